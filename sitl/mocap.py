"""Motion-capture emulator and ground truth over Zenoh (DESIGN §6, §9).

Topics, under ``flycrane/<team>/``:

- ``mocap/load``, ``mocap/uav<i>`` — one **pose sample** per body at
  ``MocapConfig.rate_hz`` (default 120 Hz), with configurable latency (a delay
  buffer, so late and out-of-order delivery are possible with jitter),
  Gaussian noise (seeded :class:`numpy.random.Generator`) and dropouts.
- ``sim/truth`` — the ground-truth world state at ~100 Hz.

Pose sample wire format (version 1), UTF-8 JSON object with exactly three keys::

    {"t": 1718000000.123456, "p": [x, y, z], "q": [w, x, y, z]}

- ``t``: capture time, UNIX seconds (float). In SITL it is the wall-clock
  time that corresponds to the simulation instant of the capture.
- ``p``: position of the body frame origin, world ENU, metres.
- ``q``: unit quaternion ``[w, x, y, z]``, body (FLU) → world (ENU).

:func:`encode_pose_sample` / :func:`decode_pose_sample` are pure (no Zenoh)
so the onboard side can reuse them; the decoder validates size, keys,
finiteness and ranges and raises :class:`PoseSampleError` (a ValueError).
They belong in ``onboard/codecs.py`` once that module exists; until then they
live here.

Ground truth wire format, UTF-8 JSON::

    {"t": unix_s, "sim_time_s": s,
     "bodies": {"load": {"p": [...], "q": [...], "v": [...], "w": [...]},
                "uav0": {...}, ...},
     "extra": {...}}

``v`` is the world-frame velocity [m/s], ``w`` the body-frame angular
velocity [rad/s]; ``extra`` carries simulator specifics (e.g. cable tensions).
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard import quaternion as quat

FloatArray = NDArray[np.float64]
logger = logging.getLogger(__name__)

KEY_PREFIX = "flycrane"
#: Largest pose-sample payload accepted by the decoder [bytes].
MAX_POSE_SAMPLE_BYTES = 1024
#: Positions beyond this are rejected by the decoder [m].
MAX_ABS_POSITION_M = 1e4
#: Quaternion norms outside 1 ± this are rejected (inside, they are normalised).
QUATERNION_NORM_TOLERANCE = 1e-3


# --- pose sample codec (pure) -------------------------------------------------------


class PoseSampleError(ValueError):
    """A pose sample payload is malformed."""


@dataclass(frozen=True)
class PoseSample:
    """One MoCap measurement of one rigid body (see the module docstring)."""

    t: float
    p: FloatArray
    q: FloatArray


def encode_pose_sample(sample: PoseSample) -> bytes:
    """Serialise a pose sample (JSON, version 1)."""
    payload = {
        "t": float(sample.t),
        "p": [float(x) for x in sample.p],
        "q": [float(x) for x in sample.q],
    }
    return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode("utf-8")


def decode_pose_sample(payload: bytes | bytearray | memoryview | str) -> PoseSample:
    """Parse and validate a pose sample; raises :class:`PoseSampleError`."""
    if isinstance(payload, str):
        payload = payload.encode("utf-8")
    raw = bytes(payload)
    if len(raw) > MAX_POSE_SAMPLE_BYTES:
        raise PoseSampleError(f"payload too large ({len(raw)} bytes)")
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PoseSampleError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise PoseSampleError("not a JSON object")
    if set(obj) != {"t", "p", "q"}:
        raise PoseSampleError(f"keys must be exactly t, p, q; got {sorted(obj)}")
    t = obj["t"]
    if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
        raise PoseSampleError(f"t: must be a finite number >= 0, got {t!r}")
    p = _number_list(obj["p"], 3, "p")
    if np.any(np.abs(p) > MAX_ABS_POSITION_M):
        raise PoseSampleError(f"p: out of range, got {p.tolist()}")
    q = _number_list(obj["q"], 4, "q")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise PoseSampleError(f"q: not a unit quaternion (norm {norm:.6g})")
    return PoseSample(float(t), p, q / norm)


def _number_list(value: Any, n: int, key: str) -> FloatArray:
    if not isinstance(value, list) or len(value) != n:
        raise PoseSampleError(f"{key}: must be a list of {n} numbers")
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in value):
        raise PoseSampleError(f"{key}: must be a list of {n} numbers")
    arr = np.array(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise PoseSampleError(f"{key}: must be finite")
    return arr


def mocap_key(team: str, body: str) -> str:
    """``flycrane/<team>/mocap/<body>``."""
    return f"{KEY_PREFIX}/{team}/mocap/{body}"


def truth_key(team: str) -> str:
    """``flycrane/<team>/sim/truth``."""
    return f"{KEY_PREFIX}/{team}/sim/truth"


# --- ground truth codec ---------------------------------------------------------------


@dataclass(frozen=True)
class BodyState:
    """Ground truth of one body (world ENU; ``w`` in the body frame)."""

    p: FloatArray
    q: FloatArray
    v: FloatArray = field(default_factory=lambda: np.zeros(3))
    w: FloatArray = field(default_factory=lambda: np.zeros(3))


def encode_truth(
    t_unix: float,
    sim_time_s: float,
    bodies: Mapping[str, BodyState],
    extra: Mapping[str, Any] | None = None,
) -> bytes:
    """Serialise a ground-truth snapshot (JSON)."""
    payload = {
        "t": float(t_unix),
        "sim_time_s": float(sim_time_s),
        "bodies": {
            name: {
                "p": _floats(b.p),
                "q": _floats(b.q),
                "v": _floats(b.v),
                "w": _floats(b.w),
            }
            for name, b in bodies.items()
        },
        "extra": dict(extra or {}),
    }
    return json.dumps(payload, separators=(",", ":")).encode("utf-8")


def decode_truth(payload: bytes | str) -> tuple[float, float, dict[str, BodyState]]:
    """Inverse of :func:`encode_truth` (``extra`` is dropped); raises ValueError."""
    obj = json.loads(payload)
    bodies = {
        name: BodyState(
            np.array(b["p"], dtype=float),
            np.array(b["q"], dtype=float),
            np.array(b["v"], dtype=float),
            np.array(b["w"], dtype=float),
        )
        for name, b in obj["bodies"].items()
    }
    return float(obj["t"]), float(obj["sim_time_s"]), bodies


def _floats(a: ArrayLike) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).ravel()]


# --- emulator (sans-IO) ---------------------------------------------------------------


@dataclass(frozen=True)
class MocapConfig:
    """MoCap emulation parameters."""

    #: Sample rate per body [Hz].
    rate_hz: float = 120.0
    #: Delay between capture and delivery [s] (simulation time).
    latency_s: float = 0.005
    #: Extra delay, uniform in [0, jitter] per sample [s]; > 1/rate reorders samples.
    latency_jitter_s: float = 0.0
    #: Position noise, standard deviation per axis [m].
    position_noise_m: float = 0.0005
    #: Orientation noise, standard deviation per axis of the body-frame rotation vector [rad].
    orientation_noise_rad: float = 0.002
    #: Probability that one body's sample is lost.
    dropout_probability: float = 0.0
    #: Ground-truth publication rate [Hz].
    truth_rate_hz: float = 100.0

    def __post_init__(self) -> None:
        for key in ("rate_hz", "truth_rate_hz"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key}: must be > 0, got {value!r}")
        for key in ("latency_s", "latency_jitter_s", "position_noise_m", "orientation_noise_rad"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{key}: must be >= 0, got {value!r}")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ValueError(
                f"dropout_probability: must be in [0, 1], got {self.dropout_probability!r}"
            )


@dataclass
class MocapStats:
    captured: int = 0
    dropped: int = 0
    delivered: int = 0


class MocapEmulator:
    """Samples body poses on its own clock, corrupts them and delays them.

    Call :meth:`update` often (faster than ``rate_hz``) with the simulation
    time, the matching UNIX time and the current true poses; it returns the
    samples whose delivery time has come, as ``(body, PoseSample)`` pairs.
    """

    def __init__(self, config: MocapConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.stats = MocapStats()
        self._rng = rng
        self._next_capture_s: float | None = None
        self._queue: list[tuple[float, int, str, PoseSample]] = []
        self._order = itertools.count()

    def update(
        self,
        now_s: float,
        unix_s: float,
        bodies: Mapping[str, BodyState] | Callable[[], Mapping[str, BodyState]],
    ) -> list[tuple[str, PoseSample]]:
        """Capture if a sample is due, then return what is due for delivery.

        ``bodies`` may be a callable, evaluated only when a capture is due.
        """
        cfg = self.config
        period = 1.0 / cfg.rate_hz
        if self._next_capture_s is None or now_s >= self._next_capture_s:
            self._capture(now_s, unix_s, bodies() if callable(bodies) else bodies)
            nxt = (self._next_capture_s if self._next_capture_s is not None else now_s) + period
            self._next_capture_s = nxt if nxt > now_s else now_s + period
        out: list[tuple[str, PoseSample]] = []
        while self._queue and self._queue[0][0] <= now_s:
            _, _, body, sample = heapq.heappop(self._queue)
            out.append((body, sample))
        self.stats.delivered += len(out)
        return out

    def _capture(self, now_s: float, unix_s: float, bodies: Mapping[str, BodyState]) -> None:
        cfg = self.config
        for name, body in bodies.items():
            self.stats.captured += 1
            if cfg.dropout_probability > 0 and self._rng.random() < cfg.dropout_probability:
                self.stats.dropped += 1
                continue
            p = np.asarray(body.p, dtype=float) + cfg.position_noise_m * self._rng.standard_normal(
                3
            )
            q = np.asarray(body.q, dtype=float)
            if cfg.orientation_noise_rad > 0:
                dq = quat.exp_map(cfg.orientation_noise_rad * self._rng.standard_normal(3))
                q = quat.multiply(q, dq)
            q = quat.normalize(q)
            if q[0] < 0:
                q = -q
            delay = cfg.latency_s
            if cfg.latency_jitter_s > 0:
                delay += cfg.latency_jitter_s * float(self._rng.random())
            sample = PoseSample(unix_s, p, q)
            heapq.heappush(self._queue, (now_s + delay, next(self._order), name, sample))


class RateGate:
    """True at most once per period of a clock (for the truth publisher)."""

    def __init__(self, rate_hz: float) -> None:
        self._period = 1.0 / rate_hz
        self._next: float | None = None

    def due(self, now_s: float) -> bool:
        if self._next is not None and now_s < self._next:
            return False
        nxt = (self._next if self._next is not None else now_s) + self._period
        self._next = nxt if nxt > now_s else now_s + self._period
        return True


# --- Zenoh IO ---------------------------------------------------------------------------


def loopback_zenoh_config(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> Any:
    """A ``zenoh.Config``: peer mode, explicit endpoints, multicast scouting off."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def load_zenoh_config(path: str) -> Any:
    """A ``zenoh.Config`` from a JSON5 file (passed through unchanged)."""
    import zenoh

    return zenoh.Config.from_file(path)


class ZenohMocapPublisher:
    """Publishes MoCap samples and ground truth of one team on an open Zenoh session."""

    def __init__(self, session: Any, team: str, body_names: Iterable[str]) -> None:
        self._session = session
        self._team = team
        self._publishers = {
            name: session.declare_publisher(mocap_key(team, name)) for name in body_names
        }
        self._truth = session.declare_publisher(truth_key(team))

    def publish_samples(self, samples: Iterable[tuple[str, PoseSample]]) -> None:
        for body, sample in samples:
            publisher = self._publishers.get(body)
            if publisher is None:
                publisher = self._session.declare_publisher(mocap_key(self._team, body))
                self._publishers[body] = publisher
            publisher.put(encode_pose_sample(sample))

    def publish_truth(self, payload: bytes) -> None:
        self._truth.put(payload)

    def close(self) -> None:
        for publisher in [*self._publishers.values(), self._truth]:
            try:
                publisher.undeclare()
            except Exception:  # the session may already be closed
                logger.debug("undeclare failed", exc_info=True)
        self._publishers.clear()
