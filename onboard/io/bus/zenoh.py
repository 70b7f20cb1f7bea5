"""The team bus over Zenoh, bridged into asyncio without blocking the loop (docs/design.md §6).

:class:`ZenohBus` implements :class:`onboard.io.ports.Bus` on one ``zenoh.Session``
(zenoh-python 1.x) plus :meth:`ZenohBus.watch_liveliness` for presence.
Open it from a running loop::

    async with ZenohBus.open(load_config(path)) as bus:    # or: bus = await ZenohBus.open(cfg)
        bus.subscribe("flycrane/t/agent/*/consensus", on_consensus)
        bus.publish("flycrane/t/agent/0/consensus", payload)

Who runs where:

- **Samples.** zenoh-python calls a Python callback from its own thread (one
  per declaration; Zenoh's network threads only hand samples to it). That
  callback copies the key and payload out of the sample and pushes them into
  the subscription's :class:`~onboard.io.bus.memory.Inbox`, which wakes the
  loop with ``loop.call_soon_threadsafe`` (once per burst) — it never waits for
  the loop. Handlers run in the loop's thread, at most
  :data:`~onboard.io.bus.memory.DRAIN_BATCH` per loop callback.
- **Backpressure: drop oldest, and count.** Each subscription queue holds at
  most ``queue_capacity`` samples (default 256). If the loop falls behind,
  the oldest waiting sample is discarded to make room, counted per
  subscription (:attr:`Declaration.dropped`) and per bus
  (:attr:`BusStats.dropped`), with a warning at the first drop and every
  1000th. Publishers use ``CongestionControl.DROP``: ``publish`` never waits
  for the network either (Zenoh drops the message if its transmit queue is
  full). Liveliness watchers use the same queue with a larger bound.
- **Queries served.** The queryable's callback thread schedules the async
  handler on the loop with ``asyncio.run_coroutine_threadsafe`` and returns at
  once. The handler's bytes are the reply; if it raises (or returns something
  else) the query gets an error reply carrying
  :func:`~onboard.io.bus.memory.error_payload` and the exception is logged —
  the server keeps serving. Replies are sent from a small worker pool. A
  server with ``max_pending_queries`` queries in flight answers further ones
  "busy" (error reply) straight from the callback thread.
- **Queries asked.** ``session.get`` (target ALL, no consolidation, so every
  server's reply comes back) runs in a worker thread; the coroutine awaits it.
  It returns when every server has answered, or at ``timeout_s``.
- **Open / close.** ``zenoh.open`` and ``Session.close`` run in a worker
  thread; declarations are cheap and made on the loop (zenoh-python releases
  the GIL while it waits).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
from collections.abc import Callable, Generator
from typing import TYPE_CHECKING, Any, cast

import zenoh

from onboard.io.bus.common import (
    DEFAULT_MAX_PENDING_QUERIES,
    DEFAULT_QUEUE_CAPACITY,
    BusBase,
    Declaration,
    Inbox,
    QueryReply,
    Server,
    error_reply_key,
    validate_key_expr,
)

if TYPE_CHECKING:
    from onboard.io.ports import Bus

logger = logging.getLogger(__name__)

__all__ = ["ZenohBus"]

#: Worker threads for blocking ``session.get`` calls (each lasts up to its timeout).
DEFAULT_QUERY_WORKERS = 8
#: Encoding of our error replies (Zenoh's own "Timeout" error replies have another).
ERROR_ENCODING = "application/json"
#: Extra time granted to a ``session.get`` past its own timeout before we stop waiting [s].
QUERY_GRACE_S = 1.0
#: How often :meth:`ZenohBus.wait_serving` looks at the querier's matching status [s].
SERVING_POLL_S = 0.02


class ZenohBus(BusBase):
    """:class:`onboard.io.ports.Bus` over a Zenoh session (see the module docstring).

    Use from the thread of the event loop it was opened on. ``publish``,
    ``subscribe``, ``serve``, ``liveliness`` and ``watch_liveliness`` raise
    ``ValueError`` for a key expression outside the supported subset and
    :class:`BusClosedError` once the bus is closed. A peer that dies without
    undeclaring its liveliness tokens disappears for watchers when its Zenoh
    lease expires.
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        queue_capacity: int = DEFAULT_QUEUE_CAPACITY,
        max_pending_queries: int = DEFAULT_MAX_PENDING_QUERIES,
        query_workers: int = DEFAULT_QUERY_WORKERS,
        owns_session: bool = True,
    ) -> None:
        super().__init__(
            loop,
            queue_capacity=queue_capacity,
            max_pending_queries=max_pending_queries,
            queue_names="zenoh",
            closed_message="Zenoh bus is closed",
        )
        self._session = session
        self._owns_session = owns_session
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._publishers_lock = threading.Lock()
        self._query_pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=query_workers, thread_name_prefix="zenoh-bus-query"
        )
        self._reply_pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=2, thread_name_prefix="zenoh-bus-reply"
        )

    # -- opening and closing --

    @classmethod
    def open(cls, config: zenoh.Config, **kwargs: Any) -> _OpeningBus:
        """Open a session with ``config``: ``await`` it, or use it as ``async with``.

        ``kwargs`` go to the constructor (``queue_capacity``, ...).
        """
        return _OpeningBus(cls, config, kwargs)

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for what the Bus protocol does not cover)."""
        return self._session

    async def _disconnect(self) -> None:
        """Undeclare the publishers, close the session (if owned) and stop the workers;
        never raises (failures are logged)."""
        with self._publishers_lock:
            publishers = list(self._publishers.values())
            self._publishers.clear()
        for publisher in publishers:
            try:
                publisher.undeclare()
            except Exception:
                logger.debug("undeclaring a publisher failed", exc_info=True)
        if self._owns_session:
            try:
                await asyncio.to_thread(self._session.close)
            except Exception:
                logger.warning("closing the Zenoh session failed", exc_info=True)
        self._query_pool.shutdown(wait=False, cancel_futures=True)
        self._reply_pool.shutdown(wait=False, cancel_futures=True)
        logger.info("Zenoh bus closed: %s", self.stats())

    # -- publish / subscribe --

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key`` (a declared publisher per key, cached; never waits)."""
        self._check_open()
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._declare_publisher(key)
        publisher.put(bytes(payload))
        self._counters.add("published")

    def _declare_publisher(self, key: str) -> zenoh.Publisher:
        validate_key_expr(key, concrete=True)
        with self._publishers_lock:
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = self._session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.DROP
                )
                self._publishers[key] = publisher
                logger.debug("publisher declared on %s", key)
        return publisher

    def _attach_subscriber(
        self, key_expr: str, inbox: Inbox[tuple[str, bytes]]
    ) -> Callable[[], None]:
        def on_sample(sample: zenoh.Sample) -> None:  # zenoh-python's callback thread
            if sample.kind == zenoh.SampleKind.PUT:
                inbox.push((str(sample.key_expr), sample.payload.to_bytes()))

        return self._session.declare_subscriber(key_expr, on_sample).undeclare

    # -- queries --

    def _attach_server(self, server: Server) -> Callable[[], None]:
        def on_query(query: zenoh.Query) -> None:  # zenoh-python's callback thread
            self._on_query(server, query)

        return self._session.declare_queryable(server.key, on_query).undeclare

    def _on_query(self, server: Server, query: zenoh.Query) -> None:
        """A query arrived (callback thread): hand it to the loop, never wait for it."""
        if server.closed or self._closed:
            _finalize(query)
            return
        busy = self._admit(server)
        if busy is not None:
            _reply(query, busy.key, busy.payload, ok=False)
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        coro = self._answer(server, query, payload)
        try:
            asyncio.run_coroutine_threadsafe(coro, self._loop)
        except RuntimeError:  # the loop is closed
            coro.close()
            server.finish()
            _finalize(query)

    async def _answer(self, server: Server, query: zenoh.Query, payload: bytes) -> None:
        """Run the handler (loop thread) and send its reply from the reply pool."""
        task = asyncio.current_task()
        if task is not None:
            server.tasks.add(task)
        try:
            if server.closed:
                _finalize(query)
                return
            try:
                reply = await self._run_server(server, payload)
            except asyncio.CancelledError:
                self._submit_reply(query, None)
                raise
            self._submit_reply(query, reply)
        finally:
            if task is not None:
                server.tasks.discard(task)
            server.finish()

    def _submit_reply(self, query: zenoh.Query, reply: QueryReply | None) -> None:
        """Reply (None: just finalise) off the loop; inline if the pool is gone."""

        def send() -> None:
            if reply is None:
                _finalize(query)
            else:
                _reply(query, reply.key, reply.payload, ok=reply.ok)

        try:
            self._reply_pool.submit(send)
        except RuntimeError:  # pool shut down (closing): finish here, it is quick
            send()

    async def wait_serving(self, key: str, timeout_s: float) -> bool:
        """Wait until this session knows a queryable for ``key`` (a querier's matching
        status); False after ``timeout_s``. A fresh session learns of its peers'
        queryables a moment after it opens: a query sent before reaches nobody."""
        self._check_open()
        validate_key_expr(key, concrete=True)
        querier = self._session.declare_querier(key)
        try:
            deadline = self._loop.time() + timeout_s
            # the stubs of zenoh 1.10 type matching_status as bool; it is a MatchingStatus
            while not cast(Any, querier.matching_status).matching:
                if self._loop.time() >= deadline:
                    return False
                await asyncio.sleep(SERVING_POLL_S)
            return True
        finally:
            querier.undeclare()

    async def query_replies(
        self, key_expr: str, payload: bytes, timeout_s: float
    ) -> list[QueryReply]:
        """Ask every queryable matching ``key_expr``; every reply within ``timeout_s``.

        Returns as soon as all matching servers have answered (at once when
        there is none). Error replies have ``ok`` False and the JSON of
        :func:`~onboard.io.bus.memory.error_payload` as payload.
        """
        self._check_query(key_expr, timeout_s)
        replies: list[QueryReply] = []
        future = self._loop.run_in_executor(
            self._query_pool, self._get_blocking, key_expr, bytes(payload), timeout_s, replies
        )
        try:
            await asyncio.wait_for(asyncio.shield(future), timeout_s + QUERY_GRACE_S)
        except TimeoutError:
            logger.warning("query %s: no end after %.1f s, giving up", key_expr, timeout_s)
        out = list(replies)  # the worker appends; list() takes a consistent copy under the GIL
        self._counters.add("replies_received", len(out))
        return out

    def _get_blocking(
        self, key_expr: str, payload: bytes, timeout_s: float, out: list[QueryReply]
    ) -> None:
        """Worker thread: run one ``session.get`` to its end, appending replies to ``out``."""
        try:
            replies = self._session.get(
                key_expr,
                payload=payload,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout_s,
            )
            for reply in replies:
                sample = reply.ok
                if sample is not None:
                    out.append(QueryReply(str(sample.key_expr), sample.payload.to_bytes(), True))
                    continue
                err = reply.err
                if err is None:
                    continue
                body = err.payload.to_bytes()
                if body == b"Timeout" and str(err.encoding) != ERROR_ENCODING:
                    # Zenoh's own marker (from this session or a peer on the route) that a
                    # server did not answer in time: not a reply
                    logger.debug("query %s: a server did not answer in %.3f s", key_expr, timeout_s)
                    continue
                out.append(QueryReply(error_reply_key(body), body, False))
        except Exception:
            if not self._closed:
                logger.warning("query %s failed", key_expr, exc_info=True)

    # -- liveliness --

    def liveliness(self, key: str) -> Declaration:
        """Declare the liveliness token ``key`` (presence) until closed."""
        self._check_open()
        validate_key_expr(key, concrete=True)
        token = self._session.liveliness().declare_token(key)
        return self._declare("token", key, token.undeclare)

    def _attach_watcher(self, key_expr: str, inbox: Inbox[tuple[str, bool]]) -> Callable[[], None]:
        def on_sample(sample: zenoh.Sample) -> None:  # zenoh-python's callback thread
            inbox.push((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        subscriber = self._session.liveliness().declare_subscriber(
            key_expr, on_sample, history=True
        )
        return subscriber.undeclare


class _OpeningBus:
    """``ZenohBus.open(config)``: awaitable, and an async context manager."""

    def __init__(self, cls: type[ZenohBus], config: zenoh.Config, kwargs: dict[str, Any]) -> None:
        self._cls = cls
        self._config = config
        self._kwargs = kwargs
        self._bus: ZenohBus | None = None

    async def _open(self) -> ZenohBus:
        loop = asyncio.get_running_loop()
        try:
            session = await asyncio.to_thread(zenoh.open, self._config)
        except zenoh.ZError as exc:
            raise ConnectionError(f"cannot open the Zenoh session: {exc}") from exc
        try:
            bus = self._cls(session, loop=loop, **self._kwargs)
        except BaseException:
            await asyncio.to_thread(session.close)
            raise
        logger.info("Zenoh session %s open", session.zid())
        return bus

    def __await__(self) -> Generator[Any, None, ZenohBus]:
        return self._open().__await__()

    async def __aenter__(self) -> ZenohBus:
        self._bus = await self._open()
        return self._bus

    async def __aexit__(self, *exc: object) -> None:
        if self._bus is not None:
            await self._bus.close()


def _reply(query: zenoh.Query, key: str, payload: bytes, *, ok: bool) -> None:
    """Send one reply and finalise the query (any thread; errors are logged, not raised)."""
    try:
        if ok:
            query.reply(key, payload)
        else:
            query.reply_err(payload, encoding=ERROR_ENCODING)
    except Exception:  # the querier timed out, or the session is closing
        logger.debug("reply on %s failed", key, exc_info=True)
    _finalize(query)


def _finalize(query: zenoh.Query) -> None:
    try:
        query.drop()
    except Exception:
        logger.debug("finalising a query failed", exc_info=True)


if TYPE_CHECKING:

    def _is_a_bus(bus: ZenohBus) -> Bus:  # static check: ZenohBus satisfies the protocol
        return bus
