"""Fly-Crane kinematics (paper §II-B, docs/design.md §3), numeric.

Each robot hangs the load by two cables, so relative to the load it moves on a
circle (the intersection of the two cable spheres) parameterised by its cable
angle α_i. This module holds the circle geometry, the geometric constraint (4),
the velocity map / Jacobian (6), and the inverse maps used on measurements:
α_i and ω_αi from robot and load states, and the load pose that best explains
the robots' positions (least squares of (4)); and the cable-force change a
load acceleration needs (the robots' thrust feed-forward).

The symbolic twins used inside the OCP are in :mod:`onboard.core.symbolic`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.config import CableCircle, TeamConfig, cable_circle
from onboard.core import quaternion as quat

FloatArray = NDArray[np.float64]

#: Standard gravity [m/s²] (world ENU: g = [0, 0, −GRAVITY_MPS2]).
GRAVITY_MPS2 = 9.81


def team_circles(team: TeamConfig) -> tuple[CableCircle, ...]:
    """Cable circles of every robot, in robot order."""
    return tuple(cable_circle(r) for r in team.robots)


def robot_positions(
    circles: Sequence[CableCircle], p_load: ArrayLike, q_load: ArrayLike, alpha: ArrayLike
) -> FloatArray:
    """Geometric constraint (4) for all robots: p_i = p_L + R(q_L) ^L p_i(α_i); (N, 3)."""
    R = quat.to_rotation_matrix(q_load)
    p_load = np.asarray(p_load, dtype=float)
    angles = np.asarray(alpha, dtype=float)
    return np.array([p_load + R @ c.point(float(a)) for c, a in zip(circles, angles, strict=True)])


def cable_slack(
    robot_p: ArrayLike,
    load_p: ArrayLike,
    load_q: ArrayLike,
    attach_points_m: Sequence[Sequence[float]],
    cable_lengths_m: Sequence[float],
) -> tuple[float, ...]:
    """Per cable of one robot: its length minus the robot's distance to its attach point
    on the load (world ENU, load frame attach points) [m]. 0 for a taut cable (the
    constraint (4) holds), > 0 for a slack one; < 0 only within measurement error."""
    p = np.asarray(robot_p, dtype=float)
    R = quat.to_rotation_matrix(load_q)
    anchors = np.asarray(load_p, dtype=float) + np.asarray(attach_points_m, dtype=float) @ R.T
    distances = np.linalg.norm(p - anchors, axis=1)
    return tuple(float(x) for x in np.asarray(cable_lengths_m, dtype=float) - distances)


def jacobian(circles: Sequence[CableCircle], q_load: ArrayLike, alpha: ArrayLike) -> FloatArray:
    """J(q_L, α) of (6), shape (3N, 6+N): v = J [v_L, ^L ω_L, ω_α].

    v_i = v_L − R [^L p_i]_× ^L ω_L + R t_i(α_i) ω_αi.
    """
    R = quat.to_rotation_matrix(q_load)
    n = len(circles)
    J = np.zeros((3 * n, 6 + n))
    for i, (c, a) in enumerate(zip(circles, np.asarray(alpha, dtype=float), strict=True)):
        rows = slice(3 * i, 3 * i + 3)
        J[rows, 0:3] = np.eye(3)
        J[rows, 3:6] = -R @ skew(c.point(float(a)))
        J[rows, 6 + i] = R @ c.tangent(float(a))
    return J


def skew(v: ArrayLike) -> FloatArray:
    """[v]_×, the cross-product matrix."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cable_angles(
    circles: Sequence[CableCircle], p_load: ArrayLike, q_load: ArrayLike, p_robots: ArrayLike
) -> FloatArray:
    """α_i from measured robot and load positions (docs/design.md §3): project on (e_i, f_i)."""
    R = quat.to_rotation_matrix(q_load)
    rel = (np.asarray(p_robots, dtype=float) - np.asarray(p_load, dtype=float)) @ R
    return np.array([c.angle(r) for c, r in zip(circles, rel, strict=True)])


