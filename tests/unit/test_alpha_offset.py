"""The α offset (onboard.core.mpc): a robot's real cable angle sitting off its plan's
moves that robot's α bounds of (5), so that the real angle keeps them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.core.mpc import ALPHA_OFFSET_MAX_RAD, Mpc, RobotMeasurement, local_mpc
from tests.helpers import hover_reference, hover_state, team

pytestmark = pytest.mark.unit


def _tick(mpc: Mpc, below_rad: float, ticks: int) -> None:
    """``ticks`` ticks at rest, robot 0 measured where its plan is but with a cable
    angle ``below_rad`` under the plan's (as a cable cut short makes it)."""
    load, _ = hover_state(mpc.team)
    ix = mpc.layout.robot_x(0)
    for _ in range(ticks):
        planned = mpc.states()[0, ix : ix + 7]
        real = RobotMeasurement(planned[0:3].copy(), np.zeros(3), float(planned[6]) - below_rad)
        mpc.set_state(load, [real])


def _alpha_bounds(mpc: Mpc) -> tuple[np.ndarray, np.ndarray]:
    lbw, ubw = mpc._bounds()
    lbw = mpc.solver.lbw if lbw is None else lbw
    ubw = mpc.solver.ubw if ubw is None else ubw
    i = [mpc.solver.alpha_index(h, 0) for h in range(1, mpc.layout.horizon + 1)]
    return lbw[i], ubw[i]


def _without_offset(mpc: Mpc) -> tuple[np.ndarray, np.ndarray]:
    """The α bounds the same state would get without an offset (the separation cap's)."""
    kept = mpc.alpha_offset.copy()
    mpc.alpha_offset[:] = 0.0
    mpc._bounds_cache = None
    out = _alpha_bounds(mpc)
    mpc.alpha_offset[:] = kept
    mpc._bounds_cache = None
    return out


def test_a_lasting_offset_is_learned_over_about_a_second_and_raises_the_floor() -> None:
    t = team(3)
    mpc = local_mpc(t, 0)
    load, robots = hover_state(t)
    mpc.set_state(load, robots[:1])  # first state: the measurement, no offset yet
    assert mpc.alpha_offset[0] == 0.0
    _tick(mpc, 0.04, 3)
    assert 0.0 < mpc.alpha_offset[0] < 0.01  # a few ticks: it builds up, no jump
    _tick(mpc, 0.04, 150)
    assert mpc.alpha_offset[0] == pytest.approx(0.04, rel=0.01)
    lo, hi = _alpha_bounds(mpc)
    lo0, hi0 = _without_offset(mpc)
    c = t.controller
    np.testing.assert_allclose(lo0, c.alpha_min_rad + c.alpha_tightening_rad)
    np.testing.assert_allclose(lo, lo0 + mpc.alpha_offset[0])
    np.testing.assert_allclose(hi, hi0)


def test_a_real_angle_above_the_plans_lowers_the_ceiling_and_the_offset_is_capped() -> None:
    t = team(3)
    mpc = local_mpc(t, 0)
    load, robots = hover_state(t)
    mpc.set_state(load, robots[:1])
    _tick(mpc, -1.0, 300)  # absurd: a wrong pose, not a cable
    assert mpc.alpha_offset[0] == -ALPHA_OFFSET_MAX_RAD
    lo, hi = _alpha_bounds(mpc)
    lo0, hi0 = _without_offset(mpc)
    c = t.controller
    np.testing.assert_allclose(lo, lo0)
    top = c.alpha_max_rad - c.alpha_tightening_rad - ALPHA_OFFSET_MAX_RAD
    np.testing.assert_allclose(hi, np.minimum(hi0, top))
    assert np.any(hi < hi0)


def test_a_non_finite_angle_is_skipped_and_a_plan_restarted_from_reality_forgets() -> None:
    t = team(3)
    mpc = local_mpc(t, 0)
    load, robots = hover_state(t)
    mpc.set_state(load, robots[:1])
    _tick(mpc, 0.05, 60)
    learned = float(mpc.alpha_offset[0])
    _tick(mpc, math.nan, 5)
    assert mpc.alpha_offset[0] == learned
    # the robot measured beyond robot_state_tolerance_m: its plan restarts from the
    # measurement, whose angle is then the plan's
    far = robots[0].p + np.array([0.5, 0.0, 0.0])
    mpc.set_state(load, [RobotMeasurement(far, np.zeros(3), robots[0].alpha)])
    assert mpc.alpha_offset[0] == 0.0
    assert mpc._bounds()[0] is None


def test_the_plan_keeps_the_raised_floor_where_it_binds() -> None:
    # α^d only 0.05 above the tightened floor: an offset of 0.1 puts the floor 0.05
    # above α^d, and the plan, hovering, lifts its cable angle to it
    t = team(3, alpha_min_rad=5 * math.pi / 12 - 0.12)
    c = t.controller
    mpc = local_mpc(t, 0)
    load, robots = hover_state(t)
    mpc.set_state(load, robots[:1])
    mpc.set_reference(hover_reference(t, (0.0, 0.0, 1.0)))
    mpc.alpha_offset[0] = 0.1
    for _ in range(10):
        mpc._bounds_cache = None
        assert mpc.rti().ok
    floor = c.alpha_min_rad + c.alpha_tightening_rad + 0.1
    assert floor > c.alpha_nominal_rad
    alphas = mpc.states()[1:, mpc.layout.robot_x(0) + 6]
    assert np.all(alphas >= floor - 1e-6), alphas.min()
