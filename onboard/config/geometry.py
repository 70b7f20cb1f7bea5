"""Platform geometry: each robot's cable circle and the regular N-gon (docs/design.md §3).

Pure geometry on plain numbers. It lives in the configuration layer because a
team file is only valid if every robot's two cables can be taut at once
(:func:`cable_circle` must succeed), and :mod:`onboard.config` imports nothing
else from ``onboard``; :mod:`onboard.core.model` builds on these circles.

The configuration types are imported only for type checking, so the schema can
call in here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from onboard.config.schema import RobotConfig, Vec3

FloatArray = NDArray[np.float64]

#: Rounding of generated geometry [m] and inertia, so files stay readable.
GENERATED_DIGITS = 12


@dataclass(frozen=True)
class CableCircle:
    """Circle on which robot i lies in the load frame (docs/design.md §3).

    ^L p_i(α) = center + radius (cos α e + sin α f); α = 0 is horizontal
    outward, α = π/2 straight above ``center``.
    """

    center: FloatArray
    radius: float
    e: FloatArray
    f: FloatArray

    def point(self, alpha: float) -> FloatArray:
        """^L p_i(α) of (4)."""
        return self.center + self.radius * (np.cos(alpha) * self.e + np.sin(alpha) * self.f)

    def tangent(self, alpha: float) -> FloatArray:
        """t_i(α) = ∂ ^L p_i / ∂α, used in (6)."""
        return self.radius * (-np.sin(alpha) * self.e + np.cos(alpha) * self.f)

    def angle(self, p_in_load: ArrayLike) -> float:
        """α of the point of the circle closest to ``p_in_load`` (load frame)."""
        d = np.asarray(p_in_load, dtype=float) - self.center
        return float(np.arctan2(d @ self.f, d @ self.e))

    def as_vector(self) -> FloatArray:
        """[center, e, f, radius]: the 10 numbers the OCP takes as parameters."""
        return np.concatenate([self.center, self.e, self.f, [self.radius]])


def cable_circle(robot: RobotConfig) -> CableCircle:
    """Circle geometry of one robot from its attachment points and cable lengths.

    With s = |B1 − B2| and c = (B1 − B2)/s: centre m = B2 + d c,
    d = (l2² − l1² + s²)/(2 s), radius r = sqrt(l2² − d²).
    Raises ValueError when the two cable spheres do not meet in a circle or the
    circle's outward direction is undefined.
    """
    b1 = np.asarray(robot.attach_points_m[0], dtype=float)
    b2 = np.asarray(robot.attach_points_m[1], dtype=float)
    l1, l2 = robot.cable_lengths_m
    s = float(np.linalg.norm(b1 - b2))
    if s <= 1e-9:
        raise ValueError("attachment points coincide")
    if not abs(l1 - l2) < s < l1 + l2:
        raise ValueError(
            f"cables of lengths {l1} and {l2} cannot both be taut with attachment "
            f"points {s:.4g} m apart"
        )
    c = (b1 - b2) / s
    d = (l2 * l2 - l1 * l1 + s * s) / (2.0 * s)
    radius = float(np.sqrt(l2 * l2 - d * d))
    center = b2 + d * c
    z = np.array([0.0, 0.0, 1.0])
    e = np.cross(z, c)
    ne = float(np.linalg.norm(e))
    if ne < 1e-6:
        raise ValueError("attachment points are stacked vertically: no outward direction")
    e /= ne
    outward = center[:2]
    if float(np.linalg.norm(outward)) < 1e-9:
        raise ValueError("circle centre is on the load's z axis: outward direction undefined")
    if float(e[:2] @ outward) < 0:
        e = -e
    f = np.cross(c, e)
    if f[2] < 0:
        f = -f
    return CableCircle(center=center, radius=radius, e=e, f=f)


def circumradius(n: int, edge_length_m: float) -> float:
    """Circumradius R = a / (2 sin(π/N)) of the regular N-gon with edge a."""
    return edge_length_m / (2.0 * math.sin(math.pi / n))


def regular_vertices(n: int, edge_length_m: float) -> tuple[Vec3, ...]:
    """Load-frame vertices of the regular N-gon platform (z = 0, centred on O_L).

    Convention: vertex k lies at azimuth φ_k = 2π(k − ½)/N, counter-clockwise
    from x_L, so edge k (vertex k → vertex k+1 mod N) has its midpoint at
    azimuth 2πk/N: robot 0 sits over the +x_L axis and the robots follow
    counter-clockwise. Coordinates are rounded to 1e-12 m.
    """
    radius = circumradius(n, edge_length_m)
    phis = (2.0 * math.pi * (k - 0.5) / n for k in range(n))
    return tuple((_clean(radius * math.cos(p)), _clean(radius * math.sin(p)), 0.0) for p in phis)


def plate_inertia(mass_kg: float, n: int, edge_length_m: float) -> Vec3:
    """Principal inertia of a thin, uniform regular N-gon plate [kg m^2].

    I_z = m R² (1 + 2 cos²(π/N)) / 6 about the normal (m a²/12 for the
    triangle, m a²/6 for the square, m R²/2 in the disc limit) and
    I_x = I_y = I_z / 2 by the perpendicular-axis theorem and N-fold symmetry.
    """
    radius = circumradius(n, edge_length_m)
    i_z = mass_kg * radius**2 * (1.0 + 2.0 * math.cos(math.pi / n) ** 2) / 6.0
    return (_clean(i_z / 2.0), _clean(i_z / 2.0), _clean(i_z))


def _clean(x: float) -> float:
    """Round generated numbers (and turn −0.0 into 0.0)."""
    return round(x, GENERATED_DIGITS) + 0.0
