"""Disturbance estimate: the load offset the model (1)-(4) leaves out (docs/design.md §5).

The OCP moves the load kinematically with the robots; the real load hangs on
elastic cables, swings outward on a turn, weighs what it weighs and not what
the team file says, and sits a little off where cables cut long or attachment
points drilled off put it. What the robots' low-level integrators cannot absorb
shows as a load position error that the MPC, re-planning from the measured
load each tick, only ever answers proportionally: a steady sag or drift in the
wind, an offset that turns with the load on a yaw rotation. (The outward swing
on a turn is the cable feed-forward's, ``controller.cable_feedforward``.)

:class:`LoadOffset` models that error as an offset of the load from the
position the OCP was asked for,

    d(R) = d0 + R d_b,

d0 a constant world offset (wind, masses), d_b an offset fixed in the load's
body frame, R = R(q_L) (cables and attachment points off). Each tick it takes
the residual r = p_L (measured) − p̃_L (the reference node 0 the OCP was given,
already compensated) with the measured orientation, and fits θ = [d0, d_b] by
exponentially weighted least squares with memory
``memory_ticks``. It starts from θ = 0 held by a prior that is forgotten like
the samples (:data:`PRIOR`), so that it builds up over the first tens of ticks
rather than jumping to the first residuals (a take-over, a scenario's
speed-up), and a small ridge keeps it regular where the data do not tell the
parts apart (an orientation that never changes: then d0 and R d_b share the
constant offset, which is all the compensation needs). The OCP is then given
p̃_L,h = p_L,h − d(R(q_d,h)) at every node h, so that the load ends
where the reference wants it. Because the residual is taken against the
compensated reference, it measures the loop's own offset whatever the
compensation is: the estimate converges to it rather than winding up like a
plain integrator (as long as the load can follow, which the guards assume).

Guards: while the load is more than ``gate_m`` from its reference (the
residual that far from the estimate so far), the error is a fault or a
transient (a push, a robot out of place, a wrong pose), not a model error, and
is not learned (counted in :attr:`rejected`);
non-finite input is skipped likewise; the offset at any node is capped at
``max_offset_m`` in norm. :meth:`reset` forgets everything (the agent's
restart, e.g. after a HOLD). Pure NumPy.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: The fit starts from θ = 0 held as strongly as this many memories of samples
#: (per parameter), forgotten like the samples: the estimate builds up
#: instead of jumping to the first residuals, and is unbiased later. Stronger priors
#: (2, 5) learned too slowly: lockstep MuJoCo, realistic seed 1, circle RMS 13.7 mm
#: at 0.5 against 15.6 and 18.0 mm, line 5.9 against 10.4 and 15.4 mm.
PRIOR = 0.5
#: A ridge that stays, small against any sample count: keeps the fit regular where
#: the data cannot tell d0 and R d_b apart.
RIDGE = 1e-6
#: Parameters: d0 (3), d_b (3).
N_THETA = 6


def regressor(rotation: FloatArray) -> FloatArray:
    """Φ with d = Φ θ: [I, R], shape (..., 3, 6) for R (..., 3, 3)."""
    R = np.asarray(rotation, dtype=float)
    eye = np.broadcast_to(np.eye(3), R.shape)
    out: FloatArray = np.concatenate([eye, R], axis=-1)
    return out


class LoadOffset:
    """Exponentially weighted fit of d = d0 + R d_b (module docstring)."""

    def __init__(self, memory_ticks: float, max_offset_m: float, gate_m: float) -> None:
        if not (memory_ticks >= 1.0 and max_offset_m > 0.0 and gate_m > 0.0):
            raise ValueError(
                "LoadOffset: need memory_ticks >= 1, max_offset_m > 0 and gate_m > 0, got "
                f"{memory_ticks}, {max_offset_m}, {gate_m}"
            )
        self.forget = math.exp(-1.0 / memory_ticks)
        self.memory_ticks = memory_ticks
        self.max_offset_m = max_offset_m
        self.gate_m = gate_m
        #: Σ λ^age ΦᵀΦ and Σ λ^age Φᵀ r, after the prior.
        self._S = np.zeros((N_THETA, N_THETA))
        self._b = np.zeros(N_THETA)
        #: θ = [d0, d_b].
        self.theta = np.zeros(N_THETA)
        self.updates = 0
        self.rejected = 0
        self.reset()

    @property
    def d0(self) -> FloatArray:
        return self.theta[0:3]

    @property
    def d_body(self) -> FloatArray:
        return self.theta[3:6]

    def reset(self) -> None:
        """Back to θ = 0 with the start-up prior (:data:`PRIOR`)."""
        self._S[:] = PRIOR * self.memory_ticks * np.eye(N_THETA)
        self._b[:] = 0.0
        self.theta[:] = 0.0

    def update(self, residual_m: FloatArray, rotation: FloatArray) -> bool:
        """Learn from one tick's residual r = p_L − p̃_L at measured load rotation R.

        Returns False (and learns nothing) for non-finite input, or when r is more
        than ``gate_m`` from the offset already estimated, i.e. the load is that far
        from its reference: a fault or a transient, not a model error."""
        r, R = np.asarray(residual_m, dtype=float), np.asarray(rotation, dtype=float)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(R))):
            self.rejected += 1
            return False
        phi = regressor(R)
        if np.linalg.norm(r - phi @ self.theta) > self.gate_m:  # the load off its reference
            self.rejected += 1
            return False
        self._S = self.forget * self._S + phi.T @ phi
        self._b = self.forget * self._b + phi.T @ r
        self.theta = np.linalg.solve(self._S + RIDGE * np.eye(N_THETA), self._b)
        self.updates += 1
        return True

    def offset(self, rotation: FloatArray) -> FloatArray:
        """d at each of ``rotation`` (n, 3, 3) (or one (3, 3)), capped in norm."""
        d = regressor(rotation) @ self.theta
        norm = np.linalg.norm(d, axis=-1, keepdims=True)
        scale = np.minimum(1.0, self.max_offset_m / np.maximum(norm, 1e-12))
        out: FloatArray = d * scale
        return out
