"""Load-state estimator and cable state (docs/design.md §3, §6, §8; paper §II-B).

The onboard service receives the load's motion-capture pose samples
(``mocap/load``, docs/design.md §6: capture time ``t``, position ``p`` world ENU,
quaternion ``q`` ``[w, x, y, z]`` body→world) at ~120 Hz, late, noisy, with
dropouts and possibly out of order or duplicated. :class:`LoadEstimator` turns
them into the load pose **and twist** (v_L in the world frame, ^L ω_L in the
load body frame, docs/design.md §2) at any query time, compensating the latency.
:func:`cable_state` then gives robot i's cable angle α_i and rate ω_αi from
the load estimate and the robot's own state, inverting (4) and (6).

Method: sliding-window least squares
------------------------------------
The accepted samples of the last ``window_s`` seconds (default 0.08 s, ~10
samples at 120 Hz) are kept sorted by capture time; let t_n be the newest and
τ_k = t_k − t_n ≤ 0.

- Position: fit p(τ) = a + b τ (+ c τ² when ``degree=2``) by least squares;
  p̂ = a and v̂_L = b at t_n.
- Orientation: express every sample relative to the newest one by the log map,
  φ_k = log(q_nᶜ ⊗ q_k), so that q_k = q_n ⊗ exp(φ_k). For a constant body rate
  the kinematics (2) give φ_k = ^L ω τ_k exactly, so fitting
  φ(τ) = φ₀ + w τ (+ c τ²) yields the smoothed orientation q̂ = q_n ⊗ exp(φ₀)
  and the body rate ^L ω̂ = J_r(φ₀) w ≈ w − ½ φ₀ × w (right Jacobian of the
  exponential to first order; φ₀ is noise-sized).
- Latency compensation: the pose is propagated from t_n to the query time with
  the estimated twist held constant, with the exact step of (2)
  (:func:`onboard.core.model.discretize_load`: p + v Δ, q ⊗ exp(ω Δ / 2)), for at
  most ``max_extrapolation_s`` (default 0.1 s); beyond that the estimate is
  refused (``None``) and the caller treats the load as unobserved.

The default ``degree=1`` is chosen for robustness: the noise gain of the slope
is ~4× lower than with a quadratic, at the price of a lag bias of about
acceleration × (window/2 + latency) on the twist (≈ 1 cm/s per 0.2 m/s² with
the defaults and 15 ms latency); ``degree=2`` removes that bias for clean,
fast-accelerating data. The fit is stateless over the window, so it is
insensitive to the arrival order of samples and recovers by itself after a
dropout.

Sample hygiene (each counted in :attr:`LoadEstimator.counters`):
non-finite or mis-shaped samples, non-unit quaternions, duplicates (same
capture time), samples older than ``newest − window_s`` and, optionally,
samples stamped in the future are rejected, and so are jumps farther than the
load can have moved since its neighbour in time (:mod:`onboard.core.gate`, the
MoCap bridge's gate); late samples inside the window are
inserted in time order (``reordered``); a quaternion whose sign flipped with
respect to its neighbour in time is negated (``sign_flip``) so the stored
samples stay in one continuous hemisphere (q and −q are the same rotation).

Pure NumPy: no asyncio, MAVSDK or Zenoh (docs/design.md §10). Not thread-safe; the
service calls it from its event loop only.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.config import CableCircle
from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.gate import JumpGate
from onboard.core.mpc import LoadMeasurement, RobotMeasurement

FloatArray = NDArray[np.float64]

#: Two samples whose capture times differ by at most this are the same sample [s].
DUPLICATE_TOLERANCE_S = 1e-6
#: Quaternions whose norm is outside 1 ± this are rejected (inside, normalised).
QUATERNION_NORM_TOLERANCE = 0.05

#: Estimates whose position leaves this box are refused [m] (the wire bound of
#: positions, :data:`onboard.protocol.messages.MAX_ABS_POSITION_M`).
MAX_ABS_POSITION_M = 1e4

#: The load's jump gate: the bridge's defaults (a load carried at a few m/s).
DEFAULT_GATE = JumpGate()
#: Keys of :attr:`LoadEstimator.counters`.
COUNTER_KEYS: tuple[str, ...] = (
    "accepted",
    "malformed",
    "non_finite",
    "bad_quaternion",
    "duplicate",
    "too_old",
    "future",
    "jump",
    "reordered",
    "sign_flip",
)


@dataclass(frozen=True)
class LoadEstimate:
    """Load state at ``t_s`` (docs/design.md §2 frames).

    ``v`` is v_L in the world frame, ``omega_body`` is ^L ω_L in the load body
    frame, ``age_s`` = ``t_s`` − capture time of the newest sample used (the
    extrapolated span), ``n_samples`` the number of samples in the fit.
    """

    t_s: float
    p: FloatArray
    q: FloatArray
    v: FloatArray
    omega_body: FloatArray
    age_s: float
    n_samples: int


#: One stored sample: p (3 floats, world ENU) then q (4 floats, unit, [w, x, y, z]).
_Pose = tuple[float, float, float, float, float, float, float]


@dataclass(frozen=True)
class _Fit:
    """Window fit at the newest sample time ``t``."""

    t: float
    p: FloatArray
    q: FloatArray
    v: FloatArray
    omega_body: FloatArray
    n: int


class LoadEstimator:
    """Load pose and twist from MoCap pose samples (module docstring: method).

    Parameters
    ----------
    window_s:
        Length of the sliding fit window behind the newest sample [s].
    max_extrapolation_s:
        Longest span the estimate is propagated past the newest sample [s];
        :meth:`estimate` returns ``None`` beyond it (also before it by more).
    degree:
        Polynomial degree of the fits in time: 1 (constant twist, default) or 2.
    min_samples:
        Fewest samples in the window for an estimate (≥ 2, and > ``degree``
        for the full degree; fewer samples lower the degree).
    max_future_s:
        With ``add(..., t_receive_s=...)``, samples stamped more than this after
        their reception time are rejected (clock error) [s].
    gate:
        A sample the load cannot have reached from its neighbour in time
        (:class:`~onboard.core.gate.JumpGate`) is rejected (``jump``) while that
        neighbour is at most ``max_extrapolation_s`` away in time; after a longer
        gap the next sample is taken (a ghost accepted first locks the true poses
        out for that long at most). None: no gate.
    """

    def __init__(
        self,
        window_s: float = 0.08,
        max_extrapolation_s: float = 0.1,
        *,
        degree: int = 1,
        min_samples: int = 3,
        max_future_s: float = 0.05,
        gate: JumpGate | None = DEFAULT_GATE,
    ) -> None:
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s: must be > 0, got {window_s!r}")
        if not (math.isfinite(max_extrapolation_s) and max_extrapolation_s >= 0):
            raise ValueError(f"max_extrapolation_s: must be >= 0, got {max_extrapolation_s!r}")
        if degree not in (1, 2):
            raise ValueError(f"degree: must be 1 or 2, got {degree!r}")
        if min_samples < 2:
            raise ValueError(f"min_samples: must be >= 2, got {min_samples!r}")
        if not (math.isfinite(max_future_s) and max_future_s >= 0):
            raise ValueError(f"max_future_s: must be >= 0, got {max_future_s!r}")
        self.window_s = float(window_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.degree = degree
        self.min_samples = min_samples
        self.max_future_s = float(max_future_s)
        self.gate = gate
        # sorted by capture time; plain floats: a tick and every sample touch them, and
        # numpy's per-call cost on 3- and 4-vectors exceeds the arithmetic
        self._times: list[float] = []
        self._poses: list[_Pose] = []
        self._counters = dict.fromkeys(COUNTER_KEYS, 0)
        self._fit: _Fit | None = None
        self._fit_valid = False

    # --- input ---------------------------------------------------------------------

    def add(
        self, t_sample_s: float, p: ArrayLike, q: ArrayLike, t_receive_s: float | None = None
    ) -> bool:
        """Offer one pose sample; returns whether it was accepted.

        ``t_sample_s`` is the capture time (UNIX s), ``p`` the position (world
        ENU, m), ``q`` the orientation ``[w, x, y, z]`` body→world. Never
        raises on bad data: rejections are counted in :attr:`counters`.
        """
        try:
            t = float(t_sample_s)
            pl = np.asarray(p, dtype=float).ravel().tolist()
            ql = np.asarray(q, dtype=float).ravel().tolist()
        except (TypeError, ValueError, OverflowError):  # OverflowError: int beyond float
            return self._reject("malformed")
        if len(pl) != 3 or len(ql) != 4:
            return self._reject("malformed")
        if not (math.isfinite(t) and all(map(math.isfinite, pl + ql))):
            return self._reject("non_finite")
        norm = math.hypot(*ql)
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            return self._reject("bad_quaternion")
        ql = [x / norm for x in ql]
        if (
            t_receive_s is not None
            and math.isfinite(t_receive_s)
            and t > t_receive_s + self.max_future_s
        ):
            return self._reject("future")

        times = self._times
        if times and t < times[-1] - self.window_s:
            return self._reject("too_old")
        k = bisect.bisect_left(times, t)
        for j in (k - 1, k):
            if 0 <= j < len(times) and abs(times[j] - t) <= DUPLICATE_TOLERANCE_S:
                return self._reject("duplicate")
        if times and self.gate is not None and self._jumped(k, t, pl, ql):
            return self._reject("jump")
        if times:
            # Hemisphere of the neighbour in time (the stored samples are continuous).
            neighbour = self._poses[k - 1] if k > 0 else self._poses[0]
            if sum(a * b for a, b in zip(neighbour[3:], ql, strict=True)) < 0.0:
                ql = [-x for x in ql]
                self._counters["sign_flip"] += 1
            if k < len(times):
                self._counters["reordered"] += 1
        times.insert(k, t)
        self._poses.insert(k, (pl[0], pl[1], pl[2], ql[0], ql[1], ql[2], ql[3]))
        self._prune()
        self._counters["accepted"] += 1
        self._fit_valid = False
        return True

    def _jumped(self, k: int, t: float, p: list[float], q: list[float]) -> bool:
        """Whether the sample at insertion index ``k`` is out of reach of its nearest
        neighbour in time, when that one is recent enough to judge by."""
        assert self.gate is not None
        near = [j for j in (k - 1, k) if 0 <= j < len(self._times)]
        j = min(near, key=lambda j: abs(self._times[j] - t))
        if abs(self._times[j] - t) > self.max_extrapolation_s:
            return False
        ref = self._poses[j]
        return not self.gate.reachable(t - self._times[j], ref[:3], ref[3:], p, q)

    def reset(self) -> None:
        """Forget every sample (counters are kept)."""
        self._poses.clear()
        self._times.clear()
        self._fit_valid = False
        self._fit = None

    # --- queries -------------------------------------------------------------------

    @property
    def counters(self) -> dict[str, int]:
        """Accepted / rejected / corrected sample counts (a copy), keys :data:`COUNTER_KEYS`."""
        return dict(self._counters)

    @property
    def newest_time_s(self) -> float | None:
        """Capture time of the newest accepted sample, ``None`` before the first."""
        return self._times[-1] if self._times else None

    @property
    def newest_position(self) -> FloatArray | None:
        """Position of the newest accepted sample as captured (no fit, no extrapolation),
        ``None`` before the first: where a load resting on the ground lies."""
        return np.array(self._poses[-1][:3]) if self._poses else None

    @property
    def n_samples(self) -> int:
        """Samples currently in the window."""
        return len(self._poses)

    def stale(self, t_now: float, timeout_s: float) -> bool:
        """MoCap-timeout fault of docs/design.md §8.

        True when no accepted sample was captured in the last ``timeout_s``, and
        before the first sample. Rejected samples do not refresh it.
        """
        newest = self.newest_time_s
        return newest is None or not (t_now - newest <= timeout_s)

    def estimate(self, t_query_s: float) -> LoadEstimate | None:
        """Load pose and twist at ``t_query_s``, or ``None``.

        ``None`` when the window holds fewer than ``min_samples`` samples,
        when ``t_query_s`` is more than ``max_extrapolation_s`` away from the
        newest sample (stale: do not control on it), or when the propagated
        position leaves ±:data:`MAX_ABS_POSITION_M` (samples jumping across the
        workspace: no load moves so, and no message could carry the result).
        """
        fit = self._current_fit()
        if fit is None:
            return None
        dt = float(t_query_s) - fit.t
        if not (abs(dt) <= self.max_extrapolation_s):
            return None
        p, q = model.discretize_load(fit.p, fit.q, fit.v, fit.omega_body, dt)
        if not float(np.max(np.abs(p))) <= MAX_ABS_POSITION_M:
            return None
        return LoadEstimate(
            t_s=float(t_query_s),
            p=p,
            q=quat.normalize(q),
            v=fit.v.copy(),
            omega_body=fit.omega_body.copy(),
            age_s=dt,
            n_samples=fit.n,
        )

    # --- internals -----------------------------------------------------------------

    def _reject(self, reason: str) -> bool:
        self._counters[reason] += 1
        return False

    def _prune(self) -> None:
        cut = bisect.bisect_left(self._times, self._times[-1] - self.window_s)
        if cut:
            del self._times[:cut]
            del self._poses[:cut]

    def _current_fit(self) -> _Fit | None:
        if not self._fit_valid:
            self._fit = self._compute_fit()
            self._fit_valid = True
        return self._fit

    def _compute_fit(self) -> _Fit | None:
        n = len(self._poses)
        if n < self.min_samples:
            return None
        poses = np.array(self._poses)
        t_new, q_new = self._times[-1], poses[-1, 3:7]
        # Time scaled by the window for conditioning: s = τ / window ∈ [−1, 0].
        s = (np.array(self._times) - t_new) / self.window_s
        deg = min(self.degree, n - 1)
        Y = np.empty((n, 6))
        Y[:, 0:3] = poses[:, 0:3]
        Y[:, 3:6] = quat.log_map(quat.multiply(quat.conjugate(q_new), poses[:, 3:7]))
        coef = _polyfit(s, Y, deg)
        p0, v = coef[0, 0:3], coef[1, 0:3] / self.window_s
        phi0, w = coef[0, 3:6], coef[1, 3:6] / self.window_s
        q = quat.normalize(quat.multiply(q_new, quat.exp_map(phi0)))
        omega = w - 0.5 * quat.cross(phi0, w)
        return _Fit(t=t_new, p=p0, q=q, v=v, omega_body=omega, n=n)


def _polyfit(s: FloatArray, Y: FloatArray, degree: int) -> FloatArray:
    """Least-squares coefficients (degree + 1, m) of Y(s) = Σ_d c_d s^d, column by column.

    A straight line in closed form (the default fit, every tick: a fifth of
    ``np.linalg.lstsq``'s time on ten samples); higher degrees by least squares.
    """
    if degree == 1:
        s_mean = float(s.mean())
        ds = s - s_mean
        y_mean = Y.mean(axis=0)
        slope = (ds @ (Y - y_mean)) / float(ds @ ds)
        return np.vstack([y_mean - slope * s_mean, slope])
    A = np.vander(s, degree + 1, increasing=True)
    return np.asarray(np.linalg.lstsq(A, Y, rcond=None)[0], dtype=float)


def cable_state(
    circle: CableCircle, load: LoadEstimate, p_robot: ArrayLike, v_robot: ArrayLike
) -> tuple[float, float]:
    """Robot i's cable angle α_i and rate ω_αi (docs/design.md §3).

    α_i: R_Lᵀ(p_i − p_L) − m_i projected on (e_i, f_i), atan2
    (:meth:`CableCircle.angle`). ω_αi from the velocity map (6),
    v_i = v_L − R_L [^L p_i]_× ^L ω_L + R_L t_i ω_αi, solved for ω_αi in least
    squares: the robot's velocity relative to the motion of the load point at
    ^L p_i(α_i), in the load frame, u = R_Lᵀ(v_i − v_L) − ^L ω_L × ^L p_i, is
    projected on the circle tangent, ω_αi = t_i·u / |t_i|². Exact for states
    that satisfy (4) and (6).
    """
    R = quat.to_rotation_matrix(load.q)
    p_rel = R.T @ (np.asarray(p_robot, dtype=float) - load.p)
    alpha = circle.angle(p_rel)
    p_on_circle = circle.point(alpha)
    tangent = circle.tangent(alpha)
    u = R.T @ (np.asarray(v_robot, dtype=float) - load.v) - quat.cross(load.omega_body, p_on_circle)
    omega_alpha = float(tangent @ u) / float(tangent @ tangent)
    return alpha, omega_alpha


def agent_measurement(
    circle: CableCircle, load_estimate: LoadEstimate, p_robot: ArrayLike, v_robot: ArrayLike
) -> tuple[LoadMeasurement, RobotMeasurement]:
    """The controller's measured state (:mod:`onboard.core.mpc`) from the load estimate.

    Load: the estimated pose (p_L, q_L); robot: its own position and velocity
    (autopilot telemetry, world ENU) with α_i from :func:`cable_state`.
    """
    p = np.array(p_robot, dtype=float).reshape(3)
    v = np.array(v_robot, dtype=float).reshape(3)
    alpha, _ = cable_state(circle, load_estimate, p, v)
    return (
        LoadMeasurement(load_estimate.p.copy(), load_estimate.q.copy()),
        RobotMeasurement(p, v, alpha),
    )
