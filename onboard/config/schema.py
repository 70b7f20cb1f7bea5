"""The team-file schema: frozen dataclasses, each range beside its field.

The classes are pydantic dataclasses, so they stay real frozen dataclasses
(``dataclasses.replace``, ``dataclasses.fields``, equality, hashing and
``repr`` as before) and validate whenever they are built: by a loader, by
their constructor and by ``dataclasses.replace``. A bad value raises
:class:`~onboard.config.errors.ConfigError` naming the field, e.g.
``horizon_steps: must be >= 2, got 1 (in ControllerConfig)``; the loaders
report the same error with the key's full path in the file.

Numbers are strict: ints are accepted for floats (and become floats), bools
and strings are not numbers, nothing is non-finite. Arrays are TOML arrays
(lists) or tuples; tables are TOML tables or instances. Rules across fields
are in :mod:`onboard.config.checks`.

Defaults reproduce the paper's values (De Carli et al., §IV).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import field
from typing import Annotated, Any, Literal, TypeVar, cast, dataclass_transform

import pydantic.dataclasses
from pydantic import (
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from onboard.config import checks
from onboard.config import graph as _graph
from onboard.config.errors import config_error

Vec3 = tuple[float, float, float]

ConsensusPartName = Literal["position", "velocity", "angular_velocity"]
GraphKind = Literal["complete", "ring", "line", "edges"]
SolveMode = Literal["rti", "converged"]
DeadlinePolicy = Literal["wait", "reuse_last", "drop"]
ControllerKind = Literal["distributed", "centralized"]
Schedule = Literal["synchronous", "pipelined"]

#: Number of consensus numbers per node contributed by each part (docs/design.md §5).
CONSENSUS_PART_SIZE: dict[str, int] = {"position": 3, "velocity": 3, "angular_velocity": 3}

# --------------------------------------------------------------------------
# Field types
# --------------------------------------------------------------------------

T = TypeVar("T")
C = TypeVar("C", bound=type)

#: A finite number; an int is accepted and becomes a float, a bool or a string is refused.
Real = Annotated[float, Strict()]
#: An integer; a bool or a float (even 3.0) is refused.
Integer = Annotated[int, Strict()]
Boolean = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]

#: The ranges most fields share; the others are written out at their field.
Positive = Annotated[Real, Field(gt=0.0)]
NonNegative = Annotated[Real, Field(ge=0.0)]
#: A cable angle strictly between horizontal outward (0) and inward (π) [rad].
Angle = Annotated[Real, Field(gt=0.0, lt=math.pi)]


def _array(value: object) -> object:
    """Arrays are lists (TOML) or tuples: a set or a generator has no fixed order."""
    if isinstance(value, list | tuple):
        return value
    raise PydanticCustomError("tuple_type", "Input should be a valid tuple")


_ARRAY = BeforeValidator(_array)
Pair = Annotated[tuple[T, T], _ARRAY]
Triple = Annotated[tuple[T, T, T], _ARRAY]
Array = Annotated[tuple[T, ...], _ARRAY]

# --------------------------------------------------------------------------
# The classes
# --------------------------------------------------------------------------

#: Unknown keys are refused; floats must be finite.
_PYDANTIC = ConfigDict(extra="forbid", allow_inf_nan=False)


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, Field))
def config_class(cls: C) -> C:
    """A frozen pydantic dataclass whose constructor raises ConfigError, not ValidationError."""
    built = pydantic.dataclasses.dataclass(frozen=True, config=_PYDANTIC)(cls)
    validate: Callable[..., None] = built.__init__

    @functools.wraps(validate)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:  # noqa: N807
        try:
            validate(self, *args, **kwargs)
        except ValidationError as exc:
            raise config_error(exc, cls, source=cls.__name__) from None

    built.__init__ = __init__  # type: ignore[method-assign]
    return cast(C, built)


@config_class
class RobotConfig:
    """One multirotor and its two cables (paper Fig. 2)."""

    #: Load-frame attachment points ^L B_i1, ^L B_i2 of the two cables [m].
    attach_points_m: Pair[Triple[Real]]
    #: Cable lengths l_i1, l_i2 [m].
    cable_lengths_m: Pair[Positive] = (1.1, 1.1)
    #: Vehicle mass [kg].
    mass_kg: Positive = 1.3

    @model_validator(mode="after")
    def _reachable(self) -> RobotConfig:
        checks.check_reachable(self)
        return self


@config_class
class LoadConfig:
    """The rigid platform."""

    mass_kg: Positive = 0.338
    #: Principal moments of inertia about the load frame axes [kg m^2].
    inertia_kgm2: Triple[Positive] = (0.02, 0.02, 0.04)
    #: Where the load rests before take-off (world ENU) [m].
    initial_position_m: Triple[Real] = (0.0, 0.0, 0.0)


@config_class
class Weights:
    """Diagonal cost weights of (9)-(10); paper §IV values by default, except P_α.

    P_α and P_αT are 1 (the paper: 0.01). The cable angles are the formation's
    internal motion, which moves the robots and not the load; at 0.01 its
    restoring cost is 2·10⁴ times weaker than the load's, so after a
    disturbance the formation drifts for tens of seconds while the load tracks
    (docs: design, "The formation's own motion"). Every weight is >= 0.
    """

    p: Triple[NonNegative] = (200.0, 200.0, 200.0)
    q: Triple[NonNegative] = (200.0, 200.0, 200.0)
    v: Triple[NonNegative] = (8.0, 8.0, 8.0)
    omega: Triple[NonNegative] = (0.1, 0.1, 0.1)
    alpha: NonNegative = 1.0
    omega_alpha: NonNegative = 0.01
    u: Triple[NonNegative] = (1.0, 1.0, 1.0)
    #: Terminal weights P_pT, P_qT, P_alphaT of (10).
    p_terminal: Triple[NonNegative] = (200.0, 200.0, 200.0)
    q_terminal: Triple[NonNegative] = (200.0, 200.0, 200.0)
    alpha_terminal: NonNegative = 1.0


@config_class
class DisturbanceConfig:
    """The disturbance estimate (:mod:`onboard.core.disturbance`, docs/design.md §5):
    each agent fits the load's offset from the position its OCP was asked for,
    d0 + R(q_L)·d_b, and asks the OCP for the reference minus that offset."""

    enabled: Boolean = True
    #: Memory of the exponentially weighted fit [s].
    memory_s: Positive = 5.0
    #: The offset at any node is capped at this, in norm [m].
    max_offset_m: Positive = 0.1
    #: While the load is farther than this from its reference, the error is a fault
    #: or a transient, not a model error: not learned [m].
    gate_m: Positive = 0.05


@config_class
class ConsensusPart:
    """One part of the consensus vector z_i and its ADMM penalty rho (docs/design.md §5)."""

    name: ConsensusPartName
    rho: Positive


@config_class
class Obstacle:
    """A sphere robots must keep away from: ||p_i - center|| >= safe_distance_m."""

    center_m: Triple[Real]
    radius_m: Positive
    #: Minimum distance of a robot's centre from the obstacle's centre [m].
    safe_distance_m: Positive

    @model_validator(mode="after")
    def _outside(self) -> Obstacle:
        checks.check_obstacle(self)
        return self


@config_class
class ControllerConfig:
    """Controller parameters (paper §III, §IV): the DNMPC, or the centralized MPC (8)."""

    horizon_steps: Annotated[Integer, Field(ge=2)] = 20
    horizon_s: Positive = 1.0
    weights: Weights = field(default_factory=Weights)
    consensus: Array[ConsensusPart] = (
        ConsensusPart("position", 20.0),
        ConsensusPart("angular_velocity", 10.0),
    )
    alpha_min_rad: Angle = math.pi / 4
    alpha_max_rad: Angle = 2 * math.pi / 3
    #: The plans keep α this far inside [alpha_min_rad, alpha_max_rad] (constraint
    #: tightening of (5)), so that the robots' tracking error does not take the
    #: real cable angles outside the bounds; a robot's lasting offset of its real
    #: angle from its plan's moves its bounds on top (:meth:`onboard.core.mpc.Mpc.set_state`).
    #: 0.035 let a robot overshoot its plan's bound by 0.07 where the yaw rotation
    #: brings α down to it fast (lockstep MuJoCo, realistic seed 3) [rad].
    alpha_tightening_rad: NonNegative = 0.07
    #: Desired cable angle alpha^d of (9).
    alpha_nominal_rad: Angle = 5 * math.pi / 12
    #: No plan brings two robots closer than this: from ``SEPARATION_LEAD_S`` ahead
    #: on, each robot's α is capped so that it keeps this distance from every other
    #: robot at that robot's current cable angle (:mod:`onboard.core.formation`). At least
    #: ``safety.min_separation_m``; 0 = no cap [m].
    min_separation_m: NonNegative = 0.6
    a_max_mps2: Positive = 6.0
    v_max_mps: Positive = 3.0
    obstacles: Array[Obstacle] = ()
    #: Control (setpoint) rate [Hz]; paper: 30 Hz.
    rate_hz: Positive = 30.0
    #: ADMM iterations per control tick (K).
    admm_iterations: Annotated[Integer, Field(ge=1)] = 3
    #: Primal step (16): one SQP step ("rti") or iterate to tolerance ("converged").
    solve_mode: SolveMode = "rti"
    #: Converged mode: IPOPT tolerance and iteration limit per primal step.
    converged_tol: Positive = 1e-8
    converged_max_iter: Annotated[Integer, Field(ge=1)] = 100
    #: What to do with a neighbour whose message for this iteration is late.
    deadline_policy: DeadlinePolicy = "reuse_last"
    #: The robot's initial state x̂_i of (8)/(16) is its previous plan, shifted to
    #: now, while the measured position is within this distance of it; the
    #: low-level controller closes the robot's own loop (paper §III-C). Farther
    #: away, the measurement resets the plan. 0 = always the measurement [m].
    robot_state_tolerance_m: NonNegative = 0.1
    #: Add to each robot's acceleration setpoint the change of its cables' pull
    #: that the reference's load acceleration needs (Newton–Euler of the load,
    #: split over the cables by statics; see :func:`onboard.core.model.cable_force_change`).
    #: The low-level integrator absorbs only the slowly varying part (the
    #: weight share); without this a circling load drifts outward. Off for a
    #: plant without cables (the kinematic one).
    cable_feedforward: Boolean = True
    #: Setpoints are read from the plan this far past the moment they are sent.
    #: The autopilot holds each one until the next (1/rate_hz later) and lags
    #: it a little. The best lead shrinks with the period, about T/2 − 6.7 ms
    #: (lockstep MuJoCo, circle and spiral: 10 ms at 30 Hz, circle RMS 15 → 6 mm;
    #: 3 ms at 50 Hz; 0 at 100 Hz, docs/results.md): set it with ``rate_hz``
    #: (``flycrane-sitl … --rate-hz`` does, for a team at this default) [s].
    setpoint_lead_s: NonNegative = 0.01
    #: Which controller flies the team: "distributed", the DNMPC of §III-B (local
    #: problems (16), ADMM (17) with the graph neighbours), or "centralized", the
    #: baseline: every agent solves the whole problem (8) itself from the shared
    #: load measurement and flies its own robot's part; no consensus messages, one
    #: solve per tick (admm_iterations, deadline_policy and the graph unused).
    kind: ControllerKind = "distributed"
    #: How the DNMPC's ADMM meets the ticks (docs/design.md §5). "pipelined": one dual
    #: and one primal step per tick with each neighbour's vector of the previous tick
    #: (shifted like the plan); nothing waits, the setpoint follows one solve, and the
    #: duals carry over from tick to tick (admm_iterations and the slow-link rule
    #: unused). "synchronous": the paper's Algorithm 1, admm_iterations rounds of
    #: (16)-(17) per tick, each waiting for the neighbours' vectors until its deadline;
    #: the duals restart every tick. Pipelined is the default: on a loaded 2-core
    #: machine it kept the deadlines the synchronous one missed (docs/results.md).
    schedule: Schedule = "pipelined"
    #: Pipelined schedule: the carried duals fade with this time constant. A lost or
    #: late vector makes the two dual steps of an edge differ; the difference would
    #: act on the agreed load plan for good if carried unchanged [s].
    dual_memory_s: Positive = 0.5
    #: What the model leaves out, estimated and compensated (on by default).
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)

    @model_validator(mode="after")
    def _consistent(self) -> ControllerConfig:
        checks.check_controller(self)
        return self

    @property
    def dt_s(self) -> float:
        """Shooting interval Δt = T/H."""
        return self.horizon_s / self.horizon_steps

    @property
    def iterations_per_tick(self) -> int:
        """Primal solves per tick: K synchronous, 1 pipelined or centralized."""
        if self.kind == "centralized" or self.schedule == "pipelined":
            return 1
        return self.admm_iterations

    @property
    def n_z(self) -> int:
        """Numbers per node in the consensus vector."""
        return sum(CONSENSUS_PART_SIZE[p.name] for p in self.consensus)


@config_class
class GraphConfig:
    """Communication graph (paper §II-A); must be connected."""

    kind: GraphKind = "complete"
    #: Only for kind == "edges": undirected edges (i, j), i != j.
    edges: Array[Pair[Integer]] = ()

    @model_validator(mode="after")
    def _edges_for_kind(self) -> GraphConfig:
        checks.check_graph_kind(self)
        return self


@config_class
class SafetyConfig:
    """Fault thresholds and mission timing of the onboard service (docs/design.md §7, §8).

    Read by :mod:`onboard.control.supervisor` (fault detection) and :mod:`onboard.control.mission`
    (take-off and ``start`` checks). Every value is > 0 but ``gs_timeout_s`` (0: off).
    """

    #: A neighbour silent for longer than this is lost → HOLD (docs/design.md §8) [s].
    peer_lost_s: Positive = 0.5
    #: A neighbour that is heard but none of whose consensus vectors was in time
    #: (from the previous tick's last iteration on, :mod:`onboard.control.exchange`) for
    #: this long is lost too (docs/design.md §8). The duals restart each tick
    #: (synchronous) or fade with ``controller.dual_memory_s`` (pipelined), so late
    #: vectors only blur the agreement; this is for a link (or peer) too slow to
    #: cooperate at all, not for a busy moment [s].
    peer_late_s: Positive = 2.0
    #: A load pose older than this is stale → HOLD (docs/design.md §8) [s].
    mocap_timeout_s: Positive = 0.5
    #: A failing solver may reuse the shifted previous plan this long, then HOLD [s].
    plan_reuse_s: Positive = 0.3
    #: HOLD brakes the robot to a stop along its velocity at this deceleration,
    #: then holds the stopping point (:mod:`onboard.core.brake`) [m/s²]. A trade
    #: between two faults (docs/results.md): a robot whose setpoints froze (its
    #: autopilot link cut, noticed after the telemetry timeout) has already stopped,
    #: and the others must stop soon after it (1.5: α left its bounds); one whose
    #: agent died flies on along its last setpoint, and survivors that stop too
    #: hard close on it (3.0, PX4's MPC_ACC_HOR: 0.64 m apart).
    hold_decel_mps2: Positive = 2.25
    #: Time kept back for each later ADMM iteration of the tick: iteration k of K
    #: waits for the neighbours until 0.9·T − (K−1−k)·this after the tick start
    #: (docs/design.md §6), so late neighbours cost the early iterations first [s].
    iteration_deadline_s: Positive = 0.004
    #: ``arm`` is refused unless the drone stands within this (horizontally) of where
    #: robot i takes off to, and the load (MoCap) lies within it of
    #: ``load.initial_position_m``: TAKEOFF flies to those places, so from elsewhere
    #: the team would fly sideways with the load on its cables, and two drones put
    #: down in each other's place (or a drone whose id is another's) would cross. Half
    #: the paper team's 0.89 m spacing would let a swap through; a third does not [m].
    max_stand_offset_m: Positive = 0.3
    #: TAKEOFF lifts the load this high above its resting position (docs/design.md §7) [m].
    takeoff_height_m: Positive = 1.0
    #: The lifted load is settled once its speed stays below this [m/s] ...
    load_settled_speed_mps: Positive = 0.05
    #: ... for this long (docs/design.md §7: the team is ready when the load is settled) [s].
    load_settled_s: Positive = 1.0
    #: Status alerts when α_i comes within this of a bound of (5); α_i beyond a bound
    #: by more than this → HOLD [rad].
    alpha_margin_rad: Positive = 0.05
    #: Two robots closer than this now, or within ``separation_lookahead_s`` at their
    #: relative velocity (positions and velocities: the own autopilot's, the peers'
    #: statuses; :func:`onboard.core.formation.gaps_ahead`) → HOLD [m].
    min_separation_m: Positive = 0.5
    #: How far ahead the separation guard carries a pair's relative velocity: a pair
    #: went on closing for about this long after the measured HOLDs (0.12 m at 0.4 m/s,
    #: docs/results.md) [s].
    separation_lookahead_s: Positive = 0.3
    #: TAKEOFF not done (load lifted and settled) this long after it began → LANDING.
    #: paper3's take-offs in the fault matrix took 11.6–11.9 s (docs/results.md) [s].
    takeoff_timeout_s: Positive = 40.0
    #: The ground-station watchdog (docs/design.md §8): with no heartbeat of a running
    #: ground station (``flycrane-gs monitor`` or ``live``, 2 Hz) for this long, ``arm``
    #: and ``start`` are refused and TRACKING holds. 0 turns the watchdog off (a test
    #: bench without an operator; never for a real team) [s].
    gs_timeout_s: NonNegative = 3.0
    #: A HOLD this long ends in a landing (docs/design.md §8): nobody decided to go on,
    #: and a degraded team is not kept in the air until its batteries run out. Not
    #: for a vehicle the service yielded to its pilot [s].
    hold_timeout_s: Positive = 60.0
    #: Own battery below this → HOLD, the operator is told (docs/design.md §8); ``arm``
    #: is refused below it. Above PX4's low-battery warning (BAT_LOW_THR, 15 %) so that
    #: the team stops before PX4's own failsafes act on one drone alone [%].
    battery_hold_pct: Annotated[Real, Field(gt=0.0, lt=100.0)] = 30.0
    #: Own battery below this → the team lands (docs/design.md §8) [%].
    battery_land_pct: Annotated[Real, Field(gt=0.0, lt=100.0)] = 20.0
    #: The load tilted farther than this from level → HOLD [deg] ...
    max_load_tilt_deg: Annotated[Real, Field(gt=0.0, lt=180.0)] = 30.0
    #: ... and still beyond it this long after → ABORT (the HOLD did not right it) [s].
    load_tilt_abort_s: Positive = 2.0
    #: A cable whose robot is nearer its attach point than the cable is long by more
    #: than this is slack: an alert [m] ...
    slack_cable_margin_m: Positive = 0.05
    #: ... and HOLD once it has lasted this long [s].
    slack_cable_s: Positive = 1.0
    #: A ``start`` whose start time is further in the future than this is refused [s].
    max_start_delay_s: Positive = 30.0
    #: A ``start`` whose trajectory begins farther than this from the measured load
    #: is refused: the ground station flies a transfer there first [m] ...
    max_start_offset_m: Positive = 0.15
    #: ... or turned from the load's attitude by more than this [deg].
    max_start_turn_deg: Positive = 10.0
    #: A team command (arm, takeoff, start, land) is carried out only once every
    #: agent has accepted it; one not accepted by all within this is dropped, and
    #: an agent not where the team is this long after a team transition stops the
    #: others (TAKEOFF: they land; HOVER, TRACKING: HOLD; ARMED: disarm) [s].
    team_agree_s: Positive = 1.0


@config_class
class ArenaConfig:
    """The box the team flies in (docs/design.md §8), world ENU [m].

    ``flycrane-gs run`` and every agent refuse a reference that would take the load
    or a robot (in the nominal formation) out of it or that is faster than
    ``max_speed_mps`` / ``max_accel_mps2``; setpoints are clamped to it, and a robot
    outside it by more than ``margin_m`` holds the team. The default is the SITL
    world's lab (8 m x 12 m x 4 m, room for the paper's line): a real team sets
    its own.
    """

    #: The box's lowest corner [m] ...
    min_m: Triple[Real] = (-4.0, -4.0, 0.0)
    #: ... and its highest [m].
    max_m: Triple[Real] = (4.0, 8.0, 4.0)
    #: A robot outside the box by more than this → HOLD [m].
    margin_m: Positive = 0.3
    #: Fastest and hardest reference ``run`` accepts: the paper's spiral peaks at
    #: 1.5 m/s and 1.5 m/s² [m/s] ...
    max_speed_mps: Positive = 2.0
    #: ... [m/s²].
    max_accel_mps2: Positive = 3.0

    @model_validator(mode="after")
    def _ordered(self) -> ArenaConfig:
        checks.check_arena(self)
        return self


@config_class
class VisionConfig:
    """What each drone tells its autopilot about its own MoCap pose (``--forward-vision``):
    the 1-σ noise of the VISION_POSITION_ESTIMATE it sends, as the message's diagonal
    covariance (docs/operations.md, "Motion capture"). PX4's EKF2 with its default
    EKF2_EV_NOISE_MD = 0 takes the message's variance with EKF2_EVP_NOISE /
    EKF2_EVA_NOISE as lower bounds (PX4 defaults 0.1 m and 0.1 rad, smallest allowed
    0.01 m and 0.05 rad; src/modules/ekf2/params_external_vision.yaml), so a MoCap
    team lowers those to let these count. The defaults: a MoCap system's millimetre
    precision plus what a 5 ms latency error makes of 1 m/s, and about a degree of
    attitude.
    """

    #: Position noise, per axis [m].
    position_std_m: Positive = 0.005
    #: Attitude noise, per axis (roll, pitch, yaw) [rad].
    angle_std_rad: Positive = 0.02


@config_class
class TeamConfig:
    """A whole team: what every agent, the simulator and the ground station read."""

    #: Goes into every Zenoh key of the team: letters, digits, '_' and '-'.
    name: Text
    #: At least 3, in index order.
    robots: Array[RobotConfig]
    load: LoadConfig = field(default_factory=LoadConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    arena: ArenaConfig = field(default_factory=ArenaConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)

    @field_validator("name")
    @classmethod
    def _name(cls, name: str) -> str:
        checks.check_name(name)
        return name

    @field_validator("robots")
    @classmethod
    def _size(cls, robots: tuple[RobotConfig, ...]) -> tuple[RobotConfig, ...]:
        checks.check_team_size(robots)
        return robots

    @model_validator(mode="after")
    def _consistent(self) -> TeamConfig:
        checks.check_team(self)
        return self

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
