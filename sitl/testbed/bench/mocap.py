"""``flycrane-sitl bench mocap``: how many bodies × frames per second the MoCap bridge
sustains, at what CPU share, and how long a frame takes from receive to publish.

The bridge is the real one (``flycrane-gs mocap``'s :func:`groundstation.mocap.cli.run`,
its :class:`~groundstation.mocap.sources.LibMotionCaptureSource` with its reader
thread and queue, a real Zenoh session); only the MoCap system is synthetic: an
object with libmotioncapture's interface whose ``waitForNextFrame`` sleeps to the
next frame at ``--rate-hz`` and whose bodies move on circles, y-up millimetres as OptiTrack
sends them. A subscriber in another process receives every pose (so that Zenoh
really sends them); the CPU share is the bridge process's alone
(``time.process_time``: every thread of it, Zenoh's included).

Printed per case: frames per second received and processed, poses published per
second, frames dropped by the queue, the bridge process's CPU share of one core,
and receive → publish p50 / p99 / max.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from groundstation.mocap.bridge import Bridge, BridgeConfig, team_bodies
from groundstation.mocap.cli import run
from groundstation.mocap.frames import SystemFrame
from groundstation.mocap.sources import LibMotionCaptureSource
from onboard.io.bus.zenoh import ZenohBus
from onboard.io.zenoh_config import free_tcp_endpoint, loopback_config

TEAM = "benchmocap"
_SUBSCRIBER = """
import sys, threading, zenoh, json
conf = zenoh.Config.from_json5(sys.argv[1])
session = zenoh.open(conf)
count = [0]
lock = threading.Lock()
def on(sample):
    with lock:
        count[0] += 1
