"""Onboard mission state machine (docs/design.md §7), sans IO.

::

    CONNECTING → IDLE → ARMED → TAKEOFF → HOVER → TRACKING → HOVER … → LANDING → IDLE
    HOLD from every airborne state; ABORT from any state.

:class:`Mission` is pure logic: it never reads a clock, never touches the
autopilot or the bus. The service feeds it

- **commands** from ``agent/<i>/cmd`` (docs/design.md §6): :meth:`~Mission.arm`,
  :meth:`~Mission.takeoff`, :meth:`~Mission.start`, :meth:`~Mission.hold`,
  :meth:`~Mission.land`, :meth:`~Mission.abort` (or :meth:`~Mission.command`
  by name), each answered by a :class:`Reply` — the ack/nack with its reason;
- **events** from the autopilot and the world: :meth:`~Mission.autopilot_connected`,
  :meth:`~Mission.autopilot_lost`, :meth:`~Mission.armed`,
  :meth:`~Mission.in_air`, :meth:`~Mission.landed`,
  :meth:`~Mission.robot_position`, :meth:`~Mission.load_lifted_and_settled`;
- **faults** from :class:`onboard.control.supervisor.Supervisor` (docs/design.md §8):
  :meth:`~Mission.fault`;
- the passing of time: :meth:`~Mission.update`;

and reads back :attr:`~Mission.intent`, a frozen :class:`Intent` saying what
the vehicle must be doing now. The intent is a *level*: the service executes
it when it changes (intents compare by value) and, for the setpoint kinds,
keeps streaming setpoints while it holds.

Every call takes ``now_s``: the shared (wall) clock of docs/design.md §2, the clock of
``start`` times and of tick alignment (docs/design.md §6).

Modes and their intents
-----------------------
============  ====================================================================
CONNECTING    no autopilot link: ``NONE``. A process restart starts here; on
              :meth:`~Mission.autopilot_connected` the agent rejoins in IDLE on
              the ground or HOLD in the air (LANDING if the link dropped during a
              landing) — never TRACKING (docs/design.md §8, last row).
IDLE          on the ground, disarmed: ``NONE`` (``DISARM`` while the autopilot
              still reports armed, e.g. just after touch-down).
ARMED         ``ARM`` until the autopilot reports armed, then ``NONE``; back to
              IDLE when it disarms, or if it has not armed within ``arm_timeout_s``.
TAKEOFF       ``TAKEOFF_TO(target)``: this robot alone, under plain position
              control, flies to its nominal configuration over the *lifted* load
              (:func:`takeoff_targets`: constraint (4) at the load's resting
              position raised by ``safety.takeoff_height_m``, identity attitude,
              α_i = α^d) and so lifts it. → HOVER on
              :meth:`~Mission.load_lifted_and_settled` (see :class:`LiftDetector`);
              → LANDING if that has not come within ``safety.takeoff_timeout_s``.
HOVER         ``RUN_DNMPC`` with a constant ``hover`` reference: at the lifted pose
              after take-off, at the final pose of the trajectory after TRACKING.
TRACKING      ``RUN_DNMPC(spec, start_time_s)``; → HOVER once ``start_time_s +
              duration_s`` has passed (never, for an endless trajectory); → HOLD
              when no ground station has been heard for ``safety.gs_timeout_s``.
HOLD          ``POSITION_HOLD(target)``: from where the robot was when HOLD
              began, the service brakes it to a stop along its velocity and
              holds there (:mod:`onboard.core.brake`); ``target`` is None until a
              position is known: send nothing, the autopilot's own
              offboard-loss failsafe holds. ``NONE`` once the service has
              *yielded* (below): the vehicle is someone else's. → LANDING once
              it has lasted ``safety.hold_timeout_s``, or when another agent
              lands (the team goes down together); not when yielded.
LANDING       The coordinated landing (below) when there is a descent: until its
              start ``POSITION_HOLD`` (where the robot stops), then
              ``RUN_DNMPC(descent)`` lowers the formation together, cables taut,
              until the load rests on the ground (measured within 3 cm of its
              resting height once the descent has ended, or 3 s after), then
              ``LAND`` (the autopilot's land mode): each drone comes down where it
              is, beside the load. Without one (``land`` from TAKEOFF, a peer
              landing on its own, no load pose) and after any fault while in it
              (the battery's excepted): ``LAND`` at once. → IDLE on touch-down.
ABORT         The coordinated landing too when ``abort`` carries a descent;
              else ``LAND`` while in the air (or not known to be on the ground);
              then ``DISARM``; ``KILL`` (flight termination) instead if requested.
              ABORT latches: only ``arm``, once on the ground and disarmed,
              leaves it, so every status keeps showing the abort until then.
============  ====================================================================

The coordinated landing (docs/design.md §7): a descent straight down from the
measured load (:func:`onboard.core.reference.descent_spec`), from a start time
on. The ground station decides it (``land``, ``abort`` with a trajectory) or
the agent does (a HOLD timeout, a critical battery: :meth:`Mission._land_together`);
the agent takes part from HOVER, TRACKING or HOLD, not yielded (:meth:`Mission._can_lower`),
and shows it in its status (:attr:`~Mission.descent`). The others follow it
(:meth:`~Mission.peer_mode`): a HOLD follows a peer's descent; a descent gives
way to a peer's earlier one (start time, then index), so the team flies one;
a peer landing on its own takes the team's descent with it (PX4's Land).

The ground-station watchdog (docs/design.md §8): every running ground station
(``flycrane-gs monitor``, ``live``) sends a heartbeat (:meth:`~Mission.gs_heartbeat`).
With ``safety.gs_timeout_s`` > 0, ``arm`` and ``start`` are refused while none
has been heard for that long, and TRACKING holds: nobody is watching.

TAKEOFF, HOVER, TRACKING, HOLD go to IDLE whenever the autopilot reports the
vehicle on the ground *and* disarmed (a failsafe landed it).

The pilot and the autopilot outrank the service (docs/design.md §8). In those
four modes the service flies the vehicle in the autopilot's OFFBOARD mode,
which it requests once per take-off. Once the autopilot has reported OFFBOARD,
any other flight mode (:meth:`~Mission.flight_mode`) was chosen by someone
else — the pilot's RC, a PX4 failsafe, another ground station — and the
service *yields*: HOLD with intent ``NONE`` (no setpoints, offboard never
requested again), the reason naming the mode and the autopilot's message. The
neighbours see the HOLD and stop too. Only an operator's ``land`` or
``abort`` acts on the vehicle again (or the pilot lands it: IDLE). Every mode but
ABORT goes to CONNECTING when the autopilot link drops, and rejoins as above;
ABORT stays latched across the loss.

Commands (anything not listed is refused with a reason, state unchanged)
------------------------------------------------------------------------
=========  ==================================================================
arm        IDLE → ARMED (not while the autopilot reports in air); ABORT → ARMED
           once on the ground and disarmed.
takeoff    ARMED → TAKEOFF, once the autopilot reports armed.
start      HOVER → TRACKING, if the trajectory spec is valid
           (:func:`onboard.core.reference.make_trajectory`), stays in the arena
           within its speed and acceleration limits
           (:func:`onboard.core.arena.reference_problem`), and its start time is
           neither more than one control tick in the past nor more than
           ``safety.max_start_delay_s`` in the future.
hold       TAKEOFF, HOVER, TRACKING, LANDING → HOLD.
land       TAKEOFF, HOVER, TRACKING, HOLD → LANDING.
abort      any mode → ABORT.
kill       any mode → ABORT with flight termination (motors off at once, the
           vehicle falls): the operator's last resort (``flycrane-gs kill``).
=========  ==================================================================

Commands act on the state as the last event or :meth:`~Mission.update` left
it (they trigger no time-driven transition), so a refused command changes
nothing at all. Repeating the command that led to the current mode (``arm``
in ARMED, ``takeoff`` in TAKEOFF, ``hold`` in HOLD, ``land`` in LANDING,
``abort`` in ABORT) is acknowledged and changes nothing, so a ground station
may retry a command whose reply was lost. ``start`` is never repeated that
way: in TRACKING it is refused.

Faults (docs/design.md §8) send TAKEOFF, HOVER and TRACKING to HOLD. In HOLD they
change nothing; LANDING and ABORT carry on, a coordinated landing with PX4's Land
(the autopilot's own land mode needs neither the DNMPC, nor MoCap, nor the
neighbours, and stopping it would keep a degraded team in the air); on the ground
they are only recorded (the supervisor's status reports them).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from onboard.config import SafetyConfig, TeamConfig, Vec3
from onboard.control.agreement import Proposal, TeamAgreement, TeamExpectation, Verdict
from onboard.control.supervisor import FaultKind
from onboard.core import arena
from onboard.core import quaternion as quat
from onboard.core.model import robot_positions, team_circles
from onboard.core.reference import (
    DESCENT_START_IN_S,
    Trajectory,
    TrajectorySpec,
    descent_spec,
    make_trajectory,
)
from onboard.protocol.modes import LOWER_FROM, Mode

#: Modes in which the service flies the vehicle in the autopilot's OFFBOARD mode.
OFFBOARD_MODES = frozenset({Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.HOLD})

#: Default time the autopilot has to report armed after ``arm`` [s].
ARM_TIMEOUT_S = 5.0

#: Transitions kept in :attr:`Mission.transitions`.
HISTORY_LENGTH = 64


#: Modes in which the vehicle is (meant to be) flying.
AIRBORNE_MODES = frozenset({Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.HOLD, Mode.LANDING})
#: Modes a fault sends to HOLD (docs/design.md §8); a fault in TAKEOFF gives the take-off up
#: (LANDING), in ARMED it disarms (IDLE): the team never lifts the load short-handed.
FAULT_HOLD_MODES = frozenset({Mode.HOVER, Mode.TRACKING})


class Command(enum.Enum):
    """Commands of the ``agent/<i>/cmd`` queryable (docs/design.md §6, §7)."""

    ARM = "arm"
    TAKEOFF = "takeoff"
    START = "start"
    HOLD = "hold"
    LAND = "land"
    ABORT = "abort"
    KILL = "kill"


#: Commands that change how the team flies: carried out only once every agent of
#: the team has accepted them (:mod:`onboard.control.agreement`).
TEAM_COMMANDS = frozenset({Command.ARM, Command.TAKEOFF, Command.START, Command.LAND})
#: Modes from which ``land`` acts at once, without waiting for the team: the take-off
#: is being given up, or the formation has already stopped.
LAND_AT_ONCE_MODES = frozenset({Mode.TAKEOFF, Mode.HOLD})
#: The coordinated landing's descent must end this close to the load's resting height [m].
DESCENT_END_TOLERANCE_M = 0.05
#: The load rests once measured this close to its resting height [m] ...
LOAD_DOWN_TOLERANCE_M = 0.03
#: ... and the robots land beside it then, or this long after the descent ended [s].
LOAD_DOWN_WAIT_S = 3.0
#: A descent from the ground station must start this close to the measured load [m]
#: (horizontally; a held load swings, and the DNMPC brings it onto the line anyway) ...
DESCENT_START_TOLERANCE_M = 0.5
#: Faults the coordinated landing itself answers: they do not end it.
LANDING_FAULTS = frozenset({FaultKind.BATTERY_LOW, FaultKind.BATTERY_CRITICAL})


class IntentKind(enum.Enum):
    """What the service must make the vehicle do."""

    NONE = "NONE"  #: nothing to send
    ARM = "ARM"
    DISARM = "DISARM"
    POSITION_HOLD = "POSITION_HOLD"  #: offboard position setpoint ``target_m``
    TAKEOFF_TO = "TAKEOFF_TO"  #: offboard position control to ``target_m``
    RUN_DNMPC = "RUN_DNMPC"  #: DNMPC on ``reference`` from ``start_time_s``
    LAND = "LAND"  #: the autopilot's land mode
    KILL = "KILL"  #: flight termination (motors off)


@dataclass(frozen=True)
class Intent:
    """The service's job right now; fields not used by ``kind`` are None."""

    kind: IntentKind
    #: POSITION_HOLD / TAKEOFF_TO: world ENU position [m] (None: not known yet).
    target_m: Vec3 | None = None
    #: RUN_DNMPC: the load reference every agent evaluates locally (docs/design.md §6).
    reference: TrajectorySpec | None = None
    #: RUN_DNMPC: shared-clock time of the reference's t = 0 [s].
    start_time_s: float | None = None


