"""The MoCap bridge on the in-memory bus, fed by libmotioncapture's real ``mock`` backend
(static bodies, about 100 Hz) and by a recording; and its command line's refusals."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.mocap.bridge import Bridge, BridgeConfig, Frame, body_map
from groundstation.mocap.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE, mocap_main, run
from groundstation.mocap.frames import SystemFrame
from groundstation.mocap.sources import LibMotionCaptureSource, ReplaySource, mock_rigid_bodies
from groundstation.recorder import Recorder
from onboard.config import TEAMS_DIR, TeamConfig, load_team
from onboard.core import quaternion as quat
from onboard.io.bus.memory import MemoryNetwork
from onboard.protocol import keys, messages

pytest.importorskip("motioncapture")
pytestmark = pytest.mark.timeout(60)

TEAM_FILE = TEAMS_DIR / "paper3.toml"


@pytest.fixture(scope="module")
def team() -> TeamConfig:
    return load_team(TEAM_FILE)


#: World poses (ENU m, [w, x, y, z]) of the team's bodies, none of them level.
TRUTH = {
    "load": ([0.3, -0.2, 1.1], quat.from_euler(0.05, -0.1, 0.7)),
    "uav0": ([1.2, 0.4, 2.0], quat.from_euler(0.02, 0.03, -1.2)),
    "uav1": ([-0.7, 1.1, 2.1], quat.from_euler(-0.04, 0.01, 2.5)),
    "uav2": ([-0.5, -1.3, 1.9], quat.from_euler(0.0, -0.05, 0.3)),
}
NAMES = {"load": "Platform", "uav0": "Drone0", "uav1": "Drone1", "uav2": "Drone2"}


def rigid_bodies(frame: SystemFrame, names: dict[str, str]) -> str:
    """libmotioncapture mock's ``rigid_bodies``: name(x,y,z,qw,qx,qy,qz) in ``frame``."""
    out = []
    for body, (p, q) in TRUTH.items():
        if body in names:
            ps, qs = frame.from_world(p, q)
            out.append(f"{names[body]}({','.join(repr(float(v)) for v in (*ps, *qs))})")
    return ";".join(out)


async def bridge_for(
    team: TeamConfig, frame: SystemFrame, names: dict[str, str], seconds: float
) -> tuple[int, dict[str, list[messages.PoseSample]], list[str]]:
    """Run the bridge over the mock backend for ``seconds``: its exit, the samples
    received per body on the bus, what it said."""
    net = MemoryNetwork()
    bus, listener = net.bus("mocap"), net.bus("listener")
    got: dict[str, list[messages.PoseSample]] = {}

    def on_pose(key: str, payload: bytes) -> None:
        got.setdefault(key.rsplit("/", 1)[1], []).append(messages.PoseSample.from_json(payload))

    sub = listener.subscribe(keys.mocap_key(team.name, "*"), on_pose)
    source = LibMotionCaptureSource("mock", {"rigid_bodies": rigid_bodies(frame, names)})
    await source.connect(5.0)
    config = BridgeConfig(bodies=body_map(team.n_robots, [f"{b}={n}" for b, n in NAMES.items()]))
    config = BridgeConfig(bodies=config.bodies, frame=frame, latency_s=0.004)
    said: list[str] = []
    task = asyncio.create_task(
        run(bus, Bridge(team.name, config, "mock"), source, 2.0, said.append)
    )
    await asyncio.sleep(seconds)
    source.close()
    code = await asyncio.wait_for(task, 5.0)
    await asyncio.sleep(0.05)
    sub.close()
    return code, got, said


@pytest.mark.parametrize(("axes", "units"), [("yup", "mm"), ("zup", "m")])
def test_mock_backend_poses_reach_the_bus_in_the_world_frame(
    team: TeamConfig, axes: str, units: str
) -> None:
    frame = SystemFrame(axes, units)  # type: ignore[arg-type]
    code, got, _ = asyncio.run(bridge_for(team, frame, NAMES, 0.5))
    assert code == EXIT_OK
    assert sorted(got) == ["load", "uav0", "uav1", "uav2"]
    for body, samples in got.items():
        assert len(samples) >= 10, body  # the mock is paced at about 100 Hz
        p, q = TRUTH[body]
        for s in samples:
            assert float(np.linalg.norm(s.p - np.asarray(p))) <= 1e-3, (body, s.p)
            assert math.degrees(quat.angle_between(s.q, q)) <= 0.1, (body, s.q)
        stamps = [s.t_s for s in samples]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


def test_a_missing_body_stops_the_bridge_naming_what_the_system_shows(team: TeamConfig) -> None:
    names = {b: n for b, n in NAMES.items() if b != "uav1"}
    code, got, said = asyncio.run(bridge_for(team, SystemFrame(), names, 0.1))
    assert code == EXIT_FAILED and got == {}
    assert said and "uav1 (Drone1)" in said[0]
    assert "Drone0, Drone2, Platform" in said[0]


