"""ENU/FLU ↔ NED/FRD conversions: the one frame boundary of the SITL autopilot.

The simulator, the controllers and every Zenoh message are ENU (world) / FLU
(body), quaternions ``[w, x, y, z]`` body→world (DESIGN §2). MAVLink is NED /
FRD. Everything that crosses the MAVLink adapter (:mod:`sitl.px4.mavlink_link`)
is converted here and nowhere else:

- vectors (positions, velocities, accelerations): ``ned = (y_enu, x_enu, -z_enu)``
  (the map is its own inverse);
- yaw: ``yaw_ned = π/2 − yaw_enu`` (and back), wrapped to (−π, π];
- yaw rate: ``rate_ned = −rate_enu`` (about down vs. about up);
- body vectors (rates, body velocities): ``frd = (x_flu, −y_flu, −z_flu)``;
- attitude: ``q_ned_frd = q_NED←ENU ⊗ q_enu_flu ⊗ q_FLU←FRD``.

Also the local-NED ↔ geodetic map used for GLOBAL_POSITION_INT / HOME_POSITION
(a local tangent-plane approximation around a fixed home, accurate to well
below a millimetre over the few tens of metres of an indoor arena).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl.vehicle import Setpoint, VehicleState

FloatArray = NDArray[np.float64]

_S = math.sqrt(0.5)
#: Rotation taking ENU world vectors to NED world vectors (π about (x+y)/√2).
Q_NED_FROM_ENU: FloatArray = np.array([0.0, _S, _S, 0.0])
#: Rotation taking FRD body vectors to FLU body vectors (π about x).
Q_FLU_FROM_FRD: FloatArray = np.array([0.0, 1.0, 0.0, 0.0])

#: WGS-84 equatorial radius [m]; used for the local tangent-plane projection.
EARTH_RADIUS_M = 6_378_137.0


def _quat_multiply(a: FloatArray, b: FloatArray) -> FloatArray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _quat_conjugate(q: FloatArray) -> FloatArray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _canonical(q: FloatArray) -> FloatArray:
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"not a quaternion: {q!r}")
    q = q / n
    return q if q[0] >= 0.0 else -q


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to (−π, π]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


# --- world vectors -----------------------------------------------------------------


def enu_to_ned(v_enu: ArrayLike) -> FloatArray:
    """World vector ENU → NED: ``(y, x, −z)``."""
    x, y, z = np.asarray(v_enu, dtype=float)
    return np.array([y, x, -z])


def ned_to_enu(v_ned: ArrayLike) -> FloatArray:
    """World vector NED → ENU: ``(e, n, −d)`` (the same swap as :func:`enu_to_ned`)."""
    n, e, d = np.asarray(v_ned, dtype=float)
    return np.array([e, n, -d])


# --- body vectors ------------------------------------------------------------------


def flu_to_frd(v_flu: ArrayLike) -> FloatArray:
    """Body vector FLU → FRD: ``(x, −y, −z)``."""
    x, y, z = np.asarray(v_flu, dtype=float)
    return np.array([x, -y, -z])


def frd_to_flu(v_frd: ArrayLike) -> FloatArray:
    """Body vector FRD → FLU: ``(x, −y, −z)``."""
    x, y, z = np.asarray(v_frd, dtype=float)
    return np.array([x, -y, -z])


# --- yaw -----------------------------------------------------------------------------


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading ENU (from east, counter-clockwise) → NED (from north, clockwise)."""
    return wrap_angle(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading NED → ENU; the inverse of :func:`yaw_enu_to_ned`."""
    return wrap_angle(math.pi / 2.0 - yaw_ned_rad)


def yaw_rate_ned_to_enu(rate_ned_radps: float) -> float:
    """Yaw rate about down → about up."""
    return -rate_ned_radps


# --- attitude ------------------------------------------------------------------------


def quat_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> FloatArray:
    """Attitude FLU→ENU → FRD→NED, unit, with w ≥ 0."""
    q = np.asarray(q_enu_flu, dtype=float)
    return _canonical(_quat_multiply(_quat_multiply(Q_NED_FROM_ENU, q), Q_FLU_FROM_FRD))


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> FloatArray:
    """Attitude FRD→NED → FLU→ENU, unit, with w ≥ 0; inverse of the above."""
    q = np.asarray(q_ned_frd, dtype=float)
    q_enu = _quat_multiply(_quat_multiply(_quat_conjugate(Q_NED_FROM_ENU), q), Q_FLU_FROM_FRD)
    # conj(Q_FLU_FROM_FRD) = -Q_FLU_FROM_FRD; the sign is absorbed by _canonical.
    return _canonical(q_enu)


def euler_from_quat(q: ArrayLike) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad], intrinsic Z-Y-X, of a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = (float(c) for c in np.asarray(q, dtype=float))
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def yaw_from_quat_enu(q_enu_flu: ArrayLike) -> float:
    """ENU heading of the body x axis [rad]."""
    return euler_from_quat(q_enu_flu)[2]


def ned_to_body_frd(v_ned: ArrayLike, q_ned_frd: ArrayLike) -> FloatArray:
    """Express a NED world vector in the FRD body frame of attitude ``q_ned_frd``."""
    q = np.asarray(q_ned_frd, dtype=float)
    v = np.concatenate(([0.0], np.asarray(v_ned, dtype=float)))
    return _quat_multiply(_quat_multiply(_quat_conjugate(q), v), q)[1:]


def body_velocity_frd_to_ned(v_body_frd: ArrayLike, yaw_ned_rad: float) -> FloatArray:
    """MAV_FRAME_BODY_NED velocity (x forward, y right, z down, rotated by yaw only) → NED."""
    vx, vy, vz = np.asarray(v_body_frd, dtype=float)
    c, s = math.cos(yaw_ned_rad), math.sin(yaw_ned_rad)
    return np.array([c * vx - s * vy, s * vx + c * vy, vz])


# --- whole messages ----------------------------------------------------------------


@dataclass(frozen=True)
class NedState:
    """A :class:`~sitl.vehicle.VehicleState` as MAVLink reports it (NED / FRD)."""

    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    attitude_ned_frd: FloatArray  # [w, x, y, z], FRD → NED
    rates_frd_radps: FloatArray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float  # NED heading


def state_to_ned(state: VehicleState) -> NedState:
    """Convert a simulator state to the NED/FRD quantities of the telemetry messages."""
    q = quat_enu_flu_to_ned_frd(state.attitude)
    roll, pitch, yaw = euler_from_quat(q)
    return NedState(
        position_ned_m=enu_to_ned(state.position_m),
        velocity_ned_mps=enu_to_ned(state.velocity_mps),
        attitude_ned_frd=q,
        rates_frd_radps=flu_to_frd(state.body_rates_radps),
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=yaw,
    )


def setpoint_from_ned(
    position_ned_m: ArrayLike | None = None,
    velocity_ned_mps: ArrayLike | None = None,
    acceleration_ned_mps2: ArrayLike | None = None,
    yaw_ned_rad: float | None = None,
) -> Setpoint:
    """Build an ENU :class:`~sitl.vehicle.Setpoint` from NED parts (None = not given)."""
    return Setpoint(
        position_m=None if position_ned_m is None else ned_to_enu(position_ned_m),
        velocity_mps=None if velocity_ned_mps is None else ned_to_enu(velocity_ned_mps),
        acceleration_mps2=(
            None if acceleration_ned_mps2 is None else ned_to_enu(acceleration_ned_mps2)
        ),
        yaw_rad=None if yaw_ned_rad is None else yaw_ned_to_enu(yaw_ned_rad),
    )


# --- geodetic ------------------------------------------------------------------------


@dataclass(frozen=True)
class GeodeticOrigin:
    """Where local NED (0, 0, 0) is on the Earth. Default: PX4 SITL's home (Zürich)."""

    latitude_deg: float = 47.397742
    longitude_deg: float = 8.545594
    altitude_amsl_m: float = 488.0


def ned_to_geodetic(
    position_ned_m: ArrayLike, origin: GeodeticOrigin
) -> tuple[float, float, float]:
    """Local NED → (latitude_deg, longitude_deg, altitude_amsl_m), tangent-plane approximation."""
    n, e, d = (float(c) for c in np.asarray(position_ned_m, dtype=float))
    lat0 = math.radians(origin.latitude_deg)
    lat = origin.latitude_deg + math.degrees(n / EARTH_RADIUS_M)
    lon = origin.longitude_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(lat0)))
    return lat, lon, origin.altitude_amsl_m - d


def geodetic_to_ned(
    latitude_deg: float, longitude_deg: float, altitude_amsl_m: float, origin: GeodeticOrigin
) -> FloatArray:
    """Inverse of :func:`ned_to_geodetic`."""
    lat0 = math.radians(origin.latitude_deg)
    n = math.radians(latitude_deg - origin.latitude_deg) * EARTH_RADIUS_M
    e = math.radians(longitude_deg - origin.longitude_deg) * EARTH_RADIUS_M * math.cos(lat0)
    return np.array([n, e, origin.altitude_amsl_m - altitude_amsl_m])
