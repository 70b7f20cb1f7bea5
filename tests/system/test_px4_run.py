"""End to end: ``flycrane-sitl run`` (MuJoCo world, fake PX4s, MoCap) in a subprocess.

The real MAVSDK client flies vehicle 0 in offboard and then goes silent (the
failsafe must hold the drone); a raw pymavlink client checks that DO_SET_MODE
offboard without setpoints is denied on vehicle 1; a Zenoh subscriber checks
MoCap samples and ground truth. Ports are picked free; the process is always
terminated (SIGTERM, must exit 0).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil

from onboard.core import frames
from onboard.io.zenoh_config import loopback_config
from onboard.protocol.messages import PoseSample
from onboard.protocol.truth import decode_truth
from tests.component.test_px4_mavsdk import connected, wait_for
from tests.conftest import free_tcp_port, free_udp_port

pytest.importorskip("sitl.plants.world", reason="the MuJoCo world is needed for flycrane-sitl run")

REPO = Path(__file__).resolve().parents[2]
TEAM_FILE = REPO / "onboard" / "config" / "teams" / "paper3.toml"
N_VEHICLES = 3

pytestmark = pytest.mark.timeout(90)


@dataclass
class RunningSitl:
    process: subprocess.Popen[str]
    base_port: int
    zenoh_endpoint: str
    ready_lines: list[str]


def _start(base_port: int, zenoh_config: Path) -> tuple[subprocess.Popen[str], list[str]]:
    """Start ``flycrane-sitl run`` and wait for its ready lines (after its profile line)."""
    cmd = [
        sys.executable,
        "-m",
        "sitl.cli",
        "run",
        "--team",
        str(TEAM_FILE),
        "--base-port",
        str(base_port),
        "--zenoh-config",
        str(zenoh_config),
        "--seed",
        "3",
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 30.0
        assert proc.stdout is not None
        drawn = proc.stdout.readline().strip()  # first the profile's draw (sitl.profile)
        assert drawn == 'profile: {"profile": "nominal", "seed": 3, "battery_sag": false}', drawn
        while len(lines) < N_VEHICLES:
            assert time.monotonic() < deadline, f"not ready: {lines}"
            line = proc.stdout.readline()
            assert line, f"flycrane-sitl run exited early (rc {proc.poll()})"
            lines.append(line.strip())
    except BaseException:
        _stop(proc, signal.SIGKILL)
        raise
    return proc, lines


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> int:
    """Signal the process and wait for it (SIGKILL after 10 s); returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()
    return int(proc.returncode)


def _zenoh_config(directory: Path) -> tuple[Path, str]:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    conf = directory / "zenoh.json5"
    conf.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    return conf, endpoint


@pytest.fixture(scope="module")
def sitl_process(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningSitl]:
    base_port = free_udp_port(N_VEHICLES)
    conf, endpoint = _zenoh_config(tmp_path_factory.mktemp("zenoh"))
    proc, lines = _start(base_port, conf)
    try:
        yield RunningSitl(proc, base_port, endpoint, lines)
    finally:
        rc = _stop(proc, signal.SIGTERM)
    assert rc == 0, f"flycrane-sitl run exited with {rc} on SIGTERM"


def test_ready_lines(sitl_process: RunningSitl) -> None:
    for i, line in enumerate(sitl_process.ready_lines):
        assert (
            line == f"vehicle {i} ready: sysid {i + 1} udp 127.0.0.1:{sitl_process.base_port + i}"
        )


