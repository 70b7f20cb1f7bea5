"""Team configuration: one TOML file describes a whole Fly-Crane team.

The dataclasses below are the interface every component reads (controller,
simulator, ground station). They are frozen; build them with
:func:`load_team` (from a file), :func:`team_from_dict` (from parsed TOML) or
:func:`regular_team` (the regular N-robot platform), and check ones built in
code with :func:`validate_team`. Every loader validates and raises
:class:`ConfigError` whose message starts with the offending key path,
e.g. ``robots[2].cable_lengths_m: must be > 0, got -1.0``.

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
    [safety]                        # SafetyConfig: fault thresholds (DESIGN §7, §8)

Instead of ``[[robots]]`` a ``[platform]`` table (``regular = N``,
``edge_length_m``, ``cable_length_m``, ``robot_mass_kg``) expands through
:func:`regular_team`; the load's inertia is then the plate inertia of
:func:`plate_inertia` unless ``[load]`` gives ``inertia_kgm2``.

Defaults reproduce the paper's values (De Carli et al., §IV).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import numbers
import os
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from onboard.config import graph as _graph
from onboard.config.geometry import CableCircle as CableCircle
from onboard.config.geometry import (
    cable_circle,
    plate_inertia,
    regular_vertices,
)
from onboard.config.geometry import circumradius as circumradius

Vec3 = tuple[float, float, float]

ConsensusPartName = Literal["position", "velocity", "angular_velocity"]
GraphKind = Literal["complete", "ring", "line", "edges"]
SolveMode = Literal["rti", "converged"]
DeadlinePolicy = Literal["wait", "reuse_last", "drop"]
ControllerKind = Literal["distributed", "centralized"]

#: Number of consensus numbers per node contributed by each part (DESIGN §5).
CONSENSUS_PART_SIZE: dict[str, int] = {"position": 3, "velocity": 3, "angular_velocity": 3}


class ConfigError(ValueError):
    """A team configuration is invalid. ``key`` is the dotted path of the bad value.

    ``str(error)`` is ``"<key>: <message>"``, followed by ``" (in <source>)"``
    when the configuration came from a file or a named dict.
    """

    def __init__(self, key: str, message: str, source: str | None = None) -> None:
        text = f"{key}: {message}" if source is None else f"{key}: {message} (in {source})"
        super().__init__(text)
        self.key = key
        self.message = message
        self.source = source


@dataclass(frozen=True)
class RobotConfig:
    """One multirotor and its two cables (paper Fig. 2)."""

    #: Load-frame attachment points ^L B_i1, ^L B_i2 of the two cables [m].
    attach_points_m: tuple[Vec3, Vec3]
    #: Cable lengths l_i1, l_i2 [m].
    cable_lengths_m: tuple[float, float] = (1.1, 1.1)
    #: Vehicle mass [kg].
    mass_kg: float = 1.3


@dataclass(frozen=True)
class LoadConfig:
    """The rigid platform."""

    mass_kg: float = 0.338
    #: Principal moments of inertia about the load frame axes [kg m^2].
    inertia_kgm2: Vec3 = (0.02, 0.02, 0.04)
    #: Where the load rests before take-off (world ENU) [m].
    initial_position_m: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Weights:
    """Diagonal cost weights of (9)-(10); paper §IV values by default, except P_α.

    P_α and P_αT are 1 (the paper: 0.01). The cable angles are the formation's
    internal motion, which moves the robots and not the load; at 0.01 its
    restoring cost is 2·10⁴ times weaker than the load's, so after a
    disturbance the formation drifts for tens of seconds while the load tracks
    (docs: design, "The formation's own motion").
    """

    p: Vec3 = (200.0, 200.0, 200.0)
    q: Vec3 = (200.0, 200.0, 200.0)
    v: Vec3 = (8.0, 8.0, 8.0)
    omega: Vec3 = (0.1, 0.1, 0.1)
    alpha: float = 1.0
    omega_alpha: float = 0.01
    u: Vec3 = (1.0, 1.0, 1.0)
    #: Terminal weights P_pT, P_qT, P_alphaT of (10).
    p_terminal: Vec3 = (200.0, 200.0, 200.0)
    q_terminal: Vec3 = (200.0, 200.0, 200.0)
    alpha_terminal: float = 1.0


@dataclass(frozen=True)
class ConsensusPart:
    """One part of the consensus vector z_i and its ADMM penalty rho (DESIGN §5)."""

    name: ConsensusPartName
    rho: float


@dataclass(frozen=True)
class Obstacle:
    """A sphere robots must keep away from: ||p_i - center|| >= safe_distance_m."""

    center_m: Vec3
    radius_m: float
    #: Minimum distance of a robot's centre from the obstacle's centre [m].
    safe_distance_m: float


@dataclass(frozen=True)
class ControllerConfig:
    """Controller parameters (paper §III, §IV): the DNMPC, or the centralized MPC (8)."""

    horizon_steps: int = 20
    horizon_s: float = 1.0
    weights: Weights = field(default_factory=Weights)
    consensus: tuple[ConsensusPart, ...] = (
        ConsensusPart("position", 20.0),
        ConsensusPart("angular_velocity", 10.0),
    )
    alpha_min_rad: float = math.pi / 4
    alpha_max_rad: float = 2 * math.pi / 3
    #: The plans keep α this far inside [alpha_min_rad, alpha_max_rad] (constraint
    #: tightening of (5)), so that the robots' tracking error does not take the
    #: real cable angles outside the bounds [rad].
    alpha_tightening_rad: float = 0.035
    #: Desired cable angle alpha^d of (9).
    alpha_nominal_rad: float = 5 * math.pi / 12
    #: No plan brings two robots closer than this: from ``SEPARATION_LEAD_S`` ahead
    #: on, each robot's α is capped so that it keeps this distance from every other
    #: robot at that robot's current cable angle (:mod:`onboard.core.formation`). At least
    #: ``safety.min_separation_m``; 0 = no cap [m].
    min_separation_m: float = 0.6
    a_max_mps2: float = 6.0
    v_max_mps: float = 3.0
    obstacles: tuple[Obstacle, ...] = ()
    #: Control (setpoint) rate [Hz]; paper: 30 Hz.
    rate_hz: float = 30.0
    #: ADMM iterations per control tick (K).
    admm_iterations: int = 3
    #: Primal step (16): one SQP step ("rti") or iterate to tolerance ("converged").
    solve_mode: SolveMode = "rti"
    #: Converged mode: IPOPT tolerance and iteration limit per primal step.
    converged_tol: float = 1e-8
    converged_max_iter: int = 100
    #: What to do with a neighbour whose message for this iteration is late.
    deadline_policy: DeadlinePolicy = "reuse_last"
    #: The robot's initial state x̂_i of (8)/(16) is its previous plan, shifted to
    #: now, while the measured position is within this distance of it; the
    #: low-level controller closes the robot's own loop (paper §III-C). Farther
    #: away, the measurement resets the plan. 0 = always the measurement [m].
    robot_state_tolerance_m: float = 0.1
    #: Add to each robot's acceleration setpoint the change of its cables' pull
    #: that the reference's load acceleration needs (Newton–Euler of the load,
    #: split over the cables by statics; see :func:`onboard.core.model.cable_force_change`).
    #: The low-level integrator absorbs only the slowly varying part (the
    #: weight share); without this a circling load drifts outward. Off for a
    #: plant without cables (the kinematic one).
    cable_feedforward: bool = True
    #: Setpoints are read from the plan this far past the moment they are sent.
    #: The autopilot holds each one until the next (1/rate_hz later) and lags
    #: it a little; reading ahead by about a third of the period cancels most
    #: of that (MuJoCo SITL, 30 Hz: circle RMS 17 → 7 mm) [s].
    setpoint_lead_s: float = 0.01
    #: Which controller flies the team: "distributed", the DNMPC of §III-B (local
    #: problems (16), ADMM (17) with the graph neighbours), or "centralized", the
    #: baseline: every agent solves the whole problem (8) itself from the shared
    #: load measurement and flies its own robot's part; no consensus messages, one
    #: solve per tick (admm_iterations, deadline_policy and the graph unused).
    kind: ControllerKind = "distributed"

    @property
    def dt_s(self) -> float:
        """Shooting interval Δt = T/H."""
        return self.horizon_s / self.horizon_steps

    @property
    def n_z(self) -> int:
        """Numbers per node in the consensus vector."""
        return sum(CONSENSUS_PART_SIZE[p.name] for p in self.consensus)


@dataclass(frozen=True)
class GraphConfig:
    """Communication graph (paper §II-A); must be connected."""

    kind: GraphKind = "complete"
    #: Only for kind == "edges": undirected edges (i, j), i != j.
    edges: tuple[tuple[int, int], ...] = ()


@dataclass(frozen=True)
class SafetyConfig:
    """Fault thresholds and mission timing of the onboard service (DESIGN §7, §8).

    Read by :mod:`onboard.control.supervisor` (fault detection) and :mod:`onboard.control.mission`
    (take-off and ``start`` checks). Every value is > 0.
    """

    #: A neighbour silent for longer than this is lost → HOLD (DESIGN §8) [s].
    peer_lost_s: float = 0.5
    #: A neighbour that is heard but none of whose consensus vectors was in time
    #: (from the previous tick's last iteration on, :mod:`onboard.control.exchange`) for
    #: this long is lost too (DESIGN §8). The duals restart each tick, so late
    #: vectors only blur the agreement; this is for a link (or peer) too slow to
    #: cooperate at all, not for a busy moment [s].
    peer_late_s: float = 2.0
    #: A load pose older than this is stale → HOLD (DESIGN §8) [s].
    mocap_timeout_s: float = 0.5
    #: A failing solver may reuse the shifted previous plan this long, then HOLD [s].
    plan_reuse_s: float = 0.3
    #: HOLD brakes the robot to a stop along its velocity at this deceleration,
    #: then holds the stopping point (:mod:`onboard.core.brake`) [m/s²].
    hold_decel_mps2: float = 1.5
    #: Time kept back for each later ADMM iteration of the tick: iteration k of K
    #: waits for the neighbours until 0.9·T − (K−1−k)·this after the tick start
    #: (DESIGN §6), so late neighbours cost the early iterations first [s].
    iteration_deadline_s: float = 0.004
    #: TAKEOFF lifts the load this high above its resting position (DESIGN §7) [m].
    takeoff_height_m: float = 1.0
    #: The lifted load is settled once its speed stays below this [m/s] ...
    load_settled_speed_mps: float = 0.05
    #: ... for this long (DESIGN §7: the team is ready when the load is settled) [s].
    load_settled_s: float = 1.0
    #: Status alerts when α_i comes within this of a bound of (5); α_i beyond a bound
    #: by more than this → HOLD [rad].
    alpha_margin_rad: float = 0.05
    #: Two robots closer than this (MoCap, or a peer's reported position) → HOLD [m].
    min_separation_m: float = 0.5
    #: A ``start`` whose start time is further in the future than this is refused [s].
    max_start_delay_s: float = 30.0
    #: A ``start`` whose trajectory begins farther than this from the measured load
    #: is refused: the ground station flies a transfer there first [m] ...
    max_start_offset_m: float = 0.15
    #: ... or turned from the load's attitude by more than this [deg].
    max_start_turn_deg: float = 10.0
    #: A team command (arm, takeoff, start, land) is carried out only once every
    #: agent has accepted it; one not accepted by all within this is dropped, and
    #: an agent not where the team is this long after a team transition stops the
    #: others (TAKEOFF: they land; HOVER, TRACKING: HOLD; ARMED: disarm) [s].
    team_agree_s: float = 1.0


@dataclass(frozen=True)
class TeamConfig:
    """A whole team: what every agent, the simulator and the ground station read."""

    name: str
    robots: tuple[RobotConfig, ...]
    load: LoadConfig = field(default_factory=LoadConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    @property
    def n_robots(self) -> int:
        """N, the number of robots."""
        return len(self.robots)

    def edges(self) -> tuple[tuple[int, int], ...]:
        """Undirected communication edges (i, j), i < j, sorted (:mod:`onboard.config.graph`)."""
        return _graph.graph_edges(self.graph, self.n_robots)

    def neighbours(self, i: int) -> tuple[int, ...]:
        """N_i: the robots robot ``i`` exchanges consensus vectors with, sorted."""
        if not 0 <= i < self.n_robots:
            raise IndexError(f"robot index {i} out of range 0..{self.n_robots - 1}")
        return _graph.neighbours(self.edges(), self.n_robots)[i]


#: Directory of the team files shipped with the package.
TEAMS_DIR = Path(__file__).parent / "teams"

#: Key of errors about the whole document (not a table, invalid TOML).
ROOT_KEY = "<root>"

_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")

# --------------------------------------------------------------------------
# Regular platform
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Platform:
    """The ``[platform]`` shorthand: arguments of :func:`regular_team`."""

    regular: int
    edge_length_m: float = 0.866
    cable_length_m: float = 1.1
    robot_mass_kg: float = 1.3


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
    """The regular N-robot Fly-Crane (DESIGN §3 default geometry).

    The platform is the regular N-gon of :func:`regular_vertices`; robot i's
    cables (both ``cable_length_m`` long) attach at vertices i and i+1 (mod N),
    so it hangs over the midpoint of edge i. The load is a thin plate of
    ``load_mass_kg`` (:func:`plate_inertia`). Errors in the platform arguments
    name the ``[platform]`` key (``platform.regular`` for ``n``).
    """
    spec = _platform_spec(
        {
            "regular": n,
            "edge_length_m": edge_length_m,
            "cable_length_m": cable_length_m,
            "robot_mass_kg": robot_mass_kg,
        }
    )
    load_mass = _coerce_float(load_mass_kg, "load.mass_kg")
    team = TeamConfig(
        name=name,
        robots=_regular_robots(spec),
        load=LoadConfig(mass_kg=load_mass, inertia_kgm2=_platform_inertia(spec, load_mass)),
        controller=ControllerConfig() if controller is None else controller,
        graph=GraphConfig() if graph is None else graph,
    )
    validate_team(team)
    return team


def _platform_spec(raw: Any) -> _Platform:
    """Parse and check the ``[platform]`` table (or :func:`regular_team`'s arguments)."""
    spec: _Platform = _coerce(_Platform, raw, "platform")
    _check_ranges(spec, "platform")
    if not 2.0 * spec.cable_length_m > spec.edge_length_m:
        raise ConfigError(
            "platform.cable_length_m",
            f"cables of {spec.cable_length_m!r} m cannot both be taut over an edge of "
            f"{spec.edge_length_m!r} m: need cable_length_m > edge_length_m / 2",
        )
    return spec


def _regular_robots(spec: _Platform) -> tuple[RobotConfig, ...]:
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


def _platform_inertia(spec: _Platform, load_mass_kg: float) -> Vec3:
    return plate_inertia(load_mass_kg, spec.regular, spec.edge_length_m)


# --------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------


def load_team(path: str | os.PathLike[str]) -> TeamConfig:
    """Read, parse and validate a team TOML file (errors name the file as source)."""
    source = os.fspath(path)
    with open(path, "rb") as fh:
        try:
            data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(ROOT_KEY, f"not valid TOML: {exc}", source=source) from None
    return team_from_dict(data, source=source)


def team_from_dict(d: Mapping[str, Any], source: str = "<dict>") -> TeamConfig:
    """Build and validate a team from parsed TOML (layout in the module docstring).

    Raises :class:`ConfigError` naming the first bad key; ``source`` is added
    to the message.
    """
    try:
        team = _team_from_mapping(d)
        validate_team(team)
    except ConfigError as exc:
        raise ConfigError(exc.key, exc.message, source=source) from None
    return team


def _team_from_mapping(d: Any) -> TeamConfig:
    if not isinstance(d, Mapping):
        raise ConfigError(ROOT_KEY, f"expected a table, got {_kind(d)}")
    data = dict(d)
    if "platform" in data:
        data.update(_expand_platform(data))
    team: TeamConfig = _coerce(TeamConfig, data, "")
    return team


def _expand_platform(data: dict[Any, Any]) -> dict[str, Any]:
    """Replace ``[platform]`` by the robots (and load inertia) of :func:`regular_team`."""
    raw_platform = data.pop("platform")
    if "robots" in data:
        raise ConfigError("platform", "give either [platform] or [[robots]], not both")
    spec = _platform_spec(raw_platform)
    raw_load = data.get("load", {})
    load: LoadConfig = _coerce(LoadConfig, raw_load, "load")
    if isinstance(raw_load, Mapping) and "inertia_kgm2" not in raw_load:
        load = dataclasses.replace(load, inertia_kgm2=_platform_inertia(spec, load.mass_kg))
    return {"robots": _regular_robots(spec), "load": load}


# --------------------------------------------------------------------------
# Generic parsing: walk the dataclass type hints
# --------------------------------------------------------------------------


@cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _kind(value: Any) -> str:
    """Type and (short) value of ``value`` for error messages."""
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


def _coerce(hint: Any, value: Any, path: str) -> Any:
    """Check ``value`` against the type ``hint`` and normalise it (lists → tuples, int → float)."""
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _coerce_dataclass(hint, value, path)
    origin = get_origin(hint)
    if origin is Literal:
        return _coerce_choice(get_args(hint), value, path)
    if origin is tuple:
        return _coerce_tuple(get_args(hint), value, path)
    if hint is float:
        return _coerce_float(value, path)
    if hint is int:
        return _coerce_int(value, path)
    if hint is str:
        return _coerce_str(value, path)
    if hint is bool:
        return _coerce_bool(value, path)
    raise TypeError(f"unsupported configuration type {hint!r} at {path}")


def _coerce_dataclass(cls: type, value: Any, path: str) -> Any:
    """A table (or an instance of ``cls``) → ``cls``; missing keys take the defaults."""
    if isinstance(value, cls):
        items = {f.name: getattr(value, f.name) for f in dataclasses.fields(cls)}
    elif isinstance(value, Mapping):
        items = dict(value)
        _reject_unknown_keys(cls, items, path)
    else:
        raise ConfigError(path or ROOT_KEY, f"expected a table, got {_kind(value)}")
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        key = _join(path, f.name)
        if f.name in items:
            kwargs[f.name] = _coerce(hints[f.name], items[f.name], key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(key, "missing required key")
    return cls(**kwargs)


def _reject_unknown_keys(cls: type, items: Mapping[Any, Any], path: str) -> None:
    names = [f.name for f in dataclasses.fields(cls)]
    known = names + (["platform"] if cls is TeamConfig else [])
    for key in items:
        if not isinstance(key, str):
            raise ConfigError(path or ROOT_KEY, f"keys must be strings, got {_kind(key)}")
        if key not in names:
            raise ConfigError(_join(path, key), _unknown_message("key", key, known))


def _unknown_message(what: str, value: str, known: list[str]) -> str:
    close = difflib.get_close_matches(value, known, n=1)
    hint = (
        f"did you mean {close[0]!r}?" if close else "expected one of " + ", ".join(map(repr, known))
    )
    return f"unknown {what} {value!r}; {hint}"


def _coerce_choice(choices: tuple[str, ...], value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(
            path, f"expected one of {', '.join(map(repr, choices))}, got {_kind(value)}"
        )
    if value not in choices:
        raise ConfigError(path, _unknown_message("value", value, list(choices)))
    return value


def _coerce_tuple(args: tuple[Any, ...], value: Any, path: str) -> tuple[Any, ...]:
    if not isinstance(value, list | tuple):
        raise ConfigError(path, f"expected an array, got {_kind(value)}")
    if len(args) == 2 and args[1] is Ellipsis:
        args = (args[0],) * len(value)
    elif len(value) != len(args):
        raise ConfigError(path, f"expected {len(args)} entries, got {len(value)}")
    return tuple(
        _coerce(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
    )


def _coerce_float(value: Any, path: str) -> float:
    """A finite real number (ints accepted, bool is not a number)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(path, f"expected a number, got {_kind(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ConfigError(path, f"must be finite, got {value!r}")
    return x


def _coerce_int(value: Any, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(path, f"expected an integer, got {_kind(value)}")
    return int(value)


def _coerce_bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(path, f"expected true or false, got {_kind(value)}")
    return value


def _coerce_str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(path, f"expected a string, got {_kind(value)}")
    return value


# --------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Range:
    """Allowed interval of a number: ``low < x < high`` (``low <= x`` if inclusive)."""

    low: float = -math.inf
    high: float = math.inf
    low_inclusive: bool = False
    label: str = ""

    def contains(self, x: float) -> bool:
        above = x >= self.low if self.low_inclusive else x > self.low
        return above and x < self.high

    def describe(self) -> str:
        if self.label:
            return f"must be {self.label}"
        return f"must be {'>=' if self.low_inclusive else '>'} {self.low:g}"


_POSITIVE = _Range(0.0)
_NON_NEGATIVE = _Range(0.0, low_inclusive=True)
_ANGLE = _Range(0.0, math.pi, label="in (0, π)")


def _at_least(k: int) -> _Range:
    return _Range(float(k), low_inclusive=True)


#: Per-field ranges; every number in the field (scalar or vector) must lie in it.
_RANGES: dict[type, dict[str, _Range]] = {
    RobotConfig: {"cable_lengths_m": _POSITIVE, "mass_kg": _POSITIVE},
    LoadConfig: {"mass_kg": _POSITIVE, "inertia_kgm2": _POSITIVE},
    Weights: {f.name: _NON_NEGATIVE for f in dataclasses.fields(Weights)},
    ConsensusPart: {"rho": _POSITIVE},
    Obstacle: {"radius_m": _POSITIVE, "safe_distance_m": _POSITIVE},
    ControllerConfig: {
        "horizon_steps": _at_least(2),
        "horizon_s": _POSITIVE,
        "alpha_min_rad": _ANGLE,
        "alpha_max_rad": _ANGLE,
        "alpha_nominal_rad": _ANGLE,
        "alpha_tightening_rad": _NON_NEGATIVE,
        "a_max_mps2": _POSITIVE,
        "v_max_mps": _POSITIVE,
        "rate_hz": _POSITIVE,
        "admm_iterations": _at_least(1),
        "converged_tol": _POSITIVE,
        "converged_max_iter": _at_least(1),
        "robot_state_tolerance_m": _NON_NEGATIVE,
        "setpoint_lead_s": _NON_NEGATIVE,
        "min_separation_m": _NON_NEGATIVE,
    },
    SafetyConfig: {f.name: _POSITIVE for f in dataclasses.fields(SafetyConfig)},
    _Platform: {
        "regular": _at_least(3),
        "edge_length_m": _POSITIVE,
        "cable_length_m": _POSITIVE,
        "robot_mass_kg": _POSITIVE,
    },
}


def validate_team(team: TeamConfig) -> None:
    """Check a team (e.g. one built in code); raise :class:`ConfigError` naming the bad key.

    Checks, in order: types and finiteness of every field, per-field ranges,
    the team name, N ≥ 3 and reachable cable geometry, controller consistency
    (α bounds, rates, consensus parts, obstacles), the graph, and the safety
    timings against the controller's.
    """
    checked: TeamConfig = _coerce(TeamConfig, team, "")
    _check_ranges(checked, "")
    _check_name(checked.name)
    _check_robots(checked.robots)
    _check_controller(checked.controller)
    _check_graph(checked.graph, checked.n_robots)
    _check_safety(checked.safety, checked.controller)


def _check_ranges(obj: Any, path: str) -> None:
    """Walk a dataclass tree and check every field listed in :data:`_RANGES`."""
    rules = _RANGES.get(type(obj), {})
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = _join(path, f.name)
        if f.name in rules:
            _check_range(value, rules[f.name], key)
        elif dataclasses.is_dataclass(value):
            _check_ranges(value, key)
        elif isinstance(value, tuple):
            for i, item in enumerate(value):
                if dataclasses.is_dataclass(item):
                    _check_ranges(item, f"{key}[{i}]")


def _check_range(value: Any, rule: _Range, key: str) -> None:
    for x in _numbers(value):
        if not rule.contains(x):
            raise ConfigError(key, f"{rule.describe()}, got {x!r}")


def _numbers(value: Any) -> Iterator[float]:
    if isinstance(value, tuple):
        for item in value:
            yield from _numbers(item)
    else:
        yield value


def _check_name(name: str) -> None:
    if not _NAME_RE.fullmatch(name):
        raise ConfigError(
            "name",
            "must be a non-empty Zenoh key segment of letters, digits, '_' and '-' "
            f"(it goes into flycrane/<team>/...), got {name!r}",
        )


def _check_robots(robots: tuple[RobotConfig, ...]) -> None:
    if len(robots) < 3:
        raise ConfigError(
            "robots",
            f"need at least 3 robots to control the load's full pose, got {len(robots)}",
        )
    for i, robot in enumerate(robots):
        _check_reachable(robot, f"robots[{i}]")


def _check_reachable(robot: RobotConfig, path: str) -> None:
    """The two cable spheres must meet in a circle with an outward direction (DESIGN §3)."""
    try:
        cable_circle(robot)
    except ValueError as exc:
        s = math.dist(*robot.attach_points_m)
        l1, l2 = robot.cable_lengths_m
        blame_cables = s > 1e-9 and not abs(l1 - l2) < s < l1 + l2
        key = "cable_lengths_m" if blame_cables else "attach_points_m"
        raise ConfigError(_join(path, key), f"unreachable geometry: {exc}") from None


def _check_controller(c: ControllerConfig) -> None:
    _check_alpha(c)
    period = 1.0 / c.rate_hz
    if period > c.horizon_s:
        raise ConfigError(
            "controller.rate_hz",
            f"control period 1/rate_hz = {period:g} s is longer than the horizon "
            f"horizon_s = {c.horizon_s:g} s",
        )
    _check_consensus(c.consensus)
    _check_obstacles(c.obstacles)


def _check_alpha(c: ControllerConfig) -> None:
    """Bounds (5): α_min < α_max, and α^d of (9) inside them."""
    if not c.alpha_min_rad < c.alpha_max_rad:
        raise ConfigError(
            "controller.alpha_min_rad",
            f"must be < alpha_max_rad = {c.alpha_max_rad!r}, got {c.alpha_min_rad!r}",
        )
    if not c.alpha_min_rad <= c.alpha_nominal_rad <= c.alpha_max_rad:
        raise ConfigError(
            "controller.alpha_nominal_rad",
            f"must lie in [alpha_min_rad, alpha_max_rad] = [{c.alpha_min_rad!r}, "
            f"{c.alpha_max_rad!r}], got {c.alpha_nominal_rad!r}",
        )
    low, high = c.alpha_min_rad + c.alpha_tightening_rad, c.alpha_max_rad - c.alpha_tightening_rad
    if not low <= c.alpha_nominal_rad <= high:
        raise ConfigError(
            "controller.alpha_tightening_rad",
            f"leaves [{low!r}, {high!r}] for the plans, which must contain "
            f"alpha_nominal_rad = {c.alpha_nominal_rad!r}; got {c.alpha_tightening_rad!r}",
        )


def _check_consensus(parts: tuple[ConsensusPart, ...]) -> None:
    """Consensus parts (DESIGN §5): non-empty, distinct, and enough to pin the load."""
    if not parts:
        raise ConfigError("controller.consensus", "must list at least one consensus part")
    seen: list[str] = []
    for i, part in enumerate(parts):
        if part.name in seen:
            raise ConfigError(
                f"controller.consensus[{i}].name", f"duplicate consensus part {part.name!r}"
            )
        seen.append(part.name)
    if "angular_velocity" not in seen or not {"position", "velocity"} & set(seen):
        raise ConfigError(
            "controller.consensus",
            f"parts {seen} cannot pin the load trajectory: the robots must agree on "
            "'angular_velocity' (else each local load copy may rotate differently) and on "
            "'position' or 'velocity' (else it may translate differently)",
        )


def _check_obstacles(obstacles: tuple[Obstacle, ...]) -> None:
    for i, o in enumerate(obstacles):
        if not o.safe_distance_m > o.radius_m:
            raise ConfigError(
                f"controller.obstacles[{i}].safe_distance_m",
                f"must be > radius_m = {o.radius_m!r} (it is measured from the obstacle's "
                f"centre), got {o.safe_distance_m!r}",
            )


def _check_graph(g: GraphConfig, n: int) -> None:
    """Explicit edges must be simple and in range; the graph must be connected."""
    if g.kind != "edges":
        if g.edges:
            raise ConfigError(
                "graph.edges", f"only used with kind = 'edges', got kind = {g.kind!r}"
            )
        return
    _check_edge_list(g.edges, n)
    missing = sorted(set(range(n)) - _graph.reachable(g.edges, n))
    if missing:
        raise ConfigError(
            "graph.edges", f"graph is disconnected: robots {missing} cannot reach robot 0"
        )


def _check_edge_list(edges: tuple[tuple[int, int], ...], n: int) -> None:
    seen: set[tuple[int, int]] = set()
    for k, (i, j) in enumerate(edges):
        key = f"graph.edges[{k}]"
        if i == j:
            raise ConfigError(key, f"self-loop ({i}, {j})")
        if not (0 <= i < n and 0 <= j < n):
            raise ConfigError(key, f"edge ({i}, {j}) names a robot outside 0..{n - 1}")
        pair = (min(i, j), max(i, j))
        if pair in seen:
            raise ConfigError(key, f"duplicate edge {pair}")
        seen.add(pair)


def _check_safety(s: SafetyConfig, c: ControllerConfig) -> None:
    """Safety timings (DESIGN §8) must fit the controller's tick, horizon and α bounds."""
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
    half_band = (c.alpha_max_rad - c.alpha_min_rad) / 2.0
    if not s.alpha_margin_rad < half_band:
        raise ConfigError(
            "safety.alpha_margin_rad",
            f"must be < (alpha_max_rad - alpha_min_rad) / 2 = {half_band!r} (else α is always "
            f"near a bound), got {s.alpha_margin_rad!r}",
        )


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------


def team_to_dict(team: TeamConfig) -> dict[str, Any]:
    """Every field as plain dicts, lists, strings and numbers.

    The inverse of :func:`team_from_dict`; :func:`dump_team_toml` writes it as TOML.
    """
    out: dict[str, Any] = _plain(team)
    return out


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def dump_team_toml(team: TeamConfig) -> str:
    """The team as a TOML document that :func:`load_team` reads back to an equal team."""
    return "\n".join(_toml_table(team_to_dict(team), "")).lstrip("\n") + "\n"


def _toml_table(table: Mapping[str, Any], prefix: str) -> list[str]:
    """Lines of one table: its key/values first, then sub-tables and arrays of tables."""
    lines = [
        f"{_toml_key(k)} = {_toml_value(v)}"
        for k, v in table.items()
        if not isinstance(v, Mapping) and not _is_table_array(v)
    ]
    for k, v in table.items():
        name = prefix + _toml_key(k)
        if isinstance(v, Mapping):
            lines += ["", f"[{name}]", *_toml_table(v, name + ".")]
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{name}]]", *_toml_table(item, name + ".")]
    return lines


def _is_table_array(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, Mapping) for v in value)


def _toml_key(key: str) -> str:
    return key if _NAME_RE.fullmatch(key) else _toml_string(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _toml_float(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {_kind(value)} as a TOML value")


def _toml_float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)  # shortest round-trip form, always valid TOML ("1.0", "1e-06")


def _toml_string(s: str) -> str:
    """A TOML basic string: escape quotes, backslashes and control characters."""
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'