@dataclass(frozen=True)
class Reply:
    """Answer to a command: ack (``ok``) or nack, with a human-readable reason."""

    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class Transition:
    """One mode change, for the status and the log."""

    time_s: float
    source: Mode
    target: Mode
    reason: str


@dataclass(frozen=True)
class MissionStatus:
    """Snapshot for the ``agent/<i>/status`` publication (docs/design.md §6)."""

    mode: Mode
    since_s: float
    #: Why the current mode was entered.
    reason: str
    connected: bool
    armed: bool | None
    in_air: bool | None
    intent: Intent
    #: Last fault reported: (kind, detail, time) or None.
    last_fault: tuple[FaultKind, str, float] | None
    faults_received: int
    commands_refused: int

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values."""
        intent = self.intent
        return {
            "mode": self.mode.value,
            "since_s": self.since_s,
            "reason": self.reason,
            "connected": self.connected,
            "armed": self.armed,
            "in_air": self.in_air,
            "intent": {
                "kind": intent.kind.value,
                "target_m": None if intent.target_m is None else list(intent.target_m),
                "reference": None if intent.reference is None else intent.reference.to_dict(),
                "start_time_s": intent.start_time_s,
            },
            "last_fault": None
            if self.last_fault is None
            else {
                "kind": self.last_fault[0].value,
                "detail": self.last_fault[1],
                "time_s": self.last_fault[2],
            },
            "faults_received": self.faults_received,
            "commands_refused": self.commands_refused,
        }


# --------------------------------------------------------------------------
# Take-off geometry and completion
# --------------------------------------------------------------------------


def lifted_load_position(team: TeamConfig) -> Vec3:
    """Where TAKEOFF puts the load: its resting position raised by ``takeoff_height_m``."""
    x, y, z = team.load.initial_position_m
    return (x, y, z + team.safety.takeoff_height_m)


def takeoff_targets(team: TeamConfig) -> tuple[Vec3, ...]:
    """Every robot's TAKEOFF target (docs/design.md §7), in robot order.

    Constraint (4) with the load at :func:`lifted_load_position`, identity
    attitude and every α_i at α^d (``controller.alpha_nominal_rad``).
    """
    alpha = np.full(team.n_robots, team.controller.alpha_nominal_rad)
    p = robot_positions(team_circles(team), lifted_load_position(team), [1.0, 0.0, 0.0, 0.0], alpha)
    return tuple(_vec3(row) for row in p)


def hover_spec(position_m: ArrayLike, yaw_rad: float = 0.0) -> TrajectorySpec:
    """The constant ``hover`` reference of HOVER (docs/design.md §7)."""
    p = np.asarray(position_m, dtype=float)
    return TrajectorySpec("hover", {"position_m": p.tolist(), "yaw_rad": float(yaw_rad)})


class LiftDetector:
    """Decides when TAKEOFF is over (docs/design.md §7): load off the ground and settled.

    The load is *lifted* when it is at least half of ``takeoff_height_m`` above
    its resting height, and *settled* once its speed has stayed at or below
    ``load_settled_speed_mps`` (while lifted) for ``load_settled_s``. Feed it
    the load estimate; when :meth:`sample` returns True, call
    :meth:`Mission.load_lifted_and_settled`.
    """

    def __init__(self, safety: SafetyConfig, rest_height_m: float) -> None:
        self._safety = safety
        self._lift_z = rest_height_m + 0.5 * safety.takeoff_height_m
        self._calm_since_s: float | None = None
        #: Whether the last sample had the load lifted (settled or not).
        self.lifted = False

    def sample(self, position_m: ArrayLike, velocity_mps: ArrayLike, now_s: float) -> bool:
        """One load estimate (world ENU); True once lifted and settled."""
        p = np.asarray(position_m, dtype=float)
        v = np.asarray(velocity_mps, dtype=float)
        speed = float(np.linalg.norm(v))
        lifted = bool(np.all(np.isfinite(p))) and float(p[2]) >= self._lift_z
        self.lifted = lifted
        calm = math.isfinite(speed) and speed <= self._safety.load_settled_speed_mps
        if not (lifted and calm):
            self._calm_since_s = None
            return False
        if self._calm_since_s is None:
            self._calm_since_s = now_s
        return now_s - self._calm_since_s >= self._safety.load_settled_s

    def reset(self) -> None:
        """Forget the calm period (e.g. when a new take-off begins)."""
        self._calm_since_s = None
        self.lifted = False


def _agents(ids: tuple[int, ...]) -> str:
    """``agent 2`` / ``agents 1, 2``."""
    return ("agent " if len(ids) == 1 else "agents ") + ", ".join(map(str, ids))


def _vec3(p: ArrayLike) -> Vec3:
    x, y, z = (float(c) for c in np.asarray(p, dtype=float).reshape(3))
    return (x, y, z)


# --------------------------------------------------------------------------
# The state machine
# --------------------------------------------------------------------------


class Mission:
    """Mission state machine of one agent (docs/design.md §7); see the module docstring.

    ``team`` gives the take-off geometry, the control period (for ``start``
    times) and :class:`~onboard.config.SafetyConfig`; ``index`` is this robot.
    It starts in CONNECTING at ``now_s``.
    """

    def __init__(
        self,
        team: TeamConfig,
        index: int,
        now_s: float,
        *,
        arm_timeout_s: float = ARM_TIMEOUT_S,
    ) -> None:
        if not 0 <= index < team.n_robots:
            raise IndexError(f"robot index {index} out of range 0..{team.n_robots - 1}")
        if not arm_timeout_s > 0:
            raise ValueError(f"arm_timeout_s: must be > 0, got {arm_timeout_s!r}")
        self._safety = team.safety
        self._team_config = team
        self._tick_s = 1.0 / team.controller.rate_hz
        self._arm_timeout_s = arm_timeout_s
        self._takeoff_target = takeoff_targets(team)[index]
        self._lifted_hover = hover_spec(lifted_load_position(team))

        self._mode = Mode.CONNECTING
        self._since_s = now_s
        self._reason = "process start"
        self._transitions: deque[Transition] = deque(maxlen=HISTORY_LENGTH)

        self._connected = False
        self._armed: bool | None = None
        self._in_air: bool | None = None
        self._position: Vec3 | None = None
        self._resume_landing = False

        self._armed_seen = False  # ARMED: the autopilot has reported armed
        self._hold_target: Vec3 | None = None  # HOLD
        self._reference = self._lifted_hover  # HOVER / TRACKING
        self._reference_start_s = now_s
        self._reference_end_s = math.inf
        self._kill = False  # ABORT
        #: The autopilot has reported OFFBOARD since this offboard flight (OFFBOARD_MODES) began.
        self._offboard_seen = False
        #: The flight mode someone else chose, once the service has yielded to it.
        self._yielded: str | None = None
        #: ARMED: why the autopilot refused the last ``arm``.
        self._arm_refusal = ""
        #: When a ground station's heartbeat was last heard (None: never).
        self._gs_heard_s: float | None = None
        #: LANDING: the coordinated landing's descent (spec, start, end) while the
        #: DNMPC lowers the load; None: the autopilot's Land.
        self._descent: tuple[TrajectorySpec, float, float] | None = None
        #: ... and whether it still holds where it is until the descent starts.
        self._descent_hold = False
        self._rest_z_m = team.load.initial_position_m[2]
        self._index = index
        #: The other agents' modes and the descents they take part in, from their status.
        self._peer_modes: dict[int, str] = {}
        self._peer_descents: dict[int, tuple[TrajectorySpec, float]] = {}

        self._last_fault: tuple[FaultKind, str, float] | None = None
        self._faults_received = 0
        self._commands_refused = 0

        self._team = tuple(j for j in range(team.n_robots) if j != index)
        self._agreement = TeamAgreement(self._team, team.safety.team_agree_s)
        #: The newest measured load pose (p, q), for the start checks.
        self._load: tuple[np.ndarray, np.ndarray] | None = None
        #: The last team command that was dropped, why, and when.
        self._notice: tuple[str, float] | None = None

    # --- queries --------------------------------------------------------------

    @property
    def mode(self) -> Mode:
        """The current mode."""
        return self._mode

    @property
    def since_s(self) -> float:
        """When the current mode was entered."""
        return self._since_s

    @property
    def reason(self) -> str:
        """Why the current mode was entered."""
        return self._reason

    @property
    def transitions(self) -> tuple[Transition, ...]:
        """The last :data:`HISTORY_LENGTH` mode changes, oldest first."""
        return tuple(self._transitions)

    @property
    def team_command(self) -> tuple[str, str]:
        """The last team command accepted (pending or carried out): (name, request id)."""
        return self._agreement.accepted

    @property
    def pending_command(self) -> Proposal | None:
        """The team command accepted and waiting for the others, if any."""
        return self._agreement.pending

    def notice(self, now_s: float, keep_s: float = 5.0) -> str | None:
        """Why the last team command was dropped, for ``keep_s`` after it was."""
        if self._notice is None or now_s - self._notice[1] > keep_s:
            return None
        return self._notice[0]

    def team_expectation(self) -> TeamExpectation | None:
        """Where the other agents must be while we are in this mode (see TeamExpectation).

        ARMED: armed with us (IDLE or ABORT while joining); TAKEOFF: taking off or
        hovering (ARMED while joining); HOVER, TRACKING: in the formation
        (TAKEOFF while joining). None in the other modes: nothing flies together.
        A peer already acting on the team command we accepted and have not
        carried out yet (it saw the agreement first) is tolerated too.
        """
        mode = self._mode
        grace = self._safety.team_agree_s
        pending = self._agreement.pending
        cid = "" if pending is None else pending.request_id
        if mode is Mode.ARMED:
            return TeamExpectation(  # (an arm also ends an ABORT that is over)
                frozenset({"ARMED", "TAKEOFF"}),
                frozenset({"IDLE", "ABORT"}),
                self._since_s,
                grace,
                cid,
            )
        if mode is Mode.TAKEOFF:
            return TeamExpectation(
                frozenset({"TAKEOFF", "HOVER"}), frozenset({"ARMED"}), self._since_s, grace, cid
            )
        if mode in (Mode.HOVER, Mode.TRACKING):
            return TeamExpectation(
                frozenset({"HOVER", "TRACKING"}), frozenset({"TAKEOFF"}), self._since_s, grace, cid
            )
        if self._descent is not None:  # the DNMPC never lowers the load with a robot missing
            return TeamExpectation(
                frozenset({"LANDING", "ABORT", "IDLE"}),
                frozenset({"HOVER", "TRACKING", "HOLD"}),
                self._since_s,
                grace,
                self._agreement.accepted[1],
            )
        return None

    @property
    def descent(self) -> tuple[TrajectorySpec, float] | None:
        """The coordinated landing's descent this agent takes part in (LANDING, ABORT):
        spec and start time; None when it is not in one."""
        return None if self._descent is None else (self._descent[0], self._descent[1])

    @property
    def lowering(self) -> bool:
        """The DNMPC lowers the load (the coordinated landing, past its hold)."""
        return self._descent is not None and not self._descent_hold

    def _load_rests(self) -> bool:
        """The measured load is at its resting height."""
        return self._load is not None and (
            float(self._load[0][2]) <= self._rest_z_m + LOAD_DOWN_TOLERANCE_M
        )

    @property
    def takeoff_target_m(self) -> Vec3:
        """This robot's TAKEOFF target (:func:`takeoff_targets`)."""
        return self._takeoff_target

    @property
    def intent(self) -> Intent:
        """What the service must do now (see the table in the module docstring)."""
        mode = self._mode
        if mode is Mode.IDLE:
            return Intent(IntentKind.DISARM if self._armed else IntentKind.NONE)
        if mode is Mode.ARMED:
            return Intent(IntentKind.NONE if self._armed_seen else IntentKind.ARM)
        if mode is Mode.TAKEOFF:
            return Intent(IntentKind.TAKEOFF_TO, target_m=self._takeoff_target)
        if mode in (Mode.HOVER, Mode.TRACKING):
            return Intent(
                IntentKind.RUN_DNMPC,
                reference=self._reference,
                start_time_s=self._reference_start_s,
            )
        if mode is Mode.HOLD:
            if self._yielded is not None:
                return Intent(IntentKind.NONE)
            return Intent(IntentKind.POSITION_HOLD, target_m=self._hold_target)
        if mode is Mode.ABORT and self._kill:
            return Intent(IntentKind.KILL)
        if self._descent is not None:  # LANDING, ABORT: the coordinated landing
            if self._descent_hold:
                return Intent(IntentKind.POSITION_HOLD, target_m=self._hold_target)
            spec, start, _ = self._descent
            return Intent(IntentKind.RUN_DNMPC, reference=spec, start_time_s=start)
        if mode is Mode.LANDING:
            return Intent(IntentKind.LAND)
        if mode is Mode.ABORT:
            return Intent(IntentKind.LAND if self._in_air is not False else IntentKind.DISARM)
        return Intent(IntentKind.NONE)

    def status(self) -> MissionStatus:
        """Snapshot for the status publication."""
        return MissionStatus(
            mode=self._mode,
            since_s=self._since_s,
            reason=self._reason,
            connected=self._connected,
            armed=self._armed,
            in_air=self._in_air,
            intent=self.intent,
            last_fault=self._last_fault,
            faults_received=self._faults_received,
            commands_refused=self._commands_refused,
        )

    # --- commands -------------------------------------------------------------

    def command(
        self,
        name: Command | str,
        now_s: float,
        *,
        spec: TrajectorySpec | None = None,
        start_time_s: float | None = None,
        kill: bool = False,
        request_id: str = "",
    ) -> Reply:
        """Dispatch a command by name (as it comes from the queryable); unknown → nack.

        With a ``request_id`` (the ground station's, one per team command), a
        command of :data:`TEAM_COMMANDS` is checked now but carried out only
        once every other agent has accepted the same id (:mod:`onboard.control.agreement`);
        without one it is carried out at once (tests, a single agent).
        """
        try:
            cmd = Command(name)
        except ValueError:
            known = ", ".join(c.value for c in Command)
            return self._refuse(f"unknown command {name!r}; expected one of {known}")
        if cmd is Command.START and (spec is None or start_time_s is None):
            return self._refuse("start needs a trajectory spec and a start time")
        if cmd in (Command.ABORT, Command.KILL):
            descent = None if spec is None or start_time_s is None else (spec, start_time_s)
            return self.abort(now_s, kill=kill or cmd is Command.KILL, descent=descent)
        if cmd is Command.HOLD:
            return self.hold(now_s)
        check = self._check(cmd, now_s, spec, start_time_s)
        if check is not None:
            if check.ok and request_id:  # a repeat of what is in effect: it is carried out
                self._agreement.cancel()
                self._agreement.accepted = (cmd.value, request_id)
            return check
        immediate = cmd is Command.LAND and self._mode in LAND_AT_ONCE_MODES
        if not request_id or immediate:
            if request_id:  # carried out alone: the status still shows which command it was
                self._agreement.cancel()
                self._agreement.accepted = (cmd.value, request_id)
            return self._act(cmd, now_s, spec, start_time_s)
        if self._agreement.accepted[1] == request_id:
            return Reply(True, f"{cmd.value} already accepted")
        args: tuple[tuple[str, Any], ...] = (("spec", spec), ("start_time_s", start_time_s))
        self._agreement.propose(Proposal(cmd.value, request_id, now_s, args))
        self._advance(now_s)
        waiting = self._agreement.waiting_for()
        if self._agreement.pending is None:  # everyone had accepted already: carried out
            return Reply(True, f"{cmd.value}: the team agreed")
        return Reply(
            True, f"{cmd.value} accepted; carried out once {_agents(waiting)} accepted it too"
        )

    def _check(
        self,
        cmd: Command,
        now_s: float,
        spec: TrajectorySpec | None,
        start_time_s: float | None,
    ) -> Reply | None:
        """Refusal (or the ack of a repeat) of a command in the current state; None: go."""
        mode = self._mode
        if cmd is Command.ARM:
            if mode is Mode.ARMED:
                return Reply(True, "already ARMED")
            if mode is Mode.ABORT:
                if not (self._in_air is False and self._armed is False):
                    return self._refuse(
                        "abort in progress: arm only once the vehicle is on the ground and disarmed"
                    )
            elif mode is not Mode.IDLE:
                return self._refuse_in("arm", "IDLE")
            if self._in_air:
                return self._refuse("the autopilot reports the vehicle in the air")
            if not self.gs_ok(now_s):
                return self._refuse(self._gs_silent(now_s))
            return None
        if cmd is Command.TAKEOFF:
            if mode is Mode.TAKEOFF:
                return Reply(True, "already in TAKEOFF")
            if mode is not Mode.ARMED:
                return self._refuse_in("takeoff", "ARMED")
            if not self._armed_seen:
                return self._refuse("the autopilot has not reported armed yet")
            return None
        if cmd is Command.START:
            assert spec is not None and start_time_s is not None
            if mode is Mode.HOVER and not self.gs_ok(now_s):
                return self._refuse(self._gs_silent(now_s))
            return self._check_start(spec, start_time_s, now_s)
        assert cmd is Command.LAND
        if mode is Mode.LANDING:
            return Reply(True, "already LANDING")
        if mode is Mode.ABORT:
            return self._refuse("abort in progress: it already lands the vehicle")
        if mode not in AIRBORNE_MODES:
            return self._refuse_in("land", "an airborne mode")
        if spec is not None and start_time_s is not None and mode in FAULT_HOLD_MODES:
            problem = self._descent_problem(spec, start_time_s, now_s)
            return None if problem is None else self._refuse(problem)
        return None

    def _descent_problem(
        self, spec: TrajectorySpec, start_time_s: float, now_s: float, *, ours: bool = False
    ) -> str | None:
        """What is wrong with a coordinated landing's descent (docs/design.md §7), or None:
        a finite trajectory, in the arena, ending at the load's resting height; from the
        ground station also a start time like ``start``'s and a start within
        :data:`DESCENT_START_TOLERANCE_M` of the measured load. ``ours``: computed by
        this agent or a peer (from the measured load, when it was decided)."""
        lead = start_time_s - now_s
        if not ours and not (-self._tick_s <= lead <= self._safety.max_start_delay_s):
            return f"descent start time {lead:+.3f} s from now is out of range"
        try:
            trajectory = make_trajectory(spec)
        except ValueError as exc:
            return f"bad descent: {exc}"
        if not math.isfinite(trajectory.duration_s):
            return "the descent must end"
        end_z = float(trajectory.sample(trajectory.duration_s).p[2])
        if abs(end_z - self._rest_z_m) > DESCENT_END_TOLERANCE_M:
            return (
                f"the descent ends at z = {end_z:.2f} m, not at the load's resting height "
                f"{self._rest_z_m:.2f} m"
            )
        outside = arena.reference_problem(trajectory, self._team_config)
        if outside is not None:
            return f"descent: {outside}"
        if ours:
            return None
        if self._load is None:
            return "no load pose measured: cannot check where the descent starts"
        off = trajectory.sample(0.0).p - self._load[0]
        offset = float(np.hypot(off[0], off[1]))
        if offset > DESCENT_START_TOLERANCE_M:
            return (
                f"the descent starts {offset:.2f} m from the load "
                f"(at most {DESCENT_START_TOLERANCE_M:g} m)"
            )
        return None

    def _check_start(self, spec: TrajectorySpec, start_time_s: float, now_s: float) -> Reply | None:
        if self._mode is not Mode.HOVER:
            return self._refuse_in("start", "HOVER")
        if not math.isfinite(start_time_s):
            return self._refuse(f"start time must be finite, got {start_time_s!r}")
        lead = start_time_s - now_s
        if lead < -self._tick_s:
            return self._refuse(
                f"start time is {-lead:.3f} s in the past (more than one control tick, "
                f"{self._tick_s:.3f} s)"
            )
        if lead > self._safety.max_start_delay_s:
            return self._refuse(
                f"start time is {lead:.3f} s in the future "
                f"(more than max_start_delay_s = {self._safety.max_start_delay_s:g} s)"
            )
        try:
            trajectory = make_trajectory(spec)
        except ValueError as exc:
            return self._refuse(f"bad trajectory: {exc}")
        outside = arena.reference_problem(trajectory, self._team_config)
        if outside is not None:
            return self._refuse(f"{spec.kind}: {outside}")
        return self._check_start_pose(trajectory)

    def _check_start_pose(self, trajectory: Trajectory) -> Reply | None:
        """A reference must start where the load is (within ``safety.max_start_offset_m``)."""
        if self._load is None:
            return self._refuse("no load pose measured: cannot check where the trajectory starts")
        start = trajectory.sample(0.0)
        offset = float(np.linalg.norm(np.asarray(start.p) - self._load[0]))
        limit = self._safety.max_start_offset_m
        if offset > limit:
            return self._refuse(
                f"trajectory starts {offset:.2f} m from the load (max_start_offset_m = "
                f"{limit:g}): fly a transfer to its start first"
            )
        turn = math.degrees(quat.angle_between(start.q, self._load[1]))
        if turn > self._safety.max_start_turn_deg:
            return self._refuse(
                f"trajectory starts turned {turn:.1f} deg from the load (max_start_turn_deg = "
                f"{self._safety.max_start_turn_deg:g})"
            )
        return None

    def _act(
        self,
        cmd: Command,
        now_s: float,
        spec: TrajectorySpec | None,
        start_time_s: float | None,
    ) -> Reply:
        """Carry out a command whose :meth:`_check` passed."""
        if cmd is Command.ARM:
            self._enter(Mode.ARMED, now_s, "arm command")
            self._armed_seen = bool(self._armed)
            return Reply(True, "arming")
        if cmd is Command.TAKEOFF:
            self._enter(Mode.TAKEOFF, now_s, "takeoff command")
            return Reply(True, "taking off")
        if cmd is Command.START:
            assert spec is not None and start_time_s is not None
            trajectory = make_trajectory(spec)
            self._reference = trajectory.spec
            self._reference_start_s = start_time_s
            self._reference_end_s = start_time_s + trajectory.duration_s
            self._enter(Mode.TRACKING, now_s, f"start command: {spec.kind} at {start_time_s:.3f}")
            return Reply(True, f"tracking {spec.kind} from {start_time_s:.3f}")
        if spec is not None and start_time_s is not None and self._can_lower():
            return self._command_descent(Mode.LANDING, spec, start_time_s, now_s)
        self._enter(Mode.LANDING, now_s, "land command")
        return Reply(True, "landing")

    def arm(self, now_s: float) -> Reply:
        """IDLE → ARMED (or leave a finished ABORT): the service arms the vehicle."""
        return self.command(Command.ARM, now_s)

    def takeoff(self, now_s: float) -> Reply:
        """ARMED → TAKEOFF: fly to the nominal configuration over the lifted load."""
        return self.command(Command.TAKEOFF, now_s)

    def start(self, spec: TrajectorySpec, start_time_s: float, now_s: float) -> Reply:
        """HOVER → TRACKING on ``spec`` from ``start_time_s`` (shared clock)."""
        return self.command(Command.START, now_s, spec=spec, start_time_s=start_time_s)

    def hold(self, now_s: float) -> Reply:
        """TAKEOFF, HOVER, TRACKING, LANDING → HOLD (plain position hold)."""
        if self._mode is Mode.HOLD:
            return Reply(True, "already in HOLD")
        if self._mode is Mode.ABORT:
            return self._refuse("abort in progress: it cannot be cancelled")
        if self._mode not in AIRBORNE_MODES:
            return self._refuse_in("hold", "an airborne mode")
        self._enter_hold(now_s, "hold command")
        return Reply(True, "holding")

    def land(self, now_s: float) -> Reply:
        """TAKEOFF, HOVER, TRACKING, HOLD → LANDING."""
        return self.command(Command.LAND, now_s)

    def abort(
        self,
        now_s: float,
        *,
        kill: bool = False,
        descent: tuple[TrajectorySpec, float] | None = None,
    ) -> Reply:
        """Any mode → ABORT: land at once if airborne, disarm on the ground.

        With a ``descent`` (spec, start time) the team lands together from where it
        is: from HOVER, TRACKING or HOLD (not yielded), once the descent passes the
        checks, each agent holds until it starts and the DNMPC lowers the load (an
        agent lowering it already goes on with its own descent); else PX4's Land.
        ``kill`` asks for flight termination (motors off) instead: last resort.
        """
        upgrade = kill and not self._kill
        self._kill = self._kill or kill
        if self._mode is Mode.ABORT:
            return Reply(True, "kill requested" if upgrade else "already in ABORT")
        if kill:
            self._enter(Mode.ABORT, now_s, "abort command (kill)")
            return Reply(True, "killing")
        if self._descent is not None:  # lowering already: on with the team's descent
            spec, start, _ = self._descent
            self._begin_descent(
                spec, start, now_s, Mode.ABORT, "abort command: lowering the load together"
            )
            return Reply(True, "aborting: lowering the load together")
        if descent is not None and self._can_lower():
            return self._command_descent(Mode.ABORT, descent[0], descent[1], now_s)
        self._enter(Mode.ABORT, now_s, "abort command")
        return Reply(True, "aborting")

    def _command_descent(
        self, mode: Mode, spec: TrajectorySpec, start_s: float, now_s: float
    ) -> Reply:
        """``land`` (LANDING) or ``abort`` (ABORT) with a descent, from a mode that can take
        part: lower the load together, or PX4's Land saying why the descent does not pass."""
        name, verb = ("land", "landing") if mode is Mode.LANDING else ("abort", "aborting")
        problem = self._descent_problem(spec, start_s, now_s)
        if problem is None:
            reason = f"{name} command: lowering the load together"
            self._begin_descent(spec, start_s, now_s, mode, reason)
            return Reply(True, f"{verb}: lowering the load together")
        self._enter(mode, now_s, f"{name} command; the autopilot's Land: {problem}")
        return Reply(True, f"{verb} with the autopilot's Land: {problem}")

    def _can_lower(self) -> bool:
        """This agent can take part in a coordinated landing: in the air, flying the
        formation or holding it, the vehicle its own (not yielded)."""
        return self._mode in LOWER_FROM and self._yielded is None and self._in_air is not False

    def _begin_descent(
        self, spec: TrajectorySpec, start_s: float, now_s: float, mode: Mode, reason: str
    ) -> None:
        """Enter ``mode`` (LANDING, ABORT) in the coordinated landing on ``spec`` from
        ``start_s``: hold where the robot is (a HOLD's own stopping point) until then,
        unless the DNMPC lowers the load already."""
        trajectory = make_trajectory(spec)
        was_lowering = self.lowering
        keep = self._mode is Mode.HOLD or self._descent is not None
        target = self._hold_target if keep else self._position
        self._enter(mode, now_s, reason)
        self._hold_target = target
        self._descent = (trajectory.spec, start_s, start_s + trajectory.duration_s)
        self._descent_hold = not was_lowering and now_s < start_s

    def _land_together(self, now_s: float, why: str) -> None:
        """The agent itself decides the team lands (a HOLD timeout, a critical battery):
        the coordinated landing's descent from the measured load, DESCENT_START_IN_S
        from now (the others follow it from our status); PX4's Land when the load is not
        known or the descent would not pass its checks."""
        if self._load is not None and self._can_lower():
            spec = descent_spec(self._load[0], self._load[1], self._rest_z_m)
            start = now_s + DESCENT_START_IN_S
            problem = self._descent_problem(spec, start, now_s, ours=True)
            if problem is None:
                self._begin_descent(
                    spec, start, now_s, Mode.LANDING, f"{why}: lowering the load together"
                )
                return
            why = f"{why} ({problem})"
        self._enter(Mode.LANDING, now_s, f"{why}: landing")

    def _refuse(self, reason: str) -> Reply:
        self._commands_refused += 1
        return Reply(False, reason)

    def _refuse_in(self, command: str, allowed: str) -> Reply:
        return self._refuse(f"{command} is only accepted in {allowed}; mode is {self._mode.value}")

    # --- events ---------------------------------------------------------------

    def autopilot_connected(self, in_air: bool, armed: bool, now_s: float) -> None:
        """The autopilot link is up and its first state is known: rejoin (docs/design.md §8).

        From CONNECTING: IDLE on the ground, HOLD in the air (LANDING if the
        link dropped during a landing); never TRACKING.
        """
        self._connected = True
        self._in_air = in_air
        self._armed = armed
        if self._mode is Mode.CONNECTING:
            if not in_air:
                self._enter(Mode.IDLE, now_s, "autopilot connected, on the ground")
            elif self._resume_landing:
                self._enter(Mode.LANDING, now_s, "autopilot reconnected during a landing")
            else:
                self._enter_hold(now_s, "autopilot connected, in the air")
        self._advance(now_s)

    def autopilot_lost(self, now_s: float) -> None:
        """The autopilot link dropped: → CONNECTING (ABORT stays latched).

        The autopilot's own offboard-loss failsafe holds the vehicle meanwhile.
        """
        self._connected = False
        self._position = None
        if self._mode in (Mode.CONNECTING, Mode.ABORT):
            return
        self._resume_landing = self._mode is Mode.LANDING
        self._enter(Mode.CONNECTING, now_s, f"autopilot link lost in {self._mode.value}")

    def armed(self, value: bool, now_s: float) -> None:
        """The autopilot reports its armed state (repeats are harmless)."""
        self._armed = value
        self._advance(now_s)

    def in_air(self, value: bool, now_s: float) -> None:
        """The autopilot reports whether the vehicle is in the air (repeats are harmless)."""
        self._in_air = value
        self._advance(now_s)

    def landed(self, now_s: float) -> None:
        """The autopilot's land detector reports the vehicle on the ground (= ``in_air(False)``)."""
        self.in_air(False, now_s)

    def robot_position(self, position_m: ArrayLike, now_s: float) -> None:
        """The robot's own position (world ENU), for the HOLD target."""
        p = _vec3(position_m)
        if not all(math.isfinite(c) for c in p):
            return
        self._position = p
        if self._mode is Mode.HOLD and self._hold_target is None:
            self._hold_target = p
        self._advance(now_s)

    def arm_refused(self, why: str) -> None:
        """The autopilot refused ``arm`` (PX4's message, or the command's result): the
        reason of the arm timeout names it."""
        if self._mode is Mode.ARMED:
            self._arm_refusal = why

    def flight_mode(self, flight_mode: str, cause: str, now_s: float) -> None:
        """The autopilot's flight mode as it reports it, MAVSDK's name (each telemetry
        snapshot); ``cause`` is its newest message (STATUSTEXT) or "".

        In :data:`OFFBOARD_MODES` and while the coordinated landing lowers the load,
        once OFFBOARD has been reported, another flight mode makes the service yield
        (module docstring).
        """
        if (
            self._mode not in OFFBOARD_MODES and self._descent is None
        ) or self._yielded is not None:
            return  # (the coordinated landing lowers the load in OFFBOARD too)
        if flight_mode == "OFFBOARD":
            self._offboard_seen = True
        elif self._offboard_seen:
            self._yielded = flight_mode
            why = f" ({cause})" if cause else " (no message from the autopilot)"
            self._enter_hold(
                now_s,
                f"the autopilot switched to {flight_mode}{why}: not this service's doing, "
                "so it sends nothing until land or abort",
            )

    @property
    def yielded(self) -> str | None:
        """The flight mode the service yielded to (module docstring), or None."""
        return self._yielded

    def gs_heartbeat(self, now_s: float) -> None:
        """A running ground station's heartbeat arrived (the watchdog, module docstring)."""
        self._gs_heard_s = now_s

    def gs_silence_s(self, now_s: float) -> float | None:
        """Time since the last ground-station heartbeat [s]; None if none was ever heard."""
        return None if self._gs_heard_s is None else now_s - self._gs_heard_s

    def gs_ok(self, now_s: float) -> bool:
        """A ground station was heard within ``safety.gs_timeout_s`` (or the watchdog is off)."""
        limit = self._safety.gs_timeout_s
        silence = self.gs_silence_s(now_s)
        return limit == 0.0 or (silence is not None and silence <= limit)

    def _gs_silent(self, now_s: float) -> str:
        silence = self.gs_silence_s(now_s)
        heard = "ever" if silence is None else f"for {silence:.1f} s"
        return (
            f"no ground-station heartbeat {heard} (safety.gs_timeout_s = "
            f"{self._safety.gs_timeout_s:g} s): keep flycrane-gs monitor (or live) running"
        )

    def peer_mode(
        self,
        j: int,
        mode: str,
        now_s: float,
        descent: tuple[TrajectorySpec, float] | None = None,
    ) -> None:
        """Agent ``j``'s status shows ``mode`` and the coordinated landing's ``descent``
        it takes part in (the team carries one load: it goes down together)."""
        if j == self._index or not 0 <= j < self._team_config.n_robots:
            return
        self._peer_modes[j] = mode
        if descent is not None and mode in ("LANDING", "ABORT"):
            self._peer_descents[j] = descent  # (the status decoder checked the spec)
        else:
            self._peer_descents.pop(j, None)
        self._follow_peers(now_s)

    def _follow_peers(self, now_s: float) -> None:
        """The team goes down together. In HOLD: follow a peer's coordinated landing (the
        earliest: lowest start time, then index), or land with a peer that lands on its
        own (PX4's Land). In a coordinated landing: switch to a peer's earlier descent,
        so that the whole team flies one; and when a peer lands on its own (it cannot
        take part), land on our own too. Never for a vehicle the service yielded."""
        if self._yielded is not None or self._in_air is False:
            return
        descents = self._peer_descents
        first = min(descents, key=lambda k: (descents[k][1], k)) if descents else None
        if self._mode is Mode.HOLD:
            if first is not None:
                self._follow(first, now_s, Mode.LANDING)
                return
            landing = sorted(k for k, m in self._peer_modes.items() if m == "LANDING")
            if landing:
                self._enter(
                    Mode.LANDING, now_s, f"agent {landing[0]} is landing: the team lands together"
                )
            return
        if self._descent is None:
            return
        alone = sorted(
            k
            for k, m in self._peer_modes.items()
            if m in ("LANDING", "ABORT") and k not in descents
        )
        if alone:
            self._enter(
                self._mode,
                now_s,
                f"agent {alone[0]} lands on its own (the autopilot's Land): so does this one",
            )
            return
        own = (self._descent[1], self._index)
        if (
            first is not None
            and (descents[first][1], first) < own
            and descents[first] != self.descent
        ):
            self._follow(first, now_s, self._mode)

    def _follow(self, j: int, now_s: float, mode: Mode) -> None:
        spec, start = self._peer_descents[j]
        problem = self._descent_problem(spec, start, now_s, ours=True)
        if problem is None:
            self._begin_descent(
                spec, start, now_s, mode, f"agent {j} lowers the load: the team lands together"
            )
        else:
            self._enter(mode, now_s, f"agent {j} lands; its {problem}: the autopilot's Land")

    def peer_command(self, j: int, command_id: str, now_s: float) -> None:
        """Agent ``j``'s status shows ``command_id`` as its last accepted team command."""
        self._agreement.peer(j, command_id)
        self._advance(now_s)

    def load_pose(self, p: ArrayLike, q: ArrayLike) -> None:
        """The newest measured load pose (world ENU, [w, x, y, z]), for the start checks."""
        pv, qv = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
        if (
            pv.shape == (3,)
            and qv.shape == (4,)
            and np.all(np.isfinite(pv))
            and np.all(np.isfinite(qv))
        ):
            self._load = (pv, qv)

    def load_lifted_and_settled(self, now_s: float) -> None:
        """TAKEOFF is complete (:class:`LiftDetector`): → HOVER at the lifted pose."""
        self._advance(now_s)
        if self._mode is Mode.TAKEOFF:
            self._enter_hover(self._lifted_hover, now_s, "load lifted and settled")

    def load_lifted(self, now_s: float) -> None:
        """The own :class:`LiftDetector` sees the load lifted but not yet settled: in
        TAKEOFF, follow a peer that has judged it settled (HOVER or TRACKING) into HOVER.

        Every agent judges the settle on its own load estimate, and an occlusion or a
        noisy speed restarts one agent's calm period but not another's; a peer in
        HOVER gives one in TAKEOFF only ``safety.team_agree_s`` before it holds (the
        take-off is then given up). Not below half the take-off height: there the
        peer's HOLD and the landing stand.
        """
        self._advance(now_s)
        if self._mode is not Mode.TAKEOFF:
            return
        settled = sorted(j for j, m in self._peer_modes.items() if m in ("HOVER", "TRACKING"))
        if settled:
            self._enter_hover(
                self._lifted_hover,
                now_s,
                f"load lifted, and agent {settled[0]} judged it settled: the team hovers",
            )

    def fault(self, kind: FaultKind, detail: str, now_s: float) -> None:
        """A fault from the supervisor (docs/design.md §8): HOVER, TRACKING → HOLD; TAKEOFF →
        LANDING (the take-off is given up where the robot is); ARMED → IDLE (disarm).
        LOAD_TIPPED (ABORT) and BATTERY_CRITICAL (LANDING) act in HOLD too, but not on a
        vehicle the service yielded."""
        self._advance(now_s)
        self._last_fault = (kind, detail, now_s)
        self._faults_received += 1
        own = self._mode in OFFBOARD_MODES and self._yielded is None
        if self._descent is not None:
            if kind not in LANDING_FAULTS:
                self._enter(
                    self._mode, now_s, f"fault {kind.value}: {detail}: the autopilot's Land instead"
                )
        elif kind is FaultKind.LOAD_TIPPED and own:
            self._enter(Mode.ABORT, now_s, f"fault {kind.value}: {detail}")
        elif kind is FaultKind.BATTERY_CRITICAL and own and self._mode is not Mode.TAKEOFF:
            self._land_together(now_s, f"fault {kind.value}: {detail}")
        elif self._mode is Mode.TAKEOFF:
            self._enter(Mode.LANDING, now_s, f"take-off given up: fault {kind.value}: {detail}")
        elif self._mode is Mode.ARMED:
            self._enter(Mode.IDLE, now_s, f"disarming: fault {kind.value}: {detail}")
        elif self._mode in FAULT_HOLD_MODES:
            self._enter_hold(now_s, f"fault {kind.value}: {detail}")

    def update(self, now_s: float) -> Intent:
        """Let time pass (trajectory end, arm timeout); returns :attr:`intent`."""
        self._advance(now_s)
        return self.intent

    # --- transitions ----------------------------------------------------------

    def _advance(self, now_s: float) -> None:
        """Transitions that follow from the current flags and time."""
        self._settle_agreement(now_s)
        mode = self._mode
        on_ground = self._in_air is False
        if mode is Mode.ARMED:
            if self._armed:
                self._armed_seen = True
            elif self._armed_seen:
                self._enter(Mode.IDLE, now_s, "autopilot disarmed")
            elif now_s - self._since_s > self._arm_timeout_s:
                why = f" ({self._arm_refusal})" if self._arm_refusal else ""
                self._enter(
                    Mode.IDLE,
                    now_s,
                    f"autopilot did not arm within {self._arm_timeout_s:g} s{why}",
                )
        elif mode is Mode.LANDING and on_ground:
            self._enter(Mode.IDLE, now_s, "landed")
        elif self._descent is not None:
            self._descend(now_s)
        elif mode in OFFBOARD_MODES:
            limit = self._safety.takeoff_timeout_s
            if on_ground and self._armed is False:
                self._enter(Mode.IDLE, now_s, f"on the ground and disarmed in {mode.value}")
            elif mode is Mode.TAKEOFF and now_s - self._since_s > limit:
                self._enter(
                    Mode.LANDING,
                    now_s,
                    f"take-off not done within safety.takeoff_timeout_s = {limit:g} s",
                )
            elif mode is Mode.TRACKING and not self.gs_ok(now_s):
                self._enter_hold(now_s, self._gs_silent(now_s))
            elif mode is Mode.TRACKING and now_s >= self._reference_end_s:
                self._enter_hover(self._final_hover(), now_s, "trajectory finished")
            elif mode is Mode.HOLD and self._yielded is None:
                self._follow_peers(now_s)
                if self._mode is Mode.HOLD and now_s - self._since_s > self._safety.hold_timeout_s:
                    self._land_together(
                        now_s,
                        f"HOLD lasted safety.hold_timeout_s = {self._safety.hold_timeout_s:g} s "
                        "with no operator decision",
                    )

    def _descend(self, now_s: float) -> None:
        """The coordinated landing (LANDING, ABORT): the hold ends at the descent's start;
        once the load rests after its end (or LOAD_DOWN_WAIT_S after it), each drone lands
        beside it (PX4's Land); a peer's descent or lone landing is followed."""
        assert self._descent is not None
        _, start, end = self._descent
        if self._in_air is False:
            self._enter(self._mode, now_s, "on the ground during the descent")
            return
        if self._descent_hold and now_s >= start:
            self._descent_hold = False
        if now_s >= end and (self._load_rests() or now_s >= end + LOAD_DOWN_WAIT_S):
            seen = "rests on the ground" if self._load_rests() else "was lowered"
            self._enter(self._mode, now_s, f"the load {seen}: each drone lands beside it")
            return
        self._follow_peers(now_s)

    def _settle_agreement(self, now_s: float) -> None:
        """Carry out the pending team command once the team agrees; drop it if it expired
        or can no longer be carried out."""
        verdict = self._agreement.poll(now_s)
        if verdict in (Verdict.NONE, Verdict.WAIT):
            return
        p = self._agreement.pending
        assert p is not None
        if verdict is Verdict.EXPIRED:
            waiting = _agents(self._agreement.waiting_for())
            self._agreement.cancel()
            limit = self._agreement.timeout_s
            self._drop(p, now_s, f"{waiting} did not accept it within team_agree_s = {limit:g} s")
            return
        cmd = Command(p.command)
        spec, start = p.arg("spec"), p.arg("start_time_s")
        check = self._check(cmd, now_s, spec, start)
        if check is not None:
            self._agreement.cancel()
            self._drop(p, now_s, check.reason)
            return
        self._agreement.done()
        self._act(cmd, now_s, spec, start)

    def _drop(self, p: Proposal, now_s: float, why: str) -> None:
        self._notice = (f"{p.command} ({p.request_id}) dropped: {why}", now_s)

    def _final_hover(self) -> TrajectorySpec:
        """Hover at the final pose of the current (finite) trajectory."""
        trajectory = make_trajectory(self._reference)
        end = trajectory.sample(trajectory.duration_s)
        yaw = float(quat.to_euler(end.q)[2])
        return hover_spec(end.p, yaw)

    def _enter_hover(self, reference: TrajectorySpec, now_s: float, reason: str) -> None:
        self._reference = reference
        self._reference_start_s = now_s
        self._reference_end_s = math.inf
        self._enter(Mode.HOVER, now_s, reason)

    def _enter_hold(self, now_s: float, reason: str) -> None:
        self._hold_target = self._position
        self._enter(Mode.HOLD, now_s, reason)

    def _enter(self, mode: Mode, now_s: float, reason: str) -> None:
        self._transitions.append(Transition(now_s, self._mode, mode, reason))
        self._mode = mode
        self._since_s = now_s
        self._reason = reason
        if mode is not Mode.CONNECTING:
            self._resume_landing = False
        if mode is not Mode.ABORT:
            self._kill = False
        if mode not in OFFBOARD_MODES:
            self._offboard_seen = False
            self._yielded = None
        if mode is Mode.ARMED:
            self._arm_refusal = ""
        self._descent = None  # set again by the coordinated landing's own entry
        self._descent_hold = False
