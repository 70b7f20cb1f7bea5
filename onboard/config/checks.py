"""Consistency rules between fields, each raising :class:`ConfigError` naming the blamed key.

Ranges of single numbers sit beside their fields in :mod:`onboard.config.schema`;
what involves several fields is here, one function per rule, each called from
one validator of the schema (so from the constructor, ``dataclasses.replace``
and every loader alike). Keys are relative to the object checked: a
:class:`ControllerConfig` blames ``alpha_min_rad``, which a team file reports
as ``controller.alpha_min_rad``.

The configuration types are imported only for type checking.
"""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING

from onboard.config import graph as _graph
from onboard.config.errors import ConfigError
from onboard.config.geometry import cable_circle

if TYPE_CHECKING:
    from onboard.config.schema import (
        ArenaConfig,
        ConsensusPart,
        ControllerConfig,
        GraphConfig,
        Obstacle,
        RobotConfig,
        SafetyConfig,
        TeamConfig,
    )

_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")


def check_name(name: str) -> None:
    """The team name goes into every Zenoh key of the team (docs/design.md §6)."""
    if not _NAME_RE.fullmatch(name):
        raise ValueError(
            "must be a non-empty Zenoh key segment of letters, digits, '_' and '-' "
            f"(it goes into flycrane/<team>/...), got {name!r}"
        )


def check_team_size(robots: tuple[RobotConfig, ...]) -> None:
    """N ≥ 3: fewer robots cannot hold the load's full pose (docs/design.md §3)."""
    if len(robots) < 3:
        raise ValueError(
            f"need at least 3 robots to control the load's full pose, got {len(robots)}"
        )


def check_reachable(robot: RobotConfig) -> None:
    """The two cable spheres must meet in a circle with an outward direction (docs/design.md §3)."""
    try:
        cable_circle(robot)
    except ValueError as exc:
        s = math.dist(*robot.attach_points_m)
        l1, l2 = robot.cable_lengths_m
        blame_cables = s > 1e-9 and not abs(l1 - l2) < s < l1 + l2
        key = "cable_lengths_m" if blame_cables else "attach_points_m"
        raise ConfigError(key, f"unreachable geometry: {exc}") from None


def check_obstacle(o: Obstacle) -> None:
    if not o.safe_distance_m > o.radius_m:
        raise ConfigError(
            "safe_distance_m",
            f"must be > radius_m = {o.radius_m!r} (it is measured from the obstacle's "
            f"centre), got {o.safe_distance_m!r}",
        )


def check_controller(c: ControllerConfig) -> None:
    """α bounds, the control period against the horizon, the consensus parts."""
    check_alpha(c)
    period = 1.0 / c.rate_hz
    if period > c.horizon_s:
        raise ConfigError(
            "rate_hz",
            f"control period 1/rate_hz = {period:g} s is longer than the horizon "
            f"horizon_s = {c.horizon_s:g} s",
        )
    check_consensus(c.consensus)


def check_alpha(c: ControllerConfig) -> None:
    """Bounds (5): α_min < α_max, and α^d of (9) inside them."""
    if not c.alpha_min_rad < c.alpha_max_rad:
        raise ConfigError(
            "alpha_min_rad",
            f"must be < alpha_max_rad = {c.alpha_max_rad!r}, got {c.alpha_min_rad!r}",
        )
    if not c.alpha_min_rad <= c.alpha_nominal_rad <= c.alpha_max_rad:
        raise ConfigError(
            "alpha_nominal_rad",
            f"must lie in [alpha_min_rad, alpha_max_rad] = [{c.alpha_min_rad!r}, "
            f"{c.alpha_max_rad!r}], got {c.alpha_nominal_rad!r}",
        )
    low, high = c.alpha_min_rad + c.alpha_tightening_rad, c.alpha_max_rad - c.alpha_tightening_rad
    if not low <= c.alpha_nominal_rad <= high:
        raise ConfigError(
            "alpha_tightening_rad",
            f"leaves [{low!r}, {high!r}] for the plans, which must contain "
            f"alpha_nominal_rad = {c.alpha_nominal_rad!r}; got {c.alpha_tightening_rad!r}",
        )


