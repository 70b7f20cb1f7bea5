"""CasADi twins of the model for the OCP (paper (1)-(4), docs/design.md §3).

Every function here is smooth everywhere, including ω = 0, so its
derivatives are finite wherever the solver evaluates them. The numeric
versions in :mod:`onboard.core.quaternion` / :mod:`onboard.core.model` are the
reference; tests compare the two.
"""

from __future__ import annotations

import casadi as ca

#: Below this squared half-angle the quaternion exponential uses its series.
_SERIES_TH2 = 1e-8


def quat_multiply(a: ca.SX, b: ca.SX) -> ca.SX:
    """Hamilton product a ⊗ b."""
    return ca.vertcat(
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    )


def quat_conjugate(q: ca.SX) -> ca.SX:
    return ca.vertcat(q[0], -q[1], -q[2], -q[3])


def quat_exp(phi: ca.SX) -> ca.SX:
    """exp([0, φ/2]) for a rotation vector φ, smooth at φ = 0."""
    half = phi / 2
    th2 = ca.dot(half, half)
    small = th2 < _SERIES_TH2
    th = ca.sqrt(ca.if_else(small, 1.0, th2))  # never sqrt(0): finite derivatives
    cos_th = ca.if_else(small, 1 - th2 / 2 + th2 * th2 / 24, ca.cos(th))
    sinc = ca.if_else(small, 1 - th2 / 6 + th2 * th2 / 120, ca.sin(th) / th)
    return ca.vertcat(cos_th, sinc * half)


def rotation_matrix(q: ca.SX) -> ca.SX:
    """R(q) (body → world) for a unit quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quat_error(q_desired: ca.SX, q: ca.SX) -> ca.SX:
    """e_q of (9): vector part of q_d^c ⊗ q (the caller puts q_d in q's hemisphere)."""
    return quat_multiply(quat_conjugate(q_desired), q)[1:]


def circle_point(circle: ca.SX, alpha: ca.SX) -> ca.SX:
    """^L p_i(α) for circle parameters [centre(3), e(3), f(3), radius]."""
    center, e, f, radius = circle[0:3], circle[3:6], circle[6:9], circle[9]
    return center + radius * (ca.cos(alpha) * e + ca.sin(alpha) * f)


def robot_step(p: ca.SX, v: ca.SX, a: ca.SX, dt: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Exact discretisation of the double integrator (1)."""
    return p + dt * v + 0.5 * dt * dt * a, v + dt * a


def load_step(p: ca.SX, q: ca.SX, v: ca.SX, omega: ca.SX, dt: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Exact discretisation of the kinematic load (2): q⁺ = q ⊗ exp(ω Δt / 2)."""
    return p + dt * v, quat_multiply(q, quat_exp(omega * dt))
