"""What both team buses share (docs/design.md §6): declarations, the hand-over queue,
counters, error replies and key expressions; no network library, no network.

:class:`Inbox` hands samples from whatever thread the library calls back on to
the event loop without blocking it: a bounded queue per subscription, drop the
oldest when the loop falls behind, and count. :class:`Declaration` is what
``subscribe``, ``serve``, ``liveliness`` and ``watch_liveliness`` return.
:class:`BusBase` is the part of a bus that does not depend on what carries the
messages: the open/closed state, key checks, subscription and watcher queues,
servers and their "busy" limit, running a server's handler, counters, and the
live declarations that closing the bus undeclares. :func:`validate_key_expr` /
:func:`key_expr_includes` are the subset of Zenoh key expressions both buses
support.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import logging
import math
import threading
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Self, TypeVar

from onboard.io.ports import QueryHandler, SampleHandler

logger = logging.getLogger(__name__)

T = TypeVar("T")

#: Called (in the event loop's thread) with a liveliness token's key and whether it is alive.
LivelinessHandler = Callable[[str, bool], None]

#: Default bound of a sample subscription's hand-over queue (samples).
DEFAULT_QUEUE_CAPACITY = 256
#: Default bound of a liveliness watcher's queue (events are rare; losing one is bad).
DEFAULT_EVENT_CAPACITY = 4096
#: Queries a server handles at once; beyond, it answers "busy" at once (error reply).
DEFAULT_MAX_PENDING_QUERIES = 32
#: Handler calls per event-loop callback before the queue yields to other callbacks.
DRAIN_BATCH = 64


class BusClosedError(RuntimeError):
    """An operation on a bus that was closed."""


def validate_key_expr(key_expr: str, *, concrete: bool = False) -> str:
    """Check ``key_expr`` against the key-expression subset the buses support.

    Chunks are separated by ``/`` and must be non-empty; ``*`` and ``**`` may
    only be whole chunks (``$*`` sub-chunk wildcards and ``#``/``?`` are
    refused); ``**/*`` and ``**/**`` are refused as Zenoh refuses non-canonical
    forms. With ``concrete`` no wildcard is allowed (publish keys, server keys,
    liveliness tokens). Returns ``key_expr``; raises ``ValueError``.
    """
    if not isinstance(key_expr, str) or not key_expr:
        raise ValueError(f"invalid key expression {key_expr!r}: empty")
    chunks = key_expr.split("/")
    for i, chunk in enumerate(chunks):
        if not chunk:
            raise ValueError(f"invalid key expression {key_expr!r}: empty chunk")
        bad = {"#", "?", "$"} & set(chunk)
        if bad:
            raise ValueError(f"invalid key expression {key_expr!r}: forbidden {''.join(bad)!r}")
        if "*" in chunk:
            if chunk not in ("*", "**"):
                raise ValueError(f"invalid key expression {key_expr!r}: '*' must be a whole chunk")
            if concrete:
                raise ValueError(f"a concrete key is needed here, not {key_expr!r}")
            if chunk == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
                raise ValueError(
                    f"invalid key expression {key_expr!r}: not canonical (write '*/**', '**')"
                )
    return key_expr


def key_expr_includes(key_expr: str, key: str) -> bool:
    """Whether the key expression ``key_expr`` matches the concrete ``key`` (Zenoh rules).

    ``*`` matches exactly one chunk and ``**`` any number of chunks (zero
    included: ``a/**`` matches ``a``); neither matches a verbatim chunk
    (one starting with ``@``), which only matches itself.
    """
    pattern = key_expr.split("/")
    chunks = key.split("/")
    pi = ki = 0
    star_pi = -1  # position of the last '**' in pattern
    star_ki = 0  # chunks of key it has absorbed up to
    while ki < len(chunks):
        if pi < len(pattern) and pattern[pi] == "**":
            star_pi, star_ki = pi, ki
            pi += 1
        elif pi < len(pattern) and (
            pattern[pi] == chunks[ki] or (pattern[pi] == "*" and not chunks[ki].startswith("@"))
        ):
            pi += 1
            ki += 1
        elif star_pi >= 0 and not chunks[star_ki].startswith("@"):
            star_ki += 1
            ki = star_ki
            pi = star_pi + 1
        else:
            return False
    while pi < len(pattern) and pattern[pi] == "**":
        pi += 1
    return pi == len(pattern)


@dataclass(frozen=True)
class QueryReply:
    """One reply to a query: ``ok`` False for an error reply (then ``payload`` is
    the JSON of :func:`error_payload`)."""

    key: str
    payload: bytes
    ok: bool


def error_payload(key: str, reason: str) -> bytes:
    """The payload of an error reply: UTF-8 JSON ``{"error": reason, "key": key}``."""
    return json.dumps({"error": reason, "key": key}, separators=(",", ":")).encode("utf-8")


def error_reply_key(payload: bytes) -> str:
    """The server key named in an :func:`error_payload` ("" when it names none)."""
    try:
        obj = json.loads(payload)
    except ValueError:
        return ""
    key = obj.get("key") if isinstance(obj, dict) else None
    return key if isinstance(key, str) else ""


@dataclass(frozen=True)
class BusStats:
    """Counters of one bus (a snapshot; closed subscriptions stay counted)."""

    #: Samples this bus published.
    published: int = 0
    #: Samples that reached one of this bus's subscription queues.
    received: int = 0
    #: Samples handed to a subscription handler.
    delivered: int = 0
    #: Samples dropped because a subscription queue was full (the oldest one goes).
    dropped: int = 0
    #: Sample or liveliness handlers that raised (logged, then ignored).
    handler_errors: int = 0
    #: Liveliness events dropped because a watcher's queue was full.
    events_dropped: int = 0
    queries_sent: int = 0
    replies_received: int = 0
    #: Queries this bus's servers answered (error replies included).
    queries_served: int = 0
    #: Server handlers that raised or returned something else than bytes → error reply.
    query_errors: int = 0
    #: Queries refused with a "busy" error reply (too many pending on that server).
    queries_rejected: int = 0


class Inbox(Generic[T]):
    """Bounded hand-over of items from any thread to handlers on an event loop.

    ``push`` may be called from any thread (the Zenoh callback thread) and
    never blocks beyond a short lock: it appends to a deque and, if no drain is
    pending, schedules one with ``loop.call_soon_threadsafe`` — one wake-up per
    burst, not per item. The drain runs in the loop's thread and hands at most
    :data:`DRAIN_BATCH` items to ``deliver`` before yielding to other loop
    callbacks (``call_soon``), so a burst cannot starve the loop.

    **Backpressure: drop oldest.** When ``capacity`` items are waiting, the
    oldest is discarded and counted in :attr:`dropped` (a warning is logged at
    the first drop and every 1000th): for control data a fresh sample is worth
    more than a stale one, and the producer must never wait for the loop.
    A ``deliver`` that raises is logged and counted in :attr:`errors`; the
    other items are still delivered.
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        deliver: Callable[[T], None],
        *,
        capacity: int,
        name: str,
        batch: int = DRAIN_BATCH,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.name = name
        self._loop = loop
        self._deliver = deliver
        self._capacity = capacity
        self._batch = max(1, batch)
        self._items: deque[T] = deque()
        self._lock = threading.Lock()
        self._scheduled = False
        self._closed = False
        #: Items pushed while open.
        self.received = 0
        #: Items discarded because the queue was full.
        self.dropped = 0
        #: Items handed to ``deliver`` (whether or not it raised).
        self.delivered = 0
        #: ``deliver`` calls that raised.
        self.errors = 0

    @property
    def capacity(self) -> int:
        return self._capacity

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def push(self, item: T) -> None:
        """Queue ``item`` for delivery on the loop (any thread; never blocks)."""
        with self._lock:
            if self._closed:
                return
            self.received += 1
            dropped = 0
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self.dropped += 1
                dropped = self.dropped
            self._items.append(item)
            schedule = not self._scheduled
            self._scheduled = True
        if dropped and (dropped == 1 or dropped % 1000 == 0):
            logger.warning(
                "%s: queue full (%d), dropped the oldest sample (%d dropped so far)",
                self.name,
                self._capacity,
                dropped,
            )
        if schedule:
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:  # the loop is closed: nobody will ever read this
                with self._lock:
                    self._closed = True
                    self._items.clear()

    def close(self) -> None:
        """Stop accepting items and forget the queued ones."""
        with self._lock:
            self._closed = True
            self._items.clear()

    def _drain(self) -> None:
        for _ in range(self._batch):
            with self._lock:
                if self._closed or not self._items:
                    self._scheduled = False
                    return
                item = self._items.popleft()
            self.delivered += 1
            try:
                self._deliver(item)
            except Exception:
                self.errors += 1
                if self.errors == 1 or self.errors % 1000 == 0:
                    logger.exception("%s: handler raised (%d times so far)", self.name, self.errors)
        with self._lock:
            if self._closed or not self._items:
                self._scheduled = False
                return
        self._loop.call_soon(self._drain)


class Declaration:
    """A subscriber, server, liveliness token or watcher; :meth:`close` undeclares it.

    Satisfies :class:`onboard.io.ports.Subscription`. Closing is idempotent and
    never raises (a failure to undeclare is logged).
    """

    def __init__(
        self,
        kind: str,
        key_expr: str,
        undeclare: Callable[[], None],
        inbox: Inbox[Any] | None = None,
    ) -> None:
        self.kind = kind
        self.key_expr = key_expr
        self.inbox = inbox
        self._undeclare: Callable[[], None] | None = undeclare

    @property
    def closed(self) -> bool:
        return self._undeclare is None

    @property
    def dropped(self) -> int:
        """Items this declaration's queue dropped (0 for servers and tokens)."""
        return self.inbox.dropped if self.inbox is not None else 0

    def close(self) -> None:
        undeclare, self._undeclare = self._undeclare, None
        if undeclare is None:
            return
        if self.inbox is not None:
            self.inbox.close()
        try:
            undeclare()
        except Exception:
            logger.warning("undeclaring %s %s failed", self.kind, self.key_expr, exc_info=True)

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"Declaration({self.kind}, {self.key_expr!r}, {state})"


class Counters:
    """Mutable counters of a bus; inbox counts are folded in when an inbox closes."""

    def __init__(self) -> None:
        self.values: dict[str, int] = dict.fromkeys(BusStats.__dataclass_fields__, 0)

    def add(self, name: str, n: int = 1) -> None:
        self.values[name] += n

    def fold_inbox(self, inbox: Inbox[Any], *, events: bool) -> None:
        if events:
            self.values["events_dropped"] += inbox.dropped
        else:
            self.values["received"] += inbox.received
            self.values["dropped"] += inbox.dropped
            self.values["delivered"] += inbox.delivered
        self.values["handler_errors"] += inbox.errors

    def snapshot(
        self, samples: list[Inbox[Any]], events: list[Inbox[Any]], servers: list[Server]
    ) -> BusStats:
        live = Counters()
        live.values = dict(self.values)
        for inbox in samples:
            live.fold_inbox(inbox, events=False)
        for inbox in events:
            live.fold_inbox(inbox, events=True)
        live.add("queries_rejected", sum(server.rejected for server in servers))
        return BusStats(**live.values)


@dataclass(eq=False)
class Server:
    """A declared server: its handler and the queries it is answering.

    ``pending`` and ``rejected`` change under ``lock`` (Zenoh's callback thread
    admits queries; the loop's thread finishes them).
    """

    key: str
    handler: QueryHandler
    max_pending: int
    lock: threading.Lock = field(default_factory=threading.Lock)
    pending: int = 0
    #: Queries answered "busy" not yet folded into the bus's counters.
    rejected: int = 0
    closed: bool = False
    tasks: set[asyncio.Task[None]] = field(default_factory=set)

    def admit(self) -> bool:
        """Count one more query pending; False (and one more rejected) at ``max_pending``."""
        with self.lock:
            if self.pending >= self.max_pending:
                self.rejected += 1
                return False
            self.pending += 1
            return True

    def finish(self) -> None:
        """One pending query is over (answered, cancelled or dropped)."""
        with self.lock:
            self.pending -= 1


_Item = TypeVar("_Item")


class BusBase(ABC):
    """The part of :class:`onboard.io.ports.Bus` that both buses share.

    A bus says how a subscription, a liveliness watcher and a server are
    attached to what carries its messages (:meth:`_attach_subscriber`,
    :meth:`_attach_watcher`, :meth:`_attach_server`, each returning what
    detaches it again) and how it lets go of that medium on close
    (:meth:`_disconnect`); this class keeps the queues, the servers, the
    counters and the live declarations. Use a bus from its loop's thread.
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop | None,
        *,
        queue_capacity: int,
        max_pending_queries: int,
        queue_names: str,
        closed_message: str,
    ) -> None:
        if queue_capacity < 1:
            raise ValueError(f"queue_capacity must be >= 1, got {queue_capacity}")
        self._loop = loop if loop is not None else asyncio.get_running_loop()
        self._queue_capacity = queue_capacity
        self._max_pending = max_pending_queries
        #: How the queues of this bus are named in logs (before "subscriber <key_expr>").
        self._queue_names = queue_names
        self._closed_message = closed_message
        self._closed = False
        self._counters = Counters()
        #: The queues of the open subscriptions and watchers, with their key expressions.
        self._sample_inboxes: dict[Inbox[tuple[str, bytes]], str] = {}
        self._event_inboxes: dict[Inbox[tuple[str, bool]], str] = {}
        self._servers: list[Server] = []
        self._declarations: set[Declaration] = set()

    # -- what a bus does with its medium --

    @abstractmethod
    def _attach_subscriber(
        self, key_expr: str, inbox: Inbox[tuple[str, bytes]]
    ) -> Callable[[], None]:
        """Start pushing the samples matching ``key_expr`` into ``inbox``."""

    @abstractmethod
    def _attach_watcher(self, key_expr: str, inbox: Inbox[tuple[str, bool]]) -> Callable[[], None]:
        """Start pushing (key, alive) into ``inbox`` for tokens matching ``key_expr``,
        those alive already first."""

    @abstractmethod
    def _attach_server(self, server: Server) -> Callable[[], None]:
        """Start handing the queries on ``server.key`` to ``server``."""

    @abstractmethod
    async def _disconnect(self) -> None:
        """Let go of the medium, once everything is undeclared."""

    # -- open / close --

    @property
    def closed(self) -> bool:
        return self._closed

    async def close(self) -> None:
        """Undeclare everything (cancelling queries this bus's servers are still
        answering), then disconnect. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for declaration in list(self._declarations):
            declaration.close()
        await self._disconnect()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- subscriptions, watchers, servers --

    def subscribe(
        self, key_expr: str, handler: SampleHandler, *, capacity: int | None = None
    ) -> Declaration:
        """Call ``handler(key, payload)`` in the loop's thread for each matching sample.

        ``capacity`` bounds this subscription's queue (default: the bus's
        ``queue_capacity``); when full, the oldest sample is dropped and counted.
        """
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[tuple[str, bytes]] = Inbox(
            self._loop,
            lambda item: handler(item[0], item[1]),
            capacity=capacity or self._queue_capacity,
            name=f"{self._queue_names} subscriber {key_expr}",
        )
        detach = self._attach_subscriber(key_expr, inbox)
        return self._declare_queue("subscriber", key_expr, inbox, self._sample_inboxes, detach)

    def watch_liveliness(
        self, key_expr: str, handler: LivelinessHandler, *, capacity: int | None = None
    ) -> Declaration:
        """Call ``handler(key, alive)`` in the loop's thread as tokens matching
        ``key_expr`` appear (True) and disappear (False); tokens already alive are
        reported first."""
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[tuple[str, bool]] = Inbox(
            self._loop,
            lambda item: handler(item[0], item[1]),
            capacity=capacity or DEFAULT_EVENT_CAPACITY,
            name=f"{self._queue_names} liveliness watcher {key_expr}",
        )
        detach = self._attach_watcher(key_expr, inbox)
        return self._declare_queue(
            "liveliness watcher", key_expr, inbox, self._event_inboxes, detach
        )

    def serve(self, key: str, handler: QueryHandler) -> Declaration:
        """Answer queries on the concrete ``key`` with ``await handler(payload)``.

        The handler runs in the loop's thread. An exception (or a result that is
        not bytes) is logged and answered with an error reply; the server keeps
        serving.
        """
        self._check_open()
        validate_key_expr(key, concrete=True)
        server = Server(key, handler, self._max_pending)
        detach = self._attach_server(server)
        self._servers.append(server)

        def undeclare() -> None:
            server.closed = True
            with contextlib.suppress(ValueError):
                self._servers.remove(server)
            with server.lock:
                self._counters.add("queries_rejected", server.rejected)
                server.rejected = 0
            detach()
            for task in list(server.tasks):
                task.cancel()

        return self._declare("server", key, undeclare)

    async def query(self, key_expr: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """Payloads of every reply (error replies included, see ``query_replies``)."""
        return [r.payload for r in await self.query_replies(key_expr, payload, timeout_s)]

    @abstractmethod
    async def query_replies(
        self, key_expr: str, payload: bytes, timeout_s: float
    ) -> list[QueryReply]:
        """Every reply to ``payload`` from the servers matching ``key_expr`` within
        ``timeout_s``, in arrival order; returns early once all have answered."""

    # -- counters --

    def stats(self) -> BusStats:
        """A snapshot of this bus's counters."""
        return self._counters.snapshot(
            list(self._sample_inboxes), list(self._event_inboxes), list(self._servers)
        )

    @property
    def dropped_samples(self) -> int:
        """Samples dropped so far because a subscription queue was full."""
        return self.stats().dropped

    # -- for the buses --

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError(self._closed_message)

    def _check_query(self, key_expr: str, timeout_s: float) -> None:
        """Refuse a query the bus cannot send; count the others as sent."""
        self._check_open()
        validate_key_expr(key_expr)
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self._counters.add("queries_sent")

    def _admit(self, server: Server) -> QueryReply | None:
        """Take a query in (None), or the "busy" error reply to send at once."""
        if server.admit():
            return None
        logger.warning("%s: %d queries pending, answering busy", server.key, server.pending)
        return QueryReply(server.key, error_payload(server.key, "busy"), False)

    async def _run_server(self, server: Server, payload: bytes) -> QueryReply:
        """The reply of ``server``'s handler to an admitted query, counted."""
        reply = await run_query_handler(server.key, server.handler, payload)
        self._counters.add("queries_served")
        if not reply.ok:
            self._counters.add("query_errors")
        return reply

    def _declare_queue(
        self,
        kind: str,
        key_expr: str,
        inbox: Inbox[_Item],
        queues: dict[Inbox[_Item], str],
        detach: Callable[[], None],
    ) -> Declaration:
        queues[inbox] = key_expr

        def undeclare() -> None:
            queues.pop(inbox, None)
            self._counters.fold_inbox(inbox, events=queues is self._event_inboxes)
            detach()

        return self._declare(kind, key_expr, undeclare, inbox)

    def _declare(
        self,
        kind: str,
        key_expr: str,
        undeclare: Callable[[], None],
        inbox: Inbox[Any] | None = None,
    ) -> Declaration:
        """A declaration that leaves the bus's live ones when closed (``close()`` of
        the bus closes whatever is left)."""

        def undeclare_and_forget() -> None:
            self._declarations.discard(declaration)
            undeclare()

        declaration = Declaration(kind, key_expr, undeclare_and_forget, inbox)
        self._declarations.add(declaration)
        logger.debug("%s declared on %s", kind, key_expr)
        return declaration


async def run_query_handler(key: str, handler: QueryHandler, payload: bytes) -> QueryReply:
    """Run a server's handler on ``payload``; an exception or a non-bytes result
    becomes an error reply (logged), so a faulty handler never takes its server down."""
    try:
        result: object = await _awaitable(handler(payload))
        if not isinstance(result, bytes | bytearray | memoryview):
            raise TypeError(f"query handler returned {type(result).__name__}, not bytes")
        return QueryReply(key, bytes(result), True)
    except asyncio.CancelledError:
        raise
    except Exception as exc:
        logger.exception("query handler for %s raised; answering with an error reply", key)
        return QueryReply(key, error_payload(key, f"{type(exc).__name__}: {exc}"), False)


def _awaitable(value: Awaitable[bytes]) -> Awaitable[bytes]:
    if not inspect.isawaitable(value):
        raise TypeError(f"query handler returned {type(value).__name__}, not an awaitable")
    return value
