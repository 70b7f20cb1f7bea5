"""Ground station: ``record`` → ``report`` / ``plot``.

The pure tests build a recording from synthetic samples with known errors and
check the exact metrics and the figures; the SITL test records a real team
while it takes off and hovers and compares the report with the same metrics
computed directly from the ground truth the test received itself.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from groundstation.plots import FIGURES, plot_main, plot_recording
from groundstation.recorder import Recorder
from groundstation.report import (
    TeamPose,
    metrics_from_samples,
    read_recording,
    report,
    report_main,
)
from onboard.config import TEAMS_DIR, Obstacle, load_team
from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.reference import TrajectorySpec
from onboard.io.mcap import schemas
from onboard.protocol import codec, keys, messages
from onboard.protocol.truth import BodyState, encode_truth

TEAM_FILE = TEAMS_DIR / "paper3.toml"
T0 = 1.7e9
P0 = np.array([0.5, -0.2, 1.0])
OFFSET = np.array([0.01, 0.0, 0.0])  # constant position error [m]
YAW_ERR_DEG = 2.0
RATE_HZ = 50.0
N_SAMPLES = 200
BAD_ALPHA_SAMPLES = 7
SOLVE_MS = [float(k) for k in range(1, 31)]


def _team_pose(team: object, k: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    t = T0 + 1.0 + k / RATE_HZ
    q = quat.from_euler(0.0, 0.0, np.radians(YAW_ERR_DEG))
    c = team.controller  # type: ignore[attr-defined]
    alpha = np.full(team.n_robots, c.alpha_nominal_rad)  # type: ignore[attr-defined]
    if k < BAD_ALPHA_SAMPLES:
        alpha[0] = c.alpha_max_rad + 0.1
    p = P0 + OFFSET
    robots = model.robot_positions(model.team_circles(team), p, q, alpha)  # type: ignore[arg-type]
    return t, p, q, robots


def _synthetic(path: Path, with_truth: bool = True) -> None:
    team = load_team(TEAM_FILE)
    name = team.name
    with Recorder(path, team, team_toml=TEAM_FILE.read_text(), team_source=str(TEAM_FILE)) as r:
        ref = messages.ReferenceAnnouncement(
            TrajectorySpec("hover", {"position_m": P0.tolist()}), start_time_s=T0 + 1.0
        )
        r.write(keys.reference_key(name), ref.to_json(), T0)
        for k in range(N_SAMPLES):
            t, p, q, robots = _team_pose(team, k)
            bodies = {"load": BodyState(p, q)}
            r.write(keys.mocap_key(name, "load"), messages.PoseSample(t, p, q).to_json(), t)
            for i, rp in enumerate(robots):
                bodies[f"uav{i}"] = BodyState(rp, np.array([1.0, 0, 0, 0]), v=np.ones(3))
                sample = messages.PoseSample(t, rp, np.array([1.0, 0, 0, 0]))
                r.write(keys.mocap_key(name, f"uav{i}"), sample.to_json(), t)
            if with_truth:
                r.write(keys.truth_key(name), encode_truth(t, k / RATE_HZ, bodies), t)
        for i in range(team.n_robots):
            for k, solve in enumerate(SOLVE_MS):
                status = messages.AgentStatus(
                    agent_id=i,
                    mode="HOVER",
                    t_s=T0 + 1.0 + 0.1 * k,
                    tick=100 + 3 * k,
                    deadline_policy="reuse_last",
                    solve_ms=solve,
                    admm_iterations=3,
                    deadline_misses=k,  # one missed iteration per 3 ticks × 3 iterations
                    consensus_residual_m=1e-3 * solve,
                    robot_v=np.array([0.1, 0.0, 0.0]),
                )
                r.write(keys.status_key(name, i), status.to_json(), status.t_s)
        # a consensus message, a malformed status and a foreign-schema topic
        z = codec.ConsensusMessage(
            agent_id=0,
            team_hash=codec.team_hash(team),
            tick=1,
            iteration=0,
            z=np.zeros((team.controller.horizon_steps, team.controller.n_z)),
            send_time_s=T0,
            last_iteration=False,
        )
        r.write(keys.consensus_key(name, 0), codec.encode_consensus(z), T0)
        r.write(keys.status_key(name, 1), b'{"agent_id": "x"}', T0)
        r.write(keys.key(name, "other"), b"\x00\x01", T0)
        assert r.stats.undecodable == 2


def _expected_deadline_ratio() -> float:
    return 1.0 / 9.0


def test_report_gives_the_exact_metrics_of_a_synthetic_recording(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    _synthetic(path)
    rec = read_recording(path)
    assert rec.complete and rec.team is not None and rec.team.name == "paper3"
    assert rec.consensus_messages == 1 and rec.raw_messages == 2
    m = report(rec)
    assert m.pose_source == "sim/truth"
    assert m.tracking_samples == N_SAMPLES
    assert m.tracking_span_s == pytest.approx((N_SAMPLES - 1) / RATE_HZ, abs=1e-6)
    assert m.rms_pos_m == pytest.approx(0.01, abs=1e-9)
    assert m.max_pos_m == pytest.approx(0.01, abs=1e-9)
    assert m.rms_ori_deg == pytest.approx(YAW_ERR_DEG, abs=1e-5)
    assert m.max_ori_deg == pytest.approx(YAW_ERR_DEG, abs=1e-5)
    assert m.alpha_violations == BAD_ALPHA_SAMPLES
    assert m.min_obstacle_dist_m is None
    assert m.solve_ms_p50 == pytest.approx(float(np.percentile(SOLVE_MS * 3, 50)))
    assert m.solve_ms_p99 == pytest.approx(float(np.percentile(SOLVE_MS * 3, 99)))
    assert m.deadline_miss_ratio == pytest.approx(_expected_deadline_ratio())
    assert m.consensus_residual_max_m == pytest.approx(1e-3 * max(SOLVE_MS))

    # the CLI writes the same figures as JSON
    out = tmp_path / "m.json"
    assert report_main([str(path), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    # the issue's keys, spelled out here so that renaming one in report.py fails
    issue_keys = "rms_pos_m max_pos_m rms_ori_deg max_ori_deg alpha_violations"
    issue_keys += " min_obstacle_dist_m solve_ms_p50 solve_ms_p99 deadline_miss_ratio"
    assert set(issue_keys.split()) <= set(data)
    assert data["min_obstacle_dist_m"] is None
    assert data["rms_pos_m"] == pytest.approx(0.01, abs=1e-9)

    # without sim/truth, the MoCap poses give the same figures
    path2 = tmp_path / "mocap.mcap"
    _synthetic(path2, with_truth=False)
    m2 = report(read_recording(path2))
    assert m2.pose_source == "mocap"
    assert m2.tracking_samples == N_SAMPLES
    assert m2.rms_pos_m == pytest.approx(0.01, abs=1e-6)
    assert m2.rms_ori_deg == pytest.approx(YAW_ERR_DEG, abs=1e-4)
    assert m2.alpha_violations == BAD_ALPHA_SAMPLES


def test_metrics_obstacle_clearance_and_no_reference() -> None:
    team = load_team(TEAM_FILE)
    obstacle = Obstacle(center_m=(3.0, 0.0, 1.0), radius_m=0.5, safe_distance_m=1.0)
    team = dataclasses.replace(
        team, controller=dataclasses.replace(team.controller, obstacles=(obstacle,))
    )
    t, p, q, robots = _team_pose(team, 100)
    pose = TeamPose(t, p, q, robots)
    ref = messages.ReferenceAnnouncement(
        TrajectorySpec("hover", {"position_m": P0.tolist()}), start_time_s=T0
    )
    m = metrics_from_samples(team, [pose], [ref])
    expected = float(np.min(np.linalg.norm(robots - [3.0, 0.0, 1.0], axis=1)) - 0.5)
    assert m.min_obstacle_dist_m == pytest.approx(expected)
    empty = metrics_from_samples(team, [pose], []).as_json()
    assert empty["rms_pos_m"] is None and empty["tracking_samples"] == 0


def test_plot_writes_every_figure_as_png(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    _synthetic(path)
    files = plot_recording(read_recording(path), tmp_path / "figs")
    assert sorted(f.stem for f in files) == sorted(FIGURES)
    for f in files:
        data = f.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", f
        assert len(data) > 1024, f
    assert plot_main([str(path), "-o", str(tmp_path / "cli")]) == 0
    assert len(list((tmp_path / "cli").glob("*.png"))) == len(FIGURES)


def test_recording_is_readable_without_its_footer(tmp_path: Path) -> None:
    """A killed recorder leaves a file without summary: read up to the last flush."""
    path = tmp_path / "rec.mcap"
    team = load_team(TEAM_FILE)
    r = Recorder(path, team, team_toml=TEAM_FILE.read_text())
    for k in range(50):
        sample = messages.PoseSample(T0 + k, P0, np.array([1.0, 0, 0, 0]))
        r.write(keys.mocap_key(team.name, "load"), sample.to_json(), T0 + k)
    r.flush()
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(path.read_bytes())  # as it is on disk now, without footer
    rec = read_recording(truncated)
    assert not rec.complete
    assert len(rec.mocap["load"]) == 50
    r.close()
    assert read_recording(path).complete


def test_foxglove_pose_round_trip() -> None:
    q = quat.from_euler(0.1, -0.2, 0.3)
    msg = schemas.pose_sample_to_foxglove(T0 + 0.25, P0, q)
    assert msg["frame_id"] == "world" and msg["timestamp"]["nsec"] == 250_000_000
    t, p, q2 = schemas.pose_from_foxglove(msg)
    assert t == pytest.approx(T0 + 0.25) and np.allclose(p, P0) and np.allclose(q2, q)


def test_record_topics_keeps_only_the_listed_key_expressions(tmp_path: Path) -> None:
    """``flycrane-gs record --topics sim/truth,agent/*/status``: the truth and every agent's
    status are written, the 120 Hz MoCap and anything else under the team are not; a bad
    key expression is refused with the option's name."""
    import asyncio

    from groundstation.recorder import record, topic_list
    from onboard.io.bus.memory import MemoryNetwork

    team = load_team(TEAM_FILE)
    out = tmp_path / "some.mcap"
    t, p, q, _ = _team_pose(team, 0)
    pose = messages.PoseSample(t_s=t, p=p, q=q).to_json()
    truth = encode_truth(t, 0.0, {"load": BodyState(p, q, np.zeros(3), np.zeros(3))})

    async def main() -> None:
        network = MemoryNetwork()
        async with network.bus("gs") as gs, network.bus("sim") as sim:
            stop = asyncio.Event()
            recorder = Recorder(out, team)
            task = asyncio.create_task(
                record(gs, recorder, stop=stop, topics=topic_list("sim/truth,agent/*/status"))
            )
            await asyncio.sleep(0.05)
            sim.publish(keys.mocap_key(team.name, "load"), pose)
            sim.publish(keys.truth_key(team.name), truth)
            sim.publish(keys.key(team.name, "agent/1/status"), b'{"not": "a status"}')
            sim.publish(keys.reference_key(team.name), b"{}")
            await asyncio.sleep(0.05)
            stop.set()
            stats = await task
            assert set(stats.by_topic) == {
                keys.truth_key(team.name),
                keys.key(team.name, "agent/1/status") + schemas.RAW_SUFFIX,
            }, stats

    asyncio.run(main())
    with pytest.raises(ValueError, match="--topics: invalid key expression"):
        topic_list("sim/truth,,reference")


def test_the_bridges_status_is_recorded_with_its_schema_and_a_bad_one_raw(
    tmp_path: Path,
) -> None:
    from mcap.reader import make_reader

    team = load_team(TEAM_FILE)
    status = messages.MocapStatus(
        t_s=T0, system="vicon", latency_ms=5.0, frames=10, dropped_frames=0,
        bridge_ms_p99=0.4, bodies={"load": {"rate_hz": 120.0, "published": 10.0}},
    )  # fmt: skip
    path = tmp_path / "bridge.mcap"
    with Recorder(path, team, fsync=False) as r:
        r.write(keys.mocap_status_key(team.name), status.to_json(), T0)
        r.write(keys.mocap_status_key(team.name), b'{"t_s": 1}', T0)
        assert r.stats.undecodable == 1
    with open(path, "rb") as f:
        seen = {
            (channel.topic, schema.name if schema else None)
            for schema, channel, _ in make_reader(f).iter_messages()
        }
    key = keys.mocap_status_key(team.name)
    assert seen == {(key, "flycrane.MocapStatus"), (key + "#raw", None)}
