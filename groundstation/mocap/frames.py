"""A MoCap system's axes and units to the team's world frame (docs/design.md §1).

The team's world frame is ENU, z up, in metres; orientations are unit
quaternions [w, x, y, z] of the body frame in the world frame (design §1).

MoCap software ships in one of two conventions:

- **z-up** (Vicon, Qualisys, OptiTrack with "Up axis: Z", VRPN servers on
  those): x, y horizontal, z up. Taken as the world frame as it is: calibrate
  the system's origin and ground plane where the team's world frame is.
- **y-up** (OptiTrack Motive's default, some VRPN servers): x horizontal, y up,
  z horizontal towards the viewer, right-handed. World axes are
  ``(x_w, y_w, z_w) = (x, -z, y)``: the rotation R that takes y-up coordinates
  to world coordinates is a +90° rotation about x.

A body's orientation is changed with the same R on both sides,
``q_w = q_R ⊗ q ⊗ q_R⁻¹``: the rigid body's own axes, defined in the MoCap
software in its convention, are relabelled the same way, so a body standing
level with its "up" along the system's up axis is level in the world
(identity stays identity). Units: ``mm`` positions are divided by 1000;
orientations are unitless.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

Axes = Literal["zup", "yup"]
Units = Literal["m", "mm"]
AXES: tuple[Axes, ...] = ("zup", "yup")
UNITS: tuple[Units, ...] = ("m", "mm")

#: The rotation R (world ← system) of each convention as a signed permutation:
#: world axis k is ``sign · system axis index`` (module docstring).
_AXES: dict[str, tuple[tuple[int, float], tuple[int, float], tuple[int, float]]] = {
    "zup": ((0, 1.0), (1, 1.0), (2, 1.0)),
    "yup": ((0, 1.0), (2, -1.0), (1, 1.0)),
}
_SCALE: dict[str, float] = {"m": 1.0, "mm": 1e-3}

Vector = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]


@dataclass(frozen=True)
class SystemFrame:
    """How one MoCap system writes poses: its up axis and its length unit.

    R is a signed permutation, so ``q_R ⊗ q ⊗ q_R⁻¹`` is ``(w, R·v)`` for
    ``q = (w, v)``: the conversion is done in plain floats (the bridge converts
    every body of every frame, up to thousands a second).
    """

    axes: Axes = "zup"
    units: Units = "m"

    def __post_init__(self) -> None:
        if self.axes not in AXES:
            raise ValueError(f"axes: expected one of {', '.join(AXES)}, got {self.axes!r}")
        if self.units not in UNITS:
            raise ValueError(f"units: expected one of {', '.join(UNITS)}, got {self.units!r}")

    def to_world(self, p: Sequence[float], q: Sequence[float]) -> tuple[Vector, Quaternion]:
        """``(p, q)`` in the system's frame → world ENU metres, unit [w, x, y, z]
        (module docstring). ``q`` is [w, x, y, z], non-zero, not necessarily normalised."""
        (i, si), (j, sj), (k, sk) = _AXES[self.axes]
        scale = _SCALE[self.units]
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        v = q[1] / n, q[2] / n, q[3] / n
        return (
            (si * scale * p[i], sj * scale * p[j], sk * scale * p[k]),
            (q[0] / n, si * v[i], sj * v[j], sk * v[k]),
        )

    def from_world(self, p: Sequence[float], q: Sequence[float]) -> tuple[Vector, Quaternion]:
        """The inverse of :meth:`to_world` (for tests and sources that emulate a system)."""
        scale = _SCALE[self.units]
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        ps, vs = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        for world, (axis, sign) in enumerate(_AXES[self.axes]):
            ps[axis] = sign * float(p[world]) / scale
            vs[axis] = sign * float(q[world + 1]) / n
        return (ps[0], ps[1], ps[2]), (float(q[0]) / n, vs[0], vs[1], vs[2])
