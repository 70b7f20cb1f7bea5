"""Fault detector of the onboard service (docs/design.md §8), sans IO.

The :class:`Supervisor` watches the inputs the DNMPC depends on and turns
silence and failures into :class:`Fault` values for the mission state machine
(:mod:`onboard.control.mission`, docs/design.md §7), which answers each with HOLD from the
airborne states. It never reads a clock: every call takes ``now_s``, the
service's monotonic time [s], so tests drive it with exact numbers.

Faults (docs/design.md §8, thresholds from :class:`onboard.config.SafetyConfig`):

``PEER_LOST``
    A neighbour silent for strictly more than ``peer_lost_s``. A neighbour not
    heard since the supervisor started (or was :meth:`~Supervisor.reset`) gets
    the same grace: it is lost only ``peer_lost_s`` after the start. A
    neighbour whose presence (its Zenoh liveliness token) went away is lost at
    once, until it is present again (:meth:`~Supervisor.peer_presence`): a
    process that died takes its token with it as soon as its links close.
    And while both run the DNMPC, a neighbour none of whose consensus vectors
    was *in time* for more than ``peer_late_s`` is lost too: it is heard, but
    too late to cooperate (a slow network or a starved peer). The exchange
    decides what is in time: heard from the previous tick's last iteration on
    (a slow link's final vectors are flown on in the next tick,
    :mod:`onboard.control.exchange`)
    (:meth:`~Supervisor.consensus_expected`, :meth:`~Supervisor.consensus_fresh`).
``MOCAP_STALE``
    No load-pose sample for strictly more than ``mocap_timeout_s`` (the same
    grace from the start applies).
``PEER_STOPPED``
    A neighbour reports (in its status) that it left the cooperative flight:
    HOLD, ABORT, or CONNECTING (its autopilot link is down, the autopilot's own
    failsafe holds its vehicle). The team carries one load: if one robot stops
    tracking while the others go on, the cables drag it (the fault matrix
    showed the load flipping), so everyone holds (:meth:`~Supervisor.peer_mode`).
``AUTOPILOT``
    While the service flies the DNMPC, its own autopilot is not in OFFBOARD
    (its offboard-loss failsafe or a pilot took over: our setpoints no longer
    move the vehicle) or its telemetry is older than
    :data:`TELEMETRY_TIMEOUT_S` (the link is cut; MAVSDK itself declares the
    link lost only after 3 s) (:meth:`~Supervisor.vehicle`).
``SOLVER_FAILED``
    The primal solve has been failing (error or non-finite result) for strictly
    more than ``plan_reuse_s`` since its first failure in the current run of
    failures. Until then :meth:`~Supervisor.reuse_plan` is true and the service
    flies the shifted previous plan; one good solve ends the run.

``CLOCK_SKEW``
    A neighbour's clock runs ahead of ours by more than the tick alignment
    tolerates (below): its last iterations no longer arrive in time, and the
    fault matrix saw robots come within 0.47 m of each other flying on. The
    alert comes with it.
``BATTERY_LOW`` / ``BATTERY_CRITICAL``
    The own battery below ``safety.battery_hold_pct`` (HOLD: the operator
    decides) / ``safety.battery_land_pct`` (the mission lands) (:meth:`~Supervisor.battery`).
    Unknown (no report yet, or the autopilot does not know): an alert only,
    PX4's own battery failsafe stays the backstop.
``LOAD_TILT`` / ``LOAD_TIPPED``
    The load tilted beyond ``safety.max_load_tilt_deg`` (HOLD) / for longer
    than ``safety.load_tilt_abort_s`` (the HOLD did not right it: ABORT)
    (:meth:`~Supervisor.load_tilt`).
``ARENA``
    The own robot outside the arena by more than ``arena.margin_m``
    (:meth:`~Supervisor.arena`; its setpoints are clamped to the box, so a gust or a
    bad estimate put it there).
``SLACK_CABLE``
    One of the own cables not at its length by more than
    ``safety.slack_cable_margin_m`` (robot to attach point, from the autopilot's
    position and the load estimate) for longer than ``safety.slack_cable_s``;
    an alert from the first tick (:meth:`~Supervisor.cable_slack`). Nearer than
    its length: slack. Farther: the cable is longer than the team file says (a
    knot that slipped and the load re-hung on it; the fault matrix's slack-cable
    row shows that is what a slip becomes): the DNMPC flies a wrong model.

Faults are *levels*: :meth:`~Supervisor.check` returns every fault active at
``now_s`` each time it is called, until the cause goes away. Counters count
*activations*, not calls: a fault when :meth:`~Supervisor.check` (or
:meth:`~Supervisor.status`) first sees it active, PEER_LATE when a neighbour
that was not late misses a deadline, ALPHA_NEAR_BOUND when α enters the
margin, PLAN_REUSED when a run of solver failures begins.

Status only (no fault, docs/design.md §8 "alert in status"): neighbours that missed a
per-iteration deadline (:meth:`~Supervisor.deadline_missed`) within the last
``peer_lost_s`` are *late*; α_i within ``alpha_margin_rad`` of a bound of (5)
(:meth:`~Supervisor.alpha_check`); the plan being reused; a neighbour whose
clock runs ahead of ours by more than the tick alignment tolerates
(:meth:`~Supervisor.peer_clock`, CLOCK_SKEW).

Clock skew (docs/design.md §2, §6): tick k starts at k·T on each member's own clock,
so a member whose clock is δ ahead runs its ticks δ early. A consensus message
carries its send time on the sender's clock; on arrival, *lead* = send time −
our time = (sender's offset − ours) − latency. Latency is never negative, so
a positive lead proves the sender's clock is at least that far ahead; the
largest lead over the last :data:`SKEW_WINDOW_S` is the estimate (only the
member that is behind can see it). ``skew_tolerance_s`` (the service passes
what the iteration deadlines leave: the last iteration of a neighbour δ late
still arrives in time while δ < TICK_BUDGET·T − K·iteration_deadline_s)
decides the alert.

MoCap clock (docs/design.md §6; the MoCap bridge stamps capture times on the MoCap
computer's clock): a load pose's *age* on arrival = our time − its capture time =
(our offset − the MoCap host's) + latency. The smallest age over the last
:data:`SKEW_WINDOW_S` estimates the offset (plus the shortest latency). Outside
``mocap_clock_bounds_s`` — older than the estimator flies on, or further in the
future than it accepts — the ``mocap_clock`` alert names it
(:meth:`~Supervisor.mocap_age`). It is an alert: the poses it concerns are not
flown on anyway, and MOCAP_STALE holds the team ``mocap_timeout_s`` after the
last one that was.

What counts as "heard from a neighbour" is the service's choice: any valid
message of agent j (consensus or status) — malformed ones are dropped and
counted by the decoder (docs/design.md §8, first row) and must not be fed here.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

from onboard.config import SafetyConfig
from onboard.control.agreement import TeamExpectation
from onboard.core.formation import Closest


class _WindowMax:
    """The largest value pushed within the last ``window_s`` (a deque of values that
    decrease from its front, so the maximum is its first entry still in the window)."""

    def __init__(self, window_s: float) -> None:
        self._window_s = window_s
        self._items: deque[tuple[float, float]] = deque()

    def push(self, t_s: float, value: float) -> float:
        """Add ``value`` pushed at ``t_s``; the largest in the window ending there."""
        items = self._items
        while items and items[-1][1] <= value:
            items.pop()
        items.append((t_s, value))
        while items[0][0] < t_s - self._window_s:
            items.popleft()
        return items[0][1]

    def value(self, now_s: float) -> float | None:
        """The largest value pushed at ``now_s − window_s`` or later, or None."""
        items = self._items
        while items and items[0][0] < now_s - self._window_s:
            items.popleft()
        return items[0][1] if items else None


class FaultKind(enum.Enum):
    """Faults that send an airborne agent to HOLD (docs/design.md §8)."""

    PEER_LOST = "peer_lost"
    PEER_STOPPED = "peer_stopped"
    MOCAP_STALE = "mocap_stale"
    AUTOPILOT = "autopilot"
    SOLVER_FAILED = "solver_failed"
    SEPARATION = "separation"
    ALPHA_BOUND = "alpha_bound"
    CLOCK_SKEW = "clock_skew"
    BATTERY_LOW = "battery_low"
    BATTERY_CRITICAL = "battery_critical"
    LOAD_TILT = "load_tilt"
    LOAD_TIPPED = "load_tipped"
    SLACK_CABLE = "slack_cable"
    ARENA = "arena"


class AlertKind(enum.Enum):
    """Status-only warnings (no state change)."""

    PEER_LATE = "peer_late"
    ALPHA_NEAR_BOUND = "alpha_near_bound"
    PLAN_REUSED = "plan_reused"
    CLOCK_SKEW = "clock_skew"
    SLACK_CABLE = "slack_cable"
    BATTERY_UNKNOWN = "battery_unknown"
    MOCAP_CLOCK = "mocap_clock"


#: Window of the clock-lead estimate (the largest lead seen in it) [s], and of the
#: MoCap clock's (the smallest age of a load pose on arrival seen in it).
SKEW_WINDOW_S = 1.0
#: Modes of a neighbour that stopped flying with the team (PEER_STOPPED).
STOPPED_MODES = frozenset({"HOLD", "ABORT", "CONNECTING"})
#: Modes in which a neighbour runs the DNMPC (sends consensus vectors).
DNMPC_MODES = frozenset({"HOVER", "TRACKING"})
#: Own telemetry older than this at two ticks in a row while flying the DNMPC is a
#: fault [s]: 20 position messages at PX4's 50 Hz. Well before PX4's own
#: offboard-loss failsafe (COM_OF_LOSS_T, 1 s), so that the team stops while the
#: silent robot is still close to its last setpoint (the fault matrix's link-cut row: at
#: 1 s the others flew on and α left its bounds); 0.25 s was seen to trip on a
#: loaded machine (a 0.29 s telemetry gap with the link up).
TELEMETRY_TIMEOUT_S = 0.4


@dataclass(frozen=True)
class Fault:
    """One active fault; ``peer`` is the neighbour concerned (PEER_LOST only)."""

    kind: FaultKind
    detail: str
    peer: int | None = None


@dataclass(frozen=True)
class Alert:
    """One active warning; ``peer`` is the neighbour concerned (PEER_LATE only)."""

    kind: AlertKind
    detail: str
    peer: int | None = None


@dataclass(frozen=True)
class SupervisorStatus:
    """Snapshot for the ``agent/<i>/status`` publication (docs/design.md §6, §8)."""

    #: Active faults, in the order of :meth:`Supervisor.check`.
    faults: tuple[Fault, ...]
    #: Active warnings: late peers, α near a bound, plan reused.
    alerts: tuple[Alert, ...]
    peers_lost: tuple[int, ...]
    peers_late: tuple[int, ...]
    #: Per neighbour: time since its last message (or since the start) [s].
    peer_silence_s: Mapping[int, float]
    #: Time since the last load-pose sample (or since the start) [s].
    mocap_age_s: float
    #: How long the solver has been failing [s]; None while it succeeds.
    solver_failing_s: float | None
    reusing_plan: bool
    #: Last α_i given to :meth:`Supervisor.alpha_check` (None before the first).
    alpha_rad: float | None
    #: Iterations that hit their deadline, in total and per missing neighbour.
    deadline_misses: int
    deadline_misses_by_peer: Mapping[int, int]
    #: Failed or non-finite solve results.
    solver_failures: int
    #: Messages from agents that are not neighbours (ignored).
    unknown_peer_messages: int
    #: Activations per fault / alert kind (keys: the enum values).
    fault_counts: Mapping[str, int]
    alert_counts: Mapping[str, int]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values (enum members as their string values)."""
        return {
            "faults": [_event_dict(f.kind.value, f.detail, f.peer) for f in self.faults],
            "alerts": [_event_dict(a.kind.value, a.detail, a.peer) for a in self.alerts],
            "peers_lost": list(self.peers_lost),
            "peers_late": list(self.peers_late),
            "peer_silence_s": {str(j): s for j, s in self.peer_silence_s.items()},
            "mocap_age_s": self.mocap_age_s,
            "solver_failing_s": self.solver_failing_s,
            "reusing_plan": self.reusing_plan,
            "alpha_rad": self.alpha_rad,
            "deadline_misses": self.deadline_misses,
            "deadline_misses_by_peer": {str(j): n for j, n in self.deadline_misses_by_peer.items()},
            "solver_failures": self.solver_failures,
            "unknown_peer_messages": self.unknown_peer_messages,
            "fault_counts": dict(self.fault_counts),
            "alert_counts": dict(self.alert_counts),
        }