sub = session.declare_subscriber(sys.argv[2], on)
print("ready", flush=True)
sys.stdin.read()
print(count[0], flush=True)
session.close()
"""


class _Quaternion:
    __slots__ = ("w", "x", "y", "z")

    def __init__(self, w: float, x: float, y: float, z: float) -> None:
        self.w, self.x, self.y, self.z = w, x, y, z


class _Body:
    __slots__ = ("name", "position", "rotation")

    def __init__(self, name: str, position: Any, rotation: _Quaternion) -> None:
        self.name, self.position, self.rotation = name, position, rotation


class SyntheticSystem:
    """libmotioncapture's ``MotionCapture`` interface over moving bodies (module
    docstring): ``waitForNextFrame()`` and ``rigidBodies``. The frames are computed
    ahead (one revolution in :data:`FRAMES` steps), so that the source costs what the
    library's C++ would, next to nothing, and the CPU measured is the bridge's."""

    FRAMES = 1000

    def __init__(self, names: Sequence[str], rate_hz: float) -> None:
        self._period = 1.0 / rate_hz
        self._next = time.monotonic()
        self._frames = []
        for step in range(self.FRAMES):
            bodies = {}
            for k, name in enumerate(names):
                a = 2 * math.pi * step / self.FRAMES + k
                # y-up millimetres: x, height, -y; a turn about the up axis
                p = np.array([1000 * math.cos(a), 1500.0, -1000 * math.sin(a)], dtype=np.float32)
                q = _Quaternion(math.cos(a / 2), 0.0, math.sin(a / 2), 0.0)
                bodies[name] = _Body(name, p, q)
            self._frames.append(bodies)
        self._step = 0
        self.rigidBodies: dict[str, _Body] = self._frames[0]

    def waitForNextFrame(self) -> None:  # noqa: N802 (libmotioncapture's name)
        self._next += self._period
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:  # late: the next frame is due one period from now
            self._next = time.monotonic()
        self._step = (self._step + 1) % self.FRAMES
        self.rigidBodies = self._frames[self._step]


def measure(n_bodies: int, rate_hz: float, seconds: float) -> dict[str, Any]:
    """One case: the bridge over ``n_bodies`` synthetic bodies at ``rate_hz``."""
    return asyncio.run(_measure(n_bodies, rate_hz, seconds))


async def _measure(n_bodies: int, rate_hz: float, seconds: float) -> dict[str, Any]:
    names = team_bodies(n_bodies - 1)
    endpoint = free_tcp_endpoint()
    listener = subprocess.Popen(
        [
            sys.executable,
            "-c",
            _SUBSCRIBER,
            json.dumps({**_peer(connect=[endpoint])}),
            f"flycrane/{TEAM}/mocap/**",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert listener.stdout is not None and listener.stdin is not None
        async with ZenohBus.open(loopback_config(listen=[endpoint])) as bus:
            await asyncio.to_thread(listener.stdout.readline)  # "ready"
            await asyncio.sleep(0.5)  # the subscriber's declaration arrives
            config = BridgeConfig(
                bodies={n: n for n in names}, frame=SystemFrame("yup", "mm"), latency_s=0.005
            )
            bridge = Bridge(TEAM, config, "synthetic")
            latencies: list[float] = []
            keep = bridge.published

            def published(receive_s: float, now_s: float) -> None:
                latencies.append(now_s - receive_s)
                keep(receive_s, now_s)

            bridge.published = published  # type: ignore[method-assign]
            source = LibMotionCaptureSource(
                "synthetic", {}, connect=lambda _s, _o: SyntheticSystem(names, rate_hz)
            )
            await source.connect(5.0)
            task = asyncio.create_task(run(bus, bridge, source, 5.0, lambda _: None))
            await asyncio.sleep(1.0)  # warm-up: not measured
            frames0, published0, dropped0 = bridge.frames, _published(bridge), source.dropped
            latencies.clear()
            wall0, cpu0 = time.monotonic(), time.process_time()
            await asyncio.sleep(seconds)
            wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
            frames, poses = bridge.frames - frames0, _published(bridge) - published0
            dropped = source.dropped - dropped0
            lat = np.array(latencies) * 1e3
            source.close()
            await asyncio.wait_for(task, 5.0)
        listener.stdin.close()
        received = int(listener.stdout.readline() or 0)
    finally:
        listener.kill()
        listener.wait()
    return {
        "bodies": n_bodies,
        "rate_hz": rate_hz,
        "frames_per_s": frames / wall,
        "poses_per_s": poses / wall,
        "dropped_frames": dropped,
        "received_by_subscriber": received,
        "cpu_share": cpu / wall,
        "receive_to_publish_ms_p50": float(np.percentile(lat, 50)),
        "receive_to_publish_ms_p99": float(np.percentile(lat, 99)),
        "receive_to_publish_ms_max": float(lat.max()),
    }


def _peer(connect: list[str]) -> dict[str, Any]:
    from onboard.io.zenoh_config import peer_config

    return peer_config(connect=connect)


def _published(bridge: Bridge) -> int:
    return sum(s.published for s in bridge.stats.values())


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="flycrane-sitl bench mocap", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--bodies", default="4,10", help="comma-separated body counts")
    ap.add_argument("--rate-hz", default="120,300,1000", help="comma-separated frame rates [Hz]")
    ap.add_argument("--seconds", type=float, default=5.0, help="measured seconds per case")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(list(argv))
    try:
        bodies = [int(b) for b in args.bodies.split(",")]
        rates = [float(r) for r in args.rate_hz.split(",")]
    except ValueError as exc:
        ap.error(f"--bodies / --rate-hz: {exc}")
    if any(b < 1 for b in bodies) or any(not r > 0 for r in rates) or not args.seconds > 0:
        ap.error("--bodies >= 1, --rate-hz > 0, --seconds > 0")
    rows = []
    print(
        f"{'bodies':>6} {'rate':>6} {'frames/s':>9} {'poses/s':>8} {'dropped':>7} "
        f"{'CPU':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7}"
    )
    for n in bodies:
        for rate in rates:
            r = measure(n, rate, args.seconds)
            rows.append(r)
            print(
                f"{n:>6} {rate:>6g} {r['frames_per_s']:>9.1f} "
                f"{r['poses_per_s']:>8.0f} {r['dropped_frames']:>7} {r['cpu_share']:>6.1%} "
                f"{r['receive_to_publish_ms_p50']:>7.3f} {r['receive_to_publish_ms_p99']:>7.3f} "
                f"{r['receive_to_publish_ms_max']:>7.3f}",
                flush=True,
            )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"rows": rows}, f, indent=2)
    return 0
