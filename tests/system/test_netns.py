"""Networked test hosts (:mod:`sitl.testbed.netns`) and the delay relay (:mod:`sitl.testbed.relay`).

The relay's delay line and a relay route on loopback run everywhere. The
namespace tests need root, iproute2 and nftables; without them they skip with
the reason. They only use addresses inside the namespaces they create, and
every namespace is removed when a test ends, failed or not.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from onboard.io.bus.impair import Impairment
from sitl.testbed import netns
from sitl.testbed.relay import DelayLine, Route, RouteRelay, load_faults, parse_route, write_faults
from sitl.testbed.stack import free_port

pytestmark = pytest.mark.timeout(120)

# --- the delay line and a relay route (no namespaces needed) ----------------------------


def _run_line(
    faults: Impairment, n: int, spacing_s: float
) -> tuple[list[tuple[int, float]], DelayLine[int]]:
    """Push n items spaced by spacing_s through a DelayLine; (item, delay) in arrival order."""

    async def main() -> tuple[list[tuple[int, float]], DelayLine[int]]:
        loop = asyncio.get_running_loop()
        sent: dict[int, float] = {}
        out: list[tuple[int, float]] = []
        line: DelayLine[int] = DelayLine(
            loop, lambda i: out.append((i, loop.time() - sent[i])), faults, "t"
        )
        for i in range(n):
            sent[i] = loop.time()
            line.push(i)
            await asyncio.sleep(spacing_s)
        await asyncio.sleep(faults.delay_s + faults.jitter_s + 0.1)
        return out, line

    return asyncio.run(main())


def test_delay_line_delays_and_keeps_order_without_reorder() -> None:
    out, line = _run_line(Impairment(delay_s=0.03, jitter_s=0.02, seed=1), 60, 0.002)
    assert [i for i, _ in out] == list(range(60))  # FIFO: jitter only bunches items up
    delays = [d for _, d in out]
    assert min(delays) >= 0.03 - 1e-3
    assert max(delays) < 0.03 + 0.02 + 0.2  # + timer latency
    assert line.stats.reordered == 0 and line.stats.forwarded == 60


def test_delay_line_reorders_with_reorder() -> None:
    out, line = _run_line(Impairment(delay_s=0.005, jitter_s=0.03, reorder=True, seed=2), 60, 0.002)
    order = [i for i, _ in out]
    assert sorted(order) == list(range(60))
    inversions = sum(1 for a, b in itertools.pairwise(order) if b < a)
    assert inversions > 5 and line.stats.reordered > 5


def test_delay_line_loss_is_drawn_per_item() -> None:
    _, line = _run_line(Impairment(loss=0.5, seed=3), 400, 0.0)
    assert line.stats.lost + line.stats.forwarded == 400
    assert 140 < line.stats.lost < 260  # 200 ± 6σ


def test_route_and_config_parsing(tmp_path: Path) -> None:
    r = parse_route("10.1.2.3:7000=10.1.2.4:7448", "10.1.2.3")
    assert r == Route(("10.1.2.3", 7000), ("10.1.2.4", 7448), "10.1.2.3")
    for bad in ("10.1.2.3:7000", "x=y", "h:0=h:1", "h:1=h:port"):
        with pytest.raises(ValueError, match=r"route|address"):
            parse_route(bad)
    path = tmp_path / "f.json"
    write_faults(path, Impairment(delay_s=0.01, jitter_s=0.002, reorder=True))
    assert load_faults(path) == Impairment(delay_s=0.01, jitter_s=0.002, reorder=True)
    path.write_text(json.dumps({"delay": 0.01}))
    with pytest.raises(ValueError, match="unknown key 'delay'"):
        load_faults(path)
    path.write_text(json.dumps({"delay_s": -1}))
    with pytest.raises(ValueError, match="delay_s"):
        load_faults(path)


def test_relay_route_forwards_both_ways_with_delay() -> None:
    """Echo server behind a relay route on loopback: the round trip carries both delays."""
    target_port = free_port(socket.SOCK_DGRAM)
    listen_port = free_port(socket.SOCK_DGRAM)

    class Echo(asyncio.DatagramProtocol):
        def connection_made(self, transport: asyncio.BaseTransport) -> None:
            self.transport = transport

        def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
            self.transport.sendto(data, addr)  # type: ignore[attr-defined]

    async def main() -> list[float]:
        loop = asyncio.get_running_loop()
        echo, _ = await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", target_port))
        route = Route(("127.0.0.1", listen_port), ("127.0.0.1", target_port), "127.0.0.1")
        relay = RouteRelay(route, Impairment(delay_s=0.04), loop)
        await relay.start()
        rtts: list[float] = []
        got: asyncio.Queue[bytes] = asyncio.Queue()

        class Client(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
                got.put_nowait(data)

        client, _ = await loop.create_datagram_endpoint(
            Client, remote_addr=("127.0.0.1", listen_port)
        )
        try:
            for i in range(5):
                t0 = loop.time()
                client.sendto(b"ping%d" % i)
                assert await asyncio.wait_for(got.get(), 2.0) == b"ping%d" % i
                rtts.append(loop.time() - t0)
            stats = relay.stats()
            assert stats["forth"]["forwarded"] == 5 and stats["back"]["forwarded"] == 5
            assert stats["sessions"] == 1
        finally:
            client.close()
            relay.close()
            echo.close()
        return rtts

    rtts = asyncio.run(main())
    assert min(rtts) >= 0.08 - 1e-3, rtts  # 40 ms each way
    assert max(rtts) < 0.5, rtts


# --- network namespaces -----------------------------------------------------------------

REASON = netns.unavailable_reason()
needs_netns = pytest.mark.skipif(REASON is not None, reason=f"network namespaces: {REASON}")

RECEIVER = r"""
import socket, sys, json
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], int(sys.argv[2])))
s.settimeout(float(sys.argv[3]))
print("ready", flush=True)
got = []
try:
    while True:
        got.append(int(s.recv(64)))
