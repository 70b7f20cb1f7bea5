"""The team bus (onboard.io.ports.Bus): one contract suite over ZenohBus and MemoryBus.

Zenoh sessions are loopback peers on free ports with multicast scouting off, a
full mesh (each listens on its own endpoint and connects to the earlier ones).
Every bus is closed when its test ends, passed or failed, and each test runs
under an asyncio timeout inside pytest-timeout's.

Also here: the memory bus's fault injector, key-expression matching checked
against Zenoh's own, the clocks, and the Zenoh config helpers.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import re
import threading
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

import pytest
import zenoh

from onboard.io import clock as clock_module
from onboard.io.bus.common import BusClosedError, key_expr_includes, validate_key_expr
from onboard.io.bus.impair import Impairment
from onboard.io.bus.memory import MemoryBus, MemoryNetwork
from onboard.io.bus.zenoh import ZenohBus
from onboard.io.clock import TIMER_GRAIN_S, OffsetClock, SystemClock
from onboard.io.zenoh_config import (
    ZenohConfigError,
    free_tcp_endpoint,
    load_config,
    loopback_config,
)

pytestmark = pytest.mark.timeout(60)
logger = logging.getLogger(__name__)

T = TypeVar("T")
AnyBus = ZenohBus | MemoryBus
BACKENDS = ("zenoh", "memory")
ASYNC_TIMEOUT_S = 30.0


def run(coro: Awaitable[T], timeout_s: float = ASYNC_TIMEOUT_S) -> T:
    """Run ``coro`` on a fresh loop, cancelled (so its buses close) after ``timeout_s``."""

    async def main() -> T:
        return await asyncio.wait_for(coro, timeout_s)

    return asyncio.run(main())


@contextlib.asynccontextmanager
async def team(backend: str, n: int = 2, **kwargs: Any) -> AsyncIterator[list[AnyBus]]:
    """``n`` connected buses of one backend; all closed on exit, whatever happens."""
    async with contextlib.AsyncExitStack() as stack:
        buses: list[AnyBus] = []
        if backend == "zenoh":
            endpoints = [free_tcp_endpoint() for _ in range(n)]
            for i in range(n):
                conf = loopback_config(listen=[endpoints[i]], connect=endpoints[:i])
                zbus = await ZenohBus.open(conf, **kwargs)
                stack.push_async_callback(zbus.close)
                buses.append(zbus)
        else:
            network = MemoryNetwork()
            for i in range(n):
                mbus = network.bus(f"member{i}", **kwargs)
                stack.push_async_callback(mbus.close)
                buses.append(mbus)
        yield buses


async def settle(buses: list[AnyBus], timeout_s: float = 10.0) -> None:
    """Return once every declaration made so far is known to every other member.

    Each member declares a probe subscriber last; once a probe sample from
    every other member reached it, the earlier declarations (sent before, on
    the same link) have arrived too — both ways, for every pair.
    """
    if not any(isinstance(b, ZenohBus) for b in buses):
        await asyncio.sleep(0)
        return
    token = uuid.uuid4().hex
    seen: set[tuple[int, int]] = set()
    probes = []
    for j, bus in enumerate(buses):

        def on_probe(key: str, payload: bytes, j: int = j) -> None:
            seen.add((int(payload), j))

        probes.append(bus.subscribe(f"probe/{token}/{j}", on_probe))
    wanted = {(i, j) for i in range(len(buses)) for j in range(len(buses)) if i != j}
    deadline = time.monotonic() + timeout_s
    try:
        while not wanted <= seen:
            assert time.monotonic() < deadline, f"members not connected: {sorted(wanted - seen)}"
            for i, j in wanted - seen:
                buses[i].publish(f"probe/{token}/{j}", str(i).encode())
            await asyncio.sleep(0.02)
    finally:
        for probe in probes:
            probe.close()


async def until(predicate: Callable[[], bool], timeout_s: float = 5.0, what: str = "") -> None:
    """Poll ``predicate`` every 2 ms until it holds; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or predicate}")
        await asyncio.sleep(0.002)


def _add_key(seen: set[str], key: str, payload: bytes) -> None:
    seen.add(key)


def _append_payload(out: list[bytes], key: str, payload: bytes) -> None:
    out.append(payload)


def u32(i: int) -> bytes:
    return i.to_bytes(4, "little")


def from_u32(payload: bytes) -> int:
    return int.from_bytes(payload[:4], "little")


