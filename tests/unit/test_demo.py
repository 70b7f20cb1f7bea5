"""``flycrane-sitl demo``: scoring, transfer and report pieces, then one
short demo end to end on the full stack (SITL + three ``flycrane-onboard``
processes + the ground-station recorder, loopback, free ports; every process is
stopped by :class:`sitl.testbed.stack.Stack` whatever happens)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from groundstation import report as gs_report
from groundstation.flight import transfer_spec
from onboard.config import TEAMS_DIR, ConfigError, load_team
from onboard.core import quaternion as quat
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.protocol import messages
from onboard.protocol.truth import BodyState
from sitl.testbed import demo
from sitl.testbed.closed_loop import lead_for_rate, with_controller
from sitl.testbed.mission import line_plan

T0 = 1_700_000_000.0


# --- transfer ---------------------------------------------------------------------------


def test_transfer_goes_from_the_hover_point_to_the_start_at_the_peak_speed() -> None:
    hover = np.array([0.0, 0.0, 1.0])
    circle = TrajectorySpec("circle", {})
    spec = transfer_spec(hover, circle, peak_mps=0.5, min_s=3.0)
    assert spec is not None and spec.kind == "line"
    traj = make_trajectory(spec)
    start = make_trajectory(circle).sample(0.0).p
    assert np.allclose(traj.sample(0.0).p, hover)
    assert np.allclose(traj.sample(traj.duration_s).p, start)
    distance = float(np.linalg.norm(start - hover))
    assert traj.duration_s == pytest.approx(1.875 * distance / 0.5)
    speeds = np.linalg.norm(traj.sample(np.linspace(0.0, traj.duration_s, 401)).v, axis=1)
    assert speeds.max() == pytest.approx(0.5, rel=1e-3)


def test_short_transfer_takes_the_minimum_time_and_keeps_the_start_yaw() -> None:
    hover = np.array([0.0, 0.0, 1.0])
    target = TrajectorySpec("line", {"start_m": [0.0, 0.1, 1.0], "yaw_rad": 0.7})
    spec = transfer_spec(hover, target, peak_mps=0.5, min_s=3.0)
    assert spec is not None
    assert spec.params["duration_s"] == 3.0 and spec.params["yaw_rad"] == pytest.approx(0.7)


def test_no_transfer_when_the_trajectory_starts_at_the_hover_point() -> None:
    hover = np.array([0.3, -0.2, 1.0])
    spec = line_plan().trajectory(hover)
    assert np.allclose(make_trajectory(spec).sample(0.0).p, hover)
    assert transfer_spec(hover, spec, peak_mps=0.5, min_s=3.0) is None


# --- scoring ----------------------------------------------------------------------------


def _pose(t: float, load_p: Any, robots_p: Any, pitch_rad: float = 0.0) -> gs_report.TeamPose:
    return gs_report.TeamPose(
        t_s=t,
        load_p=np.asarray(load_p, dtype=float),
        load_q=quat.from_euler(0.0, pitch_rad, 0.0),
        robots_p=np.asarray(robots_p, dtype=float),
    )


def _status(t: float, solve_ms: float, tick: int) -> messages.AgentStatus:
    return messages.AgentStatus(
        agent_id=0,
        mode="TRACKING",
        t_s=t,
        tick=tick,
        deadline_policy="reuse_last",
        solve_ms=solve_ms,
        admm_iterations=3,
    )


def test_scenario_figures_score_only_the_scenario_window() -> None:
    team = demo.build_team(3, "complete", "distributed", demo.SCENARIOS["obstacle"])
    c = np.asarray(demo.PAPER_OBSTACLE.center_m)
    spec = demo.SCENARIOS["obstacle"].spec
    traj = make_trajectory(spec)
    ann = messages.ReferenceAnnouncement(trajectory=spec, start_time_s=T0)
    far = np.tile([10.0, 10.0, 10.0], (3, 1))  # robots far from the obstacle
    end = traj.sample(traj.duration_s).p
    land = T0 + traj.duration_s + 3.0
    poses = [
        # transfer, before the window: off, pitched, a robot at the obstacle: not scored
        _pose(T0 - 1.0, [5.0, 5.0, 5.0], [c, far[1], far[2]], pitch_rad=0.5),
    ]
    offset = np.array([0.02, 0.0, 0.0])
    for k, tau in enumerate(np.linspace(0.0, traj.duration_s, 50)):
        robots = far.copy()
        if k == 20:
            robots[1] = c + np.array([0.0, 0.0, 0.9])  # closest approach: 0.9 m from the centre
        pitch = math.radians(3.0) if k == 30 else 0.0
        poses.append(_pose(T0 + tau, traj.sample(tau).p + offset, robots, pitch))
    # final hover: 5 cm short of the goal in the last 0.5 s before `land`; landing after
    poses += [_pose(land - 0.4 + 0.1 * k, end - [0.0, 0.05, 0.0], far) for k in range(4)]
    poses.append(_pose(land + 1.0, end - [0.0, 0.0, 1.0], far))
    statuses = [_status(T0 - 2.0, 300.0, 1), _status(T0 + 1.0, 6.0, 2)]
    statuses += [_status(T0 + 2.0, 9.0, 3), _status(T0 + traj.duration_s + 1.0, 300.0, 4)]

    out = demo.scenario_figures(team, poses, statuses, ann, land, "sim/truth")
    assert out["tracking_samples"] == 50
    assert out["rms_pos_m"] == pytest.approx(0.02) and out["max_pos_m"] == pytest.approx(0.02)
    assert out["min_obstacle_center_dist_m"] == pytest.approx(0.9)
    assert out["min_obstacle_dist_m"] == pytest.approx(0.9 - demo.PAPER_OBSTACLE.radius_m)
    assert out["peak_pitch_deviation_deg"] == pytest.approx(3.0)
    assert out["goal_error_m"] == pytest.approx(0.05)
    assert out["solve_ms_p50"] == pytest.approx(7.5)  # the window's statuses only
    assert out["solve_ms_per_iteration_p50"] == pytest.approx(2.5)
    assert out["duration_s"] == traj.duration_s
    checks = [crit.check(out[crit.key]) for crit in demo.SCENARIOS["obstacle"].acceptance]
    assert [ch["ok"] for ch in checks] == [False, True]  # 0.9 m < 0.98 m; 5 cm ≤ 10 cm


def test_scenario_figures_without_obstacles_or_poses() -> None:
    team = load_team(TEAMS_DIR / "paper3.toml")
    ann = messages.ReferenceAnnouncement(TrajectorySpec("line", {}), T0)
    out = demo.scenario_figures(team, [], [], ann, T0 + 20.0, None)
    assert out["min_obstacle_center_dist_m"] is None and out["min_obstacle_dist_m"] is None
    assert out["rms_pos_m"] is None and out["goal_error_m"] is None
    assert out["tracking_samples"] == 0
    assert all(not ch["ok"] for ch in (c.check(out[c.key]) for c in demo.TRACKING[:3]))


def test_criteria_fail_on_missing_or_non_finite_values() -> None:
    crit = demo.Criterion("rms_pos_m", "<=", 0.03)
    assert crit.check(0.03)["ok"] and not crit.check(0.0301)["ok"]
    assert not crit.check(None)["ok"] and not crit.check(float("nan"))["ok"]
    assert demo.Criterion("d", ">=", 0.98).check(0.98)["ok"]
    assert not demo.Criterion("d", ">=", 0.98).check(0.97)["ok"]
    assert not demo.Criterion("alpha_violations", "<=", 0).check(1)["ok"]
    assert not crit.check(0.01, completed=False)["ok"]  # a figure of a failed flight


def test_both_controllers_ratio_and_side_by_side_table() -> None:
    def run(controller: str, rms: float, passed: bool = True) -> dict[str, Any]:
        return {
            "scenario": "spiral",
            "controller": controller,
            "agents": 3,
            "completed": True,
            "passed": passed,
            "acceptance": [],
            "rms_pos_m": rms,
            "solve_ms_p50": 2.0,
        }

    doc = demo.summarise_both([run("distributed", 0.030), run("centralized", 0.025)])
    assert doc["rms_ratio"] == pytest.approx(1.2) and doc["passed"]
    doc = demo.summarise_both([run("distributed", 0.032), run("centralized", 0.025)])
    assert doc["rms_ratio"] == pytest.approx(1.28) and not doc["passed"]
    assert not demo.summarise_both([run("distributed", 0.01, False), run("centralized", 0.02)])[
        "passed"
    ]
    # two failed flights: a ratio of 0.09 is computed, and never printed as a pass
    failed = [run("distributed", 0.002), run("centralized", 0.022)]
    for r in failed:
        r["completed"] = r["passed"] = False
    doc = demo.summarise_both(failed)
    assert doc["rms_ratio"] == pytest.approx(0.0909, abs=1e-4) and not doc["passed"]
    assert not doc["acceptance"][0]["ok"]
    line = demo._check_line(doc["acceptance"][0])
    assert "PASS" not in line and line.startswith("  NOT JUDGED rms_ratio = ")
    assert demo._check_line(demo.Criterion("rms_pos_m", "<=", 0.03).check(0.01)).startswith(
        "  PASS rms_pos_m = 0.01"
    )
    table = demo.format_runs([run("distributed", 0.030), run("centralized", 0.025)])
    header, rms_row = table.splitlines()[:2]
    assert header.split() == ["distributed", "centralized", "ratio"]
    assert rms_row.split() == ["rms_pos_m", "0.03", "0.025", "1.2"]


def test_build_team_applies_scenario_and_controller() -> None:
    paper = load_team(TEAMS_DIR / "paper3.toml")
    team = demo.build_team(3, "complete", "centralized", demo.SCENARIOS["obstacle"])
    assert team.name == paper.name and team.robots == paper.robots
    assert team.controller.obstacles == (demo.PAPER_OBSTACLE,)
    assert team.controller.kind == "centralized"
    ring = demo.build_team(6, "ring", "distributed", demo.SCENARIOS["circle"])
    assert ring.n_robots == 6 and ring.graph.kind == "ring" and not ring.controller.obstacles
    with pytest.raises(demo.DemoError, match=r"platform\.regular"):
        demo.build_team(2, "complete", "distributed", demo.SCENARIOS["line"])


def test_bad_agent_count_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    from sitl.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["demo", "--agents", "2", "--out", "unused"])
    assert exc.value.code == 2
    assert "--agents 2" in capsys.readouterr().err


class _FakeBus:
    def subscribe(self, key: str, handler: Any) -> None:
        return None


def test_progress_load_error_follows_the_started_trajectories() -> None:
    from sitl.testbed.mission import Observer

    obs = Observer(_FakeBus(), load_team(TEAMS_DIR / "paper3.toml"))
    level = quat.from_euler(0.0, 0.0, 0.0)
    obs.truth.append((T0, {"load": BodyState(np.array([0.0, 0.0, 1.0]), level)}))
    assert demo.load_error_now(obs) is None  # nothing started yet
    spec = TrajectorySpec("line", {"start_m": [0.0, 0.0, 1.0], "end_m": [0.0, 1.0, 1.0]})
    obs.references.append(messages.ReferenceAnnouncement(spec, T0 + 1.0))
    assert demo.load_error_now(obs) is None  # started in the future
    obs.truth.append((T0 + 1.0, {"load": BodyState(np.array([0.0, 0.0, 1.03]), level)}))
    assert demo.load_error_now(obs) == pytest.approx(0.03)
    # long after the end, the reference holds the end point
    obs.truth.append((T0 + 100.0, {"load": BodyState(np.array([0.0, 1.0, 1.0]), level)}))
    assert demo.load_error_now(obs) == pytest.approx(0.0, abs=1e-12)
    line = demo.progress_line(obs, T0, "line distributed")
    assert "load error" in line and "no status yet" in line


def _landing(
    tilt_rad: float,
) -> tuple[list[tuple[float, dict[str, BodyState]]], list[tuple[float, Any]], float]:
    """The simulated plate (radius 0.5 m for paper3) comes down 1 cm per 0.1 s, tilted by
    ``tilt_rad``, until its centre rests at the plate's half thickness, robots above
    until 4 s; the cables carry 0.6 N until its lowest point is on the ground. Returns
    truth, tensions and the time the lowest point came within 1 cm of the ground."""
    from sitl.plants.world import PLATE_HALF_THICKNESS_M, plate_radius_m

    radius = plate_radius_m(load_team(TEAMS_DIR / "paper3.toml"))
    assert radius == pytest.approx(0.5, abs=1e-3)
    q = quat.from_euler(tilt_rad, 0.0, 0.0)
    drop = radius * math.sin(tilt_rad) + PLATE_HALF_THICKNESS_M * math.cos(tilt_rad)
    truth, tensions, touch = [], [], math.nan
    for k in range(60):
        t = T0 + 0.1 * k
        z = max(PLATE_HALF_THICKNESS_M, 0.305 - 0.01 * k)
        lowest = z - drop
        if lowest <= 0.01 and math.isnan(touch):
            touch = t - T0
        bodies = {"load": BodyState(np.array([0.0, 0.0, z]), q, np.array([0, 0, -0.1]))}
        robot_z = 1.3 if k < 40 else 0.1
        for i in range(3):
            bodies[f"uav{i}"] = BodyState(np.array([float(i), 0.0, robot_z]), quat.IDENTITY)
        truth.append((t, bodies))
        tensions.append((t, np.full((3, 2), 0.6 if lowest > 1e-9 else 0.0)))
    return truth, tensions, touch


def test_landing_figures_from_ground_truth() -> None:
    """Touchdown time and speed, load first, the lowest tension until touchdown (the
    ground takes the load then: its zero tensions do not count), robots down."""
    from sitl.testbed.mission import landing_figures

    team = load_team(TEAMS_DIR / "paper3.toml")
    truth, tensions, touch = _landing(0.0)
    assert touch == pytest.approx(2.9)  # the plate's underside 1 cm up, its centre 2 cm
    f = landing_figures(team, truth, tensions, T0)
    assert f["touchdown_s"] == pytest.approx(touch)
    assert f["touchdown_speed_mps"] == pytest.approx(0.1)
    assert f["load_first"] is True and f["min_tension_n"] == pytest.approx(0.6)
    assert f["robots_down_s"] == pytest.approx(4.0)
    assert landing_figures(team, truth[:5], tensions[:5], T0)["touchdown_s"] is None


def test_a_tilted_load_touches_down_with_its_rim() -> None:
    """Tilted by 3°, the plate's rim reaches the ground 2.6 cm before its centre would
    rest: that is the touchdown, and the tensions after it (the ground takes the rim)
    are not counted as slack cables of a load in the air."""
    from sitl.testbed.mission import landing_figures

    team = load_team(TEAMS_DIR / "paper3.toml")
    truth, tensions, touch = _landing(math.radians(3.0))
    assert touch == pytest.approx(2.6)  # the centre still 4.5 cm up
    f = landing_figures(team, truth, tensions, T0)
    assert f["touchdown_s"] == pytest.approx(touch)
    assert f["min_tension_n"] == pytest.approx(0.6)


def test_a_together_row_needs_one_descent_shown_by_every_agent() -> None:
    """The campaign's "together" rows (hold-timeout, battery-low, abort-track): the team
    lowered the load together only if every agent's status showed the same descent, and
    it is judged until the last status showing it (the load rested)."""
    from sitl.testbed.campaign.judge import Flight, _lowered_together

    team = load_team(TEAMS_DIR / "paper3.toml")
    level = quat.from_euler(0.0, 0.0, 0.0)
    rest = team.load.initial_position_m[2]
    spec = TrajectorySpec("line", {"start_m": [0, 0, 1.0], "end_m": [0, 0, rest]})
    truth = []
    for k in range(60):
        z = max(rest, 1.0 - 0.02 * k)
        bodies = {"load": BodyState(np.array([0.0, 0.0, z]), level, np.array([0, 0, -0.2]))}
        bodies.update(
            {f"uav{i}": BodyState(np.array([float(i), 0, z + 0.9]), level) for i in range(3)}
        )
        truth.append((T0 + 0.1 * k, bodies))

    def shown(starts: list[float]) -> Flight:
        statuses = [
            (T0 + 0.1 * k, _landing_status(i, descent=spec, descent_start_s=starts[i]))
            for k in range(50)
            for i in range(3)
        ]
        return Flight(statuses=statuses, truth=truth)

    f: dict[str, Any] = {}
    words: list[str] = []
    assert _lowered_together(team, shown([T0, T0, T0]), T0, f, words) == pytest.approx(T0 + 4.9)
    assert f["lowered_from_s"] == 0.0 and f["touchdown_speed_mps"] == pytest.approx(0.2)
    assert _lowered_together(team, shown([T0, T0, T0 + 0.5]), T0, {}, words) is None
    assert "NOT lowered together" in words[-1]


def _landing_status(i: int, **kw: Any) -> messages.AgentStatus:
    return messages.AgentStatus(
        agent_id=i, mode="LANDING", t_s=T0, tick=1, deadline_policy="reuse_last", **kw
    )


# --- overrides ----------------------------------------------------------------------------


def test_a_new_rate_brings_its_setpoint_lead_unless_the_team_chose_its_own() -> None:
    team = load_team(TEAMS_DIR / "paper3.toml")
    assert team.controller.setpoint_lead_s == lead_for_rate(team.controller.rate_hz) == 0.01
    leads = {r: with_controller(team, rate_hz=r).controller.setpoint_lead_s for r in (30, 50, 100)}
    assert leads == {30: 0.01, 50: 0.0033, 100: 0.0}
    assert with_controller(team, schedule="synchronous").controller.setpoint_lead_s == 0.01
    # a lead given with the rate, or one the team file chose for its rate, stands
    given = with_controller(team, rate_hz=100, setpoint_lead_s=0.002).controller
    assert given.setpoint_lead_s == 0.002
    chosen = dataclasses.replace(
        team, controller=dataclasses.replace(team.controller, setpoint_lead_s=0.003)
    )
    assert with_controller(chosen, rate_hz=50).controller.setpoint_lead_s == 0.003
    with pytest.raises(ConfigError, match="rate_hz"):
        with_controller(team, rate_hz=-5.0)
