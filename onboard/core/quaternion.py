"""Unit quaternions ``[w, x, y, z]``, Hamilton product, body→world (docs/design.md §2).

Numeric (NumPy) versions. The symbolic twins used inside the OCP live in
:mod:`onboard.core.symbolic` and are tested against these.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

IDENTITY: FloatArray = np.array([1.0, 0.0, 0.0, 0.0])


def multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product a ⊗ b = Q(a) b (paper §II-A).

    ``a`` and ``b`` are quaternions (4,) or rows of them (n, 4), broadcast row by
    row (one quaternion against n rows, or n against n).
    """
    a_arr, b_arr = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    aw, ax, ay, az = a_arr.T
    bw, bx, by, bz = b_arr.T
    out = np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )
    return out if out.ndim == 1 else out.T


def cross(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """a × b of two 3-vectors (the vector part of [0, a] ⊗ [0, b]); ``np.cross`` costs
    ten times as much on one pair, and the control tick takes several."""
    ax, ay, az = np.asarray(a, dtype=float)
    bx, by, bz = np.asarray(b, dtype=float)
    return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def conjugate(q: ArrayLike) -> FloatArray:
    """q^c: the inverse of a unit quaternion."""
    w, x, y, z = np.asarray(q, dtype=float)
    return np.array([w, -x, -y, -z])


def normalize(q: ArrayLike) -> FloatArray:
    """q / ||q||; raises ValueError for a (near) zero quaternion."""
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"cannot normalise quaternion {q!r}")
    return q / n


def to_rotation_matrix(q: ArrayLike) -> FloatArray:
    """R(q) mapping body vectors to world vectors."""
    w, x, y, z = np.asarray(q, dtype=float)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_matrices(q: ArrayLike) -> FloatArray:
    """R(q) of each row of ``q`` (n, 4) → (n, 3, 3) (:func:`to_rotation_matrix`, vectorised)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def from_rotation_matrix(R: ArrayLike) -> FloatArray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    out = normalize(q)
    return out if out[0] >= 0 else -out


def from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Quaternion of intrinsic Z-Y-X (yaw, pitch, roll) Euler angles."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def to_euler(q: ArrayLike) -> FloatArray:
    """(roll, pitch, yaw) [rad] of a unit quaternion, Z-Y-X convention."""
    w, x, y, z = np.asarray(q, dtype=float)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def exp_map(rotation_vector: ArrayLike) -> FloatArray:
    """exp([0, φ/2]) for a rotation vector φ: the quaternion of rotating by φ.

    Smooth at φ = 0 (series for sin(θ)/θ), so q ⊗ exp_map(ω Δt) is the exact
    discretisation of (2) for constant body rate ω. φ (3,) or rows (n, 3).
    """
    phi = np.asarray(rotation_vector, dtype=float)
    half = 0.5 * phi
    if phi.ndim > 1:
        th2 = np.einsum("ij,ij->i", half, half)
        small = th2 < 1e-12
        th = np.sqrt(th2)
        c = np.where(small, 1.0 - th2 / 2.0, np.cos(th))
        sinc = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / np.where(small, 1.0, th))
        return np.column_stack([c, sinc[:, None] * half])
    th2 = float(half @ half)
    if th2 < 1e-12:
        c = 1.0 - th2 / 2.0
        sinc = 1.0 - th2 / 6.0
    else:
        th = np.sqrt(th2)
        c = float(np.cos(th))
        sinc = float(np.sin(th) / th)
    return np.array([c, *(sinc * half)])


def log_map(q: ArrayLike) -> FloatArray:
    """Rotation vector φ with exp_map(φ) = ±q (inverse of :func:`exp_map`).

    The shortest rotation (|φ| ≤ π) is returned, so q and −q give the same φ;
    smooth at the identity (series of θ / sin(θ/2)). q (4,) or rows (n, 4).
    """
    q = np.asarray(q, dtype=float)
    if q.ndim > 1:
        q = np.where(q[:, :1] < 0.0, -q, q)
        w, vec = q[:, 0], q[:, 1:]
        s2 = np.einsum("ij,ij->i", vec, vec)
        small = s2 < 1e-12
        s_safe = np.sqrt(np.where(small, 1.0, s2))
        k_rows = np.where(
            small,
            2.0 / w * (1.0 - s2 / (3.0 * w * w)),
            2.0 * np.arctan2(s_safe, w) / s_safe,
        )
        return np.asarray(k_rows[:, None] * vec, dtype=float)
    if q[0] < 0.0:
        q = -q
    w_s = float(q[0])
    vec = q[1:]
    s2_s = float(vec @ vec)
    if s2_s < 1e-12:
        # 2 atan2(s, w) / s = (2 / w) (1 − s² / (3 w²) + O(s⁴)), w ≈ 1 here.
        k = 2.0 / w_s * (1.0 - s2_s / (3.0 * w_s * w_s))
    else:
        s = math.sqrt(s2_s)
        k = 2.0 * math.atan2(s, w_s) / s
    return k * vec


def tilt_rad(q: ArrayLike) -> float:
    """Angle between the body z axis and the world z axis [rad]; π for a non-finite or
    zero ``q`` (the worst case: treated as upside down)."""
    w, x, y, z = (float(c) for c in np.asarray(q, dtype=float).reshape(4))
    n2 = w * w + x * x + y * y + z * z
    if not (math.isfinite(n2) and n2 > 0.0):
        return math.pi
    cos_tilt = 1.0 - 2.0 * (x * x + y * y) / n2
    return math.acos(max(-1.0, min(1.0, cos_tilt)))


def angle_between(a: ArrayLike, b: ArrayLike) -> float:
    """Rotation angle [rad] between two orientations, in [0, π]."""
    d = abs(float(np.dot(normalize(a), normalize(b))))
    return float(2.0 * np.arccos(min(1.0, d)))


def error_vector(q_desired: ArrayLike, q: ArrayLike) -> FloatArray:
    """e_q of (9): vector part of q_d^c ⊗ q, with q taken in q_d's hemisphere."""
    q = np.asarray(q, dtype=float)
    if float(np.dot(q_desired, q)) < 0:
        q = -q
    return multiply(conjugate(q_desired), q)[1:]


def body_rate_from_derivative(q: ArrayLike, q_dot: ArrayLike) -> FloatArray:
    """^L ω from q and q̇ using (2): [0, ω] = 2 q^c ⊗ q̇."""
    return 2.0 * multiply(conjugate(q), q_dot)[1:]
