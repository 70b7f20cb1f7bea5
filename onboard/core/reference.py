"""Reference trajectories of the load (paper §IV), analytic in time.

A trajectory maps time ``t`` [s since its start] to the desired load pose and
twist ``(p, q, v, ^L ω)`` of the paper's objective (§II-C) plus the linear
acceleration ``a``. Every derivative is closed form (no finite differences).
Conventions follow docs/design.md §2: world ENU, quaternions ``[w, x, y, z]``
body→world, ``ω`` in the load body frame. Before ``t = 0`` a trajectory holds
its start state; after ``duration_s`` it holds its final state at rest.

A trajectory is described by a JSON-serialisable :class:`TrajectorySpec`
(it travels over the ``reference`` topic, docs/design.md §6; every agent evaluates it
locally) and built with :func:`make_trajectory`, which validates it and fills
in the defaults below (paper §IV unless stated otherwise). Specs come from the
network, so the builder bounds every number: each parameter (vector
components too) has magnitude at most :data:`MAX_ABS_PARAM` (1e6) and the
lengths, speeds, durations and periods are at least
:data:`MIN_POSITIVE_PARAM` (1e-3); within these bounds every sample is finite
at every finite time.

Kinds and parameters (vectors are 3 floats, world frame):

``hover``
    ``position_m`` (**required**: a hover point is never guessed), ``yaw_rad=0``.
``line``
    Straight line (§IV-B.2, §IV-C(i)) ``start_m=[0, 0, 0.675]`` →
    ``end_m=[0, 5, 1]`` with the quintic minimum-jerk time scaling (zero
    velocity and acceleration at both ends) over ``duration_s=10``: the peak
    speed is 1.875·L/T ≈ 0.94 m/s for the paper's 5.01 m. ``yaw_rad=0``.
``spiral``
    Helix about the vertical axis through ``center_m=[0, 0, 0.675]`` (§IV-B.1),
    ``radius_m=1.5``, climbing at ``climb_mps=0.05`` and moving at
    ``speed_mps=1.5`` (the load speed; the helix pitch is fixed, so the speed
    is exactly ``speed_mps`` times the envelope). The speed rises smoothly
    over ``ramp_s=2`` and falls back to zero over the last ``ramp_s`` of
    ``duration_s=20``. Starts at ``center_m + [radius_m, 0, 0]``, counter-
    clockwise seen from above, ``yaw_rad=0``. The paper gives the speed, not
    the radius; at 1 m the 2.25 m/s² centripetal acceleration needs more
    cable tilt than the taut cables give (MuJoCo SITL: cables go slack, robots
    up to 12 cm off their circles), at 1.5 m it is 1.5 m/s².
``circle``
    Fast horizontal circle (§IV-C(iii)) ``center_m=[0, 0, 0.6]``,
    ``radius_m=1.3``, ``speed_mps=1.08``: the paper's robots reach 1.5 m/s on
    it, and the paper team's robots fly 0.51 m outside the load's path at
    α^d, so the load moves at 1.5·1.3/(1.3 + 0.51) m/s. Same envelope as the
    spiral (``ramp_s=2``, ``duration_s=20``, about 2.6 laps), start angle 0,
    ``yaw_rad=0``.
``yaw_rotation``
    Large yaw with smaller roll/pitch about ``position_m=[0, 0, 0.675]``
    (§IV-C(ii)): each Z-Y-X Euler angle is ``A·e(t)·sin(2π t / T)`` with
    ``yaw_amplitude_rad=π/2``, ``roll_amplitude_rad = pitch_amplitude_rad =
    10°``, ``yaw_period_s=12``, ``roll_period_s=6``, ``pitch_period_s=8``,
    around ``yaw_rad=0``; ``e`` is the same smooth envelope (``ramp_s=4``,
    ``duration_s=24``), so the motion starts and ends at rest. (With a 2 s
    ramp, A·ė adds up to 0.74 rad/s of yaw rate in the last 2 s; the MPC alone,
    on the kinematic plant, already lags that by 5.4°.)

The time scaling is one C2 quintic ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵``
(:func:`_smoothstep`): it is the line's progress and, via
:func:`_envelope`, the spiral/circle speed profile and the yaw-rotation
amplitude envelope.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.core import quaternion as quat

FloatArray = NDArray[np.float64]
ParamValue = float | list[float]
_Arrays = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


@dataclass(frozen=True)
class ReferenceSample:
    """Reference at one time (shapes (3,)/(4,)) or n times ((n, 3)/(n, 4))."""

    p: FloatArray  #: load position, world [m]
    q: FloatArray  #: load orientation, unit [w, x, y, z], body→world
    v: FloatArray  #: linear velocity, world [m/s]
    omega: FloatArray  #: angular velocity, load body frame [rad/s]
    a: FloatArray  #: linear acceleration, world [m/s²]


@dataclass(frozen=True)
class TrajectorySpec:
    """Wire description of a trajectory: ``kind`` plus named parameters.

    Values are normalised on construction to ``float`` or ``list[float]``
    (``ValueError`` naming the key otherwise); ranges, finiteness and defaults
    are checked by :func:`make_trajectory`.
    """

    kind: str
    params: Mapping[str, ParamValue]

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str):
            raise ValueError(f"kind: must be a string, got {self.kind!r}")
        if not isinstance(self.params, Mapping):
            raise ValueError(f"params: must be a mapping, got {type(self.params).__name__}")
        norm = {str(k): _normalise_value(str(k), v) for k, v in self.params.items()}
        object.__setattr__(self, "params", norm)

    def __hash__(self) -> int:
        return hash(self.to_json())

    def to_dict(self) -> dict[str, Any]:
        """Plain ``{"kind": ..., "params": {...}}`` (fresh copies)."""
        return {
            "kind": self.kind,
            "params": {k: list(v) if isinstance(v, list) else v for k, v in self.params.items()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrajectorySpec:
        """Inverse of :meth:`to_dict`; ``ValueError`` on a malformed dict."""
        if not isinstance(d, Mapping):
            raise ValueError(f"spec: must be a mapping, got {type(d).__name__}")
        extra = set(d) - {"kind", "params"}
        if extra:
            raise ValueError(f"{sorted(extra)[0]}: unknown spec field")
        if "kind" not in d:
            raise ValueError("kind: missing")
        return cls(kind=d["kind"], params=d.get("params", {}))

    def to_json(self) -> str:
        """Canonical JSON (sorted keys); ``ValueError`` for non-finite values."""
        return json.dumps(self.to_dict(), sort_keys=True, allow_nan=False)

    @classmethod
    def from_json(cls, s: str | bytes) -> TrajectorySpec:
        """Parse :meth:`to_json` output; ``ValueError`` on bad JSON or structure.

        Network input: any payload (not text, invalid UTF-8, nested too deeply,
        integers too large for a float) gives ``ValueError``, nothing else.
        """
        if not isinstance(s, str | bytes | bytearray):
            raise ValueError(f"spec: must be JSON text, got {type(s).__name__}")
        try:
            obj = json.loads(s)
        except RecursionError:
            raise ValueError("spec: not valid JSON: nested too deeply") from None
        return cls.from_dict(obj)


def _short(value: object) -> str:
    """``repr(value)``, cut to 60 characters (error messages quote network input)."""
    try:
        text = repr(value)
    except ValueError:  # an int too long for str() (sys.get_int_max_str_digits)
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 60 else text[:57] + "..."


def _normalise_value(key: str, value: object) -> ParamValue:
    def scalar(x: object) -> float:
        if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating):
            raise ValueError(f"{key}: must be a number or a list of numbers, got {_short(value)}")
        try:
            return float(x)
        except OverflowError:  # an int beyond the float range
            raise ValueError(f"{key}: must be finite, got an integer out of range") from None

    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, list | tuple):
        return [scalar(x) for x in value]
    return scalar(value)


class Trajectory(Protocol):
    """A load reference: analytic ``sample`` plus the spec that rebuilds it."""

    @property
    def duration_s(self) -> float:
        """End time [s]; ``math.inf`` for trajectories without an end."""
        ...

    @property
    def spec(self) -> TrajectorySpec:
        """Complete spec (defaults filled): ``make_trajectory(spec)`` rebuilds it."""
        ...

    def sample(self, t: ArrayLike) -> ReferenceSample:
        """Reference at time(s) ``t`` [s since start], scalar or 1-D."""
        ...


# --- shared time scaling ----------------------------------------------------


def _smoothstep(tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Quintic s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ with τ clamped to [0, 1].

    Returns ``(∫₀^τ s, s, s', s'')`` (derivatives w.r.t. τ); s is C2 across
    τ = 0 and τ = 1, and its integral continues with slope 1 beyond τ = 1.
    """
    x = np.clip(tau, 0.0, 1.0)
    x2 = x * x
    integral = x2 * x2 * (2.5 - 3.0 * x + x2) + np.maximum(tau - 1.0, 0.0)
    s = x2 * x * (10.0 - 15.0 * x + 6.0 * x2)
    ds = 30.0 * x2 * (1.0 - x) ** 2
    dds = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
    return integral, s, ds, dds


