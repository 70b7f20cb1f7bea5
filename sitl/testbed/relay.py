"""Userspace UDP relay that delays, jitters and reorders datagrams (networked tests).

The test hosts of :mod:`sitl.testbed.netns` have no ``netem`` qdisc, so delay, jitter
and reordering are made here, in a small forwarder on the path between two
companion computers; packet loss is made by nftables in the namespaces
(:meth:`sitl.testbed.netns.TestNet.set_loss`).

**Why UDP.** Zenoh peers between agents use ``udp/`` endpoints in the
networked tests. Over TCP a reordered segment is put back in order by the
receiving kernel and a lost one is retransmitted (after at least the 200 ms
minimum RTO when no later segment follows), so the application would see
neither reordering nor loss, only stalls. Over UDP one Zenoh batch is one
datagram: a datagram held longer than the next one arrives after it (real
reordering of consensus messages), and a dropped one is gone (the deadline
policy of docs/design.md §6 has to cope).

**What it does.** Each :class:`Route` listens on one UDP address and forwards
to one target. A new client address gets its own upstream socket (bound on
the route's ``upstream_host``, ephemeral port) connected to the target; what
the target answers on it goes back to that client from the listening socket.
Both directions go through a delay line with the semantics of
:class:`onboard.io.bus.memory.Impairment` (one vocabulary for both fault
injectors): each datagram is lost with probability ``loss`` (normally 0 here:
loss is nftables' job), else sent after ``delay_s`` + uniform ``[0, jitter_s]``;
without ``reorder`` a direction stays FIFO, with it each datagram's delay is
independent and later ones may overtake earlier ones. Randomness comes from one
:class:`random.Random` per direction seeded from ``seed`` and the route, so a
run is reproducible.

The impairment can be changed while running: SIGHUP re-reads the JSON file
given with ``--config`` (keys of :class:`Impairment`); a bad file is logged
and the old setting kept. Counters per route and direction are written as JSON
to ``--stats`` on exit (SIGTERM/SIGINT) and on SIGUSR1.

::

    python -m sitl.testbed.relay --route 10.1.2.253:7001=10.1.2.2:7447 [--route ...]
        [--upstream-host 10.1.2.253] [--config impair.json] [--stats stats.json]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import random
import signal
import sys
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

from onboard.io.bus.impair import Impairment

logger = logging.getLogger(__name__)

Address = tuple[str, int]
T = TypeVar("T")

#: Upstream sockets of clients silent this long are closed [s].
IDLE_SESSION_S = 60.0


@dataclass(frozen=True)
class Route:
    """Datagrams to ``listen`` go to ``target``; the answers come back the same way."""

    listen: Address
    target: Address
    #: Local address of the upstream sockets ("" = any).
    upstream_host: str = ""


def parse_address(text: str) -> Address:
    """``host:port`` → (host, port); ``ValueError`` naming the bad part."""
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"address {text!r}: expected HOST:PORT")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"address {text!r}: port must be an integer") from None
    if not 0 < number < 65536:
        raise ValueError(f"address {text!r}: port must be in 1..65535")
    return host, number


def parse_route(text: str, upstream_host: str = "") -> Route:
    """``LISTEN=TARGET`` (both ``host:port``)."""
    listen, sep, target = text.partition("=")
    if not sep:
        raise ValueError(f"route {text!r}: expected LISTEN_HOST:PORT=TARGET_HOST:PORT")
    return Route(parse_address(listen), parse_address(target), upstream_host)


@dataclass
class DirectionStats:
    """Datagrams of one direction of one route."""

    received: int = 0
    lost: int = 0
    forwarded: int = 0
    #: Forwarded after a datagram received later in the same direction.
    reordered: int = 0
    #: Could not be sent (socket error).
    send_errors: int = 0
    #: How late datagrams went out after their due time (timer and scheduling
    #: latency of this process), largest and total [s].
    late_max_s: float = 0.0
    late_total_s: float = 0.0


class DelayLine(Generic[T]):
    """One direction: impair, then call ``send(item)`` when each item is due.

    Items are whatever the caller needs on arrival (here: a datagram and its
    destination); :attr:`stats` counts them.
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        send: Callable[[T], None],
        faults: Impairment,
        name: str,
    ) -> None:
        self._loop = loop
        self._send = send
        self.name = name
        self.stats = DirectionStats()
        self._seq = 0
        self._max_sent_seq = -1
        self._fifo: deque[tuple[float, int, T]] = deque()
        self._timer: asyncio.TimerHandle | None = None
        self._last_due = -math.inf
        self._timers: set[asyncio.TimerHandle] = set()
        self.configure(faults)

    def configure(self, faults: Impairment) -> None:
        """New impairment (reseeds the draws; items in flight keep their due times)."""
        self.faults = faults
        self._rng = random.Random(f"{faults.seed}:{self.name}")

    def push(self, item: T) -> None:
        f = self.faults
        self.stats.received += 1
        seq = self._seq
        self._seq += 1
        if f.loss > 0.0 and self._rng.random() < f.loss:
            self.stats.lost += 1
            return
        now = self._loop.time()
        if not f.impaired and not self._fifo:
            self._emit(seq, item, now)
            return
        delay = f.delay_s + (f.jitter_s * self._rng.random() if f.jitter_s > 0.0 else 0.0)
        due = now + delay
        if f.reorder:
            self._schedule_alone(due, seq, item)
            return
        due = max(due, self._last_due)  # FIFO: never overtake the item before
        self._last_due = due
        self._fifo.append((due, seq, item))
        if self._timer is None:
            self._timer = self._loop.call_at(self._fifo[0][0], self._pump)

    def _schedule_alone(self, due: float, seq: int, item: T) -> None:
        def fire() -> None:
            self._timers.discard(handle)
            self._emit(seq, item, due)

        handle = self._loop.call_at(due, fire)
        self._timers.add(handle)

    def _pump(self) -> None:
        self._timer = None
        now = self._loop.time()
        while self._fifo and self._fifo[0][0] <= now:
            due, seq, item = self._fifo.popleft()
            self._emit(seq, item, due)
        if self._fifo:
            self._timer = self._loop.call_at(self._fifo[0][0], self._pump)

    def _emit(self, seq: int, item: T, due: float) -> None:
        late = max(0.0, self._loop.time() - due)
        self.stats.late_max_s = max(self.stats.late_max_s, late)
        self.stats.late_total_s += late
        if seq < self._max_sent_seq:
            self.stats.reordered += 1
        else:
            self._max_sent_seq = seq
        try:
            self._send(item)
            self.stats.forwarded += 1
        except OSError:
            self.stats.send_errors += 1

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        for handle in self._timers:
            handle.cancel()
        self._timers.clear()
        self._fifo.clear()


