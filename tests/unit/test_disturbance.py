"""The disturbance estimate (onboard.core.disturbance) and where the MPC applies it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.config import ConfigError, DisturbanceConfig, team_from_dict, team_to_dict
from onboard.core import quaternion as quat
from onboard.core.disturbance import LoadOffset
from onboard.core.mpc import local_mpc
from tests.helpers import hover_reference, hover_state, team

D0 = np.array([0.01, -0.02, -0.015])  # e.g. wind, a heavier load
D_BODY = np.array([0.012, 0.0, -0.004])  # e.g. a cable cut long
LEVEL = np.eye(3)


def yawing(k: int, rate: float = 30.0) -> np.ndarray:
    return quat.to_rotation_matrix(quat.from_euler(0.1 * math.sin(k / rate), 0.0, 0.5 * k / rate))


def true_offset(k: int) -> np.ndarray:
    return D0 + yawing(k) @ D_BODY


def test_the_fit_tells_the_world_and_the_body_parts_of_the_offset_apart() -> None:
    est = LoadOffset(memory_ticks=90, max_offset_m=0.1, gate_m=0.25)
    for k in range(900):
        assert est.update(true_offset(k), yawing(k))
    np.testing.assert_allclose(est.d0, D0, atol=1e-3)
    np.testing.assert_allclose(est.d_body, D_BODY, atol=1e-3)
    np.testing.assert_allclose(est.offset(yawing(7)), true_offset(7), atol=1e-3)


def test_compensating_with_the_estimate_brings_the_load_onto_the_reference() -> None:
    """A plant whose load ends d off from where it is asked to: asking for the
    reference minus the estimate puts it on the reference, without windup."""
    est = LoadOffset(memory_ticks=90, max_offset_m=0.1, gate_m=0.25)
    errors = []
    for k in range(900):
        R = yawing(k)
        p_ref = np.array([1.3, 0.0, 1.0])
        asked = p_ref - est.offset(R)
        measured = asked + true_offset(k)  # the loop's own offset
        errors.append(float(np.linalg.norm(measured - p_ref)))
        est.update(measured - asked, R)
    assert errors[0] > 0.02  # uncompensated: the offset itself
    assert errors[1] > 0.9 * errors[0]  # builds up, no jump to the first sample
    assert max(errors[-300:]) < 1e-3


def test_without_rotation_the_constant_is_still_removed() -> None:
    est = LoadOffset(memory_ticks=30, max_offset_m=0.1, gate_m=0.25)
    for _ in range(300):
        est.update(D0, LEVEL)
    # d0 and d_b cannot be told apart: they share it, and the offset is right
    np.testing.assert_allclose(est.d0, est.d_body, atol=1e-9)
    np.testing.assert_allclose(est.offset(LEVEL), D0, atol=1e-4)


def test_a_fault_sized_or_non_finite_residual_is_not_learned_and_is_counted() -> None:
    est = LoadOffset(memory_ticks=30, max_offset_m=0.1, gate_m=0.25)
    assert not est.update(np.array([0.3, 0.0, 0.0]), LEVEL)
    assert not est.update(np.array([np.nan, 0.0, 0.0]), LEVEL)
    assert not est.update(np.zeros(3), np.full((3, 3), np.inf))
    assert est.rejected == 3 and est.updates == 0
    np.testing.assert_array_equal(est.theta, 0.0)


def test_the_gate_judges_how_far_the_load_is_from_its_reference_not_the_offset() -> None:
    """Once 4 cm are learned, a residual of 7 cm is a load 3 cm off: learned; 12 cm is not."""
    est = LoadOffset(memory_ticks=30, max_offset_m=0.1, gate_m=0.05)
    for _ in range(300):
        assert est.update(np.array([0.04, 0.0, 0.0]), LEVEL)
    assert est.update(np.array([0.07, 0.0, 0.0]), LEVEL)
    assert not est.update(np.array([0.12, 0.0, 0.0]), LEVEL)


def test_the_offset_is_capped_in_norm_and_reset_forgets_it() -> None:
    est = LoadOffset(memory_ticks=10, max_offset_m=0.05, gate_m=0.25)
    for _ in range(200):
        est.update(np.array([0.2, 0.0, 0.0]), LEVEL)
    d = est.offset(np.broadcast_to(LEVEL, (4, 3, 3)))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 0.05)
    est.reset()
    np.testing.assert_array_equal(est.offset(LEVEL), 0.0)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="memory_ticks"):
        LoadOffset(memory_ticks=0.5, max_offset_m=0.1, gate_m=0.25)


def test_the_team_file_switches_it_and_names_a_bad_key() -> None:
    t = team(3)  # on by default
    assert local_mpc(t, 0).offset is not None
    assert local_mpc(team(3, disturbance=DisturbanceConfig(enabled=False)), 0).offset is None
    d = team_to_dict(t)
    d["controller"]["disturbance"]["memory_s"] = -1.0
    with pytest.raises(ConfigError, match=r"controller\.disturbance\.memory_s"):
        team_from_dict(d)


def test_the_mpc_asks_for_the_reference_minus_the_offset_and_learns_only_when_told() -> None:
    t = team(3, disturbance=DisturbanceConfig(enabled=True, memory_s=0.1))
    mpc = local_mpc(t, 0)
    assert mpc.offset is not None
    ref = hover_reference(t, (0.0, 0.0, 1.0))
    block = mpc.layout.params["ref"]

    def asked_z() -> float:
        return float(mpc.p[block].reshape(-1, 16)[0, 2])

    def tick(learn: bool) -> None:
        """The load hangs 3 cm above wherever the OCP was asked for last tick."""
        load, robots = hover_state(t, (0.0, 0.0, asked_z() + 0.03))
        mpc.set_state(load, [robots[0]])
        mpc.set_reference(ref, learn=learn)

    mpc.set_reference(ref, learn=False)  # the first ask: the reference itself
    for _ in range(3):
        tick(learn=False)
    assert asked_z() == pytest.approx(1.0) and mpc.offset.updates == 0
    for _ in range(60):
        tick(learn=True)
    assert mpc.offset.updates == 60
    assert asked_z() == pytest.approx(0.97, abs=2e-3)  # asks 3 cm lower, to end at 1.0