# --- contract: publish / subscribe ----------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_samples_reach_handlers_on_the_loop_thread(backend: str) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):
            loop_thread = threading.get_ident()
            got: list[tuple[str, bytes, int]] = []
            b.subscribe(
                "flycrane/t/agent/*/consensus",
                lambda k, p: got.append((k, p, threading.get_ident())),
            )
            await settle([a, b])
            delivered, published = b.stats().delivered, a.stats().published
            for i in range(20):
                a.publish("flycrane/t/agent/0/consensus", u32(i))
            assert got == []  # never delivered synchronously from publish
            await until(lambda: len(got) == 20, what="20 samples")
            assert [from_u32(p) for _, p, _ in got] == list(range(20))
            assert {k for k, _, _ in got} == {"flycrane/t/agent/0/consensus"}
            assert {t for _, _, t in got} == {loop_thread}
            assert b.stats().delivered - delivered == 20
            assert a.stats().published - published == 20

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_own_publications_are_delivered_too(backend: str) -> None:
    async def body() -> None:
        async with team(backend, 1) as (a,):
            got: list[bytes] = []
            a.subscribe("t/self", lambda k, p: got.append(p))
            a.publish("t/self", b"me")
            await until(lambda: got == [b"me"], what="own sample")

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_wildcard_subscriptions(backend: str) -> None:
    exprs = [
        "flycrane/t/**",
        "flycrane/t/agent/*/status",
        "flycrane/t/agent/1/status",
        "flycrane/t/agent/**",
        "flycrane/*/reference",
        "flycrane/t/mocap/*",
    ]
    keys = [
        "flycrane/t/agent/0/status",
        "flycrane/t/agent/1/status",
        "flycrane/t/agent/1/plan",
        "flycrane/t/reference",
        "flycrane/t/mocap/load",
        "flycrane/u/agent/0/status",
    ]

    async def body() -> None:
        async with team(backend) as (a, b):
            got: dict[str, set[str]] = {e: set() for e in exprs}
            for expr in exprs:
                b.subscribe(expr, partial(_add_key, got[expr]))
            await settle([a, b])
            for key in keys:
                a.publish(key, key.encode())
            expected = {e: {k for k in keys if zenoh.KeyExpr(e).includes(k)} for e in exprs}
            total = sum(len(v) for v in expected.values())
            await until(lambda: sum(len(v) for v in got.values()) >= total, what="samples")
            await asyncio.sleep(0.05)  # nothing else comes
            assert got == expected
            assert expected["flycrane/t/agent/*/status"] == {
                "flycrane/t/agent/0/status",
                "flycrane/t/agent/1/status",
            }

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_closed_subscription_stops_delivery(backend: str) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):
            got: list[bytes] = []
            sub = b.subscribe("t/x", lambda k, p: got.append(p))
            await settle([a, b])
            a.publish("t/x", b"1")
            await until(lambda: got == [b"1"])
            sub.close()
            sub.close()  # idempotent
            a.publish("t/x", b"2")
            await asyncio.sleep(0.1)
            assert got == [b"1"]

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_handler_exception_does_not_stop_delivery(
    backend: str, caplog: pytest.LogCaptureFixture
) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):
            got: list[int] = []

            def handler(key: str, payload: bytes) -> None:
                if from_u32(payload) == 1:
                    raise RuntimeError("bad sample")
                got.append(from_u32(payload))

            b.subscribe("t/x", handler)
            await settle([a, b])
            for i in range(3):
                a.publish("t/x", u32(i))
            await until(lambda: got == [0, 2])
            assert b.stats().handler_errors == 1

    with caplog.at_level(logging.ERROR):
        run(body())
    assert "bad sample" in caplog.text