class _Listener(asyncio.DatagramProtocol):
    def __init__(self, relay: RouteRelay) -> None:
        self.relay = relay

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.relay.from_client(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        logger.debug("listener error: %s", exc)


class _Upstream(asyncio.DatagramProtocol):
    def __init__(self, session: _Session) -> None:
        self.session = session

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.session.from_target(data)

    def error_received(self, exc: Exception) -> None:
        logger.debug("upstream error: %s", exc)  # e.g. ICMP port unreachable: target not up yet


@dataclass
class _Session:
    relay: RouteRelay
    client: Address
    transport: asyncio.DatagramTransport | None = None
    pending: list[bytes] = field(default_factory=list)
    last_s: float = 0.0

    def from_target(self, data: bytes) -> None:
        self.last_s = self.relay.loop.time()
        self.relay.back.push((data, self.client))

    def send_up(self, data: bytes) -> None:
        if self.transport is None:
            self.pending.append(data)  # the upstream socket is still opening
        else:
            self.transport.sendto(data)


class RouteRelay:
    """One route: the listening socket, the client sessions, both delay lines."""

    def __init__(self, route: Route, faults: Impairment, loop: asyncio.AbstractEventLoop) -> None:
        self.route = route
        self.loop = loop
        self.listener: asyncio.DatagramTransport | None = None
        self.sessions: dict[Address, _Session] = {}
        name = f"{route.listen[0]}:{route.listen[1]}->{route.target[0]}:{route.target[1]}"
        self.name = name
        self.forth: DelayLine[tuple[bytes, _Session]] = DelayLine(
            loop, self._deliver_up, faults, name + "/forth"
        )
        self.back: DelayLine[tuple[bytes, Address]] = DelayLine(
            loop, self._deliver_back, faults, name + "/back"
        )

    async def start(self) -> None:
        transport, _ = await self.loop.create_datagram_endpoint(
            lambda: _Listener(self), local_addr=self.route.listen
        )
        self.listener = transport

    def configure(self, faults: Impairment) -> None:
        self.forth.configure(faults)
        self.back.configure(faults)

    def from_client(self, data: bytes, client: Address) -> None:
        session = self.sessions.get(client)
        if session is None:
            session = _Session(self, client, last_s=self.loop.time())
            self.sessions[client] = session
            self.loop.create_task(self._open_upstream(session))
        session.last_s = self.loop.time()
        self.forth.push((data, session))

    async def _open_upstream(self, session: _Session) -> None:
        local = (self.route.upstream_host, 0) if self.route.upstream_host else None
        try:
            transport, _ = await self.loop.create_datagram_endpoint(
                lambda: _Upstream(session), local_addr=local, remote_addr=self.route.target
            )
        except OSError as exc:
            logger.warning("%s: cannot open the upstream socket: %s", self.name, exc)
            self.sessions.pop(session.client, None)
            return
        session.transport = transport
        for data in session.pending:
            transport.sendto(data)
        session.pending.clear()

    def _deliver_up(self, item: tuple[bytes, _Session]) -> None:
        data, session = item
        session.send_up(data)

    def _deliver_back(self, item: tuple[bytes, Address]) -> None:
        data, client = item
        if self.listener is not None:
            self.listener.sendto(data, client)

    def expire(self, now_s: float) -> None:
        for client, session in list(self.sessions.items()):
            if now_s - session.last_s > IDLE_SESSION_S:
                if session.transport is not None:
                    session.transport.close()
                del self.sessions[client]

    def stats(self) -> dict[str, Any]:
        return {
            "listen": f"{self.route.listen[0]}:{self.route.listen[1]}",
            "target": f"{self.route.target[0]}:{self.route.target[1]}",
            "sessions": len(self.sessions),
            "forth": asdict(self.forth.stats),
            "back": asdict(self.back.stats),
        }

    def close(self) -> None:
        self.forth.close()
        self.back.close()
        for session in self.sessions.values():
            if session.transport is not None:
                session.transport.close()
        if self.listener is not None:
            self.listener.close()


def load_faults(path: str | Path) -> Impairment:
    """A :class:`Impairment` from a JSON object; ``ValueError`` naming the bad key."""
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object")
    known = set(Impairment.__dataclass_fields__)
    unknown = sorted(set(obj) - known)
    if unknown:
        raise ValueError(f"{path}: unknown key {unknown[0]!r}; expected some of {sorted(known)}")
    try:
        return Impairment(**obj)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_faults(path: str | Path, faults: Impairment) -> None:
    """Write ``faults`` for :func:`load_faults` (atomically: write, then rename)."""
    target = Path(path)
    tmp = target.with_suffix(target.suffix + ".tmp")
    tmp.write_text(json.dumps(asdict(faults)))
    tmp.replace(target)


async def serve(
    routes: Sequence[Route],
    faults: Impairment,
    stop: asyncio.Event,
    *,
    config_path: str | None = None,
    stats_path: str | None = None,
) -> int:
    loop = asyncio.get_running_loop()
    relays = [RouteRelay(r, faults, loop) for r in routes]

    def write_stats() -> None:
        if stats_path:
            Path(stats_path).write_text(json.dumps([r.stats() for r in relays], indent=1))

    def reload() -> None:
        if not config_path:
            return
        try:
            new = load_faults(config_path)
        except ValueError as exc:
            logger.error("relay: keeping the old impairment: %s", exc)
            return
        for r in relays:
            r.configure(new)
        logger.info("relay: impairment now %s", new)

    try:
        for r in relays:
            await r.start()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        loop.add_signal_handler(signal.SIGHUP, reload)
        loop.add_signal_handler(signal.SIGUSR1, write_stats)
        print(f"relay ready: {len(relays)} routes", flush=True)
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 5.0)
            for r in relays:
                r.expire(loop.time())
    finally:
        write_stats()
        for r in relays:
            r.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.testbed.relay", description=__doc__)
    ap.add_argument("--route", action="append", default=[], help="LISTEN_HOST:PORT=TARGET:PORT")
    ap.add_argument("--upstream-host", default="", help="local address of the upstream sockets")
    ap.add_argument("--config", help="JSON impairment (Impairment keys), re-read on SIGHUP")
    ap.add_argument("--stats", help="write counters here as JSON on exit and on SIGUSR1")
    args = ap.parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s relay %(levelname)s %(message)s")
    try:
        routes = [parse_route(r, args.upstream_host) for r in args.route]
        if not routes:
            raise ValueError("--route: give at least one")
        faults = load_faults(args.config) if args.config else Impairment()
    except ValueError as exc:
        ap.error(str(exc))
    try:
        return asyncio.run(
            serve(routes, faults, asyncio.Event(), config_path=args.config, stats_path=args.stats)
        )
    except OSError as exc:
        sys.stderr.write(f"relay: {exc}\n")
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