except socket.timeout:
    pass
print(json.dumps(got), flush=True)
"""

SENDER = r"""
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
n, gap = int(sys.argv[3]), float(sys.argv[4])
for i in range(n):
    s.sendto(b"%d" % i, (sys.argv[1], int(sys.argv[2])))
    time.sleep(gap)
"""


def _in_ns(prefix: list[str], code: str, *args: object) -> list[str]:
    return [*prefix, sys.executable, "-c", code, *(str(a) for a in args)]


def _transfer(
    plan: netns.NetPlan, src: str, dst: str, dst_ip: str, n: int, gap_s: float = 0.0005
) -> list[int]:
    """Send n numbered datagrams from member src to dst_ip (member dst); what arrived."""
    recv = subprocess.Popen(
        _in_ns(plan.exec_prefix(dst), RECEIVER, dst_ip, 9000, 1.5),
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert recv.stdout is not None
        assert recv.stdout.readline().strip() == "ready"
        subprocess.run(
            _in_ns(plan.exec_prefix(src), SENDER, dst_ip, 9000, n, gap_s), check=True, timeout=60
        )
        out, _ = recv.communicate(timeout=30)
    finally:
        if recv.poll() is None:
            recv.kill()
            recv.wait()
    got: list[int] = json.loads(out.strip().splitlines()[-1])
    return got


@pytest.fixture
def net() -> Iterator[netns.TestNet]:
    with netns.TestNet(3, via_relay=False) as n:
        yield n


@needs_netns
def test_harness_up_and_down() -> None:
    with netns.TestNet(3) as net:
        plan = net.plan
        have = set(netns.list_namespaces())
        assert set(plan.namespaces) <= have
        addrs = subprocess.run(
            [*plan.exec_prefix("agent1"), "ip", "-4", "-o", "addr"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert plan.agent_ip(1) in addrs and plan.mavlink_ip(1) in addrs
        assert "127.0.0.1" in addrs  # its own loopback, nothing of ours
    assert not set(plan.namespaces) & set(netns.list_namespaces())


@needs_netns
def test_harness_is_removed_when_the_body_fails() -> None:
    with pytest.raises(RuntimeError, match="boom"), netns.TestNet(2) as net:
        names = net.plan.namespaces
        raise RuntimeError("boom")
    assert not set(names) & set(netns.list_namespaces())


@needs_netns
def test_names_and_subnets_differ_between_harnesses() -> None:
    with netns.TestNet(2) as a, netns.TestNet(2) as b:
        assert not set(a.plan.namespaces) & set(b.plan.namespaces)
        assert a.plan.tag != b.plan.tag


@needs_netns
def test_peers_reach_each_other_and_loss_rule_drops(net: netns.TestNet) -> None:
    plan = net.plan
    assert len(_transfer(plan, "agent1", "agent0", plan.agent_ip(0), 300)) == 300
    plan.set_loss(30.0)
    n = 3000
    got = _transfer(plan, "agent1", "agent0", plan.agent_ip(0), n)
    seen, dropped = plan.loss_counters(0)
    assert seen == n and dropped == n - len(got)
    # binomial(3000, 0.3): σ ≈ 25 → ±6σ
    assert 750 < dropped < 1050, dropped
    # the simulator's side (the hub) is not a peer link: never dropped
    assert len(_transfer(plan, "gs", "agent0", plan.agent_ip(0), 300)) == 300
    plan.set_loss(0.0)
    assert len(_transfer(plan, "agent1", "agent0", plan.agent_ip(0), 300)) == 300


@needs_netns
def test_mavlink_cut_drops_both_ways_and_heals(net: netns.TestNet) -> None:
    plan = net.plan
    assert len(_transfer(plan, "gs", "agent2", plan.mavlink_ip(2), 100)) == 100
    plan.cut_mavlink(2, True)
    assert _transfer(plan, "gs", "agent2", plan.mavlink_ip(2), 100) == []
    assert _transfer(plan, "agent2", "gs", plan.mavlink_hub_ip, 100) == []
    # the Zenoh link and the other drones' MAVLink are untouched
    assert len(_transfer(plan, "gs", "agent2", plan.agent_ip(2), 100)) == 100
    assert len(_transfer(plan, "gs", "agent1", plan.mavlink_ip(1), 100)) == 100
    plan.cut_mavlink(2, False)
    assert len(_transfer(plan, "agent2", "gs", plan.mavlink_hub_ip, 100)) == 100


ECHO = r"""
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind((sys.argv[1], int(sys.argv[2])))
s.settimeout(10)
try:
    while True:
        data, addr = s.recvfrom(64)
        s.sendto(data, addr)
