"""Motion-capture emulator and ground truth over Zenoh (docs/design.md §6, §9).

Topics, under ``flycrane/<team>/``:

- ``mocap/load``, ``mocap/uav<i>`` — one **pose sample** per body at
  ``MocapConfig.rate_hz`` (default 120 Hz), with configurable latency (a delay
  buffer, so late and out-of-order delivery are possible with jitter),
  Gaussian noise (seeded :class:`numpy.random.Generator`) and dropouts.
- ``sim/truth`` — the ground-truth world state at ~100 Hz.

Pose samples are :class:`onboard.protocol.messages.PoseSample` (``{"t", "p", "q"}``
JSON; the format is documented there). In SITL ``t`` is the wall-clock time
that corresponds to the simulation instant of the capture.

Ground truth samples are :mod:`onboard.protocol.truth` (its wire format is
documented there).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from onboard.protocol.keys import mocap_key, truth_key
from onboard.protocol.messages import PoseSample
from onboard.protocol.truth import BodyState

FloatArray = NDArray[np.float64]
logger = logging.getLogger(__name__)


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
    #: Occlusions: per body, they begin at this mean rate (a Poisson process) and last
    #: a time uniform in ``occlusion_s``; the body is absent meanwhile [Hz], [s].
    occlusion_rate_hz: float = 0.0
    occlusion_s: tuple[float, float] = (0.03, 0.1)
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
        lo, hi = self.occlusion_s
        if not (math.isfinite(self.occlusion_rate_hz) and self.occlusion_rate_hz >= 0):
            raise ValueError(f"occlusion_rate_hz: must be >= 0, got {self.occlusion_rate_hz!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
            raise ValueError(f"occlusion_s: must be 0 <= low <= high, got {self.occlusion_s!r}")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ValueError(
                f"dropout_probability: must be in [0, 1], got {self.dropout_probability!r}"
            )


@dataclass
class MocapStats:
    captured: int = 0
    dropped: int = 0
    #: Samples not taken because the body was occluded (also counted in ``dropped``).
    occluded: int = 0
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
        #: Per body, until when (simulation time) it is occluded.
        self._occluded_until: dict[str, float] = {}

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
            if self._occluded(name, now_s):
                self.stats.dropped += 1
                self.stats.occluded += 1
                continue
            if cfg.dropout_probability > 0 and self._rng.random() < cfg.dropout_probability:
                self.stats.dropped += 1
                continue
            noise = self._rng.standard_normal(3).tolist()
            p = [float(x) + cfg.position_noise_m * n for x, n in zip(body.p, noise, strict=True)]
            q = [float(x) for x in body.q]
            if cfg.orientation_noise_rad > 0:
                phi = (cfg.orientation_noise_rad * self._rng.standard_normal(3)).tolist()
                q = _perturbed(q, phi)
            norm = math.hypot(*q)
            sign = -1.0 if q[0] < 0 else 1.0
            q = [sign * x / norm for x in q]
            delay = cfg.latency_s
            if cfg.latency_jitter_s > 0:
                delay += cfg.latency_jitter_s * float(self._rng.random())
            sample = PoseSample(t_s=unix_s, p=np.array(p), q=np.array(q))
            heapq.heappush(self._queue, (now_s + delay, next(self._order), name, sample))

    def _occluded(self, name: str, now_s: float) -> bool:
        """Whether ``name`` is occluded at this capture (one may begin now)."""
        cfg = self.config
        if now_s < self._occluded_until.get(name, -math.inf):
            return True
        begins = cfg.occlusion_rate_hz / cfg.rate_hz  # per capture, for rate << rate_hz
        if begins > 0 and self._rng.random() < begins:
            self._occluded_until[name] = now_s + float(self._rng.uniform(*cfg.occlusion_s))
            return True
        return False


def _perturbed(q: list[float], phi: list[float]) -> list[float]:
    """q ⊗ exp(φ), body-frame rotation vector φ (:func:`onboard.core.quaternion.exp_map`
    and ``multiply``, in plain floats: four bodies at 120 Hz in the simulator's loop)."""
    hx, hy, hz = 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]
    th = math.sqrt(hx * hx + hy * hy + hz * hz)
    c, k = (math.cos(th), math.sin(th) / th) if th > 1e-6 else (1.0 - th * th / 2.0, 1.0)
    bw, bx, by, bz = c, k * hx, k * hy, k * hz
    aw, ax, ay, az = q
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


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


class ZenohMocapPublisher:
    """Publishes MoCap samples and ground truth of one team on an open Zenoh session."""

    def __init__(self, session: Any, team: str, body_names: Iterable[str]) -> None:
        self._session = session
        self._publishers = {
            mocap_key(team, name): session.declare_publisher(mocap_key(team, name))
            for name in body_names
        }
        self._truth = session.declare_publisher(truth_key(team))

    def publish_encoded(self, payloads: Iterable[tuple[str, bytes]]) -> None:
        """Each ``(key, payload)`` as it is (the MoCap bridge's output: its keys are
        ``mocap/<body>`` and ``mocap_status``)."""
        for key, payload in payloads:
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = self._session.declare_publisher(key)
                self._publishers[key] = publisher
            publisher.put(payload)

    def publish_truth(self, payload: bytes) -> None:
        self._truth.put(payload)

    def close(self) -> None:
        for publisher in [*self._publishers.values(), self._truth]:
            try:
                publisher.undeclare()
            except Exception:  # the session may already be closed
                logger.debug("undeclare failed", exc_info=True)
        self._publishers.clear()
