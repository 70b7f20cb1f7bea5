"""Team configuration: one TOML file describes a whole Fly-Crane team.

The dataclasses of :mod:`onboard.config.schema` are the interface every
component reads (controller, simulator, ground station). They are frozen and
check themselves whenever they are built; build them with :func:`load_team`
(from a file), :func:`team_from_dict` (from parsed TOML), :func:`regular_team`
(the regular N-robot platform) or their constructors. Every error is a
:class:`ConfigError` whose message starts with the offending key path, e.g.
``robots[2].cable_lengths_m: must be > 0, got -1.0``.

Key paths: fields are joined with ``.``, entries of arrays with ``[i]``.
Parse errors (unknown key, wrong type, non-finite number) name the exact
element, e.g. ``load.inertia_kgm2[2]``; range and consistency errors name the
field (``robots[2].cable_lengths_m``) or the array entry they concern
(``graph.edges[1]``, ``controller.consensus[0].name``).

TOML layout (every missing key takes the dataclass default)::

    name = "paper3"
    [[robots]]                      # one table per robot, in index order
    attach_points_m = [[x, y, z], [x, y, z]]
    cable_lengths_m = [1.1, 1.1]
    mass_kg = 1.3
    [load]                          # mass_kg, inertia_kgm2, initial_position_m
    [controller]                    # ControllerConfig scalars
    [controller.weights]            # Weights
    [[controller.consensus]]        # name, rho
    [[controller.obstacles]]        # center_m, radius_m, safe_distance_m
    [graph]                         # kind, edges
    [safety]                        # SafetyConfig: fault thresholds (docs/design.md §7, §8)
    [arena]                         # ArenaConfig: the box flown in, speed and accel limits
    [vision]                        # VisionConfig: the MoCap pose's noise sent to PX4

Instead of ``[[robots]]`` a ``[platform]`` table (``regular = N``,
``edge_length_m``, ``cable_length_m``, ``robot_mass_kg``) expands through
:func:`regular_team`; the load's inertia is then the plate inertia of
:func:`plate_inertia` unless ``[load]`` gives ``inertia_kgm2``.

Modules: :mod:`~onboard.config.schema` (the classes and their ranges),
:mod:`~onboard.config.checks` (rules across fields),
:mod:`~onboard.config.errors` (:class:`ConfigError`, pydantic's errors in the
file's terms), :mod:`~onboard.config.load` (reading),
:mod:`~onboard.config.toml` (writing), :mod:`~onboard.config.platform` (the
regular team), :mod:`~onboard.config.geometry` (cable circles, the N-gon) and
:mod:`~onboard.config.graph` (the communication graph). This package imports
nothing else from ``onboard``: every other layer imports it.
"""

from onboard.config import graph
from onboard.config.errors import ROOT_KEY, ConfigError
from onboard.config.geometry import (
    CableCircle,
    cable_circle,
    circumradius,
    plate_inertia,
    regular_vertices,
)
from onboard.config.load import TEAMS_DIR, load_team, team_from_dict, validate_team
from onboard.config.platform import regular_team
from onboard.config.schema import (
    CONSENSUS_PART_SIZE,
    ArenaConfig,
    ConsensusPart,
    ConsensusPartName,
    ControllerConfig,
    ControllerKind,
    DeadlinePolicy,
    DisturbanceConfig,
    GraphConfig,
    GraphKind,
    LoadConfig,
    Obstacle,
    RobotConfig,
    SafetyConfig,
    Schedule,
    SolveMode,
    TeamConfig,
    Vec3,
    VisionConfig,
    Weights,
)
from onboard.config.toml import dump_team_toml, team_to_dict

__all__ = [
    "CONSENSUS_PART_SIZE",
    "ROOT_KEY",
    "TEAMS_DIR",
    "ArenaConfig",
    "CableCircle",
    "ConfigError",
    "ConsensusPart",
    "ConsensusPartName",
    "ControllerConfig",
    "ControllerKind",
    "DeadlinePolicy",
    "DisturbanceConfig",
    "GraphConfig",
    "GraphKind",
    "LoadConfig",
    "Obstacle",
    "RobotConfig",
    "SafetyConfig",
    "Schedule",
    "SolveMode",
    "TeamConfig",
    "Vec3",
    "VisionConfig",
    "Weights",
    "cable_circle",
    "circumradius",
    "dump_team_toml",
    "graph",
    "load_team",
    "plate_inertia",
    "regular_team",
    "regular_vertices",
    "team_from_dict",
    "team_to_dict",
    "validate_team",
]