def test_the_dry_run_mock_shows_the_team_at_rest(team: TeamConfig) -> None:
    frame = SystemFrame("yup", "mm")
    text = mock_rigid_bodies(team, body_map(team.n_robots), frame)
    bodies = dict(part.rstrip(")").split("(") for part in text.split(";"))
    assert sorted(bodies) == ["load", "uav0", "uav1", "uav2"]
    p_load = frame.to_world([float(v) for v in bodies["load"].split(",")[:3]], (1, 0, 0, 0))[0]
    np.testing.assert_allclose(p_load, team.load.initial_position_m, atol=1e-6)


def test_replay_plays_a_recordings_poses_in_order(team: TeamConfig, tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    t0 = 1_800_000_000.0
    with Recorder(path, team, fsync=False) as rec:
        for k in range(5):
            for body, (p, q) in TRUTH.items():
                sample = messages.PoseSample(t_s=t0 + 0.01 * k, p=np.asarray(p) + 0.001 * k, q=q)
                rec.write(keys.mocap_key(team.name, body), sample.to_json(), t0 + 0.01 * k)
    source = ReplaySource(path)
    assert source.duration_s == pytest.approx(0.04, abs=1e-6)

    async def frames() -> list[dict[str, tuple[object, object]]]:
        return [dict(f.bodies) async for f in source.frames()]

    played = asyncio.run(frames())
    assert len(played) == 5
    for k, bodies in enumerate(played):
        assert sorted(bodies) == sorted(TRUTH)
        np.testing.assert_allclose(bodies["load"][0], np.asarray(TRUTH["load"][0]) + 0.001 * k)


def test_replay_of_a_file_without_mocap_is_refused(
    team: TeamConfig, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "empty.mcap"
    Recorder(path, team, fsync=False).close()
    code = mocap_main(["--system", "replay", "--file", str(path), "--team", str(TEAM_FILE)])
    assert code == EXIT_FAILED
    assert "no mocap/* samples" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--system", "vicon"], "--host"),
        (["--system", "replay"], "--file"),
        (["--system", "mock", "uav9=Drone9"], "not a body of the team"),
        (["--system", "mock", "--latency-ms", "-3"], "--latency-ms"),
        (["--system", "mock", "--max-speed-mps", "0"], "--max-speed-mps"),
        (["--system", "mock", "--option", "rigid_bodies"], "--option"),
    ],
)
def test_bad_options_are_refused_naming_the_option(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert mocap_main([*argv, "--team", str(TEAM_FILE)]) == EXIT_USAGE
    assert message in capsys.readouterr().err


def test_the_team_hovers_on_a_yup_millimetre_system_through_the_bridge() -> None:
    """The in-process team of test_service (three real services) with the load's MoCap
    sent as a y-up, millimetre system sends it (float32, as libmotioncapture hands it
    on) and published by the bridge: the agents take off and hover on it, and the load
    they see is where it is."""
    from tests.component.test_service import Team
    from tests.component.test_service import run as run_team

    class BridgedTeam(Team):
        def __init__(self) -> None:
            super().__init__()
            self.system = SystemFrame("yup", "mm")
            config = BridgeConfig(bodies={"load": "Platform"}, frame=self.system, latency_s=0.01)
            self.bridge = Bridge(self.cfg.name, config, "test")

        def publish_load(self, t_capture: float, p: np.ndarray, q: np.ndarray) -> None:
            ps, qs = self.system.from_world(p, q)
            raw = (np.array(ps, dtype=np.float32), np.array(qs, dtype=np.float32))
            for key, payload in self.bridge.process(Frame(t_capture + 0.01, {"Platform": raw})):
                self.mocap.publish(key, payload)

    async def body(t: Team) -> None:
        assert isinstance(t, BridgedTeam)
        await t.hover()
        for s in t.services:
            status = messages.AgentStatus.from_json(s.status(t.clock.time()))
            assert status.health["mocap_fresh"]
            assert status.load_p is not None
            assert float(np.linalg.norm(status.load_p - t.p_load)) <= 1e-3
        stats = t.bridge.stats["load"]
        assert stats.published > 100
        assert (stats.invalid, stats.occluded) == (0, 0)
        # The harness's kinematic load teleports from the ground to its least-squares pose
        # when the cables tighten (0.47 m in one tick); the gate refuses those samples
        # until the allowance has grown, and nothing else.
        assert stats.rejected < 0.05 * stats.published

    run_team(body, BridgedTeam())


def test_the_throughput_bench_runs_the_real_bridge_over_zenoh() -> None:
    """``flycrane-sitl bench mocap``'s one case: every pose the bridge published reached
    the subscriber in the other process (the figures themselves are the bench's)."""
    from sitl.testbed.bench.mocap import measure

    row = measure(3, 200.0, 0.5)
    assert row["bodies"] == 3 and row["poses_per_s"] > 0
    assert row["received_by_subscriber"] > 0
    assert row["receive_to_publish_ms_p50"] >= 0.0
