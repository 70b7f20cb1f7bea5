"""HOLD's braking stop (onboard.core.brake): kinematics, edge cases, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.core.brake import Brake


def test_stops_along_its_velocity_at_the_deceleration() -> None:
    b = Brake.start([1.0, 2.0, 3.0], [1.5, 0.0, 0.0], 1.5)
    assert b.stop_time_s == pytest.approx(1.0)
    np.testing.assert_allclose(b.stop_point_m, [1.75, 2.0, 3.0])
    p, v, a = b.sample(0.0)
    np.testing.assert_allclose(p, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(v, [1.5, 0.0, 0.0])
    np.testing.assert_allclose(a, [-1.5, 0.0, 0.0])
    p, v, a = b.sample(0.5)
    np.testing.assert_allclose(p, [1.0 + 0.75 - 0.1875, 2.0, 3.0])
    np.testing.assert_allclose(v, [0.75, 0.0, 0.0])
    for t in (1.0, 1.2, 100.0):
        p, v, a = b.sample(t)
        np.testing.assert_allclose(p, b.stop_point_m)
        assert not v.any() and not a.any()


def test_setpoints_are_consistent_integrals_in_3d() -> None:
    v0 = np.array([0.6, -0.8, 0.3])
    b = Brake.start(np.zeros(3), v0, 2.0)
    dt = 1e-4
    ts = np.arange(0.0, b.stop_time_s + 0.2, dt)
    ps = np.array([b.sample(t)[0] for t in ts])
    vs = np.array([b.sample(t)[1] for t in ts])
    np.testing.assert_allclose(np.diff(ps, axis=0) / dt, 0.5 * (vs[1:] + vs[:-1]), atol=1e-3)
    speeds = np.linalg.norm(vs, axis=1)
    assert np.all(np.diff(speeds) <= 1e-12)  # never speeds up
    np.testing.assert_allclose(np.cross(vs[:100], v0), 0.0, atol=1e-12)  # straight line
    assert np.linalg.norm(b.stop_point_m) == pytest.approx(np.linalg.norm(v0) ** 2 / (2 * 2.0))


def test_at_rest_or_without_velocity_it_holds_the_start() -> None:
    for v in ([0.0, 0.0, 0.0], [1e-5, 0.0, 0.0], [math.nan, 0.0, 0.0]):
        b = Brake.start([1.0, 1.0, 1.0], v, 1.0)
        assert b.stop_time_s == 0.0
        for t in (-1.0, 0.0, 3.0):
            p, vv, a = b.sample(t)
            np.testing.assert_allclose(p, [1.0, 1.0, 1.0])
            assert not vv.any() and not a.any()


def test_before_the_start_it_is_at_the_start() -> None:
    b = Brake.start([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 1.0)
    p, v, _ = b.sample(-0.5)
    np.testing.assert_allclose(p, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(v, [1.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("p0", "decel", "message"),
    [
        ([math.inf, 0.0, 0.0], 1.0, "p0: must be finite"),
        ([0.0, 0.0, 0.0], 0.0, "decel_mps2: must be > 0"),
        ([0.0, 0.0, 0.0], math.nan, "decel_mps2: must be > 0"),
    ],
)
def test_bad_input_is_refused_with_the_name(p0: list[float], decel: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Brake.start(p0, [1.0, 0.0, 0.0], decel)
