"""The arena (docs/design.md §8, ``[arena]`` of the team file): the box the team flies in.

Three uses, one geometry:

- :func:`reference_problem`: before a trajectory is flown (``flycrane-gs run`` and
  every agent's ``start``), the load's reference and every robot of the nominal
  formation around it (constraint (4) with α_i = α^d) stay inside the box, and the
  reference is no faster than ``max_speed_mps`` / ``max_accel_mps2``;
- :func:`clamp`: every setpoint the service sends is clamped to the box;
- :func:`outside_by_m`: how far a robot is outside (the supervisor's ARENA fault past
  ``margin_m``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.config import ArenaConfig, TeamConfig
from onboard.core import quaternion as quat
from onboard.core.model import robot_positions, team_circles
from onboard.core.reference import ReferenceSample, Trajectory

FloatArray = NDArray[np.float64]

#: The reference is checked at this rate [Hz] ...
CHECK_RATE_HZ = 20.0
#: ... over its duration, or this long for an endless one [s].
ENDLESS_CHECK_S = 120.0


def outside_by_m(p: ArrayLike, arena: ArenaConfig) -> float:
    """Distance from ``p`` to the box (0 inside) [m]; inf for a non-finite ``p``."""
    x = np.asarray(p, dtype=float).reshape(3)
    if not np.all(np.isfinite(x)):
        return math.inf
    lo, hi = np.asarray(arena.min_m), np.asarray(arena.max_m)
    return float(np.linalg.norm(np.maximum(lo - x, 0.0) + np.maximum(x - hi, 0.0)))


def clamp(p: ArrayLike, arena: ArenaConfig) -> FloatArray:
    """``p`` moved into the box (unchanged inside)."""
    return np.clip(np.asarray(p, dtype=float), arena.min_m, arena.max_m)


def _samples(trajectory: Trajectory) -> tuple[FloatArray, ReferenceSample]:
    """The check's times over ``trajectory`` and the reference sampled at them."""
    duration = trajectory.duration_s
    span = duration if math.isfinite(duration) else ENDLESS_CHECK_S
    t = np.linspace(0.0, span, max(2, int(span * CHECK_RATE_HZ) + 1))
    return t, trajectory.sample(t)


def nominal_bodies(trajectory: Trajectory, team: TeamConfig) -> tuple[FloatArray, FloatArray]:
    """The check's times (K,) and the load and every robot of the nominal formation
    (constraint (4), α_i = α^d) along ``trajectory`` at them: (K, 1 + N, 3), the load
    first."""
    t, s = _samples(trajectory)
    return t, _bodies(team, s)


def _bodies(team: TeamConfig, s: ReferenceSample) -> FloatArray:
    p, q = np.atleast_2d(s.p), np.atleast_2d(s.q)
    # with α_i fixed, (4) makes each robot a point fixed in the load frame
    alpha = np.full(team.n_robots, team.controller.alpha_nominal_rad)
    offsets = robot_positions(team_circles(team), np.zeros(3), quat.IDENTITY, alpha)
    R = np.moveaxis(
        quat.to_rotation_matrix((q / np.linalg.norm(q, axis=1, keepdims=True)).T), -1, 0
    )
    robots = p[:, None, :] + np.einsum("kij,nj->kni", R, offsets)  # (K, N, 3)
    out: FloatArray = np.concatenate([p[:, None, :], robots], axis=1)
    return out


def reference_problem(trajectory: Trajectory, team: TeamConfig) -> str | None:
    """Why ``trajectory`` may not be flown in ``team.arena`` (None: it may)."""
    a = team.arena
    t, s = _samples(trajectory)
    speed = np.linalg.norm(np.atleast_2d(s.v), axis=-1)
    accel = np.linalg.norm(np.atleast_2d(s.a), axis=-1)
    if float(speed.max()) > a.max_speed_mps:
        k = int(speed.argmax())
        return (
            f"the load's reference reaches {speed[k]:.2f} m/s at t = {t[k]:.1f} s "
            f"(arena.max_speed_mps = {a.max_speed_mps:g})"
        )
    if float(accel.max()) > a.max_accel_mps2:
        k = int(accel.argmax())
        return (
            f"the load's reference reaches {accel[k]:.2f} m/s² at t = {t[k]:.1f} s "
            f"(arena.max_accel_mps2 = {a.max_accel_mps2:g})"
        )
    bodies = _bodies(team, s)
    lo, hi = np.asarray(a.min_m), np.asarray(a.max_m)
    out = np.linalg.norm(np.maximum(lo - bodies, 0.0) + np.maximum(bodies - hi, 0.0), axis=-1)
    if not np.any(out > 0.0):
        return None
    k, b = (int(x) for x in np.argwhere(out > 0.0)[0])
    who = "the load" if b == 0 else f"robot {b - 1}"
    return _leaves(who, bodies[k, b], float(out[k, b]), float(t[k]), a)


def _leaves(who: str, p: FloatArray, d: float, t: float, a: ArenaConfig) -> str:
    where = ", ".join(f"{x:.2f}" for x in p)
    return (
        f"{who} would leave the arena [{list(a.min_m)}, {list(a.max_m)}] by {d:.2f} m at "
        f"t = {t:.1f} s (at [{where}])"
    )
