"""Tests of onboard.core.reference: analytic derivatives, geometry, specs (paper §IV)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from onboard.core import quaternion as quat
from onboard.core.reference import (
    ReferenceSample,
    Trajectory,
    TrajectorySpec,
    make_trajectory,
    sample_horizon,
)

H = 1e-5  # central-difference step [s]

SPECS: dict[str, TrajectorySpec] = {
    "hover": TrajectorySpec("hover", {"position_m": [0.5, -1.0, 1.2], "yaw_rad": 0.7}),
    "line": TrajectorySpec("line", {}),
    "spiral": TrajectorySpec("spiral", {}),
    "circle": TrajectorySpec("circle", {}),
    "yaw_rotation": TrajectorySpec("yaw_rotation", {}),
    "spiral_custom": TrajectorySpec(
        "spiral", {"climb_mps": -0.3, "radius_m": 0.7, "ramp_s": 1.5, "duration_s": 6.0}
    ),
    "yaw_rotation_custom": TrajectorySpec(
        "yaw_rotation",
        {"yaw_rad": 2.5, "pitch_amplitude_rad": 0.6, "roll_period_s": 3.0, "duration_s": 9.0},
    ),
}


def _times(traj: Trajectory) -> np.ndarray:
    """Dense times plus every ramp/end boundary (and points just around them)."""
    p = traj.spec.params
    end = traj.duration_s if math.isfinite(traj.duration_s) else 30.0
    knots = [0.0, end]
    if "ramp_s" in p:
        ramp = float(p["ramp_s"])  # type: ignore[arg-type]
        knots += [ramp, 0.5 * ramp, end - ramp]
    if not math.isfinite(traj.duration_s):
        knots.remove(end)
    extra = [k + d for k in knots for d in (-1e-3, 0.0, 1e-3)]
    return np.concatenate([np.linspace(-1.0, end + 1.0, 157), extra])


def _fd(traj: Trajectory, t: np.ndarray) -> tuple[ReferenceSample, ReferenceSample]:
    return traj.sample(t + H), traj.sample(t - H)


@pytest.mark.parametrize("name", SPECS)
def test_analytic_derivatives_match_finite_differences(name: str) -> None:
    traj = make_trajectory(SPECS[name])
    t = _times(traj)
    s = traj.sample(t)
    hi, lo = _fd(traj, t)
    np.testing.assert_allclose(s.v, (hi.p - lo.p) / (2 * H), atol=2e-6)
    np.testing.assert_allclose(s.a, (hi.v - lo.v) / (2 * H), atol=2e-6)
    q_dot = (hi.q - lo.q) / (2 * H)
    omega_fd = np.array(
        [quat.body_rate_from_derivative(q, qd) for q, qd in zip(s.q, q_dot, strict=True)]
    )
    np.testing.assert_allclose(s.omega, omega_fd, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(s.q, axis=1), 1.0, atol=1e-12)
    assert s.p.shape == s.v.shape == s.omega.shape == s.a.shape == (t.size, 3)
    assert s.q.shape == (t.size, 4)


@pytest.mark.parametrize("name", SPECS)
def test_holds_start_and_final_state(name: str) -> None:
    traj = make_trajectory(SPECS[name])
    before = traj.sample([-5.0, -0.1, 0.0])
    for f in ("p", "q", "v", "omega", "a"):
        x = getattr(before, f)
        np.testing.assert_allclose(x, np.broadcast_to(x[-1], x.shape), atol=1e-15)
    np.testing.assert_allclose(before.v, 0.0, atol=1e-15)
    np.testing.assert_allclose(before.omega, 0.0, atol=1e-15)
    if math.isfinite(traj.duration_s):
        after = traj.sample(traj.duration_s + np.array([0.0, 0.1, 50.0]))
        for f in ("p", "q"):
            x = getattr(after, f)
            np.testing.assert_allclose(x, np.broadcast_to(x[0], x.shape), atol=1e-12)
        for f in ("v", "omega", "a"):
            np.testing.assert_allclose(getattr(after, f), 0.0, atol=1e-12)


@pytest.mark.parametrize("name", SPECS)
def test_spec_round_trip_gives_identical_samples(name: str) -> None:
    traj = make_trajectory(SPECS[name])
    wire = traj.spec.to_json()
    back = TrajectorySpec.from_json(wire)
    assert back == traj.spec
    assert TrajectorySpec.from_dict(json.loads(json.dumps(traj.spec.to_dict()))) == traj.spec
    assert make_trajectory(back).spec == traj.spec  # the filled spec is a fixed point
    t = _times(traj)
    a, b = traj.sample(t), make_trajectory(back).sample(t)
    for f in ("p", "q", "v", "omega", "a"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


def test_defaults_are_filled_and_match_paper() -> None:
    circle = make_trajectory(TrajectorySpec("circle", {})).spec.params
    assert circle["center_m"] == [0.0, 0.0, 0.6] and circle["radius_m"] == 1.3
    assert circle["speed_mps"] == 1.08 and circle["ramp_s"] == 2.0
    line = make_trajectory(TrajectorySpec("line", {})).spec.params
    assert line["start_m"] == [0.0, 0.0, 0.675] and line["end_m"] == [0.0, 5.0, 1.0]
    assert make_trajectory(TrajectorySpec("spiral", {})).spec.params["speed_mps"] == 1.5


def test_circle_geometry_and_speed() -> None:
    traj = make_trajectory(TrajectorySpec("circle", {}))
    assert traj.duration_s == 20.0
    s0 = traj.sample(0.0)
    np.testing.assert_allclose(s0.p, [1.3, 0.0, 0.6], atol=1e-15)
    np.testing.assert_allclose(s0.q, [1.0, 0.0, 0.0, 0.0], atol=1e-15)
    t = np.linspace(0.0, 25.0, 4001)
    s = traj.sample(t)
    np.testing.assert_allclose(np.linalg.norm(s.p[:, :2], axis=1), 1.3, atol=1e-12)
    np.testing.assert_allclose(s.p[:, 2], 0.6, atol=1e-15)
    np.testing.assert_allclose(s.q, np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1)), atol=1e-15)
    speed = np.linalg.norm(s.v, axis=1)
    full = (t >= 2.0) & (t <= 18.0)
    assert np.all(speed <= 1.08 + 1e-9)
    np.testing.assert_allclose(speed[full], 1.08, atol=1e-12)
    # centripetal acceleration v²/r once at full speed
    np.testing.assert_allclose(np.linalg.norm(s.a[full], axis=1), 1.08**2 / 1.3, atol=1e-9)
    assert np.all(np.diff(speed[t <= 2.0]) >= -1e-12)  # monotone ramp-up
    np.testing.assert_allclose(speed[t >= 20.0], 0.0, atol=1e-12)  # ends at rest


@pytest.mark.parametrize("name", ["spiral", "spiral_custom"])
def test_spiral_speed_bounded_and_reached(name: str) -> None:
    traj = make_trajectory(SPECS[name])
    p = traj.spec.params
    vmax = float(p["speed_mps"])  # type: ignore[arg-type]
    t = np.linspace(-1.0, traj.duration_s + 1.0, 20001)
    s = traj.sample(t)
    speed = np.linalg.norm(s.v, axis=1)
    assert speed.max() <= vmax + 1e-9
    assert speed.max() >= vmax - 1e-9
    c = np.array(p["center_m"])
    np.testing.assert_allclose(np.linalg.norm(s.p[:, :2] - c[:2], axis=1), p["radius_m"])
    np.testing.assert_allclose(s.p[0], c + np.array([p["radius_m"], 0.0, 0.0]), atol=1e-12)
    climb = np.diff(s.p[:, 2])
    assert np.all(climb * np.sign(p["climb_mps"]) >= -1e-15)  # monotone in z


def test_line_endpoints_and_peak_speed() -> None:
    traj = make_trajectory(TrajectorySpec("line", {}))
    s = traj.sample([0.0, traj.duration_s])
    np.testing.assert_allclose(s.p, [[0.0, 0.0, 0.675], [0.0, 5.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(s.v, 0.0, atol=1e-15)
    np.testing.assert_allclose(s.a, 0.0, atol=1e-15)
    peak = np.linalg.norm(traj.sample(traj.duration_s / 2).v)
    assert 0.8 < peak < 1.1  # ≈ 1.875·L/T
    t = np.linspace(0.0, traj.duration_s, 501)
    d = traj.sample(t).p - [0.0, 0.0, 0.675]
    direction = np.array([0.0, 5.0, 0.325]) / np.linalg.norm([0.0, 5.0, 0.325])
    np.testing.assert_allclose(np.cross(d, direction), 0.0, atol=1e-12)  # straight


def test_yaw_rotation_is_large_yaw_small_roll_pitch() -> None:
    traj = make_trajectory(TrajectorySpec("yaw_rotation", {}))
    t = np.linspace(0.0, traj.duration_s, 2401)
    s = traj.sample(t)
    rpy = np.array([quat.to_euler(q) for q in s.q])
    assert np.abs(rpy[:, 2]).max() > math.radians(80)
    assert np.abs(rpy[:, :2]).max() < math.radians(10) + 1e-9
    assert np.abs(rpy[:, :2]).max() > math.radians(8)
    np.testing.assert_allclose(s.p, np.tile([0.0, 0.0, 0.675], (t.size, 1)))


def test_scalar_time_and_horizon() -> None:
    traj = make_trajectory(TrajectorySpec("circle", {}))
    one = traj.sample(3.21)
    assert one.p.shape == (3,) and one.q.shape == (4,)
    hor = sample_horizon(traj, 1.0, 0.1, 20)
    assert hor.p.shape == (20, 3) and hor.q.shape == (20, 4)
    np.testing.assert_array_equal(hor.p[5], traj.sample(1.0 + 5 * 0.1).p)
    assert sample_horizon(traj, 0.0, 0.1, 0).p.shape == (0, 3)
    with pytest.raises(ValueError, match="t"):
        traj.sample([[0.0, 1.0]])
    with pytest.raises(ValueError, match="t"):
        traj.sample(float("nan"))


@pytest.mark.parametrize(
    ("kind", "params", "key"),
    [
        ("circle", {"radius": 1.0}, "radius"),
        ("hover", {}, "position_m"),
        ("hover", {"position_m": [0.0, 0.0]}, "position_m"),
        ("hover", {"position_m": 1.0}, "position_m"),
        ("line", {"duration_s": float("nan")}, "duration_s"),
        ("line", {"end_m": [0.0, float("inf"), 1.0]}, "end_m"),
        ("line", {"duration_s": [1.0, 2.0, 3.0]}, "duration_s"),
        ("line", {"duration_s": 0.0}, "duration_s"),
        ("circle", {"radius_m": -1.3}, "radius_m"),
        ("circle", {"speed_mps": 0.0}, "speed_mps"),
        ("circle", {"ramp_s": 0.0}, "ramp_s"),
        ("circle", {"climb_mps": 0.1}, "climb_mps"),
        ("spiral", {"climb_mps": 2.0}, "climb_mps"),
        ("spiral", {"duration_s": 3.0}, "duration_s"),
        ("yaw_rotation", {"pitch_amplitude_rad": 1.6}, "pitch_amplitude_rad"),
        ("yaw_rotation", {"yaw_period_s": -1.0}, "yaw_period_s"),
        ("wobble", {}, "kind"),
    ],
)
def test_bad_specs_raise_naming_the_key(kind: str, params: dict[str, object], key: str) -> None:
    with pytest.raises(ValueError, match=key):
        make_trajectory(TrajectorySpec(kind, params))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("params", "key"),
    [({"radius_m": True}, "radius_m"), ({"radius_m": "1.3"}, "radius_m"), ({"c": [1, "x"]}, "c")],
)
def test_bad_param_types_raise_naming_the_key(params: dict[str, object], key: str) -> None:
    with pytest.raises(ValueError, match=key):
        TrajectorySpec("circle", params)  # type: ignore[arg-type]


def test_bad_wire_input() -> None:
    with pytest.raises(ValueError):
        TrajectorySpec.from_json("{not json")
    with pytest.raises(ValueError, match="kind"):
        TrajectorySpec.from_json('{"params": {}}')
    with pytest.raises(ValueError, match="extra"):
        TrajectorySpec.from_json('{"kind": "circle", "params": {}, "extra": 1}')
    with pytest.raises(ValueError, match="params"):
        TrajectorySpec.from_json('{"kind": "circle", "params": [1]}')
    with pytest.raises(ValueError):
        TrajectorySpec("circle", {"radius_m": float("nan")}).to_json()


def test_spec_is_a_copy_and_normalised() -> None:
    raw: dict[str, object] = {"center_m": np.array([0, 1, 2]), "radius_m": np.float32(2.0)}
    spec = TrajectorySpec("circle", raw)  # type: ignore[arg-type]
    raw["radius_m"] = 5.0
    assert spec.params == {"center_m": [0.0, 1.0, 2.0], "radius_m": 2.0}
    assert hash(spec) == hash(TrajectorySpec.from_json(spec.to_json()))
