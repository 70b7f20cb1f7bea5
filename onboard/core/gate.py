"""How far a rigid body can have moved: the jump gate of the MoCap bridge and the
load estimator (docs/design.md §8), sans IO.

A pose farther from the body's last accepted pose than ``max_speed_mps · Δt +
position_slack_m`` in position, or ``max_rate_rad_s · Δt + angle_slack_rad`` in
orientation, is a marker swap or a ghost, not motion. The allowance grows with
the time since the last accepted pose, so a body that really moved while it was
occluded is taken back. The bridge (``groundstation.mocap.bridge``) gates every
body at the source; the onboard estimator gates the load again, for a MoCap
source that is not this bridge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class JumpGate:
    """The fastest a body of the team moves and turns, and the noise on top."""

    #: The fastest any body of the team moves [m/s].
    max_speed_mps: float = 5.0
    #: The fastest any body of the team turns [rad/s].
    max_rate_rad_s: float = 20.0
    #: Noise and jitter allowed on top of the motion [m], [rad].
    position_slack_m: float = 0.05
    angle_slack_rad: float = 0.2

    def __post_init__(self) -> None:
        for key in ("max_speed_mps", "max_rate_rad_s"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key}: must be > 0, got {value!r}")
        for key in ("position_slack_m", "angle_slack_rad"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{key}: must be >= 0, got {value!r}")

    def reachable(
        self,
        dt_s: float,
        p0: Sequence[float],
        q0: Sequence[float],
        p: Sequence[float],
        q: Sequence[float],
    ) -> bool:
        """Whether pose (``p``, ``q``) can follow (``p0``, ``q0``) after ``dt_s`` (≥ 0; the
        quaternions [w, x, y, z] unit, of either sign)."""
        dt = abs(dt_s)
        if math.dist(p, p0) > self.max_speed_mps * dt + self.position_slack_m:
            return False
        dot = abs(q0[0] * q[0] + q0[1] * q[1] + q0[2] * q[2] + q0[3] * q[3])
        return 2.0 * math.acos(min(1.0, dot)) <= self.max_rate_rad_s * dt + self.angle_slack_rad
