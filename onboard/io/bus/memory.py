"""In-process twin of the Zenoh bus, with a fault injector (docs/design.md §6, §10).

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

**Impairments.** Each link may be impaired (:mod:`onboard.io.bus.impair`):
loss, delay, jitter, reordering. Liveliness changes are delayed like the rest
but never lost (Zenoh declarations travel reliably). A lost query request or
reply means that server's answer is missing and the query runs to its
timeout, as on a real network.

What both buses share is :mod:`onboard.io.bus.common`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING

from onboard.io.bus.common import (
    DEFAULT_MAX_PENDING_QUERIES,
    DEFAULT_QUEUE_CAPACITY,
    BusClosedError,
    BusStats,
    Counters,
    Declaration,
    DeclarationOwner,
    Inbox,
    LivelinessHandler,
    QueryReply,
    error_payload,
    key_expr_includes,
    liveliness_inbox,
    run_query_handler,
    sample_inbox,
    validate_key_expr,
)
from onboard.io.bus.impair import Impairment, LinkStats, _Link
from onboard.io.ports import QueryHandler, SampleHandler

if TYPE_CHECKING:
    from onboard.io.ports import Bus

logger = logging.getLogger(__name__)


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

    def __init__(self, faults: Impairment | None = None) -> None:
        self._faults: dict[tuple[str | None, str | None], Impairment] = {}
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
        faults: Impairment | None,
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

    def faults_for(self, sender: str, receiver: str) -> Impairment | None:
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
        inbox = liveliness_inbox(
            self._loop, handler, capacity, f"{self.name} liveliness watcher {key_expr}"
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


if TYPE_CHECKING:

    def _is_a_bus(bus: MemoryBus) -> Bus:  # static check: MemoryBus satisfies the protocol
        return bus
