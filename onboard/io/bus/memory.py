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
import random
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING

from onboard.io.bus.common import (
    DEFAULT_MAX_PENDING_QUERIES,
    DEFAULT_QUEUE_CAPACITY,
    BusBase,
    Declaration,
    Inbox,
    QueryReply,
    Server,
    key_expr_includes,
    validate_key_expr,
)
from onboard.io.bus.impair import Impairment, LinkStats, _Link

if TYPE_CHECKING:
    from onboard.io.ports import Bus

logger = logging.getLogger(__name__)


# --- the in-process network ---------------------------------------------------------------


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

    def _servers(self, key_expr: str) -> list[tuple[MemoryBus, Server]]:
        return [
            (bus, server)
            for bus in self._buses.values()
            for server in bus._servers
            if key_expr_includes(key_expr, server.key)
        ]

    def _token_changed(self, owner: MemoryBus, key: str, alive: bool) -> None:
        for bus in list(self._buses.values()):
            for inbox, inbox_expr in bus._event_inboxes.items():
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


class MemoryBus(BusBase):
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
        super().__init__(
            loop,
            queue_capacity=queue_capacity,
            max_pending_queries=max_pending_queries,
            queue_names=name,
            closed_message=f"memory bus {name} is closed",
        )
        self.name = name
        self._network = network
        self._tokens: list[str] = []

    # -- Bus --

    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` to every matching subscription (handlers run later, on the loop)."""
        self._check_open()
        validate_key_expr(key, concrete=True)
        self._counters.add("published")
        self._network._publish(self, key, bytes(payload))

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

    async def query_replies(
        self, key_expr: str, payload: bytes, timeout_s: float
    ) -> list[QueryReply]:
        """Every reply within ``timeout_s``, in arrival order; returns early once all
        matching servers have answered."""
        self._check_query(key_expr, timeout_s)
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
                server: Server = server,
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

    # -- the network is what carries the messages --

    def _attach_subscriber(
        self, key_expr: str, inbox: Inbox[tuple[str, bytes]]
    ) -> Callable[[], None]:
        return _nothing  # the network routes to the bus's queues

    def _attach_watcher(self, key_expr: str, inbox: Inbox[tuple[str, bool]]) -> Callable[[], None]:
        for owner, key in self._network._tokens(key_expr):
            arrive = partial(inbox.push, (key, True))
            self._network._send(owner.name, self.name, arrive, lossy=False)
        return _nothing  # later changes: the network routes to the bus's queues

    def _attach_server(self, server: Server) -> Callable[[], None]:
        return _nothing  # the network finds the bus's servers

    async def _disconnect(self) -> None:
        """Leave the network."""
        self._network._remove(self)
        logger.debug("memory bus %s closed: %s", self.name, self.stats())

    def _matching_inboxes(self, key: str) -> list[Inbox[tuple[str, bytes]]]:
        return [
            inbox for inbox, expr in self._sample_inboxes.items() if key_expr_includes(expr, key)
        ]

    def _handle_query(
        self,
        server: Server,
        payload: bytes,
        answer_back: Callable[[QueryReply | None], None],
    ) -> None:
        """A query reached ``server`` (on the loop): answer it from a task."""
        if server.closed or self._closed:
            answer_back(None)
            return
        busy = self._admit(server)
        if busy is not None:
            answer_back(busy)
            return
        task = self._loop.create_task(self._answer(server, payload, answer_back))
        server.tasks.add(task)
        task.add_done_callback(server.tasks.discard)

    async def _answer(
        self,
        server: Server,
        payload: bytes,
        answer_back: Callable[[QueryReply | None], None],
    ) -> None:
        try:
            reply = await self._run_server(server, payload)
        except asyncio.CancelledError:
            answer_back(None)
            raise
        finally:
            server.finish()
        answer_back(reply)


def _nothing() -> None:
    pass


if TYPE_CHECKING:

    def _is_a_bus(bus: MemoryBus) -> Bus:  # static check: MemoryBus satisfies the protocol
        return bus
