"""What both team buses share (docs/design.md §6): declarations, the hand-over queue,
counters, error replies and key expressions; no network library, no network.

:class:`Inbox` hands samples from whatever thread the library calls back on to
the event loop without blocking it: a bounded queue per subscription, drop the
oldest when the loop falls behind, and count. :class:`Declaration` is what
``subscribe``, ``serve``, ``liveliness`` and ``watch_liveliness`` return;
:class:`DeclarationOwner` keeps a bus's live ones so that closing the bus
undeclares the rest. :func:`validate_key_expr` / :func:`key_expr_includes` are
the subset of Zenoh key expressions both buses support.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import logging
import threading
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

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

    def snapshot(self, samples: list[Inbox[Any]], events: list[Inbox[Any]]) -> BusStats:
        live = Counters()
        live.values = dict(self.values)
        for inbox in samples:
            live.fold_inbox(inbox, events=False)
        for inbox in events:
            live.fold_inbox(inbox, events=True)
        return BusStats(**live.values)


def sample_inbox(
    loop: asyncio.AbstractEventLoop, handler: SampleHandler, capacity: int, name: str
) -> Inbox[tuple[str, bytes]]:
    """The bounded queue that hands (key, payload) samples to ``handler`` on the loop."""
    return Inbox(loop, lambda item: handler(item[0], item[1]), capacity=capacity, name=name)


class DeclarationOwner:
    """What both buses share: the set of live declarations and how one is made.

    A declaration removes itself from the set when closed; ``close()`` of the
    bus closes whatever is left.
    """

    _declarations: set[Declaration]

    def _declare(
        self,
        kind: str,
        key_expr: str,
        undeclare: Callable[[], None],
        inbox: Inbox[Any] | None = None,
    ) -> Declaration:
        def undeclare_and_forget() -> None:
            self._declarations.discard(declaration)
            undeclare()

        declaration = Declaration(kind, key_expr, undeclare_and_forget, inbox)
        self._declarations.add(declaration)
        logger.debug("%s declared on %s", kind, key_expr)
        return declaration


def liveliness_inbox(
    loop: asyncio.AbstractEventLoop,
    handler: LivelinessHandler,
    capacity: int | None,
    name: str,
) -> Inbox[tuple[str, bool]]:
    """The bounded queue that hands (key, alive) liveliness events to ``handler`` on the loop."""
    return Inbox(
        loop,
        lambda item: handler(item[0], item[1]),
        capacity=capacity or DEFAULT_EVENT_CAPACITY,
        name=name,
    )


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
