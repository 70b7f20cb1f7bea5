"""How close the robots of a formation come, and the cable angle that keeps them apart.

The robots hang on a rigid load, so the distance between robots i and j
depends only on their cable angles (constraint (4) in the load frame):
|^L p_i(α_i) − ^L p_j(α_j)|. As α_i grows past π/2 robot i leans in over the
platform, towards the others; the bounds (5) alone allow two robots of the
paper's platform to touch (α_i = α_j = 1.9 rad puts them 2 mm apart).

:func:`alpha_ceiling` is the largest α_i that keeps robot i at least a
distance away from each other robot at its current cable angle; the OCP uses
it as an upper bound of α_i (:meth:`onboard.core.mpc.Mpc.set_formation`), so no plan
brings two robots closer than ``controller.min_separation_m``.
:func:`close_robots` says which robots can come that close at all (the
others never constrain robot i). :func:`min_separation` is the figure the
report and the monitor watch; the supervisor also watches :func:`gaps_ahead`,
how close two robots that close on each other come within a short look-ahead
(they go on closing for a while after a HOLD, and a guard that waits for the
gap itself fires too late).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.config import CableCircle

FloatArray = NDArray[np.float64]

#: Cable angles sampled over [α_min, α_max] by :func:`alpha_ceiling` and :func:`close_robots`.
SAMPLES = 61
#: Bisection steps of :func:`alpha_ceiling` between two samples (22 mrad / 2^10 ≈ 0.02 mrad).
BISECTIONS = 10


def min_separation(positions_m: ArrayLike) -> float:
    """Smallest distance between two of the (N, 3) robot positions [m] (inf for N < 2)."""
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        return float("inf")
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    d[np.diag_indices(len(p))] = np.inf
    return float(d.min())


def _arc(circle: CableCircle, alphas: FloatArray) -> FloatArray:
    c, s = np.cos(alphas)[:, None], np.sin(alphas)[:, None]
    return circle.center + circle.radius * (c * circle.e + s * circle.f)


def close_robots(
    circles: Sequence[CableCircle], alpha_min: float, alpha_max: float, distance_m: float
) -> tuple[tuple[int, ...], ...]:
    """Per robot i, the robots j whose arcs over [α_min, α_max] come within ``distance_m``."""
    alphas = np.linspace(alpha_min, alpha_max, SAMPLES)
    arcs = [_arc(c, alphas) for c in circles]
    out: list[tuple[int, ...]] = []
    for i, arc_i in enumerate(arcs):
        near = []
        for j, arc_j in enumerate(arcs):
            if j == i:
                continue
            gap = np.linalg.norm(arc_i[:, None, :] - arc_j[None, :, :], axis=2).min()
            if gap < distance_m:
                near.append(j)
        out.append(tuple(near))
    return tuple(out)


def alpha_ceiling(
    circle: CableCircle,
    others: Sequence[tuple[CableCircle, float]],
    distance_m: float,
    alpha_min: float,
    alpha_max: float,
) -> float:
    """Largest α in [α_min, α_max] such that robot i stays ``distance_m`` from each other robot
    (its circle and current α) for every angle from α_min up to it.

    α_min when even that is too close (the formation is already too tight on
    that side); α_max when no other robot is ever that close. Called once per
    robot and tick: sampled with numpy, the crossing bisected in plain floats.
    """
    if not others:
        return alpha_max
    alphas = np.linspace(alpha_min, alpha_max, SAMPLES)
    arc = _arc(circle, alphas)
    points = np.array([o.point(a) for o, a in others])
    gap = np.sqrt(((arc[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    bad = np.flatnonzero(gap < distance_m)
    if bad.size == 0:
        return alpha_max
    k = int(bad[0])
    if k == 0:
        return alpha_min
    # bisect the crossing between the last good sample and the first bad one; the good end
    c, e, f, r = circle.center.tolist(), circle.e.tolist(), circle.f.tolist(), circle.radius
    others_xyz = points.tolist()
    d2 = distance_m * distance_m

    def clear(alpha: float) -> bool:
        ca, sa = math.cos(alpha), math.sin(alpha)
        p = [c[m] + r * (ca * e[m] + sa * f[m]) for m in range(3)]
        return all(
            (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2 >= d2 for q in others_xyz
        )

    good, bad_alpha = float(alphas[k - 1]), float(alphas[k])
    for _ in range(BISECTIONS):
        mid = 0.5 * (good + bad_alpha)
        if clear(mid):
            good = mid
        else:
            bad_alpha = mid
    return good


def closing_gap(dp: FloatArray, dv: FloatArray, horizon_s: ArrayLike) -> FloatArray:
    """min over s ∈ [0, horizon] of |dp + dv s| (broadcast over leading axes of the (…, 3)
    relative positions ``dp`` and velocities ``dv``): how close a pair comes in that time."""
    closing = -(dp * dv).sum(axis=-1)
    speed2 = (dv * dv).sum(axis=-1)
    s = np.divide(closing, speed2, out=np.zeros_like(closing), where=speed2 > 0)
    s = np.clip(s, 0.0, horizon_s)
    return np.asarray(np.linalg.norm(dp + dv * s[..., None], axis=-1), dtype=float)


def gaps_ahead(positions_m: ArrayLike, velocities_mps: ArrayLike, lookahead_s: float) -> FloatArray:
    """(N, N) smallest distances [m] the robots come to within ``lookahead_s`` at their
    present relative velocities; inf on the diagonal (:func:`closing_gap`, exact).

    The separation guard's look-ahead: robots that hang on one rigid load move
    as one formation, so what they do to each other is what their relative
    velocity Δv does. A translating or turning formation (Δv = 0, or Δv ⊥ Δp)
    never closes; a pair closing at speed c comes c·``lookahead_s`` nearer.
    ``safety.separation_lookahead_s`` is how long a closing went on after the
    HOLDs that were measured (``docs/results.md``). Each entry is at most
    today's distance.
    """
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    v = np.asarray(velocities_mps, dtype=float).reshape(-1, 3)
    gaps = closing_gap(p[:, None, :] - p[None, :, :], v[:, None, :] - v[None, :, :], lookahead_s)
    gaps[np.diag_indices(len(p))] = np.inf
    return gaps


class Closest(NamedTuple):
    """The pair of robots that would come closest within the guard's look-ahead
    (:meth:`RobotPositions.closest_ahead`)."""

    #: Their distance at ``t_s`` [m].
    distance_m: float
    #: The smallest distance from ``t_s`` to the end of the look-ahead [m] (≤ ``distance_m``).
    ahead_m: float
    #: When both were seen: the older of their newest sightings [s].
    t_s: float
    i: int
    j: int


def carried(
    position_m: ArrayLike, velocity_mps: ArrayLike, t_s: float, now_s: float, max_age_s: float
) -> FloatArray | None:
    """A robot seen at ``position_m`` moving at ``velocity_mps`` at ``t_s``, carried along
    its velocity to ``now_s``; None when the sighting is older than ``max_age_s``."""
    age = now_s - t_s
    if not age <= max_age_s:
        return None
    return np.asarray(position_m, dtype=float) + np.asarray(velocity_mps, dtype=float) * age


class RobotPositions:
    """The last :data:`HISTORY` sightings (position, velocity) of every robot, from
    whichever source reported them (the own autopilot, a peer's status), for the
    formation guards.

    A position is carried to the time asked for along its velocity when one is
    known (a status is up to a tenth of a second old, and robots flying side by
    side at 1.5 m/s would otherwise look 15 cm closer or farther than they are).
    A position older than ``max_age_s`` is not used: a robot nobody has seen
    lately is left out of :meth:`closest` rather than judged where it was.

    :meth:`closest_ahead` compares two robots at one time, the older of their
    newest sightings (the fresher robot's state interpolated from its
    history): a status 0.3 s old taken on a turn at 2 m/s², carried to now on
    a straight line, is 9 cm off and its velocity 0.6 m/s off, and against
    the fresh own state that would look like the pair closing. What happened
    since is covered by a longer look-ahead instead.
    """

    #: Sightings kept per robot (the own autopilot's at the tick rate: about a second).
    HISTORY = 32

    def __init__(self, n_robots: int, max_age_s: float) -> None:
        self._n = n_robots
        self._max_age_s = max_age_s
        self._history: dict[int, deque[tuple[float, FloatArray, FloatArray]]] = {}

    def update(
        self, j: int, position_m: ArrayLike, t_s: float, velocity_mps: ArrayLike | None = None
    ) -> None:
        """Robot ``j`` was at ``position_m`` (moving at ``velocity_mps``) at time ``t_s``;
        older news than held, a robot outside the team and non-finite values are ignored
        (news as old as the newest replaces it)."""
        p = np.asarray(position_m, dtype=float)
        v = np.zeros(3) if velocity_mps is None else np.asarray(velocity_mps, dtype=float)
        if not (0 <= j < self._n) or p.shape != (3,) or v.shape != (3,):
            return
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and math.isfinite(t_s)):
            return
        history = self._history.setdefault(j, deque(maxlen=self.HISTORY))
        if history and t_s < history[-1][0]:
            return
        if history and t_s == history[-1][0]:
            history.pop()
        history.append((t_s, p, v))

    def _latest(self, now_s: float) -> dict[int, tuple[float, FloatArray, FloatArray]]:
        out = {}
        for j, history in self._history.items():
            t, p, v = history[-1]
            if now_s - t <= self._max_age_s:
                out[j] = (t, p, v)
        return out

    def _at(self, j: int, t_s: float) -> tuple[FloatArray, FloatArray]:
        """Robot ``j``'s position and velocity at ``t_s`` (at most its newest sighting):
        interpolated between the two sightings around it, carried back from the oldest."""
        history = self._history[j]
        for (t0, p0, v0), (t1, p1, v1) in itertools.pairwise(reversed(history)):
            if t1 <= t_s:  # reversed: (t0, ·) is the later sighting
                w = (t_s - t1) / (t0 - t1) if t0 > t1 else 1.0
                return p1 + w * (p0 - p1), v1 + w * (v0 - v1)
        t, p, v = history[0]
        return p + v * (t_s - t), v

    def fresh(self, now_s: float) -> dict[int, FloatArray]:
        """Robot → position at ``now_s``, for the positions no older than ``max_age_s``."""
        return {j: p + v * (now_s - t) for j, (t, p, v) in self._latest(now_s).items()}

    def closest(self, now_s: float) -> tuple[float, int, int] | None:
        """(distance, i, j) of the closest two robots with fresh positions (None: < 2 known)."""
        fresh = self.fresh(now_s)
        ids = sorted(fresh)
        best: tuple[float, int, int] | None = None
        for a, i in enumerate(ids):
            for j in ids[a + 1 :]:
                d = float(np.linalg.norm(fresh[i] - fresh[j]))
                if best is None or d < best[0]:
                    best = (d, i, j)
        return best

    def closest_ahead(self, now_s: float, lookahead_s: float) -> Closest | None:
        """The pair of fresh robots that would come closest within ``lookahead_s``
        (:func:`gaps_ahead`, each pair compared at the older of its two newest
        sightings, the look-ahead longer by that age); None: < 2 known."""
        latest = self._latest(now_s)
        ids = sorted(latest)
        pairs = [(i, j) for a, i in enumerate(ids) for j in ids[a + 1 :]]
        if not pairs:
            return None
        times, dp, dv = [], [], []
        for i, j in pairs:
            t = min(latest[i][0], latest[j][0])
            (p_i, v_i), (p_j, v_j) = self._at(i, t), self._at(j, t)
            times.append(t)
            dp.append(p_i - p_j)
            dv.append(v_i - v_j)
        # every pair in one call: numpy's cost per call is most of a pair's
        gaps = closing_gap(np.array(dp), np.array(dv), now_s - np.array(times) + lookahead_s)
        k = int(np.argmin(gaps))  # the first of equal gaps, in pair order
        i, j = pairs[k]
        return Closest(float(np.linalg.norm(dp[k])), float(gaps[k]), times[k], i, j)