def check_consensus(parts: tuple[ConsensusPart, ...]) -> None:
    """Consensus parts (docs/design.md §5): non-empty, distinct, and enough to pin the load."""
    if not parts:
        raise ConfigError("consensus", "must list at least one consensus part")
    seen: list[str] = []
    for i, part in enumerate(parts):
        if part.name in seen:
            raise ConfigError(f"consensus[{i}].name", f"duplicate consensus part {part.name!r}")
        seen.append(part.name)
    if "angular_velocity" not in seen or not {"position", "velocity"} & set(seen):
        raise ConfigError(
            "consensus",
            f"parts {seen} cannot pin the load trajectory: the robots must agree on "
            "'angular_velocity' (else each local load copy may rotate differently) and on "
            "'position' or 'velocity' (else it may translate differently)",
        )


def check_graph_kind(g: GraphConfig) -> None:
    """Explicit edges belong to kind = 'edges' only."""
    if g.kind != "edges" and g.edges:
        raise ConfigError("edges", f"only used with kind = 'edges', got kind = {g.kind!r}")


def check_team(team: TeamConfig) -> None:
    """What spans tables: the graph over the N robots, the safety timings, the load
    resting inside the arena."""
    check_graph(team.graph, team.n_robots)
    check_safety(team.safety, team.controller)
    a = team.arena
    p = team.load.initial_position_m
    if not all(lo <= x <= hi for lo, x, hi in zip(a.min_m, p, a.max_m, strict=True)):
        raise ConfigError(
            "load.initial_position_m",
            f"must be inside the arena [{list(a.min_m)}, {list(a.max_m)}], got {list(p)}",
        )


def check_arena(a: ArenaConfig) -> None:
    """Each of the box's axes is a non-empty interval."""
    if not all(lo < hi for lo, hi in zip(a.min_m, a.max_m, strict=True)):
        raise ConfigError(
            "arena.max_m",
            f"must be above arena.min_m = {list(a.min_m)} on every axis, got {list(a.max_m)}",
        )


def check_graph(g: GraphConfig, n: int) -> None:
    """Explicit edges must be simple and in range; the graph must be connected."""
    if g.kind != "edges":
        return
    seen: set[tuple[int, int]] = set()
    for k, (i, j) in enumerate(g.edges):
        key = f"graph.edges[{k}]"
        if i == j:
            raise ConfigError(key, f"self-loop ({i}, {j})")
        if not (0 <= i < n and 0 <= j < n):
            raise ConfigError(key, f"edge ({i}, {j}) names a robot outside 0..{n - 1}")
        pair = (min(i, j), max(i, j))
        if pair in seen:
            raise ConfigError(key, f"duplicate edge {pair}")
        seen.add(pair)
    missing = sorted(set(range(n)) - _graph.reachable(g.edges, n))
    if missing:
        raise ConfigError(
            "graph.edges", f"graph is disconnected: robots {missing} cannot reach robot 0"
        )


def check_safety(s: SafetyConfig, c: ControllerConfig) -> None:
    """Safety timings (docs/design.md §8) must fit the controller's tick, horizon and α bounds."""
    period = 1.0 / c.rate_hz
    if not s.iteration_deadline_s < period:
        raise ConfigError(
            "safety.iteration_deadline_s",
            f"must be < the control period 1/rate_hz = {period:g} s, "
            f"got {s.iteration_deadline_s!r}",
        )
    if not s.peer_lost_s > period:
        raise ConfigError(
            "safety.peer_lost_s",
            f"must be > the control period 1/rate_hz = {period:g} s (a neighbour is heard at "
            f"most once per tick), got {s.peer_lost_s!r}",
        )
    if not s.plan_reuse_s < c.horizon_s:
        raise ConfigError(
            "safety.plan_reuse_s",
            f"must be < horizon_s = {c.horizon_s!r} (the shifted plan runs out), "
            f"got {s.plan_reuse_s!r}",
        )
    if 0.0 < c.min_separation_m < s.min_separation_m:
        raise ConfigError(
            "controller.min_separation_m",
            f"must be 0 (no cap) or >= safety.min_separation_m = {s.min_separation_m!r} "
            f"(plans closer than the HOLD guard would hold the team), got {c.min_separation_m!r}",
        )
    if not s.battery_land_pct < s.battery_hold_pct:
        raise ConfigError(
            "safety.battery_land_pct",
            f"must be < battery_hold_pct = {s.battery_hold_pct!r} (the team holds before it "
            f"lands), got {s.battery_land_pct!r}",
        )
    half_band = (c.alpha_max_rad - c.alpha_min_rad) / 2.0
    if not s.alpha_margin_rad < half_band:
        raise ConfigError(
            "safety.alpha_margin_rad",
            f"must be < (alpha_max_rad - alpha_min_rad) / 2 = {half_band!r} (else α is always "
            f"near a bound), got {s.alpha_margin_rad!r}",
        )
