"""Cable-force feed-forward: the load's Newton–Euler wrench split over the cables."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.mpc import LoadMeasurement, RobotMeasurement, centralized_mpc, local_mpc
from onboard.core.reference import TrajectorySpec, make_trajectory, sample_horizon
from tests.helpers import hover_reference, hover_state, team

LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
ZERO = np.zeros(3)


def nominal_in_load(t):  # type: ignore[no-untyped-def]
    alpha = t.controller.alpha_nominal_rad
    return np.array([c.point(alpha) for c in model.team_circles(t)])


@pytest.mark.parametrize("n", [3, 4, 6])
def test_cable_forces_balance_the_load_wrench(n: int) -> None:
    t = team(n)
    q = quat.from_euler(0.1, -0.05, 0.7)
    a, w, dw = np.array([0.8, -0.3, 0.4]), np.array([0.1, 0.2, -0.3]), np.array([0.5, 0, 1.0])
    wrench = model.load_wrench(t, q, a, w, dw)
    forces = model.cable_forces(t, q, nominal_in_load(t), wrench)
    # Newton: the cables' total force accelerates the load against gravity (world frame)
    g = np.array([0.0, 0.0, -model.GRAVITY_MPS2])
    np.testing.assert_allclose(forces.sum(axis=0), t.load.mass_kg * (a - g), atol=1e-9)


def test_hanging_symmetric_load_is_shared_equally() -> None:
    t = team(3)
    wrench = model.load_wrench(t, LEVEL, ZERO, ZERO, ZERO)
    forces = model.cable_forces(t, LEVEL, nominal_in_load(t), wrench)
    np.testing.assert_allclose(forces[:, 2], t.load.mass_kg * model.GRAVITY_MPS2 / 3, rtol=1e-9)
    # horizontal pulls cancel, and each points inward-up along the robot's cables
    np.testing.assert_allclose(forces[:, :2].sum(axis=0), 0.0, atol=1e-12)


def _mpc_with_reference(t, centralized: bool, spec: TrajectorySpec, t0: float):  # type: ignore[no-untyped-def]
    mpc = centralized_mpc(t) if centralized else local_mpc(t, 0)
    load, robots = hover_state(t)
    mpc.set_state(load, robots if centralized else robots[:1])
    c = t.controller
    mpc.set_reference(sample_horizon(make_trajectory(spec), t0, c.dt_s, c.horizon_steps + 1))
    return mpc


@pytest.mark.parametrize("centralized", [False, True])
def test_feedforward_vanishes_in_nominal_hover(centralized: bool) -> None:
    t = team(3)
    mpc = centralized_mpc(t) if centralized else local_mpc(t, 0)
    load, robots = hover_state(t)
    mpc.set_state(load, robots if centralized else robots[:1])
    mpc.set_reference(hover_reference(t, (0.0, 0.0, 1.0)))
    np.testing.assert_allclose(mpc.cable_feedforward(0, 0.0), 0.0, atol=1e-12)
    _, _, a = mpc.robot_setpoint(0, 0.0)
    np.testing.assert_allclose(
        a, mpc.inputs()[0, mpc.layout.robot_u(0) : mpc.layout.robot_u(0) + 3]
    )


def test_feedforward_carries_the_loads_inertial_force() -> None:
    # Mid-circle the reference accelerates the level load centripetally: the robots
    # together must pull m_L·a more than in hover (the integrators hold the rest).
    t = team(3)
    spec = TrajectorySpec("circle", {"center_m": [0.0, 0.0, 1.0]})
    mpc = _mpc_with_reference(t, True, spec, 8.0)
    ff = mpc.cable_feedforward(0, 0.0)
    a_ref = make_trajectory(spec).sample(8.0).a
    masses = np.array([r.mass_kg for r in t.robots])
    np.testing.assert_allclose(
        (ff * masses[:, None]).sum(axis=0), t.load.mass_kg * a_ref, atol=1e-9
    )
    # and the setpoint adds it to the plan's acceleration only when configured
    k = mpc.layout.robot_u(1)
    _, _, a_sp = mpc.robot_setpoint(1, 0.0)
    np.testing.assert_allclose(a_sp, mpc.inputs()[0, k : k + 3] + ff[1], atol=1e-12)
    off = _mpc_with_reference(team(3, cable_feedforward=False), True, spec, 8.0)
    _, _, a_off = off.robot_setpoint(1, 0.0)
    np.testing.assert_allclose(a_off, off.inputs()[0, k : k + 3])


def test_feedforward_is_capped_at_the_load_weight() -> None:
    # A reference demanding 50 g sideways: the statics would ask each robot for far
    # more than the load weighs; the setpoint never carries more than m_L g / m_i.
    t = team(3)
    spec = TrajectorySpec("circle", {"center_m": [0.0, 0.0, 1.0], "speed_mps": 25.0,
                                     "radius_m": 1.3})  # fmt: skip
    mpc = _mpc_with_reference(t, True, spec, 8.0)
    ff = mpc.cable_feedforward(0, 0.0)
    limit = t.load.mass_kg * model.GRAVITY_MPS2 / t.robots[0].mass_kg
    assert np.all(np.linalg.norm(ff, axis=1) <= limit + 1e-12)
    assert np.max(np.linalg.norm(ff, axis=1)) == pytest.approx(limit)


def test_a_local_problem_splits_the_wrench_over_the_formation_the_team_flies() -> None:
    # The load tilted by the rotation's roll and pitch, the robots' cables off α^d:
    # robot 0's local problem, told the others' current angles, asks its robot for
    # the same feed-forward as the centralized plan of the same team state does
    # (which holds every cable's angle); at α^d for the others it does not.
    t = team(3)
    c = t.controller
    spec = TrajectorySpec("yaw_rotation", {"position_m": [0.0, 0.0, 1.0]})
    q = quat.from_euler(0.15, -0.1, 0.4)
    alphas = np.array([1.15, 1.40, 1.25])
    p_load = np.array([0.0, 0.0, 1.0])
    positions = model.robot_positions(model.team_circles(t), p_load, q, alphas)
    load = LoadMeasurement(p_load, q)
    robots = [RobotMeasurement(positions[i], ZERO, float(alphas[i])) for i in range(3)]
    ref = sample_horizon(make_trajectory(spec), 6.0, c.dt_s, c.horizon_steps + 1)
    central = centralized_mpc(t)
    central.set_state(load, robots)
    central.set_reference(ref)
    local = local_mpc(t, 0)
    local.set_state(load, robots[:1])
    local.set_reference(ref)
    blind = local.cable_feedforward(0, 0.0)[0]
    local.set_formation({1: alphas[1], 2: alphas[2]})
    want = central.cable_feedforward(0, 0.0)[0]
    np.testing.assert_allclose(local.cable_feedforward(0, 0.0)[0], want, atol=1e-9)
    assert np.linalg.norm(blind - want) > 0.05  # m/s²: what α^d for the others got wrong
