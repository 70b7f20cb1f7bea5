"""The regular N-robot team, and the ``[platform]`` table that stands for it (docs/design.md §3).

:func:`regular_team` hangs robot i under edge i of the regular N-gon platform
of :func:`~onboard.config.geometry.regular_vertices`; a team file may give a
``[platform]`` table (its arguments) instead of ``[[robots]]``, which
:func:`expand_platform` turns into the same robots and, unless ``[load]``
gives ``inertia_kgm2``, the plate inertia of the load.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Annotated, Any

from pydantic import Field, model_validator

from onboard.config.errors import ConfigError, parse
from onboard.config.geometry import plate_inertia, regular_vertices
from onboard.config.schema import (
    ControllerConfig,
    GraphConfig,
    Integer,
    LoadConfig,
    Positive,
    RobotConfig,
    TeamConfig,
    config_class,
)

#: Key of the shorthand in a team file.
PLATFORM_KEY = "platform"


@config_class
class PlatformTable:
    """The ``[platform]`` table: the arguments of :func:`regular_team`."""

    #: N, the number of robots and of platform vertices.
    regular: Annotated[Integer, Field(ge=3)]
    #: Edge of the regular N-gon [m] (0.866 m: the paper's triangle, circumradius 0.5 m).
    edge_length_m: Positive = 0.866
    #: Both cables of every robot [m].
    cable_length_m: Positive = 1.1
    robot_mass_kg: Positive = 1.3

    @model_validator(mode="after")
    def _taut(self) -> PlatformTable:
        if not 2.0 * self.cable_length_m > self.edge_length_m:
            raise ConfigError(
                "cable_length_m",
                f"cables of {self.cable_length_m!r} m cannot both be taut over an edge of "
                f"{self.edge_length_m!r} m: need cable_length_m > edge_length_m / 2",
            )
        return self


def regular_team(
    n: int,
    *,
    name: str = "team",
    edge_length_m: float = 0.866,
    cable_length_m: float = 1.1,
    robot_mass_kg: float = 1.3,
    load_mass_kg: float = 0.338,
    controller: ControllerConfig | None = None,
    graph: GraphConfig | None = None,
) -> TeamConfig:
    """The regular N-robot Fly-Crane (docs/design.md §3 default geometry).

    The platform is the regular N-gon of :func:`regular_vertices`; robot i's
    cables (both ``cable_length_m`` long) attach at vertices i and i+1 (mod N),
    so it hangs over the midpoint of edge i. The load is a thin plate of
    ``load_mass_kg`` (:func:`plate_inertia`). Errors in the platform arguments
    name the ``[platform]`` key (``platform.regular`` for ``n``).
    """
    table = {
        "regular": n,
        "edge_length_m": edge_length_m,
        "cable_length_m": cable_length_m,
        "robot_mass_kg": robot_mass_kg,
    }
    spec = parse(PlatformTable, table, PLATFORM_KEY)
    load = _plate_load(spec, parse(LoadConfig, {"mass_kg": load_mass_kg}, "load"))
    team = {
        "name": name,
        "robots": regular_robots(spec),
        "load": load,
        "controller": ControllerConfig() if controller is None else controller,
        "graph": GraphConfig() if graph is None else graph,
    }
    return parse(TeamConfig, team)


def expand_platform(data: dict[str, Any]) -> dict[str, Any]:
    """Replace ``[platform]`` in a team table by the robots (and load) of :func:`regular_team`."""
    raw_platform = data.pop(PLATFORM_KEY)
    if "robots" in data:
        raise ConfigError(PLATFORM_KEY, "give either [platform] or [[robots]], not both")
    spec = parse(PlatformTable, raw_platform, PLATFORM_KEY)
    raw_load = data.get("load", {})
    load = parse(LoadConfig, raw_load, "load")
    if isinstance(raw_load, Mapping) and "inertia_kgm2" not in raw_load:
        load = _plate_load(spec, load)
    return {"robots": regular_robots(spec), "load": load}


def regular_robots(spec: PlatformTable) -> tuple[RobotConfig, ...]:
    """Robot i on edge i of the platform: cables at vertices i and i+1 (mod N)."""
    vertices = regular_vertices(spec.regular, spec.edge_length_m)
    n = spec.regular
    return tuple(
        RobotConfig(
            attach_points_m=(vertices[i], vertices[(i + 1) % n]),
            cable_lengths_m=(spec.cable_length_m, spec.cable_length_m),
            mass_kg=spec.robot_mass_kg,
        )
        for i in range(n)
    )


def _plate_load(spec: PlatformTable, load: LoadConfig) -> LoadConfig:
    """``load`` with the inertia of a thin plate of the platform's shape."""
    inertia = plate_inertia(load.mass_kg, spec.regular, spec.edge_length_m)
    return dataclasses.replace(load, inertia_kgm2=inertia)
