"""Kinematic closed loop (lockstep, in process) and the benchmark commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from onboard.core.reference import TrajectorySpec, make_trajectory
from sitl import cli
from sitl.plants.kinematic import KinematicPlant, cableless
from sitl.testbed.closed_loop import (
    initial_plant_state,
    make_controller,
    metrics,
    run_closed_loop,
)
from tests.helpers import team


@pytest.mark.parametrize("kind", ["distributed", "centralized"])
def test_kinematic_circle_is_tracked(kind: str) -> None:
    t = cableless(team(3))
    traj = make_trajectory(TrajectorySpec("circle", {}))
    plant = KinematicPlant(t, *initial_plant_state(t, traj))
    ctl = make_controller(kind, t)
    log = run_closed_loop(t, traj, plant, ctl, 4.0)
    m = metrics(t, log)
    assert m["solver_failures"] == 0
    assert m["alpha_violations"] == 0
    assert m["rms_pos_m"] < 0.02
    assert m["rms_ori_deg"] < 2.0
    if kind == "distributed":
        assert 0 < m["consensus_residual_m"] < 0.01
    # the load really went round: it moved along the circle, not just hovered
    assert np.linalg.norm(log.p_load[-1] - log.p_load[0]) > 1.0


def test_kinematic_plant_keeps_the_load_consistent_with_4() -> None:
    from onboard.core import model

    t = cableless(team(3))
    traj = make_trajectory(TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]}))
    plant = KinematicPlant(t, *initial_plant_state(t, traj))
    from sitl.plants.vehicle import Setpoint

    for i, a in enumerate([[0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0]]):
        plant.command(i, Setpoint(acceleration_mps2=np.array(a, dtype=float)))
    plant.step(0.4)
    p_l, q_l = plant.load_pose()
    np.testing.assert_allclose(p_l, [0.5 * 0.5 * 0.16, 0, 1.0], atol=1e-9)  # rigid translation
    p_r, _ = plant.robot_states()
    alpha = model.cable_angles(plant.circles, p_l, q_l, p_r)
    np.testing.assert_allclose(
        model.robot_positions(plant.circles, p_l, q_l, alpha), p_r, atol=1e-9
    )


def test_bench_closed_loop_writes_the_documented_keys(tmp_path: Path) -> None:
    out = tmp_path / "cl.json"
    argv = ["bench", "closed-loop", "--plant", "kinematic", "--scenario", "circle"]
    argv += ["--duration", "2.5", "--no-compile", "--json", str(out)]
    assert cli.main(argv) == 0
    data = json.loads(out.read_text())
    for key in ("rms_pos_m", "max_pos_m", "rms_ori_deg", "max_ori_deg", "alpha_violations"):
        assert key in data
    assert data["consensus_residual_m"] > 0 and data["step_ms"] > 0


def test_bench_solver_writes_the_documented_keys(tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    argv = ["bench", "solver", "--agents", "3,4", "--graphs", "ring", "--ticks", "4"]
    argv += ["--no-compile", "--json", str(out)]
    assert cli.main(argv) == 0
    data = json.loads(out.read_text())
    assert set(data["distributed_step_ms"]) == {"3", "4"}
    for n, primal in data["distributed_primal_ms_by_graph"]["ring"].items():
        step = data["distributed_step_ms_by_graph"]["ring"][n]
        # every primal step (16) is one RTI step and the local problem's work around it
        assert primal["n"] == step["n"] > 0
        assert primal["median"] >= step["median"] and primal["p90"] >= step["p90"]
    assert set(data["centralized_step_ms"]) == {"3", "4"}
    assert {"median", "p90"} <= set(data["ipopt_agent_ms"])
    assert data["horizon"] == 20
    assert 0 <= data["rti_u0_error"] < 0.05


def test_a_realism_profile_needs_the_mujoco_plant(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["bench", "closed-loop", "--plant", "kinematic", "--profile", "realistic"]
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    assert "--profile: the kinematic plant has no world to perturb" in capsys.readouterr().err


@pytest.mark.parametrize("duration", ["1", "2", "-3", "inf", "nan"])
def test_a_flight_too_short_to_score_is_refused_before_it_flies(
    duration: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        cli.main(["bench", "closed-loop", "--duration", duration])
    assert exit_.value.code == 2
    assert "--duration: the first 2 s are not scored" in capsys.readouterr().err


def test_a_lockstep_campaign_flies_its_draws_and_summarises_them(tmp_path: Path) -> None:
    """``campaign --plant mujoco``: each seed's world drawn (different masses), flown on the
    lockstep plant with the disturbance estimate as asked, one row each and the summary."""
    out = tmp_path / "c.json"
    argv = ["campaign", "--plant", "mujoco", "--scenario", "line", "--runs", "2"]
    argv += ["--seed", "5", "--disturbance", "on", "--json", str(out)]
    assert cli.main(argv) == 0
    data = json.loads(out.read_text())
    rows, summary = data["rows"], data["summary"]
    assert [r["seed"] for r in rows] == [5, 6] and summary["runs"] == 2
    masses = [r["perturbation"]["load_mass_scale"] for r in rows]
    assert masses[0] != masses[1] and all(0.9 <= m <= 1.1 for m in masses)
    assert "mocap_latency_s" not in rows[0]["perturbation"]  # a world effect only
    assert all(r["safe"] and r["completed"] for r in rows)
    assert summary["plant"] == "mujoco" and summary["disturbance_estimate"] is True
    assert summary["rms_pos_m_p50"] < 0.05