# --- contract: queries ----------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_queries_reach_every_matching_server(backend: str) -> None:
    async def body() -> None:
        async with team(backend, 3) as buses:
            loop_thread = threading.get_ident()
            threads: set[int] = set()

            def server(i: int) -> Callable[[bytes], Awaitable[bytes]]:
                async def answer(payload: bytes) -> bytes:
                    threads.add(threading.get_ident())
                    await asyncio.sleep(0.01)
                    return f"{i}:".encode() + payload

                return answer

            for i in (1, 2):
                buses[i].serve(f"flycrane/t/agent/{i}/cmd", server(i))
                buses[i].serve("flycrane/t/everyone", server(10 + i))
            buses[0].serve("flycrane/t/agent/0/cmd", server(0))  # its own server answers too
            await settle(buses)
            q = buses[0]
            t0 = time.monotonic()
            replies = await q.query("flycrane/t/agent/*/cmd", b"ping", 30.0)
            assert time.monotonic() - t0 < 15.0  # returns when all answered, not at the timeout
            assert sorted(replies) == [b"0:ping", b"1:ping", b"2:ping"]
            detailed = await q.query_replies("flycrane/t/agent/2/cmd", b"x", 3.0)
            assert [(r.key, r.payload, r.ok) for r in detailed] == [
                ("flycrane/t/agent/2/cmd", b"2:x", True)
            ]
            # two servers on the same key: both replies come back (no consolidation)
            assert sorted(await q.query("flycrane/t/everyone", b"y", 3.0)) == [b"11:y", b"12:y"]
            assert threads == {loop_thread}
            assert buses[1].stats().queries_served == 2
            assert q.stats().replies_received == 6

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_query_without_any_server_returns_no_reply(backend: str) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):
            await settle([a, b])
            t0 = time.monotonic()
            assert await a.query("flycrane/t/nobody/**", b"", 0.3) == []
            assert time.monotonic() - t0 < 5.0  # ends at its timeout, does not hang

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_query_times_out_on_a_slow_server(backend: str) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):
            started = asyncio.Event()

            async def slow(payload: bytes) -> bytes:
                started.set()
                await asyncio.sleep(10.0)
                return b"late"

            async def quick(payload: bytes) -> bytes:
                return b"quick"

            b.serve("t/slow/cmd", slow)
            b.serve("t/quick/cmd", quick)
            await settle([a, b])
            t0 = time.monotonic()
            assert await a.query("t/slow/cmd", b"", 0.3) == []
            elapsed = time.monotonic() - t0
            assert started.is_set()
            assert 0.25 <= elapsed < 5.0, elapsed  # its timeout, not the server's 10 s
            # the one that answers in time is returned, the slow one is not waited for past it
            t0 = time.monotonic()
            assert await a.query("t/*/cmd", b"", 0.3) == [b"quick"]
            assert time.monotonic() - t0 < 5.0
        # leaving the block closed both buses with the slow handlers still pending

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_raising_handler_gives_an_error_reply_and_keeps_serving(
    backend: str, caplog: pytest.LogCaptureFixture
) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):

            async def handler(payload: bytes) -> bytes:
                if payload == b"boom":
                    raise ValueError("cannot do boom")
                if payload == b"str":
                    return "not bytes"  # type: ignore[return-value]
                return b"ack:" + payload

            b.serve("flycrane/t/agent/1/cmd", handler)
            await settle([a, b])
            (reply,) = await a.query_replies("flycrane/t/agent/1/cmd", b"boom", 2.0)
            assert not reply.ok
            error = json.loads(reply.payload)
            assert error["key"] == reply.key == "flycrane/t/agent/1/cmd"
            assert "ValueError" in error["error"] and "cannot do boom" in error["error"]
            (reply,) = await a.query_replies("flycrane/t/agent/1/cmd", b"str", 2.0)
            assert not reply.ok and "TypeError" in json.loads(reply.payload)["error"]
            # the server is still there
            assert await a.query("flycrane/t/agent/1/cmd", b"arm", 2.0) == [b"ack:arm"]
            stats = b.stats()
            assert (stats.queries_served, stats.query_errors) == (3, 2)

    with caplog.at_level(logging.ERROR):
        run(body())
    assert "cannot do boom" in caplog.text


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_server_with_too_many_pending_queries_answers_busy(backend: str) -> None:
    async def body() -> None:
        async with team(backend, max_pending_queries=1) as (a, b):

            async def slow(payload: bytes) -> bytes:
                await asyncio.sleep(0.3)
                return b"done"

            b.serve("t/b/cmd", slow)
            await settle([a, b])
            first = asyncio.create_task(a.query_replies("t/b/cmd", b"1", 3.0))
            await until(lambda: b.stats().queries_served == 0 and _pending(b) == 1)
            (busy,) = await a.query_replies("t/b/cmd", b"2", 3.0)
            assert not busy.ok and json.loads(busy.payload)["error"] == "busy"
            assert [r.payload for r in await first] == [b"done"]
            assert b.stats().queries_rejected == 1
            assert await a.query("t/b/cmd", b"3", 3.0) == [b"done"]  # free again

    run(body())


