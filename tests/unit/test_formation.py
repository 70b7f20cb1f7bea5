"""Formation geometry (onboard.core.formation) and the plans' separation cap (onboard.core.mpc)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from onboard.config import TEAMS_DIR, ConfigError, load_team, regular_team, validate_team
from onboard.core import formation, model
from onboard.core.mpc import LoadMeasurement, RobotMeasurement, local_mpc
from onboard.core.reference import TrajectorySpec, make_trajectory, sample_horizon

TEAM = load_team(TEAMS_DIR / "paper3.toml")
C = TEAM.controller
CIRCLES = model.team_circles(TEAM)


def test_the_paper_bounds_alone_let_two_robots_touch() -> None:
    # why the cap exists: angles inside (5) put two robots a few centimetres apart
    a, b = CIRCLES[0].point(1.8), CIRCLES[1].point(1.8)
    assert np.linalg.norm(a - b) < 0.05
    nominal = [c.point(C.alpha_nominal_rad) for c in CIRCLES]
    assert formation.min_separation(nominal) == pytest.approx(0.886, abs=1e-3)


def test_alpha_ceiling_keeps_the_distance_and_is_the_largest_such_angle() -> None:
    others = [(CIRCLES[1], C.alpha_nominal_rad), (CIRCLES[2], C.alpha_nominal_rad)]
    d = 0.6
    top = formation.alpha_ceiling(CIRCLES[0], others, d, C.alpha_min_rad, C.alpha_max_rad)
    assert C.alpha_nominal_rad < top < C.alpha_max_rad
    for alpha in np.linspace(C.alpha_min_rad, top, 50):
        p = CIRCLES[0].point(alpha)
        assert min(np.linalg.norm(p - o.point(a)) for o, a in others) >= d - 1e-6
    beyond = CIRCLES[0].point(top + 0.01)
    assert min(np.linalg.norm(beyond - o.point(a)) for o, a in others) < d
    # nobody near: the bound of (5); too tight already: the lower bound
    assert formation.alpha_ceiling(CIRCLES[0], [], d, 0.8, 2.0) == 2.0
    assert formation.alpha_ceiling(CIRCLES[0], others, 5.0, 0.8, 2.0) == 0.8


def test_close_robots_are_the_platform_neighbours() -> None:
    assert formation.close_robots(CIRCLES, C.alpha_min_rad, C.alpha_max_rad, 0.6) == (
        (1, 2),
        (0, 2),
        (0, 1),
    )
    hex6 = regular_team(6, name="h")
    close = formation.close_robots(model.team_circles(hex6), C.alpha_min_rad, C.alpha_max_rad, 0.6)
    # over the hexagon every robot can lean in far enough to meet every other one
    assert close == tuple(tuple(j for j in range(6) if j != i) for i in range(6))
    far = formation.close_robots(model.team_circles(hex6), C.alpha_min_rad, 1.4, 0.6)
    assert far == ((), (), (), (), (), ())  # leaning out, nobody comes within 0.6 m


def test_robot_positions_keep_the_newest_and_forget_the_stale() -> None:
    r = formation.RobotPositions(3, max_age_s=0.5)
    r.update(0, [0.0, 0.0, 1.0], 10.0)
    r.update(1, [0.8, 0.0, 1.0], 10.0)
    r.update(1, [9.0, 9.0, 9.0], 9.0)  # older news: ignored
    r.update(2, [float("nan"), 0.0, 0.0], 10.0)  # not finite: ignored
    r.update(7, [0.0, 0.0, 0.0], 10.0)  # no such robot: ignored
    assert r.closest(10.2) == pytest.approx((0.8, 0, 1))
    r.update(2, [0.0, 0.3, 1.0], 10.4)
    assert r.closest(10.6) is None or r.closest(10.6)[1:] != (0, 1)
    assert r.closest(10.6) is None  # robots 0 and 1 are 0.6 s old: unknown
    assert set(r.fresh(10.45)) == {0, 1, 2}


def test_no_plan_brings_a_robot_closer_than_min_separation() -> None:
    # robot 0 alone, the others leaning in towards it: its plan stops its α short of them
    others = {1: 1.75, 2: 1.75}
    mpc = local_mpc(TEAM, 0)
    mpc.set_formation(others)
    load = LoadMeasurement(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    alpha0 = C.alpha_nominal_rad
    p0 = model.robot_positions([CIRCLES[0]], load.p, load.q, [alpha0])[0]
    mpc.set_state(load, [RobotMeasurement(p0, np.zeros(3), alpha0)])
    # hovering where it is: at α^d robot 0 would be closer than min_separation_m to them
    hover = make_trajectory(TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]}))
    mpc.set_reference(sample_horizon(hover, 0.0, C.dt_s, C.horizon_steps + 1))
    for _ in range(15):
        assert mpc.rti().ok
    alphas = mpc.states()[mpc._lead_node :, mpc.layout.robot_x(0) + 6]
    for a in alphas:
        gap = min(
            np.linalg.norm(CIRCLES[0].point(a) - CIRCLES[j].point(b)) for j, b in others.items()
        )
        assert gap >= C.min_separation_m - 1e-3
    # without the others' angles known they count as nominal, and the cap is looser
    free = local_mpc(dataclasses.replace(TEAM, name="free"), 0)
    assert free.alpha_ceilings()[0] >= mpc.alpha_ceilings()[0]


def test_plan_separation_must_not_be_below_the_hold_guard() -> None:
    bad = dataclasses.replace(TEAM.controller, min_separation_m=0.4)
    with pytest.raises(ConfigError, match=r"controller\.min_separation_m"):
        validate_team(dataclasses.replace(TEAM, controller=bad))
    off = dataclasses.replace(TEAM.controller, min_separation_m=0.0)
    validate_team(dataclasses.replace(TEAM, controller=off))


def test_positions_are_carried_to_now_along_their_velocity() -> None:
    # two robots flying side by side at 1.5 m/s, 0.886 m apart; one heard 0.2 s ago
    r = formation.RobotPositions(3, max_age_s=0.5)
    v = np.array([1.5, 0.0, 0.0])
    r.update(0, [3.0, 0.0, 2.0], 10.0, v)
    r.update(1, [3.0 - 0.3, 0.886, 2.0], 9.8, v)  # where it was 0.2 s ago
    d, i, j = r.closest(10.0)  # type: ignore[misc]
    assert (i, j) == (0, 1) and d == pytest.approx(0.886)
    r.update(2, [0.0, 0.0, 0.0], 10.0, [float("inf"), 0.0, 0.0])  # non-finite: ignored
    assert set(r.fresh(10.0)) == {0, 1}


def test_gaps_ahead_are_the_closest_the_relative_motion_comes() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        p_i, p_j, v_i, v_j = (rng.normal(size=3) for _ in range(4))
        lookahead = float(rng.uniform(0.05, 1.0))
        s = np.linspace(0.0, lookahead, 20001)[:, None]
        sampled = np.linalg.norm((p_i - p_j) + (v_i - v_j) * s, axis=1).min()
        gaps = formation.gaps_ahead([p_i, p_j], [v_i, v_j], lookahead)
        assert gaps[0, 1] == gaps[1, 0] == pytest.approx(sampled, abs=1e-6)
        assert gaps[0, 1] <= np.linalg.norm(p_i - p_j) + 1e-12
        assert np.isinf(gaps[0, 0])


def test_a_turning_formation_never_closes() -> None:
    # the load turning at 1 rad/s under the three robots of the paper's platform, and
    # flying on at 1.5 m/s: robots at different speeds, no pair closing
    nominal = np.array([c.point(C.alpha_nominal_rad) for c in CIRCLES])
    centre = nominal.mean(axis=0)
    v = np.cross([0.0, 0.0, 1.0], nominal - centre) + np.array([1.5, 0.0, 0.0])
    gaps = formation.gaps_ahead(nominal, v, 0.3)
    apart = np.linalg.norm(nominal[:, None] - nominal[None], axis=2)
    off = ~np.eye(3, dtype=bool)
    np.testing.assert_allclose(gaps[off], apart[off])


def test_gap_ahead_of_a_robot_closing_on_a_still_one() -> None:
    # 1-D: d − v·lookahead; robots moving together or apart keep today's distance
    def gap(p_i: list[float], v_i: list[float], p_j: list[float], v_j: list[float]) -> float:
        return float(formation.gaps_ahead([p_i, p_j], [v_i, v_j], 0.3)[0, 1])

    assert gap([0, 0, 1], [0.6, 0, 0], [1, 0, 1], [0, 0, 0]) == pytest.approx(1.0 - 0.6 * 0.3)
    assert gap([0, 0, 1], [6.0, 0, 0], [1, 0, 1], [0, 0, 0]) == pytest.approx(0.0)  # they meet
    v = [1.5, 0.3, 0.0]
    assert gap([0, 0, 1], v, [0.886, 0, 1], v) == pytest.approx(0.886)
    assert gap([0, 0, 1], [-1, 0, 0], [0.886, 0, 1], [1, 0, 0]) == pytest.approx(0.886)


def test_closest_ahead_names_the_pair_that_closes_not_the_nearest_pair() -> None:
    positions = formation.RobotPositions(3, max_age_s=0.5)
    positions.update(0, [0.0, 0.0, 1.0], 10.0, [0.0, 0.0, 0.0])
    positions.update(1, [0.7, 0.0, 1.0], 10.0, [0.0, 0.0, 0.0])  # nearest, but still
    positions.update(2, [0.0, 1.0, 1.0], 10.0, [0.0, -1.2, 0.0])  # farther, closing fast
    closest = positions.closest_ahead(10.0, 0.3)
    assert closest is not None
    assert (closest.i, closest.j) == (0, 2)
    assert closest.distance_m == pytest.approx(1.0)
    assert closest.ahead_m == pytest.approx(1.0 - 1.2 * 0.3)
    positions.update(2, [0.0, 1.0, 1.0], 10.0, [0.0, 0.0, 0.0])  # equal time: news replaces
    still = positions.closest_ahead(10.0, 0.3)
    assert still is not None and (still.i, still.j, still.ahead_m) == (0, 1, pytest.approx(0.7))


def test_a_stale_status_on_a_turn_is_compared_at_its_own_time() -> None:
    # two robots 0.7 m apart fly one turn together (2.25 m/s² centripetal); robot 0's
    # autopilot is read every tick, robot 1's status is 0.2 s old
    omega, speed = 1.5, 1.5

    def state(t: float, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v = speed * np.array([np.cos(omega * t), np.sin(omega * t), 0.0])
        p = speed / omega * np.array([np.sin(omega * t), 1.0 - np.cos(omega * t), 0.0])
        return p + offset, v

    o0, o1 = np.array([0.0, 0.0, 1.0]), np.array([0.0, -0.7, 1.0])
    positions = formation.RobotPositions(2, max_age_s=0.5)
    for t in np.arange(9.7, 10.2 + 1e-9, 1 / 30):
        positions.update(0, *state(float(t), o0)[:1], float(t), state(float(t), o0)[1])
    positions.update(1, state(10.0, o1)[0], 10.0, state(10.0, o1)[1])
    now = 10.2
    closest = positions.closest_ahead(now, 0.3)
    assert closest is not None
    assert closest.ahead_m == pytest.approx(0.7, abs=0.01)  # they are not closing
    # the same sightings taken as of now (newest velocity of each) would look like closing
    p = [state(now, o0)[0], positions.fresh(now)[1]]
    mixed = formation.gaps_ahead(p, [state(now, o0)[1], state(10.0, o1)[1]], 0.3)
    assert mixed[0, 1] < 0.6