def twist_from_robot_velocities(
    circles: Sequence[CableCircle], q_load: ArrayLike, alpha: ArrayLike, v_robots: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(v_L, ^L ω_L, ω_α) from robot velocities: least squares of (6)."""
    J = jacobian(circles, q_load, alpha)
    sol, *_ = np.linalg.lstsq(J, np.asarray(v_robots, dtype=float).reshape(-1), rcond=None)
    return sol[0:3], sol[3:6], sol[6:]


def load_pose_from_robots(
    circles: Sequence[CableCircle],
    p_robots: ArrayLike,
    p_load_guess: ArrayLike,
    q_load_guess: ArrayLike,
    alpha_guess: ArrayLike,
    iterations: int = 20,
    tol: float = 1e-12,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Load pose and cable angles that best satisfy (4) for given robot positions.

    Gauss-Newton on Σ_i ||p_i − p_L − R(q_L) ^L p_i(α_i)||², with the
    orientation updated multiplicatively (q ← q ⊗ exp(δ)); the residual's
    Jacobian is −J of (6). Returns (p_L, q_L, α).
    """
    p_robots = np.asarray(p_robots, dtype=float)
    p_load = np.asarray(p_load_guess, dtype=float).copy()
    q_load = quat.normalize(q_load_guess)
    alpha = np.asarray(alpha_guess, dtype=float).copy()
    for _ in range(iterations):
        residual = (p_robots - robot_positions(circles, p_load, q_load, alpha)).reshape(-1)
        J = jacobian(circles, q_load, alpha)
        step, *_ = np.linalg.lstsq(J, residual, rcond=None)
        p_load += step[0:3]
        q_load = quat.normalize(quat.multiply(q_load, quat.exp_map(step[3:6])))
        alpha += step[6:]
        if float(step @ step) < tol:
            break
    return p_load, q_load, alpha


def load_wrench(
    team: TeamConfig,
    q_load: ArrayLike,
    a_load: ArrayLike,
    omega_body: ArrayLike,
    omega_dot_body: ArrayLike,
) -> FloatArray:
    """[force; torque] the cables must apply to the load, load frame (6,).

    Newton–Euler of the rigid load about its centre of mass, gravity included:
    f = m_L R^T (a_L − g), τ = J ω̇ + ω × J ω (ω in the load frame).
    """
    R = quat.to_rotation_matrix(q_load)
    J = np.diag(team.load.inertia_kgm2)
    w, dw = np.asarray(omega_body, dtype=float), np.asarray(omega_dot_body, dtype=float)
    a = np.asarray(a_load, dtype=float) + np.array([0.0, 0.0, GRAVITY_MPS2])
    return np.concatenate([team.load.mass_kg * (R.T @ a), J @ dw + quat.cross(w, J @ w)])


def cable_forces(
    team: TeamConfig, q_load: ArrayLike, robots_in_load: ArrayLike, wrench_load: ArrayLike
) -> FloatArray:
    """F_i: force robot i's two cables apply to the load, world frame, (N, 3) [N].

    With u_k the unit vector from attachment point ^L a_k to its robot (load
    frame, robots at ``robots_in_load`` = ^L p_i(α_i) of (4)) and t_k the
    tensions, Σ_k t_k u_k = f and Σ_k ^L a_k × t_k u_k = τ for the
    :func:`load_wrench` (f, τ): unique for N = 3 (six cables), least-norm over
    the 2N tensions otherwise. The robot's cables pull it back by −F_i, so
    its thrust has to supply F_i on top of its own m_i (a_i − g).
    """
    rel = np.asarray(robots_in_load, dtype=float)
    # cable k = 2 i + c: attachment point c of robot i (every robot has two), all at once
    attach = np.array([a for robot in team.robots for a in robot.attach_points_m], dtype=float)
    u = np.repeat(rel, 2, axis=0) - attach
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    a0, a1, a2 = attach[:, 0], attach[:, 1], attach[:, 2]
    u0, u1, u2 = u[:, 0], u[:, 1], u[:, 2]
    moment = np.stack([a1 * u2 - a2 * u1, a2 * u0 - a0 * u2, a0 * u1 - a1 * u0], axis=1)
    columns = np.hstack([u, moment])  # [u_k; ^L a_k × u_k] (np.cross costs 4x more)
    tensions = _tensions(columns.T, np.asarray(wrench_load, dtype=float))
    forces = (tensions[:, None] * u).reshape(team.n_robots, 2, 3).sum(axis=1)
    return np.asarray(forces @ quat.to_rotation_matrix(q_load).T, dtype=float)


def _tensions(a: FloatArray, wrench: FloatArray) -> FloatArray:
    """The cable tensions of :func:`cable_forces`: solved directly when the six equations
    have six unknowns (N = 3; several times cheaper than least squares, run every
    tick), least-norm otherwise or when the layout is singular."""
    if a.shape[0] == a.shape[1]:
        try:
            return np.asarray(np.linalg.solve(a, wrench), dtype=float)
        except np.linalg.LinAlgError:
            pass
    tensions, *_ = np.linalg.lstsq(a, wrench, rcond=None)
    return np.asarray(tensions, dtype=float)


def discretize_robot(
    p: ArrayLike, v: ArrayLike, a: ArrayLike, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """Exact step of the double integrator (1) for constant acceleration a."""
    p, v, a = (np.asarray(x, dtype=float) for x in (p, v, a))
    return p + dt_s * v + 0.5 * dt_s * dt_s * a, v + dt_s * a


def discretize_load(
    p: ArrayLike, q: ArrayLike, v: ArrayLike, omega_body: ArrayLike, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """Exact step of the kinematic load (2) for constant v_L and ^L ω_L."""
    p = np.asarray(p, dtype=float) + dt_s * np.asarray(v, dtype=float)
    q = quat.multiply(q, quat.exp_map(np.asarray(omega_body, dtype=float) * dt_s))
    return p, q
