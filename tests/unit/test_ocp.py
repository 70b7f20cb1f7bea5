"""The OCP (8)/(16) and its Gauss-Newton SQP: optimality and constraints."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.config import Obstacle, Weights
from onboard.core.mpc import centralized_mpc, local_mpc
from tests.helpers import setup, team


@pytest.mark.parametrize("centralized", [False, True])
def test_rti_fixed_point_is_the_converged_solution(centralized: bool) -> None:
    """Iterated Gauss-Newton steps (HPIPM) reach the KKT point IPOPT finds."""
    t = team(3)
    mpc = centralized_mpc(t) if centralized else local_mpc(t, 1)
    robots = tuple(range(3)) if centralized else (1,)
    setup(mpc, t, robots, target=(0.4, -0.2, 1.3), yaw_rad=0.4)
    if not centralized:  # some ADMM data, as in an iteration of (16)
        rng = np.random.default_rng(3)
        W = np.r_[np.full(3, 40.0), np.zeros(3), np.full(3, 20.0)]
        G = rng.normal(scale=5.0, size=(t.controller.horizon_steps, 9)) * (W > 0)
        mpc.set_admm(W, G)
    w_start = mpc.w.copy()
    info = mpc.converge(tol=1e-10)
    assert info.ok, info
    w_ipopt = mpc.w.copy()
    mpc.w = w_start
    for _ in range(150):
        assert mpc.rti().ok
    L = mpc.layout
    np.testing.assert_allclose(mpc.w[L.inputs[0]], w_ipopt[L.inputs[0]], atol=1e-4)
    np.testing.assert_allclose(mpc.w, w_ipopt, atol=1e-3)


def test_geometric_constraint_holds_at_predicted_nodes() -> None:
    t = team(3)
    mpc = centralized_mpc(t)
    setup(mpc, t, (0, 1, 2), target=(0.5, 0.0, 1.2), yaw_rad=0.3)
    assert mpc.converge().ok
    g = mpc.solver.constraint_values(mpc.w, mpc.p)
    eq = mpc.solver.lbg == mpc.solver.ubg
    assert np.max(np.abs(g[eq])) < 1e-8


def test_acceleration_and_velocity_bounds_hold_and_are_active() -> None:
    t = team(3, a_max_mps2=2.0, v_max_mps=0.8)
    mpc = centralized_mpc(t)
    setup(mpc, t, (0, 1, 2), target=(2.0, 0.0, 1.0))
    assert mpc.converge().ok
    L = mpc.layout
    acc = np.concatenate(
        [np.linalg.norm(mpc.inputs()[:, L.robot_u(k) : L.robot_u(k) + 3], axis=1) for k in range(3)]
    )
    vel = np.concatenate(
        [
            np.linalg.norm(mpc.states()[1:, L.robot_x(k) + 3 : L.robot_x(k) + 6], axis=1)
            for k in range(3)
        ]
    )
    assert acc.max() <= 2.0 + 1e-6 and acc.max() > 2.0 - 1e-3
    assert vel.max() <= 0.8 + 1e-6 and vel.max() > 0.8 - 1e-3


def test_alpha_bounds_hold_and_are_active() -> None:
    # Lifting the load 0.4 m while robots prefer not to accelerate pulls α down
    # (with the paper's weak α weight); the plan stops at the tightened bound
    # α_min + alpha_tightening_rad.
    weak = Weights(alpha=0.01, alpha_terminal=0.01)
    t = team(3, alpha_min_rad=1.15, alpha_max_rad=1.45, alpha_nominal_rad=1.3,
             alpha_tightening_rad=0.05, weights=weak)  # fmt: skip
    mpc = centralized_mpc(t)
    setup(mpc, t, (0, 1, 2), target=(0.0, 0.0, 1.4))
    assert mpc.converge().ok
    L = mpc.layout
    alpha = mpc.states()[1:, [L.robot_x(k) + 6 for k in range(3)]]
    assert alpha.min() >= 1.2 - 1e-7 and alpha.max() <= 1.4 + 1e-7
    assert alpha.min() < 1.2 + 1e-4


@pytest.mark.parametrize("centralized", [False, True])
def test_obstacle_distance_holds_and_is_active(centralized: bool) -> None:
    # Robot 0 hangs over +x; the load moves +x by 1 m, straight at the sphere.
    t0 = team(3)
    from tests.helpers import hover_state

    _, meas = hover_state(t0)
    centre = tuple(meas[0].p + np.array([0.6, 0.05, 0.0]))
    obstacle = Obstacle(center_m=centre, radius_m=0.2, safe_distance_m=0.4)
    t = team(3, obstacles=(obstacle,))
    mpc = centralized_mpc(t) if centralized else local_mpc(t, 0)
    setup(mpc, t, (0, 1, 2) if centralized else (0,), target=(1.0, 0.0, 1.0))
    assert mpc.converge().ok
    L = mpc.layout
    p0 = mpc.states()[1:, L.robot_x(0) : L.robot_x(0) + 3]
    dist = np.linalg.norm(p0 - np.array(centre), axis=1)
    assert dist.min() >= 0.4 - 1e-6
    assert dist.min() < 0.4 + 1e-3  # the constraint actually shaped the plan


def test_the_plan_stays_in_the_arena() -> None:
    """The load's reference 2 m away in +x, the arena's wall 0.4 m past the robot that
    leads: every planned robot and load position stays inside, at the wall."""
    import dataclasses

    from onboard.config import ArenaConfig
    from tests.helpers import hover_state

    t0 = team(3)
    _, meas = hover_state(t0)
    wall = float(max(m.p[0] for m in meas)) + 0.4
    t = dataclasses.replace(t0, arena=ArenaConfig(max_m=(wall, 8.0, 4.0)))
    mpc = centralized_mpc(t)
    setup(mpc, t, (0, 1, 2), target=(2.0, 0.0, 1.0))
    assert mpc.converge().ok
    L = mpc.layout
    x = mpc.states()[1:]
    reach = max(float(x[:, L.robot_x(k)].max()) for k in range(3))
    assert reach <= wall + 1e-6 and reach > wall - 1e-3  # inside, and the box shaped it
    assert float(x[:, 0].max()) <= wall + 1e-6


def test_each_rti_step_solves_its_own_qp() -> None:
    """The step evaluated on the solver's fixed arrays is the QP CasADi solves from
    the same data through an ordinary call, step after step, bounds overridden or not
    (a buffer that kept an earlier step's answer, or an earlier step's bounds, fails)."""
    t = team(3)
    mpc = local_mpc(t, 1)
    setup(mpc, t, (1,), target=(0.4, -0.2, 1.3), yaw_rad=0.4)
    s, L = mpc.solver, mpc.layout
    ubw = s.ubw.copy()
    ubw[s.alpha_index(1, 0)] -= 0.2  # as Mpc.set_formation lowers an α
    bad = mpc.p.copy()
    bad[L.params["x0"]] = np.nan  # CasADi refuses the QP's NaN bounds: the steps after
    with pytest.raises(RuntimeError, match="Ill-posed"):  # it must not see its data
        s.rti_step(mpc.w, bad)
    for k, bound in enumerate((None, ubw, None)):
        w, p = mpc.w.copy(), mpc.p.copy()
        p[L.params["x0"]] += 0.01 * k
        w_new, info = s.rti_step(w, p, ubw=bound)
        assert info.ok, info
        w[s._x0_idx] = p[L.params["x0"]]
        hess, grad, g, jac = s._lin(w, p)
        ub = (s.ubw if bound is None else bound) - w
        lb = s.lbw - w
        ub[s._x0_idx] = lb[s._x0_idx] = 0.0
        g = np.asarray(g).ravel()
        sol = s._qp(h=hess, g=grad, a=jac, lba=s.lbg - g, uba=s.ubg - g, lbx=lb, ubx=ub)
        np.testing.assert_allclose(w_new, w + np.asarray(sol["x"]).ravel(), rtol=0, atol=1e-12)
        mpc.w = w_new