def _pending(bus: AnyBus) -> int:
    return sum(server.pending for server in bus._servers)


# --- contract: liveliness -------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_liveliness_appears_and_disappears(backend: str) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):
            loop_thread = threading.get_ident()
            events: list[tuple[str, bool]] = []
            threads: set[int] = set()

            def on_change(key: str, alive: bool) -> None:
                threads.add(threading.get_ident())
                events.append((key, alive))

            a.liveliness("flycrane/t/alive/agent/0")  # alive before anyone watches
            await settle([a, b])
            b.watch_liveliness("flycrane/t/alive/**", on_change)
            await until(lambda: ("flycrane/t/alive/agent/0", True) in events, what="history")
            token = a.liveliness("flycrane/t/alive/agent/1")
            await until(lambda: ("flycrane/t/alive/agent/1", True) in events, what="appear")
            token.close()
            await until(lambda: ("flycrane/t/alive/agent/1", False) in events, what="gone")
            await a.close()  # a member leaving takes its tokens with it
            await until(lambda: ("flycrane/t/alive/agent/0", False) in events, what="bus closed")
            assert events == [
                ("flycrane/t/alive/agent/0", True),
                ("flycrane/t/alive/agent/1", True),
                ("flycrane/t/alive/agent/1", False),
                ("flycrane/t/alive/agent/0", False),
            ]
            assert threads == {loop_thread}

    run(body())


# --- contract: the loop is never blocked; backpressure --------------------------------------


