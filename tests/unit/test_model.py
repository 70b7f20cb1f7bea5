"""Model (paper §II-B): circle geometry, constraint (4), Jacobian (6), discretisation."""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from onboard.config import cable_circle, regular_team
from onboard.core import model, symbolic
from onboard.core import quaternion as quat

RNG = np.random.default_rng(7)


def random_pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = rng.normal(size=3)
    q = quat.normalize(np.array([1.0, *(0.2 * rng.normal(size=3))]))
    return p, q


@pytest.mark.parametrize("n", [3, 4, 6, 12])
def test_circle_points_satisfy_both_cable_lengths(n: int) -> None:
    team = regular_team(n)
    for robot, circle in zip(team.robots, model.team_circles(team), strict=True):
        for alpha in np.linspace(-np.pi, np.pi, 13):
            p = circle.point(alpha)
            lengths = [np.linalg.norm(p - np.array(b)) for b in robot.attach_points_m]
            np.testing.assert_allclose(lengths, robot.cable_lengths_m, atol=1e-12)
        # α = π/2 is straight above the centre, α = 0 points away from the load centre
        np.testing.assert_allclose(circle.f, [0, 0, 1], atol=1e-12)
        assert circle.e[:2] @ circle.center[:2] > 0


def test_unequal_cables_give_the_intersection_circle() -> None:
    from onboard.config import RobotConfig

    robot = RobotConfig(((0.5, 0.2, 0.0), (0.1, 0.6, 0.05)), (1.0, 1.3))
    circle = cable_circle(robot)
    for alpha in np.linspace(0, 2 * np.pi, 9):
        p = circle.point(alpha)
        assert abs(np.linalg.norm(p - robot.attach_points_m[0]) - 1.0) < 1e-12
        assert abs(np.linalg.norm(p - robot.attach_points_m[1]) - 1.3) < 1e-12


def test_unreachable_geometry_is_rejected() -> None:
    # RobotConfig refuses such a robot itself; the geometry alone must refuse it too.
    robot = SimpleNamespace(attach_points_m=((0, 0, 0), (3.0, 0, 0)), cable_lengths_m=(1.0, 1.0))
    with pytest.raises(ValueError, match="taut"):
        cable_circle(robot)  # type: ignore[arg-type]


@pytest.mark.parametrize("n", [3, 6])
def test_jacobian_matches_finite_differences(n: int) -> None:
    circles = model.team_circles(regular_team(n))
    for _ in range(5):
        p, q = random_pose(RNG)
        alpha = RNG.uniform(0.8, 2.0, size=n)
        v, w, wa = RNG.normal(size=3), RNG.normal(size=3), RNG.normal(size=n)

        def positions(t: float, p=p, q=q, alpha=alpha, v=v, w=w, wa=wa) -> np.ndarray:
            qt = quat.multiply(q, quat.exp_map(w * t))
            return model.robot_positions(circles, p + v * t, qt, alpha + wa * t).ravel()

        h = 1e-6
        fd = (positions(h) - positions(-h)) / (2 * h)
        J = model.jacobian(circles, q, alpha)
        np.testing.assert_allclose(J @ np.concatenate([v, w, wa]), fd, atol=1e-7)


@pytest.mark.parametrize("n", [3, 4, 6, 12])
def test_jacobian_has_full_column_rank_in_nominal_configurations(n: int) -> None:
    team = regular_team(n)
    circles = model.team_circles(team)
    for alpha0 in (team.controller.alpha_min_rad, team.controller.alpha_nominal_rad, 1.9):
        _, q = random_pose(RNG)
        J = model.jacobian(circles, q, np.full(n, alpha0))
        assert np.linalg.matrix_rank(J, tol=1e-8) == 6 + n


def test_alpha_round_trip_and_twist_recovery() -> None:
    circles = model.team_circles(regular_team(4))
    p, q = random_pose(RNG)
    alpha = RNG.uniform(0.8, 2.0, size=4)
    robots = model.robot_positions(circles, p, q, alpha)
    np.testing.assert_allclose(model.cable_angles(circles, p, q, robots), alpha, atol=1e-12)
    xi = RNG.normal(size=10)
    v_robots = (model.jacobian(circles, q, alpha) @ xi).reshape(4, 3)
    v, w, wa = model.twist_from_robot_velocities(circles, q, alpha, v_robots)
    np.testing.assert_allclose(np.concatenate([v, w, wa]), xi, atol=1e-10)


def test_load_pose_from_robots_inverts_the_constraint() -> None:
    circles = model.team_circles(regular_team(3))
    p, q = random_pose(RNG)
    alpha = np.array([0.9, 1.2, 1.5])
    robots = model.robot_positions(circles, p, q, alpha)
    q_guess = quat.multiply(q, quat.exp_map([0.05, -0.03, 0.08]))
    p_est, q_est, a_est = model.load_pose_from_robots(
        circles, robots, p + 0.05, q_guess, alpha + 0.1
    )
    np.testing.assert_allclose(p_est, p, atol=1e-9)
    assert quat.angle_between(q_est, q) < 1e-9
    np.testing.assert_allclose(a_est, alpha, atol=1e-9)


def test_exact_discretisation() -> None:
    p, v, a, dt = np.ones(3), np.array([0.5, -1, 2]), np.array([1.0, 0, -9.81]), 0.05
    p1, v1 = model.discretize_robot(p, v, a, dt)
    # fine Euler integration converges to the closed form
    pe, ve = p.copy(), v.copy()
    for _ in range(20000):
        pe, ve = pe + ve * dt / 20000 + 0.5 * a * (dt / 20000) ** 2, ve + a * dt / 20000
    np.testing.assert_allclose(p1, pe, atol=1e-12)
    np.testing.assert_allclose(v1, ve, atol=1e-12)
    q = quat.IDENTITY
    for k in range(2000):
        _, q = model.discretize_load(p, q, v, np.array([3.0, -2.0, 5.0]) * np.sin(k), dt)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12


def test_symbolic_twins_match_numeric_and_are_smooth_at_zero_rate() -> None:
    w = ca.SX.sym("w", 3)
    q = ca.SX.sym("q", 4)
    f_exp = ca.Function("e", [w], [symbolic.quat_exp(w), ca.jacobian(symbolic.quat_exp(w), w)])
    for phi in (np.zeros(3), np.array([1e-7, 0, 0]), np.array([0.3, -1.2, 2.0])):
        val, jac = f_exp(phi)
        np.testing.assert_allclose(np.asarray(val).ravel(), quat.exp_map(phi), atol=1e-14)
        assert np.all(np.isfinite(np.asarray(jac)))
    f_rot = ca.Function("r", [q], [symbolic.rotation_matrix(q)])
    _, qn = random_pose(RNG)
    np.testing.assert_allclose(np.asarray(f_rot(qn)), quat.to_rotation_matrix(qn), atol=1e-14)
    q2 = quat.normalize(RNG.normal(size=4))
    f_mul = ca.Function("m", [q], [symbolic.quat_multiply(q, ca.DM(q2))])
    np.testing.assert_allclose(np.asarray(f_mul(qn)).ravel(), quat.multiply(qn, q2), atol=1e-14)
