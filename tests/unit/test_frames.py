"""ENU/FLU ↔ NED/FRD at the autopilot boundary (sitl.px4.frames), property style.

Each property is checked on a few hundred random samples from a seeded
generator, plus the hand-checked cases that pin the conventions down.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.core import frames
from onboard.core import quaternion as quat
from sitl.plants.vehicle import VehicleState
from sitl.px4 import frames as sim_frames

N = 300


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240613)


def random_quaternions(rng: np.random.Generator, n: int = N) -> np.ndarray:
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def same_rotation(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    return abs(abs(float(np.dot(a, b))) - 1.0) < tol


def test_vector_conventions() -> None:
    assert np.allclose(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert np.allclose(frames.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    assert np.allclose(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


def test_vector_round_trips(rng: np.random.Generator) -> None:
    for v in rng.uniform(-100, 100, (N, 3)):
        assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v, rtol=0, atol=0)
        assert np.allclose(frames.enu_to_ned(frames.ned_to_enu(v)), v, rtol=0, atol=0)
        assert np.allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v, rtol=0, atol=0)


@pytest.mark.parametrize(
    "yaw_enu_deg, yaw_ned_deg",
    [(0.0, 90.0), (90.0, 0.0), (180.0, -90.0), (-90.0, 180.0), (45.0, 45.0)],
)
def test_yaw_conventions(yaw_enu_deg: float, yaw_ned_deg: float) -> None:
    """East is 0 in ENU and 90° in NED; north is 90° in ENU and 0 in NED."""
    got = math.degrees(frames.yaw_enu_to_ned(math.radians(yaw_enu_deg)))
    assert math.remainder(got - yaw_ned_deg, 360.0) == pytest.approx(0.0, abs=1e-9)


def test_yaw_round_trips_and_wraps(rng: np.random.Generator) -> None:
    for yaw in rng.uniform(-10.0, 10.0, N):
        ned = frames.yaw_enu_to_ned(yaw)
        assert -math.pi < ned <= math.pi
        back = frames.yaw_ned_to_enu(ned)
        assert math.remainder(back - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert frames.yaw_rate_ned_to_enu(0.3) == -0.3


def test_quaternion_round_trips(rng: np.random.Generator) -> None:
    for q in random_quaternions(rng):
        ned = frames.quat_enu_flu_to_ned_frd(q)
        assert np.linalg.norm(ned) == pytest.approx(1.0) and ned[0] >= 0
        assert same_rotation(frames.quat_ned_frd_to_enu_flu(ned), q)
        assert same_rotation(frames.quat_enu_flu_to_ned_frd(frames.quat_ned_frd_to_enu_flu(q)), q)


def test_quaternion_conversion_is_the_frame_change(rng: np.random.Generator) -> None:
    """R_ned_frd · v_frd == enu_to_ned(R_enu_flu · v_flu) for v_frd = flu_to_frd(v_flu)."""
    for q, v in zip(random_quaternions(rng), rng.standard_normal((N, 3)), strict=True):
        world_enu = quat.to_rotation_matrix(q) @ v
        ned = frames.quat_enu_flu_to_ned_frd(q)
        world_ned = quat.to_rotation_matrix(ned) @ frames.flu_to_frd(v)
        assert np.allclose(world_ned, frames.enu_to_ned(world_enu), atol=1e-12)


def test_level_attitude_yaw_matches_the_yaw_conversion(rng: np.random.Generator) -> None:
    for yaw in rng.uniform(-math.pi, math.pi, N):
        q_enu = quat.from_euler(0.0, 0.0, yaw)
        roll, pitch, yaw_ned = frames.euler_from_quat(frames.quat_enu_flu_to_ned_frd(q_enu))
        assert roll == pytest.approx(0.0, abs=1e-9) and pitch == pytest.approx(0.0, abs=1e-9)
        assert math.remainder(yaw_ned - frames.yaw_enu_to_ned(yaw), 2 * math.pi) == (
            pytest.approx(0.0, abs=1e-9)
        )


def test_identity_attitude_faces_east_upright() -> None:
    ned = frames.quat_enu_flu_to_ned_frd([1.0, 0.0, 0.0, 0.0])
    roll, pitch, yaw = frames.euler_from_quat(ned)
    assert (roll, pitch) == (pytest.approx(0.0, abs=1e-12), pytest.approx(0.0, abs=1e-12))
    assert yaw == pytest.approx(math.pi / 2)


def test_roll_keeps_its_sign_pitch_flips() -> None:
    """Roll keeps its sign (shared forward axis; positive = right wing down in both).
    Pitch flips sign: FLU y points left, so a positive FLU pitch is nose *down*,
    while a positive FRD pitch (y right) is nose *up*."""
    q = quat.from_euler(0.2, 0.0, 0.0)  # FLU roll: left wing up = right wing down
    roll, _, _ = frames.euler_from_quat(frames.quat_enu_flu_to_ned_frd(q))
    assert roll == pytest.approx(0.2)
    q = quat.from_euler(0.0, 0.2, 0.0)  # FLU pitch about +y_left: nose down
    _, pitch, _ = frames.euler_from_quat(frames.quat_enu_flu_to_ned_frd(q))
    assert pitch == pytest.approx(-0.2)  # FRD: nose-up is positive


def test_state_to_ned_and_body_velocity(rng: np.random.Generator) -> None:
    for q, p, v, w in zip(
        random_quaternions(rng, 50),
        rng.standard_normal((50, 3)),
        rng.standard_normal((50, 3)),
        rng.standard_normal((50, 3)),
        strict=True,
    ):
        s = sim_frames.state_to_ned(VehicleState(0.0, p, v, q, w, False))
        assert np.allclose(s.position_ned_m, frames.enu_to_ned(p))
        assert np.allclose(s.velocity_ned_mps, frames.enu_to_ned(v))
        assert np.allclose(s.rates_frd_radps, frames.flu_to_frd(w))
        body = frames.ned_to_body_frd(s.velocity_ned_mps, s.attitude_ned_frd)
        assert np.allclose(body, frames.flu_to_frd(quat.to_rotation_matrix(q).T @ v))


def test_body_ned_velocity_rotates_by_heading() -> None:
    assert np.allclose(frames.body_velocity_frd_to_ned([1.0, 0.0, 0.5], 0.0), [1.0, 0.0, 0.5])
    assert np.allclose(
        frames.body_velocity_frd_to_ned([1.0, 0.0, 0.0], math.pi / 2), [0.0, 1.0, 0.0]
    )
    assert np.allclose(
        frames.body_velocity_frd_to_ned([0.0, 1.0, 0.0], math.pi / 2), [-1.0, 0.0, 0.0]
    )


def test_setpoint_from_ned(rng: np.random.Generator) -> None:
    for p, v, a, yaw in zip(
        rng.standard_normal((50, 3)),
        rng.standard_normal((50, 3)),
        rng.standard_normal((50, 3)),
        rng.uniform(-math.pi, math.pi, 50),
        strict=True,
    ):
        sp = sim_frames.setpoint_from_ned(p, v, a, yaw)
        assert sp.position_m is not None and sp.velocity_mps is not None
        assert sp.acceleration_mps2 is not None and sp.yaw_rad is not None
        assert np.allclose(frames.enu_to_ned(sp.position_m), p)
        assert np.allclose(frames.enu_to_ned(sp.velocity_mps), v)
        assert np.allclose(frames.enu_to_ned(sp.acceleration_mps2), a)
        assert math.remainder(frames.yaw_enu_to_ned(sp.yaw_rad) - yaw, 2 * math.pi) == (
            pytest.approx(0.0, abs=1e-12)
        )
    empty = sim_frames.setpoint_from_ned()
    assert empty.position_m is None and empty.velocity_mps is None
    assert empty.acceleration_mps2 is None and empty.yaw_rad is None


def test_geodetic_round_trip_and_scale(rng: np.random.Generator) -> None:
    origin = sim_frames.GeodeticOrigin()
    for ned in rng.uniform(-50.0, 50.0, (N, 3)):
        lat, lon, alt = sim_frames.ned_to_geodetic(ned, origin)
        assert np.allclose(sim_frames.geodetic_to_ned(lat, lon, alt, origin), ned, atol=1e-6)
    lat, _, alt = sim_frames.ned_to_geodetic([111.32, 0.0, -2.0], origin)
    assert lat - origin.latitude_deg == pytest.approx(0.001, rel=1e-3)  # ~111 km per degree
    assert alt == pytest.approx(origin.altitude_amsl_m + 2.0)


def test_non_quaternion_is_rejected() -> None:
    with pytest.raises(ValueError):
        frames.quat_enu_flu_to_ned_frd([0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("roll_deg", "pitch_deg", "yaw_deg", "tilt_deg"),
    [(0, 0, 0, 0), (0, 0, 170, 0), (30, 0, 45, 30), (0, -60, 0, 60), (180, 0, 0, 180)],
)
def test_tilt_is_the_angle_of_body_z_from_world_z(
    roll_deg: float, pitch_deg: float, yaw_deg: float, tilt_deg: float
) -> None:
    q = quat.from_euler(*np.radians([roll_deg, pitch_deg, yaw_deg]))
    assert math.degrees(quat.tilt_rad(q)) == pytest.approx(tilt_deg, abs=1e-6)
    assert quat.tilt_rad(2.0 * q) == pytest.approx(quat.tilt_rad(q))  # any norm
    assert quat.tilt_rad([math.nan, 0.0, 0.0, 0.0]) == math.pi