def _event_dict(kind: str, detail: str, peer: int | None) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": kind, "detail": detail}
    if peer is not None:
        out["peer"] = peer
    return out


@dataclass
class _Counters:
    deadline_misses: int = 0
    deadline_misses_by_peer: dict[int, int] = field(default_factory=dict)
    solver_failures: int = 0
    unknown_peer_messages: int = 0
    faults: dict[FaultKind, int] = field(default_factory=lambda: dict.fromkeys(FaultKind, 0))
    alerts: dict[AlertKind, int] = field(default_factory=lambda: dict.fromkeys(AlertKind, 0))


class Supervisor:
    """Fault detector of docs/design.md §8 for one agent (see the module docstring).

    ``neighbours`` are N_i (``TeamConfig.neighbours(i)``); ``now_s`` is the
    start of every grace period.
    """

    def __init__(
        self,
        safety: SafetyConfig,
        neighbours: tuple[int, ...],
        now_s: float,
        *,
        skew_tolerance_s: float = math.inf,
        team: tuple[int, ...] | None = None,
        arena_margin_m: float = 0.3,
        mocap_clock_bounds_s: tuple[float, float] = (-math.inf, math.inf),
    ) -> None:
        if len(set(neighbours)) != len(neighbours):
            raise ValueError(f"neighbours must be distinct, got {neighbours}")
        if team is not None and not set(neighbours) <= set(team):
            raise ValueError(f"neighbours {neighbours} must be members of the team {team}")
        if not skew_tolerance_s > 0.0:
            raise ValueError(f"skew_tolerance_s must be > 0, got {skew_tolerance_s}")
        self._safety = safety
        self._arena_margin_m = arena_margin_m
        self._skew_tolerance_s = skew_tolerance_s
        #: Per neighbour: (time, lead) with decreasing leads — a sliding-window maximum.
        self._leads = {j: _WindowMax(SKEW_WINDOW_S) for j in neighbours}
        self._skewed: set[int] = set()
        #: Load poses' ages on arrival, negated: the window's maximum is the youngest.
        self._mocap_ages = _WindowMax(SKEW_WINDOW_S)
        self._mocap_clock_bounds_s = mocap_clock_bounds_s
        self._mocap_clock_off = False
        #: Neighbours whose presence went away, and when.
        self._peer_left_s: dict[int, float] = {}
        #: Last mode each neighbour reported, and since when it runs the DNMPC.
        self._peer_modes: dict[int, str] = {}
        self._peer_dnmpc_since_s: dict[int, float] = {}
        #: Since when we run the DNMPC (None: we do not), last fresh vector per neighbour.
        self._consensus_since_s: float | None = None
        self._fresh_s: dict[int, float] = {}
        #: While flying the DNMPC: the autopilot's flight mode and newest telemetry time.
        self._vehicle: tuple[str, float] | None = None
        self._telemetry_stale_reports = 0
        self._neighbours = tuple(sorted(neighbours))
        #: Every other agent of the team (neighbours or not): all of them fly the load.
        self._team = tuple(sorted(team if team is not None else neighbours))
        self._counters = _Counters(deadline_misses_by_peer=dict.fromkeys(self._neighbours, 0))
        self._active_faults: set[tuple[FaultKind, int | None]] = set()
        self._alpha: float | None = None
        self._alpha_bounds: tuple[float, float] = (-math.inf, math.inf)
        #: Where the others must be (the mission's expectation), their accepted command ids.
        self._expectation: TeamExpectation | None = None
        self._peer_command_ids: dict[int, str] = {}
        #: The pair of robots that would come closest within the look-ahead, when known.
        self._separation: Closest | None = None
        #: Own battery [%] (None: unknown; not checked: not given at all yet).
        self._battery: float | None = None
        self._battery_checked = False
        #: Load tilt [deg] and since when it is beyond the limit (None: within / unknown).
        self._tilt_deg: float | None = None
        self._tilt_since_s: float | None = None
        #: How far the own robot is outside the arena [m] (None: not judged).
        self._outside_m: float | None = None
        #: Own cables' slack [m] (None: not judged) and since when one is slack.
        self._slack_m: tuple[float, ...] | None = None
        self._slack_since_s: float | None = None
        self._start(now_s)

    def _start(self, now_s: float) -> None:
        self._peer_heard_s: dict[int, float] = dict.fromkeys(self._team, now_s)
        self._peers_ever_heard: set[int] = set()
        self._peer_late_s: dict[int, float] = {}
        self._mocap_s = now_s
        self._fail_since_s: float | None = None

    @property
    def neighbours(self) -> tuple[int, ...]:
        """N_i, sorted."""
        return self._neighbours

    @property
    def team(self) -> tuple[int, ...]:
        """Every other agent of the team, sorted."""
        return self._team

    def reset(self, now_s: float) -> None:
        """Start over at ``now_s``: new grace periods, no solver failure run; counters kept.

        For the service to call when it (re)starts the DNMPC after a pause.
        """
        self._start(now_s)

    # --- inputs ---------------------------------------------------------------

    def peer_heard(self, j: int, now_s: float) -> None:
        """A valid message of agent ``j`` arrived; agents outside the team are counted and
        ignored."""
        if j not in self._peer_heard_s:
            self._counters.unknown_peer_messages += 1
            return
        self._peer_heard_s[j] = max(self._peer_heard_s[j], now_s)
        self._peers_ever_heard.add(j)

    def peer_presence(self, j: int, present: bool, now_s: float) -> None:
        """Team member ``j``'s presence token appeared (``present``) or went away."""
        if j not in self._peer_heard_s:
            return
        if present:
            self._peer_left_s.pop(j, None)
        else:
            self._peer_left_s.setdefault(j, now_s)

    def peer_mode(self, j: int, mode: str, now_s: float, command_id: str = "") -> None:
        """Team member ``j``'s status reports ``mode`` and its last accepted team command
        (PEER_STOPPED while it is not where :meth:`expect_team` says)."""
        if j not in self._peer_heard_s:
            return
        self._peer_command_ids[j] = command_id
        if mode not in DNMPC_MODES:
            self._peer_dnmpc_since_s.pop(j, None)
        elif self._peer_modes.get(j) not in DNMPC_MODES:
            self._peer_dnmpc_since_s[j] = now_s
        self._peer_modes[j] = mode

    def expect_team(self, expectation: TeamExpectation | None) -> None:
        """Where the other agents must be now (the mission's, each tick); None: anywhere."""
        self._expectation = expectation

    def separation(self, closest: Closest | None) -> None:
        """The two robots that come closest now or within the look-ahead
        (:meth:`onboard.core.formation.RobotPositions.closest_ahead`), or None when unknown
        or irrelevant (on the ground): SEPARATION when either distance is below
        ``safety.min_separation_m``, so that the HOLD stops them before they are that close."""
        self._separation = closest

    def _stopped(self, j: int, now_s: float) -> str | None:
        """Why team member ``j`` is not flying with us (PEER_STOPPED), or None."""
        e = self._expectation
        mode = self._peer_modes.get(j)
        if e is None or mode is None or mode in e.modes:
            return None
        if mode in e.joining and now_s - e.since_s <= e.grace_s:
            return None  # a moment behind us in carrying out the command we acted on
        if e.command_id and self._peer_command_ids.get(j) == e.command_id:
            return None  # a moment ahead of us in carrying out the one we will act on
        return f"agent {j} is in {mode}, not with the team ({'/'.join(sorted(e.modes))})"

    def battery(self, remaining_pct: float | None) -> None:
        """The own battery's remaining charge [%] as the autopilot reports it, each tick
        (None: unknown)."""
        self._battery_checked = True
        ok = remaining_pct is not None and math.isfinite(remaining_pct)
        self._battery = float(remaining_pct) if ok and remaining_pct is not None else None

    def load_tilt(self, tilt_deg: float | None, now_s: float) -> None:
        """The load's tilt from level [deg] (the load estimate), or None where it is not
        judged (on the ground, landing, no estimate): LOAD_TILT, LOAD_TIPPED."""
        self._tilt_deg = tilt_deg
        beyond = tilt_deg is not None and not tilt_deg <= self._safety.max_load_tilt_deg
        if not beyond:
            self._tilt_since_s = None
        elif self._tilt_since_s is None:
            self._tilt_since_s = now_s

    def arena(self, outside_m: float | None) -> None:
        """How far the own robot is outside the arena [m] (0 inside), or None where it is
        not judged (on the ground): ARENA past ``arena.margin_m``."""
        self._outside_m = outside_m

    def cable_slack(self, slack_m: tuple[float, ...] | None, now_s: float) -> None:
        """Per own cable, its length minus the robot's distance to its attach point [m]
        (0: taut), or None where it is not judged (SLACK_CABLE)."""
        self._slack_m = slack_m
        if not self._slack():
            self._slack_since_s = None
        elif self._slack_since_s is None:
            self._slack_since_s = now_s
            self._counters.alerts[AlertKind.SLACK_CABLE] += 1

    def _slack(self) -> list[tuple[int, float]]:
        margin = self._safety.slack_cable_margin_m
        return [(k, x) for k, x in enumerate(self._slack_m or ()) if not abs(x) <= margin]

    def _slack_text(self) -> str:
        parts = ", ".join(
            f"cable {k} {100 * x:.0f} cm short of taut"
            if x > 0
            else f"cable {k} {-100 * x:.0f} cm longer than the team file says"
            for k, x in self._slack()
        )
        return f"{parts} (margin {self._safety.slack_cable_margin_m:g} m)"

    def consensus_expected(self, running: bool, now_s: float) -> None:
        """Whether we run the DNMPC now (each tick); starting again restarts the grace."""
        if not running:
            self._consensus_since_s = None
        elif self._consensus_since_s is None:
            self._consensus_since_s = now_s

    def consensus_fresh(self, peers: Collection[int], now_s: float) -> None:
        """These neighbours' newest vectors are in time (see PEER_LOST above)."""
        for j in peers:
            if j in self._peer_heard_s:
                self._fresh_s[j] = max(self._fresh_s.get(j, now_s), now_s)

    def _consensus_stale_s(self, j: int, now_s: float) -> float | None:
        """How long both of us ran the DNMPC without a fresh vector of j (None: n/a)."""
        since = self._consensus_since_s
        peer_since = self._peer_dnmpc_since_s.get(j)
        if since is None or peer_since is None:
            return None
        return now_s - max(since, peer_since, self._fresh_s.get(j, -math.inf))

    def vehicle(
        self, flying_dnmpc: bool, flight_mode: str, telemetry_s: float, now_s: float
    ) -> None:
        """Own autopilot, each tick at ``now_s``: whether the DNMPC flies it, its flight
        mode and the time of its newest telemetry (AUTOPILOT fault).

        Telemetry is *silent* when it was older than :data:`TELEMETRY_TIMEOUT_S` at
        this report **and** at the one before: a stalled event loop runs its next
        tick before the telemetry callbacks queued meanwhile, so one stale report
        alone says nothing about the link.
        """
        stale = not (now_s - telemetry_s <= TELEMETRY_TIMEOUT_S)
        self._telemetry_stale_reports = self._telemetry_stale_reports + 1 if stale else 0
        self._vehicle = (flight_mode, telemetry_s) if flying_dnmpc else None

    def peer_clock(self, j: int, lead_s: float, now_s: float) -> None:
        """A consensus message of ``j`` sent at our time ``now_s + lead_s`` (module docstring)."""
        leads = self._leads.get(j)
        if leads is None or not math.isfinite(lead_s):
            return
        skewed = leads.push(now_s, lead_s) > self._skew_tolerance_s
        if skewed and j not in self._skewed:
            self._counters.alerts[AlertKind.CLOCK_SKEW] += 1
        if skewed:
            self._skewed.add(j)
        else:
            self._skewed.discard(j)

    def clock_lead_s(self, j: int, now_s: float) -> float | None:
        """How far ahead ``j``'s clock is at least (largest lead in the window), or None."""
        leads = self._leads.get(j)
        return None if leads is None else leads.value(now_s)

    def mocap_age(self, age_s: float, now_s: float) -> None:
        """A load pose arrived at ``now_s``, ``age_s`` after its capture time (module
        docstring, MoCap clock); every decoded pose, flown on or not."""
        if not math.isfinite(age_s):
            return
        youngest = -self._mocap_ages.push(now_s, -age_s)
        ahead, behind = self._mocap_clock_bounds_s
        off = not ahead <= youngest <= behind
        if off and not self._mocap_clock_off:
            self._counters.alerts[AlertKind.MOCAP_CLOCK] += 1
        self._mocap_clock_off = off

    def _mocap_clock_text(self, now_s: float) -> str | None:
        youngest = self._mocap_ages.value(now_s)
        if youngest is None:
            return None
        age, (ahead, behind) = -youngest, self._mocap_clock_bounds_s
        if age > behind:
            return (
                f"load poses arrive >= {1e3 * age:.0f} ms after their capture time: the MoCap "
                f"clock is behind ours (or its latency set too high); poses older than "
                f"{1e3 * behind:.0f} ms are not flown on"
            )
        if age < ahead:
            return (
                f"load poses arrive stamped >= {-1e3 * age:.0f} ms ahead of our clock: the "
                f"MoCap clock is ahead of ours; poses more than {-1e3 * ahead:.0f} ms ahead "
                f"are refused"
            )
        return None

    def mocap_sample(self, now_s: float) -> None:
        """A valid load-pose sample arrived."""
        self._mocap_s = max(self._mocap_s, now_s)

    def solve_result(self, ok: bool, finite: bool, now_s: float) -> None:
        """Outcome of one primal solve: it failed unless ``ok`` and ``finite``."""
        if ok and finite:
            self._fail_since_s = None
            return
        self._counters.solver_failures += 1
        if self._fail_since_s is None:
            self._fail_since_s = now_s
            self._counters.alerts[AlertKind.PLAN_REUSED] += 1

    def deadline_missed(self, peers: Collection[int], now_s: float) -> None:
        """One ADMM iteration hit ``iteration_deadline_s`` with ``peers`` still missing.

        ``peers`` may be empty (e.g. the agent's own step overran); each listed
        neighbour is *late* in the status for the next ``peer_lost_s``.
        """
        self._counters.deadline_misses += 1
        late = self._peers_late(now_s, ())
        for j in peers:
            if j in self._peer_heard_s:
                self._counters.deadline_misses_by_peer[j] += 1
                if j not in late:
                    self._counters.alerts[AlertKind.PEER_LATE] += 1
                self._peer_late_s[j] = now_s

    def alpha_check(self, alpha: float | None, bounds: tuple[float, float]) -> bool:
        """Whether α_i is within ``alpha_margin_rad`` of (or beyond) a bound of (5).

        ``bounds`` is (α_min, α_max). A non-finite α counts as near. The
        latest call sets the ALPHA_NEAR_BOUND alert, and the ALPHA_BOUND fault
        while α is beyond a bound by more than ``alpha_margin_rad``. None: α is
        not meaningful now (cables not carrying the load): neither.
        """
        was_near = self._alpha_near()
        self._alpha = None if alpha is None else float(alpha)
        self._alpha_bounds = bounds
        near = self._alpha_near()
        if near and not was_near:
            self._counters.alerts[AlertKind.ALPHA_NEAR_BOUND] += 1
        return near

    def _alpha_out(self) -> bool:
        if self._alpha is None:
            return False
        lo, hi = self._alpha_bounds
        margin = self._safety.alpha_margin_rad
        a = self._alpha
        return not math.isfinite(a) or a < lo - margin or a > hi + margin

    def _alpha_near(self) -> bool:
        if self._alpha is None:
            return False
        lo, hi = self._alpha_bounds
        margin = self._safety.alpha_margin_rad
        a = self._alpha
        return not math.isfinite(a) or a <= lo + margin or a >= hi - margin

    # --- outputs --------------------------------------------------------------

    def reuse_plan(self, now_s: float) -> bool:
        """True while the solver fails but for no more than ``plan_reuse_s``: fly the old plan."""
        failing = self._failing_s(now_s)
        return failing is not None and failing <= self._safety.plan_reuse_s

    def _failing_s(self, now_s: float) -> float | None:
        return None if self._fail_since_s is None else now_s - self._fail_since_s

    def _faults(self, now_s: float) -> list[Fault]:
        s = self._safety
        faults = []
        for j in self._team:
            silent = now_s - self._peer_heard_s[j]
            if j in self._peer_left_s:
                faults.append(
                    Fault(
                        FaultKind.PEER_LOST,
                        f"agent {j} left {now_s - self._peer_left_s[j]:.3f} s ago "
                        "(its liveliness token is gone)",
                        peer=j,
                    )
                )
            elif silent > s.peer_lost_s:
                what = "silent" if j in self._peers_ever_heard else "not heard since start"
                faults.append(
                    Fault(
                        FaultKind.PEER_LOST,
                        f"agent {j} {what} for {silent:.3f} s (peer_lost_s = {s.peer_lost_s:g})",
                        peer=j,
                    )
                )
            elif (
                j in self._leads
                and (stale := self._consensus_stale_s(j, now_s)) is not None
                and stale > s.peer_late_s
            ):
                faults.append(
                    Fault(
                        FaultKind.PEER_LOST,
                        f"agent {j}: no consensus vector in time for {stale:.3f} s "
                        f"(peer_late_s = {s.peer_late_s:g})",
                        peer=j,
                    )
                )
            elif (why := self._stopped(j, now_s)) is not None:
                faults.append(Fault(FaultKind.PEER_STOPPED, why, peer=j))
        if self._vehicle is not None:
            flight_mode, telemetry_s = self._vehicle
            if flight_mode != "OFFBOARD":
                faults.append(
                    Fault(
                        FaultKind.AUTOPILOT, f"autopilot left OFFBOARD (flight mode {flight_mode})"
                    )
                )
            elif self._telemetry_stale_reports >= 2 and now_s - telemetry_s > TELEMETRY_TIMEOUT_S:
                faults.append(
                    Fault(
                        FaultKind.AUTOPILOT,
                        f"no autopilot telemetry for {now_s - telemetry_s:.3f} s "
                        f"(timeout {TELEMETRY_TIMEOUT_S:g} s)",
                    )
                )
        closest = self._separation
        if closest is not None and not closest.ahead_m >= s.min_separation_m:
            d, gap, _, i, j = closest
            closing = "" if gap >= d else f" and closing to {gap:.2f} m"
            faults.append(
                Fault(
                    FaultKind.SEPARATION,
                    f"robots {i} and {j} are {d:.2f} m apart{closing} (min_separation_m = "
                    f"{s.min_separation_m:g})",
                )
            )
        if self._alpha_out():
            lo, hi = self._alpha_bounds
            faults.append(
                Fault(
                    FaultKind.ALPHA_BOUND,
                    f"alpha = {self._alpha:.3f} rad is outside [{lo:.3f}, {hi:.3f}] by more "
                    f"than alpha_margin_rad = {s.alpha_margin_rad:g}",
                )
            )
        faults += [Fault(FaultKind.CLOCK_SKEW, why, peer=j) for j, why in self._skews(now_s)]
        faults += self._envelope_faults(now_s)
        age = now_s - self._mocap_s
        if age > s.mocap_timeout_s:
            faults.append(
                Fault(
                    FaultKind.MOCAP_STALE,
                    f"no load pose for {age:.3f} s (mocap_timeout_s = {s.mocap_timeout_s:g})",
                )
            )
        failing = self._failing_s(now_s)
        if failing is not None and failing > s.plan_reuse_s:
            faults.append(
                Fault(
                    FaultKind.SOLVER_FAILED,
                    f"solver failing for {failing:.3f} s (plan_reuse_s = {s.plan_reuse_s:g})",
                )
            )
        return faults

    def _skews(self, now_s: float) -> list[tuple[int, str]]:
        """Neighbours whose clock runs ahead of ours past the tolerance, and by how much."""
        out = []
        for j in self._neighbours:
            lead = self.clock_lead_s(j, now_s)
            if j in self._skewed and lead is not None:
                out.append(
                    (
                        j,
                        f"agent {j}'s clock is >= {1e3 * lead:.1f} ms ahead of ours (tick "
                        f"alignment tolerates {1e3 * self._skew_tolerance_s:.1f} ms)",
                    )
                )
        return out

    def _envelope_faults(self, now_s: float) -> list[Fault]:
        """Battery, load tilt, slack cables (module docstring)."""
        s = self._safety
        faults = []
        b = self._battery
        if b is not None and b < s.battery_land_pct:
            faults.append(
                Fault(
                    FaultKind.BATTERY_CRITICAL,
                    f"battery {b:.0f} % < battery_land_pct = {s.battery_land_pct:g} %",
                )
            )
        elif b is not None and b < s.battery_hold_pct:
            faults.append(
                Fault(
                    FaultKind.BATTERY_LOW,
                    f"battery {b:.0f} % < battery_hold_pct = {s.battery_hold_pct:g} %",
                )
            )
        if self._tilt_since_s is not None and self._tilt_deg is not None:
            beyond_s = now_s - self._tilt_since_s
            tipped = beyond_s > s.load_tilt_abort_s
            faults.append(
                Fault(
                    FaultKind.LOAD_TIPPED if tipped else FaultKind.LOAD_TILT,
                    f"load tilted {self._tilt_deg:.0f} deg > max_load_tilt_deg = "
                    f"{s.max_load_tilt_deg:g}"
                    + (f" for {beyond_s:.1f} s (load_tilt_abort_s)" if tipped else ""),
                )
            )
        if self._outside_m is not None and not self._outside_m <= self._arena_margin_m:
            faults.append(
                Fault(
                    FaultKind.ARENA,
                    f"robot {self._outside_m:.2f} m outside the arena "
                    f"(arena.margin_m = {self._arena_margin_m:g})",
                )
            )
        if self._slack_since_s is not None and now_s - self._slack_since_s > s.slack_cable_s:
            faults.append(
                Fault(
                    FaultKind.SLACK_CABLE,
                    f"{self._slack_text()} for {now_s - self._slack_since_s:.1f} s "
                    f"(slack_cable_s = {s.slack_cable_s:g})",
                )
            )
        return faults

    def _alerts(self, now_s: float, lost: Collection[int]) -> list[Alert]:
        alerts = [
            Alert(AlertKind.PEER_LATE, f"agent {j} missed an iteration deadline", peer=j)
            for j in self._peers_late(now_s, lost)
        ]
        if self._alpha_near():
            lo, hi = self._alpha_bounds
            alerts.append(
                Alert(
                    AlertKind.ALPHA_NEAR_BOUND,
                    f"alpha = {self._alpha:.4f} rad within {self._safety.alpha_margin_rad:g} "
                    f"of its bounds [{lo:.4f}, {hi:.4f}]",
                )
            )
        alerts += [Alert(AlertKind.CLOCK_SKEW, why, peer=j) for j, why in self._skews(now_s)]
        mocap_clock = self._mocap_clock_text(now_s)
        if mocap_clock is not None:
            alerts.append(Alert(AlertKind.MOCAP_CLOCK, mocap_clock))
        if self._slack():
            alerts.append(Alert(AlertKind.SLACK_CABLE, self._slack_text()))
        if self._battery_checked and self._battery is None:
            alerts.append(
                Alert(AlertKind.BATTERY_UNKNOWN, "the autopilot reports no battery charge")
            )
        failing = self._failing_s(now_s)
        if failing is not None and failing <= self._safety.plan_reuse_s:
            alerts.append(
                Alert(AlertKind.PLAN_REUSED, f"solver failing for {failing:.3f} s: reusing plan")
            )
        return alerts

    def _peers_late(self, now_s: float, lost: Collection[int]) -> list[int]:
        window = self._safety.peer_lost_s
        return [
            j
            for j in self._neighbours
            if j not in lost and j in self._peer_late_s and now_s - self._peer_late_s[j] <= window
        ]

    def check(self, now_s: float) -> list[Fault]:
        """Every fault active at ``now_s`` (PEER_LOST by peer, then MOCAP_STALE, SOLVER_FAILED)."""
        faults = self._faults(now_s)
        keys = {(f.kind, f.peer) for f in faults}
        for kind, _ in keys - self._active_faults:
            self._counters.faults[kind] += 1
        self._active_faults = keys
        return faults

    def status(self, now_s: float) -> SupervisorStatus:
        """Snapshot at ``now_s`` (also counts fault activations, like :meth:`check`)."""
        faults = self.check(now_s)
        lost = tuple(f.peer for f in faults if f.kind is FaultKind.PEER_LOST and f.peer is not None)
        alerts = self._alerts(now_s, lost)
        c = self._counters
        return SupervisorStatus(
            faults=tuple(faults),
            alerts=tuple(alerts),
            peers_lost=lost,
            peers_late=tuple(
                a.peer for a in alerts if a.kind is AlertKind.PEER_LATE and a.peer is not None
            ),
            peer_silence_s={j: now_s - t for j, t in self._peer_heard_s.items()},
            mocap_age_s=now_s - self._mocap_s,
            solver_failing_s=self._failing_s(now_s),
            reusing_plan=self.reuse_plan(now_s),
            alpha_rad=self._alpha,
            deadline_misses=c.deadline_misses,
            deadline_misses_by_peer=dict(c.deadline_misses_by_peer),
            solver_failures=c.solver_failures,
            unknown_peer_messages=c.unknown_peer_messages,
            fault_counts={k.value: n for k, n in c.faults.items()},
            alert_counts={k.value: n for k, n in c.alerts.items()},
        )