except socket.timeout:
    pass
"""

PINGER = r"""
import socket, sys, time, json
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.connect((sys.argv[1], int(sys.argv[2])))
s.settimeout(2)
rtts = []
for i in range(int(sys.argv[3])):
    t0 = time.monotonic()
    s.send(b"%d" % i)
    s.recv(64)
    rtts.append(time.monotonic() - t0)
print(json.dumps(rtts))
"""


@needs_netns
def test_relay_delays_peer_traffic_and_nothing_bypasses_it(tmp_path: Path) -> None:
    with netns.TestNet(2, via_relay=True) as net:
        plan = net.plan
        # agent 1's peer listener is reached only through the relay
        echo = subprocess.Popen(
            _in_ns(plan.exec_prefix("agent1"), ECHO, plan.agent_ip(1), netns.PEER_PORT)
        )
        config = tmp_path / "impair.json"
        write_faults(config, Impairment(delay_s=0.025))
        argv = [sys.executable, "-m", "sitl.testbed.relay", "--upstream-host", plan.relay_ip]
        argv += ["--route", plan.relay_routes()[0], "--config", str(config)]
        argv += ["--stats", str(tmp_path / "stats.json")]
        relay = subprocess.Popen(
            [*plan.exec_prefix("gs"), *argv], stdout=subprocess.PIPE, text=True
        )
        try:
            assert relay.stdout is not None and "relay ready" in relay.stdout.readline()
            relay_port = plan.relay_port(0, 1)
            out = subprocess.run(
                _in_ns(plan.exec_prefix("agent0"), PINGER, plan.relay_ip, relay_port, 10),
                capture_output=True, text=True, timeout=60, check=True,
            ).stdout  # fmt: skip
            rtts = json.loads(out)
            assert min(rtts) >= 0.05 - 1e-3, rtts  # 25 ms each way
            assert max(rtts) < 0.5, rtts
            # a direct packet from the peer is dropped: the relay cannot be bypassed
            direct = _transfer(plan, "agent0", "agent1", plan.agent_ip(1), 50)
            assert direct == []
            # SIGHUP re-reads the impairment: without delay the round trip is short
            write_faults(config, Impairment())
            relay.send_signal(1)  # SIGHUP
            time.sleep(0.3)
            out = subprocess.run(
                _in_ns(plan.exec_prefix("agent0"), PINGER, plan.relay_ip, relay_port, 10),
                capture_output=True, text=True, timeout=60, check=True,
            ).stdout  # fmt: skip
            assert min(json.loads(out)) < 0.05
        finally:
            relay.terminate()
            relay.wait(10)
            echo.kill()
            echo.wait()
        stats = json.loads((tmp_path / "stats.json").read_text())
        assert stats[0]["forth"]["forwarded"] == 20 and stats[0]["back"]["forwarded"] == 20
