"""Braking to a stop on entering HOLD (docs/design.md §7, §8).

HOLD holds the robot where it is. A robot that was flying the DNMPC's plan at
up to 1.5 m/s cannot be *at* a fixed point at once: a step of the position
setpoint to where HOLD began, with zero velocity, makes the autopilot's
position loop brake as hard as its tilt limit allows, overshoot and come back,
and every robot does so at a different moment, swinging the load between them.
Instead, :class:`Brake` stops the robot along its own velocity with a bounded
constant deceleration ``a`` (``safety.hold_decel_mps2``) and then holds the
stopping point:

    p(t) = p₀ + v₀ t − ½ a v̂₀ t²,  v(t) = v₀ − a v̂₀ t,  a(t) = −a v̂₀   for t < T = |v₀| / a,
    p(t) = p₀ + ½ v₀ T,  v = a = 0                                       after.

Robots of a team that move together (the load translating) stop together and
keep their formation; a robot whose agent died keeps flying its last setpoint
until the autopilot's offboard-loss failsafe, i.e. on along its velocity too,
so the survivors braking along theirs keep clear of it (the fault matrix's SIGKILL row).

Pure NumPy: no asyncio, MAVSDK or Zenoh (docs/design.md §10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Below this speed the robot is taken as stopped: hold the start point [m/s].
STOPPED_MPS = 1e-3


@dataclass(frozen=True)
class Brake:
    """Constant-deceleration stop from position ``p0`` and velocity ``v0`` (module docstring)."""

    p0: FloatArray
    v0: FloatArray
    decel_mps2: float

    @classmethod
    def start(cls, p0: ArrayLike, v0: ArrayLike, decel_mps2: float) -> Brake:
        """A stop from ``p0`` [m] at ``v0`` [m/s], world ENU; ``ValueError`` on bad input.

        A non-finite velocity (no telemetry yet) is taken as zero: hold ``p0``.
        """
        p = np.array(p0, dtype=float).reshape(3)
        v = np.array(v0, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"p0: must be finite, got {p.tolist()}")
        if not (math.isfinite(decel_mps2) and decel_mps2 > 0):
            raise ValueError(f"decel_mps2: must be > 0, got {decel_mps2!r}")
        if not np.all(np.isfinite(v)) or float(np.linalg.norm(v)) < STOPPED_MPS:
            v = np.zeros(3)
        return cls(p, v, float(decel_mps2))

    @property
    def stop_time_s(self) -> float:
        """T = |v₀| / a: when the robot is at rest [s]."""
        return float(np.linalg.norm(self.v0)) / self.decel_mps2

    @property
    def stop_point_m(self) -> FloatArray:
        """p₀ + ½ v₀ T: where the robot comes to rest and is held."""
        return self.p0 + 0.5 * self.stop_time_s * self.v0

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Setpoint (p, v, a) ``t_s`` after the stop began (before 0: the start)."""
        T = self.stop_time_s
        t = min(max(float(t_s), 0.0), T)
        if T <= 0.0 or t >= T:
            return self.stop_point_m, np.zeros(3), np.zeros(3)
        a = -self.decel_mps2 * self.v0 / float(np.linalg.norm(self.v0))
        return self.p0 + self.v0 * t + 0.5 * a * t * t, self.v0 + a * t, a
