"""The rows of the fault matrix (``flycrane-sitl faults``): each fault, how it is provoked,
what is expected of the team (:mod:`sitl.testbed.campaign`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from onboard.io.bus.impair import Impairment

#: Into the scenario when a timed fault starts [s].
FAULT_AT_S = 5.0
#: The scenario is followed this long after it ends [s].
TAIL_S = 2.0
#: Neighbours of a killed agent must be in HOLD this soon [s].
KILL_HOLD_S = 0.5
#: The ``mocap-clock`` row's MoCap clock offset: 0.3 s behind the agents' [s].
MOCAP_CLOCK_S = -0.3
#: Closest two robots may come [m].
MIN_SEPARATION_M = 0.5
#: Lowest a robot may go after take-off (no crash) [m].
MIN_HEIGHT_M = 0.3
#: Agent the single-agent faults act on.
VICTIM = 1
#: Longest a row may take before its child process is killed [s].
ROW_TIMEOUT_S = 420.0
#: The rc-takeoff row's pilot takes over this long after the victim began its take-off [s].
RC_TAKEOFF_S = 3.0
#: Neighbours of an agent that yielded to its pilot must stop (HOLD, LANDING) this soon [s].
PILOT_STOP_S = 1.5
#: PX4's HEARTBEAT period: a flight mode reaches MAVSDK up to this late [s].
HEARTBEAT_S = 1.0
#: The hold-timeout row's safety.hold_timeout_s (the default 60 s would make it long) [s].
HOLD_TIMEOUT_ROW_S = 8.0
#: The battery-low row sets agent VICTIM's battery to this [%] draining at this [%/min]:
#: below battery_hold_pct (30 %) after about 1 s, below battery_land_pct (20 %) after 11 s.
BATTERY_START_PCT = 31.0
BATTERY_DRAIN_PCT_PER_MIN = 60.0
#: The load-tip row: the two cables at one corner of the load (robot 0's cable 1 and
#: robot 1's cable 0 share platform vertex 1) slip this much, so that corner drops and
#: the load hangs tilted (an impulse does not tip it: its six cables catch it, a 6 rad/s
#: roll tilted it 4°) [m].
LOAD_TIP_SLIP_M = 0.5
LOAD_TIP_CABLES = ((0, 1), (1, 0))
#: The slack-cable row: agent VICTIM's cable 0 slips this much [m].
CABLE_SLIP_M = 0.15
#: The arena-ref row's circle: robots would leave the default arena (x up to 4 m) [m].
ARENA_REF_RADIUS_M = 4.0
#: The arena-gust row: the arena's +x wall this far beyond the farthest body of the
#: nominal formation (take-off and scenario), its margin, and the gust: agent GUST_AGENT's
#: drone (robot 0 hangs over the load's +x side) pushed outward along +x (a velocity
#: change) when its nominal place is nearest the wall, after FAULT_AT_S. Pushed another
#: way, a drone runs into its neighbour (2 m/s along +x on robot 1: the separation guard
#: held it at 0.45 m). (A steady wind bends the formation before a robot leaves the box,
#: position control and the clamped setpoints hold it; an updraft of 4 m/s tipped the
#: load past 100°) [m], [m], [m/s].
GUST_WALL_M = 0.1
GUST_MARGIN_M = 0.1
GUST_DV_MPS = 2.0
GUST_AGENT = 0
#: Runs again of a row whose team failed before its fault began.
PRE_FAULT_RETRIES = 1


@dataclass(frozen=True)
class Row:
    """One fault of the matrix."""

    name: str
    fault: str
    expected: str
    #: "netns" or "loopback".
    host: str
    #: Network impairment from the scenario's start (netns rows).
    loss_percent: float = 0.0
    relay: Impairment = field(default_factory=Impairment)
    #: Extra flycrane-onboard options of agent VICTIM.
    victim_args: tuple[str, ...] = ()
    #: What the row judges (see the module docstring).
    judge: str = "acceptance"
    #: Counted in survived / tried.
    counted: bool = True
    #: Team-file safety values of this row (``safety.<key> = value``).
    safety: tuple[tuple[str, float], ...] = ()
    #: The fault itself bends the formation: safe is separation and height, α reported.
    alpha_judged: bool = True
    #: judge "stop": every agent (but the victim when ``victim_falls``) reaches one of
    #: ``stop`` within ``stop_s`` of the fault, then one of ``then`` (if given).
    stop: tuple[str, ...] = ()
    stop_s: float = 0.0
    then: tuple[str, ...] = ()
    #: The victim's motors stop (kill): it is left out of the height and α checks.
    victim_falls: bool = False
    #: judge "stop": the team lowers the load together (every agent's status shows one
    #: descent), judged safe until the load rests; the row is watched until all are down.
    together: bool = False
    #: The row's arena: its +x wall this far beyond the farthest body of the nominal
    #: formation (take-off and scenario), with this margin (None: the team file's) [m].
    arena_wall_m: float | None = None
    arena_margin_m: float | None = None


ROWS: tuple[Row, ...] = (
    Row("baseline", "none (reference run)", "demo acceptance figures", "netns", counted=False),
    Row(
        "loss-5",
        "packet loss 5 % on every peer link",
        "demo acceptance figures",
        "netns",
        loss_percent=5.0,
    ),
    Row(
        "loss-20",
        "packet loss 20 % on every peer link",
        "team safe, degradation reported",
        "netns",
        loss_percent=20.0,
        judge="safe_reported",
    ),
    Row(
        "delay-20",
        "delay 20 ms ± 5 ms on every peer link",
        "demo acceptance figures",
        "netns",
        relay=Impairment(delay_s=0.015, jitter_s=0.010),
    ),
    Row(
        "delay-50",
        "delay 50 ms on every peer link",
        "team safe, degradation reported",
        "netns",
        relay=Impairment(delay_s=0.050),
        judge="safe_reported",
    ),
    Row(
        "reorder",
        "reordering: 0.5-4.5 ms per datagram, each on its own",
        "demo acceptance figures (messages keyed by tick/iteration)",
        "netns",
        relay=Impairment(delay_s=0.0005, jitter_s=0.004, reorder=True),
    ),
    Row(
        "kill",
        f"SIGKILL of agent {VICTIM} mid-trajectory, then restart",
        f"others HOLD within {KILL_HOLD_S} s, alpha in bounds, robots >= {MIN_SEPARATION_M} m "
        "apart; restarted agent in IDLE/HOLD, never TRACKING",
        "loopback",
        judge="kill",
    ),
    Row(
        "mocap-0.3",
        "MoCap dropout 0.3 s",
        "rides through (nobody leaves TRACKING), team safe",
        "loopback",
        judge="mocap_ride",
    ),
    Row(
        "mocap-2",
        "MoCap dropout 2 s",
        "every agent HOLD within mocap_timeout_s + 0.3 s, team safe",
        "loopback",
        judge="mocap_hold",
    ),
    Row(
        "mocap-clock",
        f"the MoCap computer's clock {-MOCAP_CLOCK_S:g} s behind",
        "mocap_clock alert naming the offset; every agent HOLD within mocap_timeout_s + 0.3 s "
        "(not flown open loop), team safe",
        "loopback",
        judge="mocap_clock",
    ),
    Row(
        "mavlink-cut",
        f"agent {VICTIM}'s autopilot link cut for 2 s",
        "autopilot failsafe holds; service has its autopilot back; team safe",
        "netns",
        judge="link_cut",
    ),
    Row(
        "skew-5",
        f"agent {VICTIM}'s clock 5 ms behind",
        "tolerated: demo acceptance figures, no clock_skew alert",
        "loopback",
        victim_args=("--clock-offset-s", "-0.005"),
        judge="skew_ok",
    ),
    Row(
        "skew-50",
        f"agent {VICTIM}'s clock 50 ms behind",
        "clock_skew in status and the team stops (past the tolerance): HOLD, or the "
        "take-off given up if it shows during the lift; team safe",
        "loopback",
        victim_args=("--clock-offset-s", "-0.050"),
        judge="skew_alert",
    ),
    Row(
        "solver-nan",
        f"agent {VICTIM}'s solver returns NaN",
        "shifted plan for plan_reuse_s, then HOLD; nothing non-finite sent; team safe",
        "loopback",
        victim_args=("--inject", "solver-nan"),
        judge="solver_nan",
    ),
    Row(
        "rc-track",
        f"agent {VICTIM}'s pilot takes over with the sticks mid-trajectory (PX4: POSCTL)",
        f"agent {VICTIM} yields (HOLD, its autopilot never back in OFFBOARD), the others "
        f"HOLD within {PILOT_STOP_S:g} s, robots >= {MIN_SEPARATION_M} m apart and above "
        f"{MIN_HEIGHT_M} m (alpha and the load's tilt reported)",
        "loopback",
        judge="pilot",
    ),
    Row(
        "rc-takeoff",
        f"agent {VICTIM}'s pilot takes over with the sticks {RC_TAKEOFF_S:g} s into the take-off",
        f"agent {VICTIM} yields (its autopilot never back in OFFBOARD), the others land; "
        f"nobody hovers with the load, robots >= {MIN_SEPARATION_M} m apart",
        "loopback",
        judge="pilot_takeoff",
    ),
)
ROWS += (
    Row(
        "kill-agent",
        f"flycrane-gs kill --agent {VICTIM} --yes mid-trajectory (flight termination)",
        f"agent {VICTIM}'s motors stop (its autopilot disarms in the air), the others HOLD "
        f"within {PILOT_STOP_S:g} s; robots >= {MIN_SEPARATION_M} m apart, the others above "
        f"{MIN_HEIGHT_M} m",
        "loopback",
        judge="stop",
        stop=("HOLD",),
        stop_s=PILOT_STOP_S,
        victim_falls=True,
    ),
    Row(
        "gs-silent",
        "the ground station's heartbeat stops mid-trajectory",
        "every agent HOLDs within safety.gs_timeout_s (3 s) + 0.5 s; team safe",
        "loopback",
        judge="stop",
        stop=("HOLD",),
        stop_s=3.5,
    ),
    Row(
        "hold-timeout",
        f"operator's hold mid-trajectory, nothing after (safety.hold_timeout_s = "
        f"{HOLD_TIMEOUT_ROW_S:g} s)",
        "every agent HOLDs at once; after hold_timeout_s the team lowers the load together "
        "(one descent), then lands beside it; team safe",
        "loopback",
        judge="stop",
        safety=(("hold_timeout_s", HOLD_TIMEOUT_ROW_S),),
        stop=("HOLD",),
        stop_s=0.5,
        then=("LANDING", "IDLE"),
        together=True,
    ),
    Row(
        "battery-low",
        f"agent {VICTIM}'s battery at {BATTERY_START_PCT:g} % draining "
        f"{BATTERY_DRAIN_PCT_PER_MIN:g} %/min mid-trajectory",
        "every agent HOLDs below battery_hold_pct (30 %); below battery_land_pct (20 %) the "
        "team lowers the load together (one descent), then lands beside it; team safe",
        "loopback",
        judge="stop",
        stop=("HOLD",),
        stop_s=3.0,
        then=("LANDING", "IDLE"),
        together=True,
    ),
    Row(
        "abort-track",
        "flycrane-gs abort mid-trajectory",
        "every agent ABORTs at once, stops, and the team lowers the load together (one "
        "descent), then lands beside it; team safe",
        "loopback",
        judge="stop",
        stop=("ABORT",),
        stop_s=0.5,
        together=True,
    ),
)
ROWS += (
    Row(
        "load-tip",
        f"both cables at one corner of the load slip {LOAD_TIP_SLIP_M:g} m mid-trajectory: "
        "it hangs tilted",
        "every agent HOLDs within 1 s (load_tilt), then ABORTs once the tilt outlasted "
        "load_tilt_abort_s (2 s); robots >= 0.5 m apart and above 0.3 m until the abort "
        "(alpha reported: the slipped cables change it)",
        "loopback",
        judge="stop",
        stop=("HOLD", "ABORT"),
        stop_s=1.0,
        then=("ABORT",),
        alpha_judged=False,
    ),
    Row(
        "slack-cable",
        f"agent {VICTIM}'s cable 0 slips {CABLE_SLIP_M:g} m mid-trajectory",
        "slack_cable alert naming the cable, every agent HOLDs within "
        "slack_cable_s (1 s) + 0.5 s; team safe",
        "loopback",
        judge="stop",
        stop=("HOLD",),
        stop_s=1.5,
    ),
)
ROWS += (
    Row(
        "arena-ref",
        f"run a circle of radius {ARENA_REF_RADIUS_M:g} m (out of the 8 m x 12 m arena), "
        "then the same start sent to the agents directly",
        "flycrane-gs run refuses it before anything moves; every agent nacks the start "
        "naming the arena; the team hovers on",
        "loopback",
        judge="refused",
    ),
    Row(
        "arena-gust",
        f"a gust pushes agent {GUST_AGENT}'s drone out along +x at {GUST_DV_MPS:g} m/s where it "
        f"passes nearest the arena's wall, {GUST_WALL_M:g} m beyond the formation "
        f"(margin {GUST_MARGIN_M:g} m)",
        "the drone out of the arena by more than the margin: every agent HOLDs within 1 s; "
        "team safe",
        "loopback",
        judge="stop",
        stop=("HOLD",),
        stop_s=1.0,
        alpha_judged=False,
        arena_wall_m=GUST_WALL_M,
        arena_margin_m=GUST_MARGIN_M,
    ),
)
ROWS_BY_NAME = {r.name: r for r in ROWS}
MOCAP_DROPOUT_S = {"mocap-0.3": 0.3, "mocap-2": 2.0}
#: Rows whose fault is there from the processes' start.
SKEW_JUDGES = ("skew_ok", "skew_alert")
LINK_CUT_S = 2.0
