"""ENU/FLU ↔ NED/FRD conversions: the one frame boundary with MAVLink.

The simulator, the controllers and every Zenoh message are ENU (world) / FLU
(body), quaternions ``[w, x, y, z]`` body→world (docs/design.md §2). MAVLink is NED /
FRD. Everything that crosses a MAVLink boundary (the onboard autopilot adapter,
the SITL autopilot :mod:`sitl.px4.mavlink_link`) is converted here and nowhere
else:

- vectors (positions, velocities, accelerations): ``ned = (y_enu, x_enu, -z_enu)``
  (the map is its own inverse);
- yaw: ``yaw_ned = π/2 − yaw_enu`` (and back), wrapped to (−π, π];
- yaw rate: ``rate_ned = −rate_enu`` (about down vs. about up);
- body vectors (rates, body velocities): ``frd = (x_flu, −y_flu, −z_flu)``;
- attitude: ``q_ned_frd = q_NED←ENU ⊗ q_enu_flu ⊗ q_FLU←FRD``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.core import quaternion as quat

FloatArray = NDArray[np.float64]

_S = math.sqrt(0.5)
#: Rotation taking ENU world vectors to NED world vectors (π about (x+y)/√2).
Q_NED_FROM_ENU: FloatArray = np.array([0.0, _S, _S, 0.0])
#: Rotation taking FRD body vectors to FLU body vectors (π about x).
Q_FLU_FROM_FRD: FloatArray = np.array([0.0, 1.0, 0.0, 0.0])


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
    return _canonical(quat.multiply(quat.multiply(Q_NED_FROM_ENU, q), Q_FLU_FROM_FRD))


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> FloatArray:
    """Attitude FRD→NED → FLU→ENU, unit, with w ≥ 0; inverse of the above."""
    q = np.asarray(q_ned_frd, dtype=float)
    q_enu = quat.multiply(quat.multiply(quat.conjugate(Q_NED_FROM_ENU), q), Q_FLU_FROM_FRD)
    # conj(Q_FLU_FROM_FRD) = -Q_FLU_FROM_FRD; the sign is absorbed by _canonical.
    return _canonical(q_enu)


def euler_from_quat(q: ArrayLike) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad], intrinsic Z-Y-X, of a unit quaternion ``[w, x, y, z]``."""
    roll, pitch, yaw = (float(a) for a in quat.to_euler(q))
    return roll, pitch, yaw


def yaw_from_quat_enu(q_enu_flu: ArrayLike) -> float:
    """ENU heading of the body x axis [rad]."""
    return euler_from_quat(q_enu_flu)[2]


def ned_to_body_frd(v_ned: ArrayLike, q_ned_frd: ArrayLike) -> FloatArray:
    """Express a NED world vector in the FRD body frame of attitude ``q_ned_frd``."""
    q = np.asarray(q_ned_frd, dtype=float)
    v = np.concatenate(([0.0], np.asarray(v_ned, dtype=float)))
    return quat.multiply(quat.multiply(quat.conjugate(q), v), q)[1:]


def body_velocity_frd_to_ned(v_body_frd: ArrayLike, yaw_ned_rad: float) -> FloatArray:
    """MAV_FRAME_BODY_NED velocity (x forward, y right, z down, rotated by yaw only) → NED."""
    vx, vy, vz = np.asarray(v_body_frd, dtype=float)
    c, s = math.cos(yaw_ned_rad), math.sin(yaw_ned_rad)
    return np.array([c * vx - s * vy, s * vx + c * vy, vz])
