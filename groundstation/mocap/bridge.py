"""The MoCap bridge's decisions, sans IO: one source frame in, pose samples out.

For each frame (the rigid bodies the system saw at one instant, as the source
read them, and the time it was received) and each body of the team's body map
(``load`` and ``uav<i>`` → the name the MoCap system gives it):

1. **absent** from the frame → *occluded* (libmotioncapture leaves an untracked
   body out of the frame);
2. a position or quaternion that is not finite, or a quaternion whose norm is
   not within :data:`QUATERNION_NORM_RANGE` → *invalid*;
3. converted to the world frame (:mod:`groundstation.mocap.frames`) and stamped
   with its capture time, receive time minus the system's latency;
4. a capture time not after the body's last accepted one → *invalid* (a
   repeated or reordered frame);
5. farther from the body's last accepted pose than it can have moved since
   (:class:`onboard.core.gate.JumpGate`: ``max_speed_mps · Δt + position_slack_m``
   in position or ``max_rate_rad_s · Δt + angle_slack_rad`` in orientation) →
   *rejected* (a marker swap or a ghost; the allowance grows with the time since
   the last accepted pose, so a body that really moved while occluded is taken
   back);
6. otherwise *published* as a :class:`~onboard.protocol.messages.PoseSample`
   on ``mocap/<body>``.

Nothing is dropped without being counted; :meth:`Bridge.status` reports the
counts per body with the publish rate and the age of its newest pose.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import SupportsFloat

import numpy as np

from groundstation.mocap.frames import Quaternion, SystemFrame, Vector
from onboard.core.gate import JumpGate
from onboard.protocol import keys, messages

#: A quaternion whose norm falls outside this is not a rotation (a zeroed body, say).
QUATERNION_NORM_RANGE = (0.9, 1.1)
#: Period of the bridge's status (``mocap_status``) [s].
STATUS_PERIOD_S = 1.0
#: Receive → publish times kept for :attr:`MocapStatus.bridge_ms_p99`.
_LATENCY_WINDOW = 2048

#: One body as the source read it: position and quaternion [w, x, y, z], system frame
#: (numbers of any kind float() takes: libmotioncapture hands on float32).
RawPose = tuple[Iterable[SupportsFloat], Iterable[SupportsFloat]]


@dataclass(frozen=True)
class Frame:
    """What the MoCap system sent at one instant: system body name → raw pose."""

    #: When the frame reached this computer, UNIX s.
    receive_s: float
    bodies: Mapping[str, RawPose]


@dataclass(frozen=True)
class BridgeConfig:
    """How the bridge reads a system (``flycrane-gs mocap`` options)."""

    #: Team body (``load``, ``uav<i>``) → the MoCap system's name for it.
    bodies: Mapping[str, str]
    frame: SystemFrame = field(default_factory=SystemFrame)
    #: Receive time minus capture time [s] (the system's processing and transport).
    latency_s: float = 0.0
    #: How far a body can have moved since its last accepted pose.
    gate: JumpGate = field(default_factory=JumpGate)

    def __post_init__(self) -> None:
        if not self.bodies:
            raise ValueError("bodies: the body map is empty")
        names = list(self.bodies.values())
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"bodies: one MoCap body for two team bodies: {', '.join(twice)}")
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0):
            raise ValueError(f"latency_s: must be >= 0, got {self.latency_s!r}")


def team_bodies(n_robots: int) -> list[str]:
    """The bodies a team of ``n_robots`` flies on: ``load``, ``uav0`` … ``uav<n-1>``."""
    return ["load", *(f"uav{i}" for i in range(n_robots))]


def body_map(n_robots: int, pairs: Iterable[str] = ()) -> dict[str, str]:
    """The team's body map: every body under its own name, except where a
    ``TEAM_BODY=MOCAP_NAME`` pair renames it; ValueError naming a bad pair."""
    out = {b: b for b in team_bodies(n_robots)}
    for pair in pairs:
        body, sep, name = pair.partition("=")
        body, name = body.strip(), name.strip()
        if not sep or not body or not name:
            raise ValueError(f"body map: expected TEAM_BODY=MOCAP_NAME, got {pair!r}")
        if body not in out:
            raise ValueError(f"body map: {body!r} is not a body of the team ({', '.join(out)})")
        out[body] = name
    return out


@dataclass
class BodyStats:
    """Counters of one team body (:class:`~onboard.protocol.messages.MocapStatus`)."""

    published: int = 0
    occluded: int = 0
    invalid: int = 0
    rejected: int = 0
    #: Last accepted pose: capture time, world position and orientation.
    last: tuple[float, Vector, Quaternion] | None = None
    #: ``published`` at the previous status (for the rate).
    published_before: int = 0


class Bridge:
    """The decisions of the module docstring, one :meth:`process` per frame."""

    def __init__(self, team_name: str, config: BridgeConfig, system: str) -> None:
        self.config = config
        self.system = system
        self.team_name = team_name
        self.frames = 0
        self.stats = {body: BodyStats() for body in config.bodies}
        self._keys = {body: keys.mocap_key(team_name, body) for body in config.bodies}
        self._latencies: deque[float] = deque(maxlen=_LATENCY_WINDOW)
        self._status_s: float | None = None

    def process(self, frame: Frame) -> list[tuple[str, bytes]]:
        """The pose samples to publish for ``frame``: (key, encoded
        :class:`~onboard.protocol.messages.PoseSample`), in body-map order."""
        self.frames += 1
        t_capture = frame.receive_s - self.config.latency_s
        out = []
        for body, name in self.config.bodies.items():
            stats = self.stats[body]
            raw = frame.bodies.get(name)
            if raw is None:
                stats.occluded += 1
                continue
            pose = self._world(raw)
            if pose is None or (stats.last is not None and t_capture <= stats.last[0]):
                stats.invalid += 1
                continue
            p, q = pose
            last = stats.last
            if last is not None and not self.config.gate.reachable(
                t_capture - last[0], last[1], last[2], p, q
            ):
                stats.rejected += 1
                continue
            stats.last = (t_capture, p, q)
            stats.published += 1
            out.append((self._keys[body], messages.PoseSample.encode(t_capture, p, q)))
        return out

    def published(self, receive_s: float, now_s: float) -> None:
        """The frame received at ``receive_s`` went out at ``now_s`` (both UNIX s)."""
        self._latencies.append(max(0.0, now_s - receive_s))

    def _world(self, raw: RawPose) -> tuple[Vector, Quaternion] | None:
        try:
            p = tuple(map(float, raw[0]))
            q = tuple(map(float, raw[1]))
        except (TypeError, ValueError, IndexError):
            return None
        if len(p) != 3 or len(q) != 4 or not all(map(math.isfinite, (*p, *q))):
            return None
        low, high = QUATERNION_NORM_RANGE
        if not low <= math.hypot(*q) <= high:
            return None
        return self.config.frame.to_world(p, q)

    def status(self, now_s: float, dropped_frames: int = 0) -> messages.MocapStatus:
        """The status to publish at ``now_s``; the rates cover the time since the last one.
        ``dropped_frames``: frames the source dropped because the bridge fell behind."""
        period = None if self._status_s is None else now_s - self._status_s
        self._status_s = now_s
        bodies: dict[str, dict[str, float]] = {}
        for body, s in self.stats.items():
            rate = 0.0
            if period is not None and period > 0:
                rate = (s.published - s.published_before) / period
            s.published_before = s.published
            entry = {
                "rate_hz": rate,
                "published": float(s.published),
                "occluded": float(s.occluded),
                "invalid": float(s.invalid),
                "rejected": float(s.rejected),
            }
            if s.last is not None:
                entry["age_s"] = max(0.0, now_s - s.last[0])
            bodies[body] = entry
        p99 = float(np.percentile(self._latencies, 99)) * 1e3 if self._latencies else 0.0
        self._latencies.clear()
        return messages.MocapStatus(
            t_s=now_s,
            system=self.system,
            latency_ms=self.config.latency_s * 1e3,
            frames=self.frames,
            dropped_frames=dropped_frames,
            bridge_ms_p99=p99,
            bodies=bodies,
        )


def missing_bodies(config: BridgeConfig, seen: Iterable[str]) -> list[str]:
    """The team bodies whose MoCap name is not among ``seen`` (``body (name)``)."""
    have = set(seen)
    return [
        body if name == body else f"{body} ({name})"
        for body, name in config.bodies.items()
        if name not in have
    ]


def status_line(status: messages.MocapStatus) -> str:
    """One console line: per body its rate and what was dropped."""
    parts = []
    for body, s in status.bodies.items():
        age = s.get("age_s")
        age_text = "never" if age is None else f"{age * 1e3:.0f} ms"
        dropped = int(s["occluded"] + s["invalid"] + s["rejected"])
        parts.append(f"{body} {s['rate_hz']:.0f} Hz, {dropped} dropped, age {age_text}")
        if s["rejected"]:
            parts[-1] += f" ({int(s['rejected'])} jumps)"
    head = (
        f"{status.system}: {status.frames} frames ({status.dropped_frames} dropped), "
        f"bridge p99 {status.bridge_ms_p99:.2f} ms"
    )
    return " | ".join([head, *parts])