def _envelope(
    t: FloatArray, ramp_s: float, duration_s: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Envelope e(t) ∈ [0, 1]: 0 → 1 over [0, ramp], 1 → 0 over [T − ramp, T].

    Returns ``(∫₀^t e, e, ė, ë)``; ``duration_s = inf`` never ramps down.
    """
    i1, s1, d1, dd1 = _smoothstep(t / ramp_s)
    i2, s2, d2, dd2 = _smoothstep((t - duration_s + ramp_s) / ramp_s)
    return ramp_s * (i1 - i2), s1 - s2, (d1 - d2) / ramp_s, (dd1 - dd2) / ramp_s**2


# --- trajectories -------------------------------------------------------------


class _Base:
    """Common sampling: validate ``t``, evaluate vectorised, restore shape."""

    def __init__(self, spec: TrajectorySpec, duration_s: float) -> None:
        self._spec = spec
        self._duration_s = duration_s

    @property
    def spec(self) -> TrajectorySpec:
        return self._spec

    @property
    def duration_s(self) -> float:
        return self._duration_s

    def sample(self, t: ArrayLike) -> ReferenceSample:
        tt = np.asarray(t, dtype=float)
        if tt.ndim > 1:
            raise ValueError(f"t: must be a scalar or 1-D, got shape {tt.shape}")
        if not np.all(np.isfinite(tt)):
            raise ValueError("t: must be finite")
        # Outside [0, duration] every kind holds its start / final state: evaluating
        # there exactly keeps far times (t ~ 1e17 s) from losing it to rounding.
        out = self._eval(np.clip(np.atleast_1d(tt), 0.0, self._duration_s))
        if tt.ndim == 0:
            return ReferenceSample(*(x[0] for x in out))
        return ReferenceSample(*out)

    def _eval(self, t: FloatArray) -> _Arrays:
        raise NotImplementedError


def _fixed_attitude(n: int, yaw_rad: float) -> tuple[FloatArray, FloatArray]:
    return np.tile(quat.from_euler(0.0, 0.0, yaw_rad), (n, 1)), np.zeros((n, 3))


class _Hover(_Base):
    def __init__(self, spec: TrajectorySpec, position_m: list[float], yaw_rad: float) -> None:
        super().__init__(spec, math.inf)
        self._p, self._yaw = np.array(position_m), yaw_rad

    def _eval(self, t: FloatArray) -> _Arrays:
        q, zero = _fixed_attitude(t.size, self._yaw)
        return np.tile(self._p, (t.size, 1)), q, zero, zero.copy(), zero.copy()


class _Line(_Base):
    def __init__(
        self,
        spec: TrajectorySpec,
        start_m: list[float],
        end_m: list[float],
        duration_s: float,
        yaw_rad: float,
    ) -> None:
        super().__init__(spec, duration_s)
        self._p0, self._dp, self._yaw = np.array(start_m), np.subtract(end_m, start_m), yaw_rad

    def _eval(self, t: FloatArray) -> _Arrays:
        T = self._duration_s
        _, s, ds, dds = _smoothstep(t / T)
        q, omega = _fixed_attitude(t.size, self._yaw)
        d = self._dp
        return self._p0 + np.outer(s, d), q, np.outer(ds / T, d), omega, np.outer(dds / T**2, d)


class _Helix(_Base):
    """Spiral (and, with zero climb, circle): speed = speed_mps·e(t)."""

    def __init__(
        self,
        spec: TrajectorySpec,
        center_m: list[float],
        radius_m: float,
        speed_mps: float,
        ramp_s: float,
        duration_s: float,
        yaw_rad: float,
        climb_mps: float = 0.0,
    ) -> None:
        super().__init__(spec, duration_s)
        self._c, self._r, self._ramp, self._yaw = np.array(center_m), radius_m, ramp_s, yaw_rad
        self._climb = climb_mps
        self._rate = math.sqrt(speed_mps**2 - climb_mps**2) / radius_m  # full angular rate

    def _eval(self, t: FloatArray) -> _Arrays:
        E, e, de, _ = _envelope(t, self._ramp, self._duration_s)
        th, dth, ddth = self._rate * E, self._rate * e, self._rate * de
        c, s, r, k = np.cos(th), np.sin(th), self._r, self._climb
        p = self._c + np.column_stack([r * c, r * s, k * E])
        v = np.column_stack([-r * s * dth, r * c * dth, k * e])
        a = np.column_stack([-r * (s * ddth + c * dth**2), r * (c * ddth - s * dth**2), k * de])
        q, omega = _fixed_attitude(t.size, self._yaw)
        return p, q, v, omega, a


class _YawRotation(_Base):
    """Z-Y-X Euler angles A·e(t)·sin(2πt/T); ω from the Euler-rate matrix."""

    def __init__(self, spec: TrajectorySpec, position_m: list[float], **k: float) -> None:
        super().__init__(spec, k["duration_s"])
        self._p, self._ramp, self._yaw0 = np.array(position_m), k["ramp_s"], k["yaw_rad"]
        names = ("roll", "pitch", "yaw")
        self._amp = np.array([k[f"{n}_amplitude_rad"] for n in names])
        self._w = np.array([2.0 * math.pi / k[f"{n}_period_s"] for n in names])

    def _eval(self, t: FloatArray) -> _Arrays:
        _, e, de, _ = _envelope(t, self._ramp, self._duration_s)
        ph = np.outer(t, self._w)
        ang = self._amp * e[:, None] * np.sin(ph)
        rate = self._amp * (de[:, None] * np.sin(ph) + e[:, None] * self._w * np.cos(ph))
        roll, pitch = ang[:, 0], ang[:, 1]
        yaw = ang[:, 2] + self._yaw0
        dr, dp, dy = rate.T
        sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
        omega = np.column_stack([dr - sp * dy, cr * dp + sr * cp * dy, -sr * dp + cr * cp * dy])
        rpy = zip(roll.tolist(), pitch.tolist(), yaw.tolist(), strict=True)
        q = np.array([quat.from_euler(r, p, y) for r, p, y in rpy])
        zero = np.zeros((t.size, 3))
        return np.tile(self._p, (t.size, 1)), q.reshape(-1, 4), zero, omega, zero.copy()


# --- specs ----------------------------------------------------------------------

_DEG10 = math.radians(10.0)
_REQUIRED = None
#: kind → {param: default} (``None`` = required); list defaults mark 3-vectors.
_DEFAULTS: dict[str, dict[str, ParamValue | None]] = {
    "hover": {"position_m": _REQUIRED, "yaw_rad": 0.0},
    "line": {"start_m": [0.0, 0.0, 0.675], "end_m": [0.0, 5.0, 1.0], "duration_s": 10.0,
             "yaw_rad": 0.0},
    "spiral": {"center_m": [0.0, 0.0, 0.675], "radius_m": 1.5, "climb_mps": 0.05,
               "speed_mps": 1.5, "ramp_s": 2.0, "duration_s": 20.0, "yaw_rad": 0.0},
    "circle": {"center_m": [0.0, 0.0, 0.6], "radius_m": 1.3, "speed_mps": 1.08, "ramp_s": 2.0,
               "duration_s": 20.0, "yaw_rad": 0.0},
    "yaw_rotation": {"position_m": [0.0, 0.0, 0.675], "yaw_amplitude_rad": math.pi / 2,
                     "roll_amplitude_rad": _DEG10, "pitch_amplitude_rad": _DEG10,
                     "yaw_period_s": 12.0, "roll_period_s": 6.0, "pitch_period_s": 8.0,
                     "ramp_s": 4.0, "duration_s": 24.0, "yaw_rad": 0.0},
}  # fmt: skip
_VECTORS = {"position_m", "start_m", "end_m", "center_m"}
#: Every parameter (each vector component too) is at most this in magnitude.
MAX_ABS_PARAM = 1e6
#: Lengths, speeds, durations and periods are at least this [m, m/s, s].
MIN_POSITIVE_PARAM = 1e-3
_POSITIVE = {"duration_s", "radius_m", "speed_mps", "ramp_s"} | {
    f"{n}_period_s" for n in ("roll", "pitch", "yaw")
}

_BUILDERS: dict[str, Callable[..., _Base]] = {
    "hover": _Hover,
    "line": _Line,
    "spiral": _Helix,
    "circle": _Helix,
    "yaw_rotation": _YawRotation,
}


def make_trajectory(spec: TrajectorySpec) -> Trajectory:
    """Validate ``spec``, fill its defaults and build the trajectory (§IV).

    Raises ``ValueError`` whose message starts with ``<kind>.<param>`` for an
    unknown, missing, mis-shaped, non-finite or out-of-range parameter, or
    with ``kind`` for an unknown kind. The result's ``spec`` is complete.
    """
    if spec.kind not in _DEFAULTS:
        raise ValueError(f"kind: unknown trajectory kind {spec.kind!r}, expected {list(_DEFAULTS)}")
    defaults = _DEFAULTS[spec.kind]
    for key in spec.params:
        if key not in defaults:
            raise ValueError(f"{spec.kind}.{key}: unknown parameter, expected {list(defaults)}")
    params: dict[str, ParamValue] = {}
    for key, default in defaults.items():
        value = spec.params.get(key, default)
        name = f"{spec.kind}.{key}"
        if value is None:
            raise ValueError(f"{name}: missing required parameter")
        if isinstance(value, list) != (key in _VECTORS) or (
            isinstance(value, list) and len(value) != 3
        ):
            want = "a list of 3 numbers" if key in _VECTORS else "a number"
            raise ValueError(f"{name}: must be {want}, got {_short(value)}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{name}: must be finite, got {_short(value)}")
        if key in _POSITIVE and not (isinstance(value, float) and value > 0.0):
            raise ValueError(f"{name}: must be > 0, got {_short(value)}")
        if key in _POSITIVE and isinstance(value, float) and value < MIN_POSITIVE_PARAM:
            raise ValueError(f"{name}: must be >= {MIN_POSITIVE_PARAM:g}, got {value!r}")
        if float(np.max(np.abs(value))) > MAX_ABS_PARAM:
            raise ValueError(f"{name}: magnitude must be <= {MAX_ABS_PARAM:g}, got {_short(value)}")
        params[key] = value
    _check_ranges(spec.kind, params)
    full = TrajectorySpec(spec.kind, params)
    return _BUILDERS[spec.kind](full, **params)


def _check_ranges(kind: str, p: Mapping[str, Any]) -> None:
    if "climb_mps" in p and not abs(p["climb_mps"]) < p["speed_mps"]:
        raise ValueError(f"{kind}.climb_mps: |climb| must be < speed_mps, got {p['climb_mps']}")
    if kind in ("spiral", "circle", "yaw_rotation") and p["duration_s"] < 2.0 * p["ramp_s"]:
        raise ValueError(f"{kind}.duration_s: must be >= 2·ramp_s, got {p['duration_s']}")
    if kind == "yaw_rotation" and not abs(p["pitch_amplitude_rad"]) < math.pi / 2:
        raise ValueError(f"{kind}.pitch_amplitude_rad: |pitch| must be < π/2 (gimbal lock)")


def sample_horizon(traj: Trajectory, t0: float, dt: float, n: int) -> ReferenceSample:
    """Samples at ``t0 + k·dt``, k = 0..n−1 (one vectorised call; shapes (n, ·))."""
    if n < 0 or not (math.isfinite(t0) and math.isfinite(dt)):
        raise ValueError(f"sample_horizon: need finite t0, dt and n >= 0, got {t0}, {dt}, {n}")
    return traj.sample(t0 + dt * np.arange(n, dtype=float))


#: The coordinated landing's descent (docs/design.md §7): peak speed [m/s], shortest
#: duration [s], and how far from when it is decided it starts [s] (every agent hears
#: of it first, and holds where it is until then).
DESCENT_PEAK_MPS = 0.25
DESCENT_MIN_S = 3.0
DESCENT_START_IN_S = 1.0


def descent_spec(load_p: ArrayLike, load_q: ArrayLike, rest_z_m: float) -> TrajectorySpec:
    """The coordinated landing's descent: a ``line`` straight down from the load's pose
    to its resting height ``rest_z_m``, yaw kept, minimum-jerk at :data:`DESCENT_PEAK_MPS`
    peak (1.875·L/T)."""
    p = np.asarray(load_p, dtype=float)
    end = p.copy()
    end[2] = rest_z_m
    drop = max(0.0, float(p[2] - rest_z_m))
    yaw = float(quat.to_euler(np.asarray(load_q, dtype=float))[2])
    duration = max(DESCENT_MIN_S, 1.875 * drop / DESCENT_PEAK_MPS)
    return TrajectorySpec(
        "line",
        {"start_m": p.tolist(), "end_m": end.tolist(), "duration_s": duration, "yaw_rad": yaw},
    )
