"""In-process twin of the Zenoh bus, with a fault injector (DESIGN §6, §10; issue 7).

:class:`MemoryNetwork` connects any number of :class:`MemoryBus` members on one
asyncio event loop. It keeps the semantics of :class:`onboard.io.bus.zenoh.ZenohBus`
that the service logic can observe:

- key expressions as Zenoh matches them, for the subset used here: exact keys,
  ``*`` (exactly one chunk) and ``**`` (any number of chunks, zero included),
  anywhere in the expression; publishers, servers and liveliness tokens use
  concrete keys;
- a member receives its own publications and answers its own queries, as a
  Zenoh session does;
- handlers never run inside ``publish``: samples go through a bounded
  per-subscription queue and are handed to handlers from the event loop
  (``call_soon``), with the same drop-oldest policy and counters as the Zenoh
  adapter (:class:`Inbox`);
- queries reach every matching server; an exception in a server's handler
  becomes an error reply (and is logged), the server keeps serving;
- liveliness tokens appear to watchers (including those that start watching
  later) and disappear when undeclared or when their bus closes.

**Fault injection.** :class:`FaultConfig` (loss, delay, jitter, reordering,
seed) applies per directed link ``sender → receiver`` between two different
members (a member's traffic to itself is never impaired). On a faulty link,
each message — a published sample, a query request, a query reply — is lost
with probability ``loss``; otherwise it is delivered after ``delay_s`` plus a
uniform ``[0, jitter_s]`` extra. Without ``reorder`` a link stays FIFO (a
message never overtakes the one sent before it, so jitter only bunches
messages up); with ``reorder`` each message's delay is independent and later
messages may overtake earlier ones. Liveliness changes are delayed like the
rest but never lost (Zenoh declarations travel reliably). A lost query request
or reply means that server's answer is missing and the query runs to its
timeout, as on a real network. Each link draws from its own
:class:`random.Random` seeded from ``seed`` and the link's names, so a run is
reproducible. :class:`LinkStats` counts sent, lost, delivered and reordered
messages per link.

This module also holds what both bus implementations share (:class:`Inbox`,
:class:`Declaration`, :class:`QueryReply`, :class:`BusStats`, the error-reply
payload and key-expression checks); it imports no network library.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import logging
import math
import random
import threading
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from onboard.io.ports import QueryHandler, SampleHandler

if TYPE_CHECKING:
    from onboard.io.ports import Bus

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

__all__ = [
    "DEFAULT_EVENT_CAPACITY",
    "DEFAULT_MAX_PENDING_QUERIES",
    "DEFAULT_QUEUE_CAPACITY",
    "BusClosedError",
    "BusStats",
    "Counters",
    "Declaration",
    "FaultConfig",
    "Inbox",
    "LinkStats",
    "LivelinessHandler",
    "MemoryBus",
    "MemoryNetwork",
    "QueryReply",
    "error_payload",
    "error_reply_key",
    "key_expr_includes",
    "run_query_handler",
    "validate_key_expr",
]


# --- shared by both bus implementations ---------------------------------------------------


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


# --- fault injection ----------------------------------------------------------------------


@dataclass(frozen=True)
class FaultConfig:
    """Impairments of one directed link (see the module docstring)."""

    #: Probability that a message is lost, in [0, 1].
    loss: float = 0.0
    #: Fixed delay [s].
    delay_s: float = 0.0
    #: Extra delay, uniform in [0, jitter_s] per message [s].
    jitter_s: float = 0.0
    #: Let messages overtake each other (needs jitter_s > 0); False keeps the link FIFO.
    reorder: bool = False
    #: Seed of the link's random draws (combined with the link's names).
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.loss) and 0.0 <= self.loss <= 1.0):
            raise ValueError(f"loss: must be in [0, 1], got {self.loss!r}")
        for name in ("delay_s", "jitter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name}: must be >= 0, got {value!r}")
        if self.reorder and self.jitter_s <= 0.0:
            raise ValueError("reorder: needs jitter_s > 0 (without jitter nothing can overtake)")

    @property
    def impaired(self) -> bool:
        return self.loss > 0.0 or self.delay_s > 0.0 or self.jitter_s > 0.0


@dataclass
class LinkStats:
    """Messages on one directed link (samples, query requests and replies, liveliness)."""

    sent: int = 0
    lost: int = 0
    delivered: int = 0
    #: Messages delivered after a message sent later on the same link.
    reordered: int = 0

    @property
    def loss_rate(self) -> float:
        return self.lost / self.sent if self.sent else 0.0


@dataclass
class _Link:
    sender: str
    receiver: str
    faults: FaultConfig | None = None
    rng: random.Random = field(default_factory=random.Random)
    stats: LinkStats = field(default_factory=LinkStats)
    seq: int = 0
    max_delivered_seq: int = -1
    #: FIFO links: messages in flight, in sending order, with their due times.
    fifo: deque[tuple[float, int, Callable[[], None]]] = field(default_factory=deque)
    fifo_timer: asyncio.TimerHandle | None = None
    last_due: float = -math.inf


# --- the in-process network ---------------------------------------------------------------


@dataclass(eq=False)
class _Server:
    key: str
    handler: QueryHandler
    max_pending: int
    pending: int = 0
    tasks: set[asyncio.Task[None]] = field(default_factory=set)
    closed: bool = False


class MemoryNetwork:
    """The medium between in-process :class:`MemoryBus` members (one event loop)."""

    def __init__(self, faults: FaultConfig | None = None) -> None:
        self._faults: dict[tuple[str | None, str | None], FaultConfig] = {}
        if faults is not None:
            self._faults[(None, None)] = faults
        self._buses: dict[str, MemoryBus] = {}
        self._links: dict[tuple[str, str], _Link] = {}
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- members --

    def bus(
        self,
        name: str,
        *,
        queue_capacity: int = DEFAULT_QUEUE_CAPACITY,
        max_pending_queries: int = DEFAULT_MAX_PENDING_QUERIES,
    ) -> MemoryBus:
        """A new member called ``name`` (unique among open members); needs a running loop."""
        loop = asyncio.get_running_loop()
        if self._loop is None or self._loop.is_closed():
            self._loop = loop
        elif loop is not self._loop:
            raise RuntimeError("all members of a MemoryNetwork must share one event loop")
        if name in self._buses:
            raise ValueError(f"a member called {name!r} is already open")
        bus = MemoryBus(
            self,
            name,
            loop,
            queue_capacity=queue_capacity,
            max_pending_queries=max_pending_queries,
        )
        self._buses[name] = bus
        return bus

    @property
    def members(self) -> list[str]:
        return list(self._buses)

    # -- faults --

    def set_faults(
        self,
        faults: FaultConfig | None,
        *,
        sender: str | None = None,
        receiver: str | None = None,
    ) -> None:
        """Impair links from ``sender`` to ``receiver`` (None: any); ``faults=None`` clears.

        The most specific setting wins: (sender, receiver), then (sender, any),
        then (any, receiver), then (any, any). Changing faults reseeds the
        affected links' random draws; their counters carry on.
        """
        slot = (sender, receiver)
        if faults is None:
            self._faults.pop(slot, None)
        else:
            self._faults[slot] = faults

    def faults_for(self, sender: str, receiver: str) -> FaultConfig | None:
        """The impairments in force from ``sender`` to ``receiver`` (None: a clean link)."""
        if sender == receiver:
            return None
        for slot in ((sender, receiver), (sender, None), (None, receiver), (None, None)):
            faults = self._faults.get(slot)
            if faults is not None:
                return faults if faults.impaired else None
        return None

    def link_stats(self, sender: str, receiver: str) -> LinkStats:
        """A copy of the counters of the link ``sender → receiver``."""
        link = self._links.get((sender, receiver))
        if link is None:
            return LinkStats()
        return LinkStats(**vars(link.stats))

    def all_link_stats(self) -> dict[tuple[str, str], LinkStats]:
        return {k: LinkStats(**vars(v.stats)) for k, v in self._links.items()}

    # -- transport --

    def _link(self, sender: str, receiver: str) -> _Link:
        link = self._links.get((sender, receiver))
        if link is None:
            link = _Link(sender, receiver)
            self._links[(sender, receiver)] = link
        faults = self.faults_for(sender, receiver)
        if faults is not link.faults:
            link.faults = faults
            seed = faults.seed if faults is not None else 0
            link.rng = random.Random(f"{seed}:{sender}->{receiver}")
        return link

    def _send(
        self, sender: str, receiver: str, deliver: Callable[[], None], *, lossy: bool = True
    ) -> bool:
        """Carry one message; ``deliver`` runs on arrival. False if the message was lost."""
        link = self._link(sender, receiver)
        link.stats.sent += 1
        seq = link.seq
        link.seq += 1
        faults = link.faults
        if faults is None:
            self._arrive(link, seq, deliver)
            return True
        rng = link.rng
        if lossy and faults.loss > 0.0 and rng.random() < faults.loss:
            link.stats.lost += 1
            return False
        delay = faults.delay_s
        if faults.jitter_s > 0.0:
            delay += faults.jitter_s * rng.random()
        loop = self._running_loop()
        due = loop.time() + delay
        if faults.reorder:
            loop.call_at(due, self._arrive, link, seq, deliver)
            return True
        due = max(due, link.last_due)
        link.last_due = due
        link.fifo.append((due, seq, deliver))
        if link.fifo_timer is None:
            link.fifo_timer = loop.call_at(link.fifo[0][0], self._pump, link)
        return True

    def _pump(self, link: _Link) -> None:
        loop = self._running_loop()
        link.fifo_timer = None
        now = loop.time()
        while link.fifo and link.fifo[0][0] <= now:
            _, seq, deliver = link.fifo.popleft()
            self._arrive(link, seq, deliver)
        if link.fifo:
            link.fifo_timer = loop.call_at(link.fifo[0][0], self._pump, link)

    def _arrive(self, link: _Link, seq: int, deliver: Callable[[], None]) -> None:
        link.stats.delivered += 1
        if seq < link.max_delivered_seq:
            link.stats.reordered += 1
        else:
            link.max_delivered_seq = seq
        try:
            deliver()
        except Exception:  # a bug in this module, not in a handler (those run later)
            logger.exception("delivery %s -> %s failed", link.sender, link.receiver)

    def _running_loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            raise RuntimeError("MemoryNetwork has no member yet")
        return self._loop

    # -- routing --

    def _publish(self, sender: MemoryBus, key: str, payload: bytes) -> None:
        for bus in list(self._buses.values()):
            inboxes = bus._matching_inboxes(key)
            if not inboxes:
                continue  # no route: nothing travels

            def deliver(inboxes: list[Inbox[tuple[str, bytes]]] = inboxes) -> None:
                for inbox in inboxes:
                    inbox.push((key, payload))

            self._send(sender.name, bus.name, deliver)

    def _servers(self, key_expr: str) -> list[tuple[MemoryBus, _Server]]:
        return [
            (bus, server)
            for bus in self._buses.values()
            for server in bus._servers
            if key_expr_includes(key_expr, server.key)
        ]

    def _token_changed(self, owner: MemoryBus, key: str, alive: bool) -> None:
        for bus in list(self._buses.values()):
            for inbox_expr, inbox in bus._watchers:
                if key_expr_includes(inbox_expr, key):
                    self._send(owner.name, bus.name, partial(inbox.push, (key, alive)), lossy=False)

    def _tokens(self, key_expr: str) -> list[tuple[MemoryBus, str]]:
        return [
            (bus, key)
            for bus in self._buses.values()
            for key in bus._tokens
            if key_expr_includes(key_expr, key)
        ]

    def _remove(self, bus: MemoryBus) -> None:
        if self._buses.get(bus.name) is bus:
            del self._buses[bus.name]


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


class MemoryBus(DeclarationOwner):
    """One member of a :class:`MemoryNetwork`; implements :class:`onboard.io.ports.Bus`.

    Create it with :meth:`MemoryNetwork.bus` inside the running loop, and use it
    from that loop's thread. Closing it undeclares everything (its liveliness
    tokens disappear for the others) and cancels queries its servers were
    still answering.
    """

    def __init__(
        self,
        network: MemoryNetwork,
        name: str,
        loop: asyncio.AbstractEventLoop,
        *,
        queue_capacity: int = DEFAULT_QUEUE_CAPACITY,
        max_pending_queries: int = DEFAULT_MAX_PENDING_QUERIES,
    ) -> None:
        if queue_capacity < 1:
            raise ValueError(f"queue_capacity must be >= 1, got {queue_capacity}")
        self.name = name
        self._network = network
        self._loop = loop
        self._queue_capacity = queue_capacity
        self._max_pending = max_pending_queries
        self._closed = False
        self._counters = Counters()
        self._subscriptions: list[tuple[str, Inbox[tuple[str, bytes]]]] = []
        self._watchers: list[tuple[str, Inbox[tuple[str, bool]]]] = []
        self._servers: list[_Server] = []
        self._tokens: list[str] = []
        self._declarations: set[Declaration] = set()

    # -- Bus --

    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` to every matching subscription (handlers run later, on the loop)."""
        self._check_open()
        validate_key_expr(key, concrete=True)
        self._counters.add("published")
        self._network._publish(self, key, bytes(payload))

    def subscribe(
        self, key_expr: str, handler: SampleHandler, *, capacity: int | None = None
    ) -> Declaration:
        """Call ``handler(key, payload)`` on the loop for each matching sample.

        ``capacity`` bounds the queue (drop oldest; default: the bus's).
        """
        self._check_open()
        validate_key_expr(key_expr)
        inbox = sample_inbox(
            self._loop,
            handler,
            capacity or self._queue_capacity,
            f"{self.name} subscriber {key_expr}",
        )
        entry = (key_expr, inbox)
        self._subscriptions.append(entry)

        def undeclare() -> None:
            with contextlib.suppress(ValueError):
                self._subscriptions.remove(entry)
            self._counters.fold_inbox(inbox, events=False)

        return self._declare("subscriber", key_expr, undeclare, inbox)

    def serve(self, key: str, handler: QueryHandler) -> Declaration:
        """Answer queries matching the concrete ``key`` with ``await handler(payload)``."""
        self._check_open()
        validate_key_expr(key, concrete=True)
        server = _Server(key, handler, self._max_pending)
        self._servers.append(server)

        def undeclare() -> None:
            server.closed = True
            with contextlib.suppress(ValueError):
                self._servers.remove(server)
            for task in list(server.tasks):
                task.cancel()

        return self._declare("server", key, undeclare)

    async def wait_serving(self, key: str, timeout_s: float) -> bool:
        """Wait until some member serves ``key`` (False after ``timeout_s``)."""
        self._check_open()
        validate_key_expr(key, concrete=True)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not self._network._servers(key):
            if loop.time() >= deadline:
                return False
            await asyncio.sleep(0.01)
        return True

    async def query(self, key_expr: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """Payloads of every reply (error replies included) within ``timeout_s``."""
        return [r.payload for r in await self.query_replies(key_expr, payload, timeout_s)]

    async def query_replies(
        self, key_expr: str, payload: bytes, timeout_s: float
    ) -> list[QueryReply]:
        """Every reply within ``timeout_s``, in arrival order; returns early once all
        matching servers have answered."""
        self._check_open()
        validate_key_expr(key_expr)
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self._counters.add("queries_sent")
        servers = self._network._servers(key_expr)
        replies: list[QueryReply] = []
        done = self._loop.create_future()
        outstanding = len(servers)
        if not servers:
            return replies
        request = bytes(payload)

        def finish_one(reply: QueryReply | None) -> None:
            nonlocal outstanding
            if done.done():
                return  # too late: the query timed out
            if reply is not None:
                replies.append(reply)
                self._counters.add("replies_received")
            outstanding -= 1
            if outstanding == 0:
                done.set_result(None)

        for bus, server in servers:

            def answer_back(reply: QueryReply | None, bus: MemoryBus = bus) -> None:
                # the reply (or the end of this server's answer) travels back
                self._network._send(bus.name, self.name, lambda: finish_one(reply))

            def request_arrives(
                bus: MemoryBus = bus,
                server: _Server = server,
                answer_back: Callable[[QueryReply | None], None] = answer_back,
            ) -> None:
                bus._handle_query(server, request, answer_back)

            self._network._send(self.name, bus.name, request_arrives)
        try:
            await asyncio.wait({done}, timeout=timeout_s)
        finally:
            if not done.done():
                done.cancel()
        return list(replies)

    def liveliness(self, key: str) -> Declaration:
        """Declare the liveliness token ``key`` until closed."""
        self._check_open()
        validate_key_expr(key, concrete=True)
        self._tokens.append(key)
        self._network._token_changed(self, key, True)

        def undeclare() -> None:
            with contextlib.suppress(ValueError):
                self._tokens.remove(key)
                self._network._token_changed(self, key, False)

        return self._declare("token", key, undeclare)

    def watch_liveliness(
        self, key_expr: str, handler: LivelinessHandler, *, capacity: int | None = None
    ) -> Declaration:
        """Call ``handler(key, alive)`` on the loop as tokens matching ``key_expr``
        appear and disappear; tokens alive already are reported first."""
        self._check_open()
        validate_key_expr(key_expr)
        inbox: Inbox[tuple[str, bool]] = Inbox(
            self._loop,
            lambda item: handler(item[0], item[1]),
            capacity=capacity or DEFAULT_EVENT_CAPACITY,
            name=f"{self.name} liveliness watcher {key_expr}",
        )
        for owner, key in self._network._tokens(key_expr):
            arrive = partial(inbox.push, (key, True))
            self._network._send(owner.name, self.name, arrive, lossy=False)
        entry = (key_expr, inbox)
        self._watchers.append(entry)

        def undeclare() -> None:
            with contextlib.suppress(ValueError):
                self._watchers.remove(entry)
            self._counters.fold_inbox(inbox, events=True)

        return self._declare("liveliness watcher", key_expr, undeclare, inbox)

    def stats(self) -> BusStats:
        return self._counters.snapshot(
            [i for _, i in self._subscriptions], [i for _, i in self._watchers]
        )

    @property
    def dropped_samples(self) -> int:
        """Samples dropped so far because a subscription queue was full."""
        return self.stats().dropped

    @property
    def closed(self) -> bool:
        return self._closed

    async def close(self) -> None:
        """Undeclare everything and leave the network (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for declaration in list(self._declarations):
            declaration.close()
        self._network._remove(self)
        logger.debug("memory bus %s closed: %s", self.name, self.stats())

    async def __aenter__(self) -> MemoryBus:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    # -- internals --

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError(f"memory bus {self.name} is closed")

    def _matching_inboxes(self, key: str) -> list[Inbox[tuple[str, bytes]]]:
        return [inbox for expr, inbox in self._subscriptions if key_expr_includes(expr, key)]

    def _handle_query(
        self,
        server: _Server,
        payload: bytes,
        answer_back: Callable[[QueryReply | None], None],
    ) -> None:
        """A query reached ``server`` (on the loop): answer it from a task."""
        if server.closed or self._closed:
            answer_back(None)
            return
        if server.pending >= server.max_pending:
            self._counters.add("queries_rejected")
            logger.warning("%s: %d queries pending, answering busy", server.key, server.pending)
            answer_back(QueryReply(server.key, error_payload(server.key, "busy"), False))
            return
        server.pending += 1
        task = self._loop.create_task(self._answer(server, payload, answer_back))
        server.tasks.add(task)
        task.add_done_callback(server.tasks.discard)

    async def _answer(
        self,
        server: _Server,
        payload: bytes,
        answer_back: Callable[[QueryReply | None], None],
    ) -> None:
        try:
            reply = await run_query_handler(server.key, server.handler, payload)
        except asyncio.CancelledError:
            answer_back(None)
            raise
        finally:
            server.pending -= 1
        self._counters.add("queries_served")
        if not reply.ok:
            self._counters.add("query_errors")
        answer_back(reply)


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


if TYPE_CHECKING:

    def _is_a_bus(bus: MemoryBus) -> Bus:  # static check: MemoryBus satisfies the protocol
        return bus