def test_mavsdk_flies_the_mujoco_drone_and_failsafe_holds(sitl_process: RunningSitl) -> None:
    port = sitl_process.base_port  # vehicle 0

    async def fly() -> np.ndarray:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
        from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

        async with connected(port) as (_mavsdk, system, _handle):
            telemetry = TelemetryAsync(system)
            action = ActionAsync(system)
            offboard = OffboardAsync(system)
            await wait_for(telemetry.subscribe_health_all_ok(), bool, 15.0)
            pv = await wait_for(telemetry.subscribe_position_velocity_ned(), lambda _: True, 5.0)
            start_ned = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
            target_ned = start_ned + np.array([0.0, 0.0, -0.6])
            await action.arm()
            await offboard.set_position_ned(PositionNedYaw(*target_ned.tolist(), 90.0))
            await offboard.start()
            await wait_for(
                telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0
            )

            def near(pv: Any) -> bool:
                p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
                return bool(np.linalg.norm(p - target_ned) < 0.05)

            await wait_for(telemetry.subscribe_position_velocity_ned(), near, 20.0)
            await asyncio.sleep(1.0)  # settle
            # MAVSDK's NED telemetry, converted at the boundary, matches MoCap (ENU)
            pv = await wait_for(telemetry.subscribe_position_velocity_ned(), bool, 2.0)
            with lock:
                recent = np.array([m.p for m in mocap[-12:]])  # last 0.1 s
            assert len(recent) == 12
            telemetry_enu = frames.ned_to_enu(
                [pv.position.north_m, pv.position.east_m, pv.position.down_m]
            )
            assert np.linalg.norm(recent.mean(axis=0) - telemetry_enu) < 0.01
            return target_ned
        # leaving the block destroys MAVSDK: setpoints stop

    import zenoh

    mocap: list[Any] = []
    lock = threading.Lock()

    def on_mocap(sample: Any) -> None:
        with lock:
            mocap.append(PoseSample.from_json(sample.payload.to_bytes()))

    with zenoh.open(loopback_config(connect=[sitl_process.zenoh_endpoint])) as session:
        sub = session.declare_subscriber("flycrane/paper3/mocap/uav0", on_mocap)
        try:
            target_ned = asyncio.run(fly())
        finally:
            sub.undeclare()
    # MAVSDK is gone: listen on its port and watch the failsafe take over.
    link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    try:
        deadline = time.monotonic() + 10.0
        hold = (4 << 16) | (3 << 24)
        mode = None
        while time.monotonic() < deadline:
            msg = link.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if msg is not None and msg.get_srcSystem() == 1:
                mode = msg.custom_mode
                if mode == hold:
                    break
        assert mode == hold, f"custom_mode {mode!r} is not AUTO_LOITER"
        assert msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        time.sleep(1.0)
        positions = []
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            m = link.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
            if m is not None:
                positions.append([m.x, m.y, m.z])
        assert positions
        err = np.linalg.norm(np.array(positions) - target_ned, axis=1)
        assert float(err.max()) < 0.15, f"drone drifted in hold: {err.max():.3f} m"
    finally:
        link.close()


def test_set_mode_offboard_without_setpoints_is_denied(sitl_process: RunningSitl) -> None:
    link = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{sitl_process.base_port + 1}", source_system=250, source_component=190
    )
    try:
        hb = link.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
        assert hb is not None and hb.get_srcSystem() == 2
        link.mav.command_long_send(
            2, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0
        )
        ack = link.recv_match(type="COMMAND_ACK", blocking=True, timeout=3.0)
        assert ack is not None
        assert ack.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE
        assert ack.result == mavutil.mavlink.MAV_RESULT_DENIED
    finally:
        link.close()


def test_mocap_and_truth_are_published(sitl_process: RunningSitl) -> None:
    import zenoh

    samples: dict[str, list[Any]] = {}
    truths: list[Any] = []
    lock = threading.Lock()
    got = threading.Event()

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        with lock:
            if key.endswith("sim/truth"):
                truths.append(decode_truth(payload))
            else:
                samples.setdefault(key.rsplit("/", 1)[1], []).append(PoseSample.from_json(payload))
            if len(truths) > 50 and all(len(samples.get(b, [])) > 60 for b in ("load", "uav2")):
                got.set()

    conf = loopback_config(connect=[sitl_process.zenoh_endpoint])
    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber("flycrane/paper3/**", on_sample)]
        try:
            assert got.wait(15.0), "not enough MoCap / truth samples"
        finally:
            for s in subs:
                s.undeclare()
    with lock:
        assert {"load", "uav0", "uav1", "uav2"} <= set(samples)
        _, _, bodies = truths[-1]
        # uav2 and the load rest on the ground: MoCap = truth within noise
        for name in ("load", "uav2"):
            p = np.array([s.p for s in samples[name][-60:]])
            assert np.all(np.abs(p - bodies[name].p) < 0.005), name  # 10 sigma
        t = np.array([s.t_s for s in samples["uav2"][-60:]])
        rate = (len(t) - 1) / (t[-1] - t[0])
        assert 100.0 < rate < 140.0
        assert abs(t[-1] - time.time()) < 1.0
        q = samples["uav2"][-1].q
        assert abs(abs(float(np.dot(q, bodies["uav2"].q))) - 1.0) < 1e-3


def test_sigint_shuts_down_cleanly(tmp_path: Path) -> None:
    conf, _ = _zenoh_config(tmp_path)
    proc, _ = _start(free_udp_port(N_VEHICLES), conf)
    assert _stop(proc, signal.SIGINT) == 0


def test_bad_team_file_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "team.toml"
    bad.write_text('name = "x"\n[[robots]]\n')
    res = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "run", "--team", str(bad)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert res.returncode == 2
    assert str(bad) in res.stderr