async def _loop_lag_under_traffic(
    backend: str, rate_hz: float = 1000.0, seconds: float = 2.0, burst: int = 5
) -> dict[str, float]:
    """Stream ``rate_hz`` consensus-sized samples between two members for ``seconds``
    while a 1 ms ticker measures how late the loop wakes it; all must arrive."""
    async with team(backend) as (a, b):
        loop = asyncio.get_running_loop()
        got: list[int] = []
        b.subscribe("flycrane/t/agent/*/consensus", lambda k, p: got.append(from_u32(p)))
        await settle([a, b])
        lags: list[float] = []
        stop = asyncio.Event()

        async def ticker(period_s: float = 0.001) -> None:
            while not stop.is_set():
                t0 = loop.time()
                await asyncio.sleep(period_s)
                lags.append(loop.time() - t0 - period_s)

        tick = asyncio.create_task(ticker())
        n = 0
        payload = bytes(40 + 8 * 30)  # a consensus message's size
        t0 = loop.time()
        for k in range(round(seconds * rate_hz / burst)):
            await asyncio.sleep(max(0.0, t0 + k * burst / rate_hz - loop.time()))
            for _ in range(burst):
                a.publish("flycrane/t/agent/0/consensus", u32(n) + payload)
                n += 1
        await until(lambda: len(got) == n, what=f"{n} samples, got {len(got)}")
        stop.set()
        await tick
        assert got == list(range(n))
        assert b.stats().dropped == 0
        assert len(lags) > 0.5 * seconds * 1000 / 2  # the ticker ran all along
        lags.sort()
        return {
            "samples": n,
            "ticks": len(lags),
            "p50_ms": round(1e3 * lags[len(lags) // 2], 3),
            "p99_ms": round(1e3 * lags[int(0.99 * len(lags))], 3),
            "max_ms": round(1e3 * lags[-1], 3),
        }


async def _bare_loop_lag(seconds: float = 1.0) -> dict[str, float]:
    """The same 1 ms ticker on an idle loop: what the machine alone does to it."""
    loop = asyncio.get_running_loop()
    lags: list[float] = []
    end = loop.time() + seconds
    while loop.time() < end:
        t0 = loop.time()
        await asyncio.sleep(0.001)
        lags.append(loop.time() - t0 - 0.001)
    lags.sort()
    return {
        "p99_ms": round(1e3 * lags[int(0.99 * len(lags))], 3),
        "max_ms": round(1e3 * lags[-1], 3),
    }


@pytest.mark.parametrize("backend", BACKENDS)
def test_loop_is_not_blocked_by_1khz_traffic(backend: str) -> None:
    """Max loop lag < 5 ms while 1000 samples/s flow (all delivered, in order).

    On the shared 2-vCPU test machines a bare asyncio ticker with no traffic at
    all sees the process descheduled for 5-10 ms in about one 2 s window out of
    five, and more often when other jobs load the machine. So: up to eight 1 s
    windows, and the test passes at the first whose max lag is below 5 ms — a
    bus that blocked the loop would spoil every window. If none passes, an
    idle-loop window decides: if the idle loop misses 5 ms too, the machine is
    too busy to tell and the test skips (with the figures); otherwise it fails.
    """
    attempts: list[dict[str, float]] = []
    for _ in range(8):
        result = run(_loop_lag_under_traffic(backend, seconds=1.0))
        attempts.append(result)
        logger.info("loop lag with %s at 1 kHz: %s", backend, result)
        if result["max_ms"] < 5.0:
            return
    bare = run(_bare_loop_lag())
    if bare["max_ms"] >= 5.0:
        pytest.skip(f"machine too busy to measure: idle loop {bare}, with traffic {attempts}")
    raise AssertionError(f"loop lag >= 5 ms in every window: {attempts}; idle loop: {bare}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_stalled_loop_drops_the_oldest_samples_and_counts_them(backend: str) -> None:
    async def body() -> None:
        async with team(backend) as (a, b):
            got: list[int] = []
            sub = b.subscribe("t/flood", lambda k, p: got.append(from_u32(p)), capacity=50)
            await settle([a, b])
            before = b.stats()
            for i in range(1000):
                a.publish("t/flood", u32(i))
            time.sleep(0.5)  # block the loop on purpose: samples pile up in the queue
            stats = b.stats()
            assert stats.received - before.received == 1000
            assert stats.delivered == before.delivered
            await until(lambda: len(got) == 50, what="the 50 newest")
            await asyncio.sleep(0.05)
            assert got == list(range(950, 1000))  # the newest survive, in order
            assert sub.dropped == 950 and b.stats().dropped == 950 == b.dropped_samples

    run(body())


# --- contract: lifecycle and key expressions ------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_closed_bus_refuses_work_and_close_is_idempotent(backend: str) -> None:
    async def body() -> None:
        async with team(backend) as (a, _b):
            sub = a.subscribe("t/x", lambda k, p: None)
            await a.close()
            await a.close()
            sub.close()
            with pytest.raises(BusClosedError):
                a.publish("t/x", b"")
            with pytest.raises(BusClosedError):
                a.subscribe("t/x", lambda k, p: None)
            with pytest.raises(BusClosedError):
                await a.query("t/x", b"", 0.1)
            with pytest.raises(BusClosedError):
                a.liveliness("t/alive")

    run(body())


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_key_expressions_are_refused(backend: str) -> None:
    async def body() -> None:
        async with team(backend, 1) as (a,):
            for bad in ("", "a//b", "a/", "/a", "a/b*", "a/**/*", "a/#", "a?b", "a/$*"):
                with pytest.raises(ValueError):
                    a.subscribe(bad, lambda k, p: None)
            for wild in ("a/*", "a/**"):
                with pytest.raises(ValueError):
                    a.publish(wild, b"")
                with pytest.raises(ValueError):
                    a.serve(wild, lambda p: asyncio.sleep(0, b""))
                with pytest.raises(ValueError):
                    a.liveliness(wild)
            with pytest.raises(ValueError):
                await a.query("t/x", b"", 0.0)

    run(body())


def test_zenoh_bus_opens_as_a_context_manager() -> None:
    async def body() -> None:
        async with ZenohBus.open(loopback_config(listen=[free_tcp_endpoint()])) as bus:
            assert not bus.closed and not bus.session.is_closed()
            session = bus.session
        assert bus.closed and session.is_closed()

    run(body())


KEY_CASES = [
    ("a/b/c", "a/b/c"),
    ("a/b/c", "a/b"),
    ("a/*/c", "a/b/c"),
    ("a/*/c", "a/b/d/c"),
    ("a/*", "a"),
    ("a/*", "a/b/c"),
    ("a/**", "a"),
    ("a/**", "a/b/c"),
    ("**", "a/b"),
    ("a/**/c", "a/c"),
    ("a/**/c", "a/b/x/c"),
    ("a/**/c", "a/b/x/d"),
    ("*/b/**", "a/b"),
    ("*/b/**", "x/b/c/d"),
    ("*/b/**", "b"),
    ("a/*/**", "a"),
    ("a/*/**", "a/b/c"),
    ("a/**/b/**/c", "a/x/b/y/z/c"),
    ("a/**/b/**/c", "a/c/b"),
    ("a/*", "a/@v"),
    ("a/**", "a/@v/b"),
    ("a/@v", "a/@v"),
]


@pytest.mark.parametrize(("expr", "key"), KEY_CASES)
def test_key_expression_matching_agrees_with_zenoh(expr: str, key: str) -> None:
    assert key_expr_includes(expr, key) == zenoh.KeyExpr(expr).includes(key)


@pytest.mark.parametrize(
    "expr", ["a", "a/*", "a/**", "*/b", "a/*/**", "", "a//b", "a/", "a/b*", "a/**/*", "a/**/**"]
)
def test_key_expression_validation_agrees_with_zenoh(expr: str) -> None:
    try:
        zenoh.KeyExpr(expr)
        zenoh_ok = True
    except zenoh.ZError:
        zenoh_ok = False
    try:
        validate_key_expr(expr)
        ours_ok = True
    except ValueError:
        ours_ok = False
    assert ours_ok == zenoh_ok


# --- memory bus: fault injection ------------------------------------------------------------


async def _received_under(faults: Impairment, n: int = 2000) -> tuple[list[int], Any]:
    network = MemoryNetwork()
    async with network.bus("a") as a, network.bus("b") as b:
        network.set_faults(faults, sender="a", receiver="b")
        got: list[int] = []
        b.subscribe("t/x", lambda k, p: got.append(from_u32(p)), capacity=n)
        for i in range(n):
            a.publish("t/x", u32(i))

        def settled() -> bool:  # every sample lost or handed over (not: a busy loop's pause)
            st = network.link_stats("a", "b")
            return st.lost + st.delivered == n and len(got) == st.delivered

        await until(settled)
        return got, network.link_stats("a", "b")


def test_loss_rate_over_2000_samples_is_within_tolerance() -> None:
    got, stats = run(_received_under(Impairment(loss=0.2, seed=42)))
    assert stats.sent == 2000 and stats.lost + stats.delivered == 2000
    assert len(got) == stats.delivered and got == sorted(got)
    # binomial: sd = sqrt(2000 * 0.2 * 0.8) ≈ 18 samples, i.e. 0.9 %; allow 3.5 sd
    assert abs(stats.loss_rate - 0.2) < 0.032, stats
    again, _ = run(_received_under(Impairment(loss=0.2, seed=42)))
    other, _ = run(_received_under(Impairment(loss=0.2, seed=43)))
    assert again == got  # a seed reproduces the run
    assert other != got
    none, clean = run(_received_under(Impairment(loss=0.0)))
    assert none == list(range(2000)) and clean.lost == 0


#: Slack for upper bounds on delivery times: what a busy machine may add.
LOOP_LAG_S = 1.0


async def stream(
    network: MemoryNetwork, n: int, gap_s: float
) -> tuple[list[float], list[int], Any]:
    """Publish ``n`` numbered samples a → b every ``gap_s``: latencies, order, link stats."""
    loop = asyncio.get_running_loop()
    async with network.bus("a") as a, network.bus("b") as b:
        sent: dict[int, float] = {}
        latency: list[float] = []
        order: list[int] = []

        def on_sample(key: str, payload: bytes) -> None:
            i = from_u32(payload)
            order.append(i)
            latency.append(loop.time() - sent[i])

        b.subscribe("t/x", on_sample)
        for i in range(n):
            sent[i] = loop.time()
            a.publish("t/x", u32(i))
            await asyncio.sleep(gap_s)
        await until(lambda: len(order) == n)
        return latency, order, network.link_stats("a", "b")


def test_delay_and_jitter_keep_a_link_fifo_without_reorder() -> None:
    network = MemoryNetwork(Impairment(delay_s=0.05, jitter_s=0.02, seed=3))
    latency, order, stats = run(stream(network, 100, 0.002))
    assert order == list(range(100)) and stats.reordered == 0 and stats.lost == 0
    # Upper bounds are loose (LOOP_LAG_S): on a busy machine the loop runs late.
    assert min(latency) >= 0.05 - 1e-3
    assert max(latency) < 0.05 + 0.02 + LOOP_LAG_S
    mean = sum(latency) / len(latency)
    assert mean > 0.055, mean  # delay + mean jitter: the jitter is there


def test_reordering_lets_samples_overtake() -> None:
    network = MemoryNetwork()
    network.set_faults(Impairment(delay_s=0.01, jitter_s=0.03, reorder=True, seed=5))
    latency, order, stats = run(stream(network, 200, 0.001))
    assert sorted(order) == list(range(200)) and order != list(range(200))
    overtaken = sum(1 for k, i in enumerate(order) if i < max(order[: k + 1]))
    assert overtaken == stats.reordered > 10
    assert min(latency) >= 0.01 - 1e-3 and max(latency) < 0.04 + LOOP_LAG_S


def test_faults_apply_per_link_and_never_to_a_member_itself() -> None:
    async def body() -> None:
        network = MemoryNetwork()
        async with network.bus("a") as a, network.bus("b") as b, network.bus("c") as c:
            network.set_faults(Impairment(loss=1.0), sender="a", receiver="b")
            got: dict[str, list[bytes]] = {"a": [], "b": [], "c": []}
            for name, bus in (("a", a), ("b", b), ("c", c)):
                bus.subscribe("t/x", partial(_append_payload, got[name]))
            for _ in range(50):
                a.publish("t/x", b"from a")
                b.publish("t/x", b"from b")
            await until(lambda: len(got["c"]) == 100 and len(got["a"]) == 100)
            await asyncio.sleep(0.01)
            assert got["b"] == [b"from b"] * 50  # a → b is cut, b → b is not
            assert got["a"].count(b"from a") == 50 and got["a"].count(b"from b") == 50
            assert network.link_stats("a", "b").lost == 50
            assert network.link_stats("b", "a").lost == 0
            assert network.link_stats("a", "a").lost == 0
            network.set_faults(None, sender="a", receiver="b")
            a.publish("t/x", b"healed")
            await until(lambda: got["b"][-1:] == [b"healed"])

    run(body())


def test_queries_and_liveliness_under_faults() -> None:
    async def body() -> None:
        network = MemoryNetwork()
        async with network.bus("a") as a, network.bus("b") as b:

            async def echo(payload: bytes) -> bytes:
                return payload

            b.serve("t/b/cmd", echo)
            network.set_faults(Impairment(delay_s=0.05))  # every link, both ways
            t0 = time.monotonic()
            assert await a.query("t/b/cmd", b"hi", 1.0) == [b"hi"]
            assert 0.1 - 2e-3 <= time.monotonic() - t0 < 0.1 + LOOP_LAG_S  # request + reply
            network.set_faults(Impairment(loss=1.0), sender="a", receiver="b")
            t0 = time.monotonic()
            assert await a.query("t/b/cmd", b"hi", 0.2) == []  # lost: runs to its timeout
            assert time.monotonic() - t0 >= 0.2 - 2e-3
            # liveliness is delayed like everything else but never lost
            events: list[tuple[str, bool, float]] = []
            a.watch_liveliness("t/alive/*", lambda k, alive: events.append((k, alive, 0.0)))
            network.set_faults(Impairment(loss=1.0, delay_s=0.05), sender="b", receiver="a")
            t0 = time.monotonic()
            b.liveliness("t/alive/b")
            await until(lambda: events[-1:] == [("t/alive/b", True, 0.0)])
            assert time.monotonic() - t0 >= 0.05 - 2e-3

    run(body())


def test_fault_config_is_validated() -> None:
    for bad in (
        {"loss": -0.1},
        {"loss": 1.5},
        {"loss": math.nan},
        {"delay_s": -1.0},
        {"jitter_s": math.inf},
        {"reorder": True},  # nothing can overtake without jitter
    ):
        with pytest.raises(ValueError):
            Impairment(**bad)


def test_memory_network_member_names_are_unique() -> None:
    async def body() -> None:
        network = MemoryNetwork()
        async with network.bus("a"):
            with pytest.raises(ValueError):
                network.bus("a")
        async with network.bus("a"):  # the name is free again once closed
            assert network.members == ["a"]

    run(body())


# --- clocks ---------------------------------------------------------------------------------


def test_sleep_until_is_never_early_and_barely_late() -> None:
    async def body() -> list[float]:
        clock = SystemClock()
        lateness = []
        for dt in (0.0005, 0.003, 0.02, 0.05):
            target = clock.time() + dt
            await clock.sleep_until(target)
            lateness.append(clock.time() - target)
        await clock.sleep_until(clock.time() - 1.0)  # the past: returns at once
        return lateness

    lateness = run(body())
    assert min(lateness) >= 0.0, lateness  # never early
    assert max(lateness) < 0.010, lateness


def test_sleep_until_blocks_the_loop_one_grain_at_most_and_then_runs_what_arrived(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The last millisecond of a wait is slept outside the loop (epoll's grain), never
    more: when the wall clock steps back 30 ms during that grain the wait goes back to
    the loop's timer. A message a bus thread queued during the last grain has reached
    its callback when the wait returns. The wall clock is scripted, so the path taken
    does not depend on how late the machine wakes the loop."""
    target = 1000.0
    readings = iter([target - 0.02, target - 0.0005, target - 0.03, target - 0.0004])
    blocking: list[float] = []
    handled: list[str] = []
    real_sleep = time.sleep

    async def body() -> None:
        loop = asyncio.get_running_loop()

        def fake_sleep(s: float) -> None:
            blocking.append(s)
            if len(blocking) == 2:  # a bus thread queues a message during the last grain
                bus_thread = threading.Thread(
                    target=loop.call_soon_threadsafe, args=(handled.append, "mocap")
                )
                bus_thread.start()
                bus_thread.join()
            real_sleep(s)

        monkeypatch.setattr(clock_module.time, "sleep", fake_sleep)
        monkeypatch.setattr(clock_module.time, "time", lambda: next(readings, target + 1e-5))
        await SystemClock().sleep_until(target)
        monkeypatch.undo()
        assert handled == ["mocap"]

    run(body())
    # 20 ms on the loop's timer, the grain, the step back: 30 ms on the timer, the grain
    assert blocking == [pytest.approx(0.0005), pytest.approx(0.0004)]
    assert max(blocking) <= TIMER_GRAIN_S


def test_periodic_ticks_on_absolute_times_do_not_drift() -> None:
    period, ticks = 0.01, 60

    async def body() -> list[float]:
        clock = SystemClock()
        t0 = clock.time() + period
        late = []
        for k in range(ticks):
            await clock.sleep_until(t0 + k * period)
            late.append(clock.time() - (t0 + k * period))
            time.sleep(0.003)  # the tick's work
        return late

    late = run(body())
    assert min(late) >= 0.0
    # no accumulation: sleeping a period after each 3 ms tick would be 0.18 s late by now
    assert sorted(late)[len(late) // 2] < 0.004, late
    assert sorted(late[-10:])[5] < 0.005, late


def test_offset_clock_reads_and_sleeps_in_its_own_time() -> None:
    async def body() -> None:
        for offset in (0.25, -0.1):
            clock = OffsetClock(offset)
            assert abs(clock.time() - time.time() - offset) < 1e-3
            target = clock.time() + 0.02
            t0 = time.monotonic()
            await clock.sleep_until(target)
            assert clock.time() >= target
            assert 0.02 - 1e-3 <= time.monotonic() - t0 < 0.04
        nested = OffsetClock(0.005, OffsetClock(0.05))
        assert abs(nested.time() - time.time() - 0.055) < 1e-3
        with pytest.raises(ValueError):
            OffsetClock(math.nan)

    run(body())


# --- Zenoh configuration --------------------------------------------------------------------


def test_loopback_config_is_a_peer_with_explicit_endpoints_and_no_multicast() -> None:
    listen, connect = free_tcp_endpoint(), free_tcp_endpoint()
    conf = loopback_config(listen=[listen], connect=[connect])
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == [listen]
    assert json.loads(conf.get_json("connect/endpoints")) == [connect]
    assert listen.startswith("tcp/127.0.0.1:") and int(listen.rsplit(":", 1)[1]) > 0
    with pytest.raises(ValueError):
        loopback_config(listen=["127.0.0.1:7447"])  # not a locator


def test_load_config_passes_a_json5_file_through(tmp_path: Path) -> None:
    endpoint = free_tcp_endpoint()
    path = tmp_path / "zenoh.conf"  # any name: the content is JSON5
    path.write_text(
        "// a team member\n"
        "{\n"
        "  mode: 'peer',\n"
        f"  listen: {{ endpoints: ['{endpoint}'] }},\n"
        "  scouting: { multicast: { enabled: false } },\n"
        "}\n"
    )
    conf = load_config(path)
    assert json.loads(conf.get_json("listen/endpoints")) == [endpoint]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_load_config_errors_name_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "missing.json5"
    with pytest.raises(ZenohConfigError, match=re.escape(str(missing))):
        load_config(missing)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'submarine' }")
    with pytest.raises(ZenohConfigError, match=re.escape(str(bad))) as info:
        load_config(str(bad))
    assert "submarine" in str(info.value)
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ValueError, match=re.escape(str(broken))):
        load_config(broken)
