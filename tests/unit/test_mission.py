"""The mission state machine of docs/design.md §7 (onboard.control.mission), fault rules §8."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from onboard.config import SafetyConfig, TeamConfig, regular_team
from onboard.control.mission import (
    AIRBORNE_MODES,
    FAULT_HOLD_MODES,
    Command,
    Intent,
    IntentKind,
    LiftDetector,
    Mission,
    Mode,
    Reply,
    hover_spec,
    lifted_load_position,
    takeoff_targets,
)
from onboard.control.supervisor import FaultKind
from onboard.core import quaternion as quat
from onboard.core.model import team_circles
from onboard.core.reference import DESCENT_START_IN_S, TrajectorySpec, descent_spec, make_trajectory

#: The team of the watchdog tests (docs/design.md §8): the default safety.gs_timeout_s.
WATCHED = regular_team(3, name="t")
#: The team of every other test: the ground-station watchdog off.
TEAM = dataclasses.replace(WATCHED, safety=dataclasses.replace(WATCHED.safety, gs_timeout_s=0.0))
T0 = 1000.0  # process start [s, shared clock]
TICK = 1.0 / TEAM.controller.rate_hz
MS = 1e-3
HERE = (0.4, -0.1, 1.9)  # a robot position for HOLD targets
LINE = TrajectorySpec("line", {"start_m": [0.0, 0.0, 1.0], "end_m": [1.0, 2.0, 1.5]})
CIRCLE = TrajectorySpec("circle", {"center_m": [0.0, 0.0, 1.0]})


# --------------------------------------------------------------------------
# Reaching each mode through legal transitions
# --------------------------------------------------------------------------


@dataclasses.dataclass
class Flight:
    """A mission plus the current time (advanced by each step); while ``gs``, a ground
    station's heartbeat arrives with every step (it matters for WATCHED only)."""

    m: Mission
    t: float
    gs: bool = True

    def step(self, dt: float = 0.1) -> float:
        self.t += dt
        if self.gs:
            self.m.gs_heartbeat(self.t)
        return self.t


def _connecting(team: TeamConfig = TEAM) -> Flight:
    return Flight(Mission(team, 0, T0), T0)


def _idle(team: TeamConfig = TEAM) -> Flight:
    f = _connecting(team)
    f.m.autopilot_connected(in_air=False, armed=False, now_s=f.step())
    return f


def _armed(team: TeamConfig = TEAM) -> Flight:
    f = _idle(team)
    assert f.m.arm(f.step()).ok
    f.m.armed(True, f.step())
    return f


def _takeoff(team: TeamConfig = TEAM) -> Flight:
    f = _armed(team)
    assert f.m.takeoff(f.step()).ok
    f.m.in_air(True, f.step())
    f.m.robot_position(HERE, f.step())
    return f


def _hover(team: TeamConfig = TEAM) -> Flight:
    f = _takeoff(team)
    f.m.load_lifted_and_settled(f.step())
    f.m.load_pose([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])  # where LINE starts
    return f


def _tracking(team: TeamConfig = TEAM) -> Flight:
    f = _hover(team)
    assert f.m.start(LINE, f.t + 1.0, f.step()).ok
    return f


def _hold(team: TeamConfig = TEAM) -> Flight:
    f = _hover(team)
    assert f.m.hold(f.step()).ok
    return f


def _landing(team: TeamConfig = TEAM) -> Flight:
    f = _hover(team)
    assert f.m.land(f.step()).ok
    return f


def _abort(team: TeamConfig = TEAM) -> Flight:
    f = _hover(team)
    assert f.m.abort(f.step()).ok
    return f


REACH: dict[Mode, Callable[[], Flight]] = {
    Mode.CONNECTING: _connecting,
    Mode.IDLE: _idle,
    Mode.ARMED: _armed,
    Mode.TAKEOFF: _takeoff,
    Mode.HOVER: _hover,
    Mode.TRACKING: _tracking,
    Mode.HOLD: _hold,
    Mode.LANDING: _landing,
    Mode.ABORT: _abort,
}


@pytest.mark.parametrize("mode", list(Mode))
def test_every_mode_is_reachable(mode: Mode) -> None:
    assert REACH[mode]().m.mode is mode


def _send(f: Flight, command: Command) -> Reply:
    now = f.step()
    if command is Command.START:
        return f.m.start(LINE, now, now)
    return f.m.command(command, now)


def _snapshot(m: Mission) -> tuple[Any, ...]:
    s = m.status()
    return (m.mode, m.since_s, m.reason, m.intent, m.transitions, s.armed, s.in_air, s.last_fault)


# --------------------------------------------------------------------------
# Commands: the full (mode, command) table
# --------------------------------------------------------------------------

#: (mode, command) → mode after an accepted command; every other pair is refused.
LEGAL: dict[tuple[Mode, Command], Mode] = {
    (Mode.IDLE, Command.ARM): Mode.ARMED,
    (Mode.ARMED, Command.ARM): Mode.ARMED,  # repeat: ack, no change
    (Mode.ARMED, Command.TAKEOFF): Mode.TAKEOFF,
    (Mode.TAKEOFF, Command.TAKEOFF): Mode.TAKEOFF,
    (Mode.TAKEOFF, Command.HOLD): Mode.HOLD,
    (Mode.TAKEOFF, Command.LAND): Mode.LANDING,
    (Mode.HOVER, Command.START): Mode.TRACKING,
    (Mode.HOVER, Command.HOLD): Mode.HOLD,
    (Mode.HOVER, Command.LAND): Mode.LANDING,
    (Mode.TRACKING, Command.HOLD): Mode.HOLD,
    (Mode.TRACKING, Command.LAND): Mode.LANDING,
    (Mode.HOLD, Command.HOLD): Mode.HOLD,
    (Mode.HOLD, Command.LAND): Mode.LANDING,
    (Mode.LANDING, Command.HOLD): Mode.HOLD,
    (Mode.LANDING, Command.LAND): Mode.LANDING,
    **{(mode, Command.ABORT): Mode.ABORT for mode in Mode},
    **{(mode, Command.KILL): Mode.ABORT for mode in Mode},
}
PAIRS = [(mode, cmd) for mode in Mode for cmd in Command]


@pytest.mark.parametrize(("mode", "command"), PAIRS, ids=[f"{m.name}-{c.value}" for m, c in PAIRS])
def test_command_table(mode: Mode, command: Command) -> None:
    f = REACH[mode]()
    before = _snapshot(f.m)
    refused_before = f.m.status().commands_refused
    reply = _send(f, command)
    if (mode, command) in LEGAL:
        assert reply.ok, reply.reason
        assert f.m.mode is LEGAL[mode, command]
        if LEGAL[mode, command] is mode and command not in (Command.ABORT, Command.KILL):
            assert _snapshot(f.m) == before  # idempotent repeat
            assert "already" in reply.reason
    else:
        assert not reply.ok
        assert reply.reason
        assert _snapshot(f.m) == before
        assert f.m.status().commands_refused == refused_before + 1


def test_refusal_reasons_name_the_mode() -> None:
    f = _idle()
    reply = f.m.takeoff(f.step())
    assert reply == Reply(False, "takeoff is only accepted in ARMED; mode is IDLE")
    now = f.step()
    assert f.m.start(LINE, now, now).reason == "start is only accepted in HOVER; mode is IDLE"
    assert "airborne" in f.m.land(f.step()).reason
    assert "airborne" in f.m.hold(f.step()).reason


def test_command_dispatch_by_name() -> None:
    f = _idle()
    assert f.m.command("arm", f.step()).ok and f.m.mode is Mode.ARMED
    reply = f.m.command("fly", f.step())
    assert not reply.ok and "unknown command 'fly'" in reply.reason
    f = _hover()
    assert not f.m.command("start", f.step()).ok  # no spec
    assert f.m.mode is Mode.HOVER
    now = f.step()
    assert f.m.command("start", now, spec=LINE, start_time_s=now).ok
    assert f.m.command("abort", f.step(), kill=True).ok
    assert f.m.intent.kind is IntentKind.KILL


# --------------------------------------------------------------------------
# The nominal mission, intent by intent
# --------------------------------------------------------------------------


def test_nominal_mission() -> None:
    m = Mission(TEAM, 1, T0)
    assert m.mode is Mode.CONNECTING and m.intent == Intent(IntentKind.NONE)
    m.autopilot_connected(in_air=False, armed=False, now_s=T0 + 1)
    assert m.mode is Mode.IDLE and m.intent == Intent(IntentKind.NONE)

    assert m.arm(T0 + 2) == Reply(True, "arming")
    assert m.mode is Mode.ARMED and m.intent == Intent(IntentKind.ARM)
    assert not m.takeoff(T0 + 2.1).ok  # not armed yet
    m.armed(True, T0 + 2.5)
    assert m.intent == Intent(IntentKind.NONE)

    assert m.takeoff(T0 + 3).ok
    target = takeoff_targets(TEAM)[1]
    assert m.intent == Intent(IntentKind.TAKEOFF_TO, target_m=target)
    m.in_air(True, T0 + 3.5)
    m.load_lifted_and_settled(T0 + 8)
    assert m.mode is Mode.HOVER
    hover = hover_spec(lifted_load_position(TEAM))
    assert m.intent == Intent(IntentKind.RUN_DNMPC, reference=hover, start_time_s=T0 + 8)

    start = T0 + 12
    assert not m.start(LINE, start, T0 + 10).ok  # where is the load? it must be measured
    m.load_pose([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])
    assert m.start(LINE, start, T0 + 10).ok
    assert m.mode is Mode.TRACKING
    full = make_trajectory(LINE).spec
    assert m.intent == Intent(IntentKind.RUN_DNMPC, reference=full, start_time_s=start)
    duration = make_trajectory(LINE).duration_s
    assert m.update(start + duration - MS).kind is IntentKind.RUN_DNMPC
    assert m.mode is Mode.TRACKING
    intent = m.update(start + duration)
    assert m.mode is Mode.HOVER
    assert intent == Intent(
        IntentKind.RUN_DNMPC, reference=hover_spec([1.0, 2.0, 1.5]), start_time_s=start + duration
    )

    assert m.land(start + duration + 1).ok
    assert m.intent == Intent(IntentKind.LAND)
    m.landed(start + duration + 5)
    assert m.mode is Mode.IDLE and m.intent == Intent(IntentKind.DISARM)
    m.armed(False, start + duration + 6)
    assert m.intent == Intent(IntentKind.NONE)
    assert [(tr.source, tr.target) for tr in m.transitions] == [
        (Mode.CONNECTING, Mode.IDLE),
        (Mode.IDLE, Mode.ARMED),
        (Mode.ARMED, Mode.TAKEOFF),
        (Mode.TAKEOFF, Mode.HOVER),
        (Mode.HOVER, Mode.TRACKING),
        (Mode.TRACKING, Mode.HOVER),
        (Mode.HOVER, Mode.LANDING),
        (Mode.LANDING, Mode.IDLE),
    ]


def test_takeoff_targets_are_the_nominal_configuration_over_the_lifted_load() -> None:
    team = dataclasses.replace(
        TEAM,
        load=dataclasses.replace(TEAM.load, initial_position_m=(1.0, -2.0, 0.1)),
        safety=SafetyConfig(takeoff_height_m=0.8),
    )
    p_load = np.array(lifted_load_position(team))
    assert p_load == pytest.approx([1.0, -2.0, 0.9])
    targets = takeoff_targets(team)
    circles = team_circles(team)
    alpha = team.controller.alpha_nominal_rad
    for i, (robot, target) in enumerate(zip(team.robots, targets, strict=True)):
        # Both cables taut (identity attitude), at the nominal cable angle α^d.
        for b, length in zip(robot.attach_points_m, robot.cable_lengths_m, strict=True):
            assert np.linalg.norm(np.array(target) - p_load - b) == pytest.approx(length)
        assert circles[i].angle(np.array(target) - p_load) == pytest.approx(alpha)
        assert Mission(team, i, T0).takeoff_target_m == target
    assert all(t[2] > p_load[2] for t in targets)


def test_tracking_ends_in_hover_at_the_final_pose() -> None:
    spec = TrajectorySpec("yaw_rotation", {"position_m": [0.5, 0.0, 1.2], "yaw_rad": 0.3})
    f = _hover()
    f.m.load_pose([0.5, 0.0, 1.2], quat.from_euler(0.0, 0.0, 0.3))
    start = f.t + 0.5
    assert f.m.start(spec, start, f.step()).ok
    end = start + make_trajectory(spec).duration_s
    f.m.update(end - MS)
    assert f.m.mode is Mode.TRACKING
    intent = f.m.update(end + MS)
    assert f.m.mode is Mode.HOVER and f.m.reason == "trajectory finished"
    assert intent.reference is not None and intent.reference.kind == "hover"
    assert intent.reference.params["position_m"] == pytest.approx([0.5, 0.0, 1.2])
    assert intent.reference.params["yaw_rad"] == pytest.approx(0.3)


def test_endless_trajectory_keeps_tracking() -> None:
    f = _hover()
    now = f.step()
    endless = TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]})  # duration_s = inf
    assert f.m.start(endless, now, now).ok
    f.m.update(now + 1e5)
    assert f.m.mode is Mode.TRACKING


def test_hover_after_tracking_accepts_a_new_start() -> None:
    f = _tracking()
    f.m.update(f.t + 60.0)
    assert f.m.mode is Mode.HOVER
    f.m.load_pose(make_trajectory(CIRCLE).sample(0.0).p, [1.0, 0.0, 0.0, 0.0])
    assert f.m.start(CIRCLE, f.t + 60.0, f.t + 60.0).ok


# --------------------------------------------------------------------------
# start: the timing and spec checks
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("lead_s", "ok"),
    [
        (-TICK - MS, False),
        (-TICK + MS, True),
        (0.0, True),
        (SafetyConfig().max_start_delay_s, True),
        (SafetyConfig().max_start_delay_s + MS, False),
    ],
)
def test_start_time_window(lead_s: float, ok: bool) -> None:
    f = _hover()
    before = _snapshot(f.m)
    now = f.step()
    reply = f.m.start(LINE, now + lead_s, now)
    assert reply.ok is ok, reply.reason
    if ok:
        assert f.m.mode is Mode.TRACKING and f.m.intent.start_time_s == now + lead_s
    else:
        assert _snapshot(f.m) == before
        assert ("in the past" if lead_s < 0 else "max_start_delay_s") in reply.reason


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        (TrajectorySpec("warp", {}), "kind: unknown trajectory kind"),
        (TrajectorySpec("hover", {}), "hover.position_m: missing"),
        (TrajectorySpec("line", {"duration_s": -1.0}), "line.duration_s: must be > 0"),
        (TrajectorySpec("line", {"speed": 1.0}), "line.speed: unknown parameter"),
    ],
)
def test_start_with_a_bad_spec_is_refused(spec: TrajectorySpec, fragment: str) -> None:
    f = _hover()
    before = _snapshot(f.m)
    now = f.step()
    reply = f.m.start(spec, now, now)
    assert not reply.ok and reply.reason.startswith("bad trajectory: ") and fragment in reply.reason
    assert _snapshot(f.m) == before


@pytest.mark.parametrize("when", [math.nan, math.inf, -math.inf])
def test_start_time_must_be_finite(when: float) -> None:
    f = _hover()
    reply = f.m.start(LINE, when, f.step())
    assert not reply.ok and f.m.mode is Mode.HOVER


# --------------------------------------------------------------------------
# Faults (docs/design.md §8)
# --------------------------------------------------------------------------


#: Faults answered by HOLD (by landing, in TAKEOFF); the others act harder (below).
HOLD_FAULTS = [k for k in FaultKind if k not in (FaultKind.LOAD_TIPPED, FaultKind.BATTERY_CRITICAL)]


@pytest.mark.parametrize("kind", HOLD_FAULTS)
@pytest.mark.parametrize("mode", [m for m in Mode if m in FAULT_HOLD_MODES])
def test_fault_sends_airborne_modes_to_hold(mode: Mode, kind: FaultKind) -> None:
    f = REACH[mode]()
    f.m.robot_position((1.0, 2.0, 3.0), f.step())
    f.m.fault(kind, "detail", f.step())
    assert f.m.mode is Mode.HOLD
    assert f.m.reason == f"fault {kind.value}: detail"
    assert f.m.intent == Intent(IntentKind.POSITION_HOLD, target_m=(1.0, 2.0, 3.0))
    assert f.m.status().last_fault == (kind, "detail", f.t)


@pytest.mark.parametrize("mode", [Mode.HOLD, Mode.LANDING, Mode.ABORT])
def test_fault_does_not_interrupt_hold_landing_or_abort(mode: Mode) -> None:
    f = REACH[mode]()
    before = _snapshot(f.m)
    f.m.fault(FaultKind.MOCAP_STALE, "no load pose", f.step())
    assert _snapshot(f.m)[:5] == before[:5]
    assert f.m.status().faults_received == 1


@pytest.mark.parametrize("kind", HOLD_FAULTS)
def test_fault_in_takeoff_gives_the_takeoff_up(kind: FaultKind) -> None:
    f = REACH[Mode.TAKEOFF]()
    f.m.fault(kind, "detail", f.step())
    assert f.m.mode is Mode.LANDING and f.m.intent == Intent(IntentKind.LAND)
    assert f.m.reason == f"take-off given up: fault {kind.value}: detail"


@pytest.mark.parametrize("kind", list(FaultKind))
def test_fault_when_armed_disarms(kind: FaultKind) -> None:
    f = REACH[Mode.ARMED]()
    f.m.fault(kind, "detail", f.step())
    assert f.m.mode is Mode.IDLE and f.m.intent == Intent(IntentKind.DISARM)
    assert f.m.status().last_fault == (kind, "detail", f.t)


@pytest.mark.parametrize("mode", [Mode.CONNECTING, Mode.IDLE])
@pytest.mark.parametrize("kind", list(FaultKind))
def test_fault_on_the_ground_is_recorded_only(mode: Mode, kind: FaultKind) -> None:
    f = REACH[mode]()
    before = _snapshot(f.m)
    f.m.fault(kind, "x", f.step())
    assert _snapshot(f.m)[:5] == before[:5]
    assert f.m.status().last_fault == (kind, "x", f.t)


def test_every_airborne_mode_can_reach_hold() -> None:
    for mode in AIRBORNE_MODES:
        f = REACH[mode]()
        assert f.m.hold(f.step()).ok and f.m.mode is Mode.HOLD, mode


# --------------------------------------------------------------------------
# HOLD target
# --------------------------------------------------------------------------


def test_hold_target_is_the_position_at_entry() -> None:
    f = _hover()
    f.m.robot_position((0.1, 0.2, 2.0), f.step())
    assert f.m.hold(f.step()).ok
    f.m.robot_position((0.3, 0.2, 2.1), f.step())  # drifting does not move the target
    assert f.m.intent == Intent(IntentKind.POSITION_HOLD, target_m=(0.1, 0.2, 2.0))
    f.m.robot_position((math.nan, 0.0, 0.0), f.step())  # ignored
    assert f.m.intent.target_m == (0.1, 0.2, 2.0)


def test_hold_target_unknown_until_the_first_position() -> None:
    m = Mission(TEAM, 2, T0)
    m.autopilot_connected(in_air=True, armed=True, now_s=T0 + 1)
    assert m.mode is Mode.HOLD and m.intent == Intent(IntentKind.POSITION_HOLD, target_m=None)
    m.robot_position(np.array([1.0, 1.0, 2.0]), T0 + 1.1)
    m.robot_position((5.0, 5.0, 5.0), T0 + 1.2)
    assert m.intent == Intent(IntentKind.POSITION_HOLD, target_m=(1.0, 1.0, 2.0))


# --------------------------------------------------------------------------
# ABORT
# --------------------------------------------------------------------------


def _air_flags(mode: Mode) -> bool | None:
    """Whether the vehicle is in the air in REACH[mode] (None: unknown)."""
    if mode is Mode.CONNECTING:
        return None
    return mode in AIRBORNE_MODES or mode is Mode.ABORT


@pytest.mark.parametrize("mode", list(Mode))
def test_abort_from_every_mode(mode: Mode) -> None:
    f = REACH[mode]()
    assert f.m.abort(f.step()).ok
    assert f.m.mode is Mode.ABORT
    in_air = _air_flags(mode)
    expected = IntentKind.DISARM if in_air is False else IntentKind.LAND
    assert f.m.intent == Intent(expected)
    for refused in (Command.TAKEOFF, Command.HOLD, Command.LAND, Command.START):
        assert not _send(f, refused).ok
        assert f.m.mode is Mode.ABORT
    # arm leaves ABORT only on the ground and disarmed (here: only from IDLE).
    assert _send(f, Command.ARM).ok is (mode is Mode.IDLE)
    assert f.m.mode is (Mode.ARMED if mode is Mode.IDLE else Mode.ABORT)


def test_abort_lands_then_disarms_and_latches_until_arm() -> None:
    f = _tracking()
    assert f.m.abort(f.step()).ok
    assert f.m.intent == Intent(IntentKind.LAND)
    f.m.update(f.t + 100.0)  # the trajectory end does not leave ABORT
    f.m.landed(f.step())
    assert f.m.mode is Mode.ABORT and f.m.intent == Intent(IntentKind.DISARM)
    assert not f.m.arm(f.step()).ok  # still armed
    f.m.armed(False, f.step())
    f.m.update(f.step())
    assert f.m.mode is Mode.ABORT
    assert f.m.abort(f.step()) == Reply(True, "already in ABORT")
    assert f.m.arm(f.step()).ok
    assert f.m.mode is Mode.ARMED and f.m.intent == Intent(IntentKind.ARM)


def test_abort_survives_a_link_loss() -> None:
    f = _abort()
    f.m.autopilot_lost(f.step())
    assert f.m.mode is Mode.ABORT and f.m.intent == Intent(IntentKind.LAND)
    f.m.autopilot_connected(in_air=True, armed=True, now_s=f.step())
    assert f.m.mode is Mode.ABORT and f.m.intent == Intent(IntentKind.LAND)


def test_kill() -> None:
    f = _hover()
    assert f.m.abort(f.step()).ok
    assert f.m.abort(f.step(), kill=True) == Reply(True, "kill requested")
    assert f.m.intent == Intent(IntentKind.KILL)
    f.m.armed(False, f.step())
    f.m.landed(f.step())
    assert f.m.arm(f.step()).ok
    assert f.m.abort(f.step()) == Reply(True, "aborting")
    assert f.m.intent == Intent(IntentKind.DISARM)  # a fresh abort does not kill


@pytest.mark.parametrize("mode", [Mode.IDLE, Mode.TAKEOFF, Mode.TRACKING, Mode.HOLD, Mode.ABORT])
def test_kill_command_terminates_from_any_mode(mode: Mode) -> None:
    f = REACH[mode]()
    reply = f.m.command("kill", f.step())
    assert reply.ok and reply.reason in ("killing", "kill requested")
    assert f.m.mode is Mode.ABORT and f.m.intent == Intent(IntentKind.KILL)
    assert f.m.command("kill", f.step()) == Reply(True, "already in ABORT")


# --------------------------------------------------------------------------
# Restart and link loss: rejoin in IDLE or HOLD, never TRACKING
# --------------------------------------------------------------------------


@pytest.mark.parametrize("in_air", [False, True])
@pytest.mark.parametrize("armed", [False, True])
def test_process_restart_rejoins_in_idle_or_hold(in_air: bool, armed: bool) -> None:
    m = Mission(TEAM, 0, T0)
    assert m.mode is Mode.CONNECTING
    m.autopilot_connected(in_air=in_air, armed=armed, now_s=T0 + 0.5)
    assert m.mode is (Mode.HOLD if in_air else Mode.IDLE)
    if not in_air:
        assert m.intent == Intent(IntentKind.DISARM if armed else IntentKind.NONE)
    for t in (T0 + 1, T0 + 50):
        m.update(t)
        assert m.mode is (Mode.HOLD if in_air else Mode.IDLE)
    m.update(T0 + 0.6 + TEAM.safety.hold_timeout_s)  # nobody decided: the HOLD lands
    assert m.mode is (Mode.LANDING if in_air else Mode.IDLE)


@pytest.mark.parametrize("mode", [m for m in Mode if m is not Mode.CONNECTING])
@pytest.mark.parametrize("in_air", [False, True])
def test_link_loss_rejoins_never_tracking(mode: Mode, in_air: bool) -> None:
    f = REACH[mode]()
    f.m.autopilot_lost(f.step())
    assert f.m.mode is (Mode.ABORT if mode is Mode.ABORT else Mode.CONNECTING)
    if mode is not Mode.ABORT:
        assert f.m.intent == Intent(IntentKind.NONE)
    f.m.autopilot_connected(in_air=in_air, armed=in_air, now_s=f.step())
    f.m.update(f.step())
    if mode is Mode.ABORT:
        expected = Mode.ABORT
    elif not in_air:
        expected = Mode.IDLE
    elif mode is Mode.LANDING:
        expected = Mode.LANDING  # a landing carries on
    else:
        expected = Mode.HOLD
    assert f.m.mode is expected
    assert f.m.mode not in (Mode.TRACKING, Mode.HOVER, Mode.TAKEOFF)


def test_commands_need_the_autopilot() -> None:
    f = _connecting()
    for cmd in (Command.ARM, Command.TAKEOFF, Command.HOLD, Command.LAND):
        reply = _send(f, cmd)
        assert not reply.ok and "CONNECTING" in reply.reason


# --------------------------------------------------------------------------
# Autopilot-driven transitions
# --------------------------------------------------------------------------


def test_arm_timeout_returns_to_idle() -> None:
    m = Mission(TEAM, 0, T0, arm_timeout_s=2.0)
    m.autopilot_connected(in_air=False, armed=False, now_s=T0)
    assert m.arm(T0 + 1).ok
    m.update(T0 + 3 - MS)
    assert m.mode is Mode.ARMED
    m.update(T0 + 3 + MS)
    assert m.mode is Mode.IDLE and "did not arm within 2 s" in m.reason
    with pytest.raises(ValueError, match="arm_timeout_s"):
        Mission(TEAM, 0, T0, arm_timeout_s=0.0)
    with pytest.raises(IndexError):
        Mission(TEAM, 3, T0)


def test_disarm_in_armed_returns_to_idle() -> None:
    f = _armed()
    f.m.armed(False, f.step())
    assert f.m.mode is Mode.IDLE and f.m.reason == "autopilot disarmed"


def test_arm_with_the_autopilot_already_armed() -> None:
    m = Mission(TEAM, 0, T0)
    m.autopilot_connected(in_air=False, armed=True, now_s=T0)
    assert m.intent == Intent(IntentKind.DISARM)
    assert m.arm(T0 + 1).ok and m.intent == Intent(IntentKind.NONE)
    assert m.takeoff(T0 + 2).ok


@pytest.mark.parametrize("mode", [Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.HOLD])
def test_on_the_ground_and_disarmed_goes_idle(mode: Mode) -> None:
    f = REACH[mode]()
    f.m.landed(f.step())
    assert f.m.mode is mode  # still armed: a touch-down alone changes nothing
    f.m.armed(False, f.step())
    assert f.m.mode is Mode.IDLE


def test_takeoff_is_complete_only_in_takeoff() -> None:
    f = _hold()
    f.m.load_lifted_and_settled(f.step())
    assert f.m.mode is Mode.HOLD


def test_a_lifted_load_follows_a_peer_that_judged_it_settled_into_hover() -> None:
    f = _takeoff()
    f.m.peer_mode(1, "TAKEOFF", f.step())
    f.m.load_lifted(f.step())  # nobody has judged it settled yet
    assert f.m.mode is Mode.TAKEOFF
    f.m.peer_mode(2, "HOVER", f.step())
    f.m.load_lifted(f.step())
    assert f.m.mode is Mode.HOVER
    assert "agent 2 judged it settled" in f.m.status().reason
    # a peer in HOLD or LANDING is no reason to hover
    for mode in ("HOLD", "LANDING", "ARMED"):
        g = _takeoff()
        g.m.peer_mode(2, mode, g.step())
        g.m.load_lifted(g.step())
        assert g.m.mode is Mode.TAKEOFF, mode
    # and outside TAKEOFF it does nothing
    h = _hold()
    h.m.peer_mode(2, "HOVER", h.step())
    h.m.load_lifted(h.step())
    assert h.m.mode is Mode.HOLD


def test_link_loss_forgets_the_position() -> None:
    f = _hover()
    f.m.autopilot_lost(f.step())
    f.m.autopilot_connected(in_air=True, armed=True, now_s=f.step())
    assert f.m.intent == Intent(IntentKind.POSITION_HOLD, target_m=None)


def test_status_is_json_ready() -> None:
    f = _tracking()
    f.m.fault(FaultKind.PEER_LOST, "agent 2 silent", f.step())
    d = json.loads(json.dumps(f.m.status().to_dict()))
    assert d["mode"] == "HOLD"
    assert d["intent"]["kind"] == "POSITION_HOLD" and d["intent"]["target_m"] == list(HERE)
    assert d["last_fault"]["kind"] == "peer_lost"
    assert d["armed"] is True and d["in_air"] is True and d["connected"] is True
    f = _tracking()
    d = f.m.status().to_dict()
    assert d["intent"]["reference"]["kind"] == "line"


# --------------------------------------------------------------------------
# LiftDetector
# --------------------------------------------------------------------------


def test_lift_detector_needs_height_and_calm_for_load_settled_s() -> None:
    safety = SafetyConfig()
    det = LiftDetector(safety, rest_height_m=0.1)
    lifted = [0.0, 0.0, 0.1 + 0.5 * safety.takeoff_height_m]
    slow = [safety.load_settled_speed_mps, 0.0, 0.0]
    assert not det.sample([0.0, 0.0, lifted[2] - MS], [0, 0, 0], T0)  # not high enough
    assert not det.lifted
    assert not det.sample(lifted, slow, T0 + 1)
    assert det.lifted  # lifted, not yet settled
    assert not det.sample(lifted, slow, T0 + 1 + safety.load_settled_s - MS)
    assert det.sample(lifted, slow, T0 + 1 + safety.load_settled_s)
    # Any fast sample restarts the calm period.
    assert not det.sample(lifted, [0.0, 0.0, safety.load_settled_speed_mps + MS], T0 + 3)
    assert not det.sample(lifted, [0, 0, 0], T0 + 3.1)
    assert not det.sample(lifted, [0, 0, 0], T0 + 3.1 + safety.load_settled_s - MS)
    assert det.sample(lifted, [0, 0, 0], T0 + 3.1 + safety.load_settled_s)
    assert not det.sample(lifted, [math.nan, 0, 0], T0 + 5)
    det.reset()
    assert not det.lifted
    assert not det.sample(lifted, [0, 0, 0], T0 + 6)


def test_a_refused_command_triggers_no_pending_transition() -> None:
    f = _tracking()
    late = f.t + 60.0  # the line has ended, but no update() has run yet
    before = _snapshot(f.m)
    assert not f.m.start(LINE, late, late).ok
    assert _snapshot(f.m) == before
    f.m.update(late)
    assert f.m.mode is Mode.HOVER
    assert f.m.start(LINE, late, late).ok


# --------------------------------------------------------------------------
# The pilot and the autopilot outrank the service (docs/design.md §8)
# --------------------------------------------------------------------------

PILOT = "autopilot: INFO Pilot took over using sticks"


@pytest.mark.parametrize("mode", [Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.HOLD])
def test_a_flight_mode_someone_else_chose_makes_the_service_yield(mode: Mode) -> None:
    f = REACH[mode]()
    f.m.flight_mode("HOLD", "", f.step())  # before OFFBOARD was seen: an old heartbeat
    assert f.m.mode is mode and f.m.yielded is None
    f.m.flight_mode("OFFBOARD", "", f.step())
    f.m.flight_mode("POSCTL", PILOT, f.step())
    assert f.m.mode is Mode.HOLD and f.m.yielded == "POSCTL"
    assert "POSCTL" in f.m.reason and "Pilot took over using sticks" in f.m.reason
    assert f.m.intent == Intent(IntentKind.NONE)  # no setpoints, no offboard request
    f.m.fault(FaultKind.PEER_LOST, "agent 2 silent", f.step())
    f.m.flight_mode("OFFBOARD", "", f.step())  # even if someone picks OFFBOARD again
    assert f.m.hold(f.step()).ok and f.m.intent == Intent(IntentKind.NONE)
    assert f.m.land(f.step()).ok  # an operator's land acts again
    assert f.m.mode is Mode.LANDING and f.m.intent == Intent(IntentKind.LAND)
    assert f.m.yielded is None


def test_a_failsafe_mode_counts_as_someone_elses() -> None:
    f = _hover()
    f.m.flight_mode("OFFBOARD", "", f.step())
    f.m.flight_mode("LAND", "", f.step())  # e.g. PX4's offboard-loss failsafe
    assert f.m.mode is Mode.HOLD and f.m.intent == Intent(IntentKind.NONE)
    assert "LAND (no message from the autopilot)" in f.m.reason


def test_a_pilot_who_lands_the_vehicle_ends_the_flight_in_idle() -> None:
    f = _tracking()
    f.m.flight_mode("OFFBOARD", "", f.step())
    f.m.flight_mode("POSCTL", PILOT, f.step())
    f.m.landed(f.step())
    f.m.armed(False, f.step())
    assert f.m.mode is Mode.IDLE and f.m.yielded is None
    assert f.m.arm(f.step()).ok


@pytest.mark.parametrize("mode", [Mode.IDLE, Mode.ARMED, Mode.LANDING, Mode.ABORT])
def test_flight_modes_outside_offboard_flight_change_nothing(mode: Mode) -> None:
    f = REACH[mode]()
    before = _snapshot(f.m)
    f.m.flight_mode("OFFBOARD", "", f.step())
    f.m.flight_mode("POSCTL", PILOT, f.step())
    assert _snapshot(f.m) == before and f.m.yielded is None


def test_a_takeoff_that_does_not_finish_lands() -> None:
    f = _takeoff()
    limit = TEAM.safety.takeoff_timeout_s
    since = f.m.since_s
    f.m.update(since + limit - MS)
    assert f.m.mode is Mode.TAKEOFF
    assert f.m.update(since + limit + MS) == Intent(IntentKind.LAND)
    assert f.m.mode is Mode.LANDING and "takeoff_timeout_s" in f.m.reason


# --------------------------------------------------------------------------
# Watchdogs: the ground station's heartbeat, the HOLD timeout (docs/design.md §8)
# --------------------------------------------------------------------------

GS_TIMEOUT_S = WATCHED.safety.gs_timeout_s


def test_arm_is_refused_until_a_ground_station_is_heard() -> None:
    f = _connecting(WATCHED)
    f.gs = False
    f.m.autopilot_connected(in_air=False, armed=False, now_s=f.step())
    reply = f.m.arm(f.step())
    assert not reply.ok and "no ground-station heartbeat ever" in reply.reason
    assert "safety.gs_timeout_s = 3 s" in reply.reason and f.m.mode is Mode.IDLE
    f.m.gs_heartbeat(f.step())
    assert f.m.gs_ok(f.t) and f.m.gs_silence_s(f.t) == 0.0
    f.m.update(f.step(GS_TIMEOUT_S + 0.1))  # heard, but too long ago
    reply = f.m.arm(f.t)
    assert not reply.ok and "for 3.1 s" in reply.reason
    f.m.gs_heartbeat(f.step())
    assert f.m.arm(f.step()).ok and f.m.mode is Mode.ARMED


def test_tracking_holds_when_the_ground_station_goes_silent_and_start_is_refused() -> None:
    f = _tracking(WATCHED)
    f.gs = False
    f.m.update(f.step(GS_TIMEOUT_S - 0.2))
    assert f.m.mode is Mode.TRACKING
    f.m.update(f.step(0.3))
    assert f.m.mode is Mode.HOLD and "no ground-station heartbeat for 3.1 s" in f.m.reason
    assert f.m.intent.kind is IntentKind.POSITION_HOLD
    g = _hover(WATCHED)
    g.gs = False
    g.m.update(g.step(GS_TIMEOUT_S + 1.0))
    assert g.m.mode is Mode.HOVER  # hovering on: only TRACKING needs someone watching
    reply = g.m.start(LINE, g.t + 0.5, g.step())
    assert not reply.ok and "no ground-station heartbeat" in reply.reason


def test_the_watchdog_off_needs_no_ground_station() -> None:
    m = Mission(TEAM, 0, T0)
    m.autopilot_connected(in_air=False, armed=False, now_s=T0 + 1.0)
    assert m.gs_ok(T0 + 1.0) and m.gs_silence_s(T0 + 1.0) is None
    assert m.arm(T0 + 1.1).ok


def test_a_hold_that_lasts_hold_timeout_lands_the_team_together() -> None:
    """The agent decides the descent itself: straight down from the measured load, from
    DESCENT_START_IN_S on, holding its stopping point until then."""
    limit = TEAM.safety.hold_timeout_s
    f = _hold()
    entered = f.m.since_s
    f.m.update(entered + limit - 0.1)
    assert f.m.mode is Mode.HOLD
    now = entered + limit + 0.1
    f.m.update(now)
    assert f.m.mode is Mode.LANDING and f"safety.hold_timeout_s = {limit:g} s" in f.m.reason
    assert "lowering the load together" in f.m.reason
    expected = make_trajectory(descent_spec([0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], REST_Z)).spec
    assert f.m.descent == (expected, now + DESCENT_START_IN_S)
    assert f.m.intent == Intent(IntentKind.POSITION_HOLD, target_m=HERE) and not f.m.lowering
    f.m.update(now + DESCENT_START_IN_S)
    assert f.m.lowering and f.m.intent.kind is IntentKind.RUN_DNMPC


def test_a_hold_timeout_without_a_load_pose_is_the_autopilots_land() -> None:
    f = _takeoff()
    f.m.load_lifted_and_settled(f.step())  # hovering, but no load pose ever measured
    assert f.m.hold(f.step()).ok
    f.m.update(f.m.since_s + TEAM.safety.hold_timeout_s + 0.1)
    assert f.m.mode is Mode.LANDING and f.m.intent == Intent(IntentKind.LAND)


def test_a_hold_yielded_to_the_pilot_never_times_out() -> None:
    f = _hover()
    f.m.flight_mode("OFFBOARD", "", f.step())
    f.m.flight_mode("POSCTL", "", f.step())
    assert f.m.mode is Mode.HOLD and f.m.yielded == "POSCTL"
    f.m.update(f.step(10 * TEAM.safety.hold_timeout_s))
    assert f.m.mode is Mode.HOLD and f.m.intent == Intent(IntentKind.NONE)


@pytest.mark.parametrize("mode", [Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING, Mode.HOLD])
def test_a_tipped_load_aborts_and_a_critical_battery_lands(mode: Mode) -> None:
    f = REACH[mode]()
    f.m.fault(FaultKind.LOAD_TIPPED, "load tilted 40 deg", f.step())
    assert f.m.mode is Mode.ABORT and f.m.intent == Intent(IntentKind.LAND)
    assert f.m.reason == "fault load_tipped: load tilted 40 deg"
    g = REACH[mode]()
    g.m.fault(FaultKind.BATTERY_CRITICAL, "battery 18 %", g.step())
    assert g.m.mode is Mode.LANDING and "battery 18 %" in g.m.reason
    if mode is Mode.TAKEOFF:  # the take-off is given up: nothing to lower yet
        assert g.m.intent == Intent(IntentKind.LAND)
    else:  # the team lowers the load together
        assert g.m.descent is not None and "lowering the load together" in g.m.reason


def test_a_yielded_vehicle_is_not_landed_or_aborted_by_a_fault() -> None:
    f = _hover()
    f.m.flight_mode("OFFBOARD", "", f.step())
    f.m.flight_mode("POSCTL", "", f.step())
    for kind in (FaultKind.LOAD_TIPPED, FaultKind.BATTERY_CRITICAL):
        f.m.fault(kind, "detail", f.step())
        assert f.m.mode is Mode.HOLD and f.m.intent == Intent(IntentKind.NONE)
    f.m.peer_mode(2, "LANDING", f.step())
    assert f.m.mode is Mode.HOLD  # the pilot's vehicle: not ours to land


def test_a_hold_lands_with_a_peer_that_lands_on_its_own() -> None:
    f = _hold()
    f.m.peer_mode(2, "HOLD", f.step())
    f.m.peer_mode(2, "ABORT", f.step())
    assert f.m.mode is Mode.HOLD  # an abort of one is not the team landing
    f.m.peer_mode(2, "LANDING", f.step())
    assert f.m.mode is Mode.LANDING and f.m.reason == "agent 2 is landing: the team lands together"
    g = _tracking()
    g.m.peer_mode(1, "LANDING", g.step())
    assert g.m.mode is Mode.TRACKING  # flying: the supervisor's PEER_STOPPED decides


# --------------------------------------------------------------------------
# The coordinated landing (docs/design.md §7)
# --------------------------------------------------------------------------

REST_Z = TEAM.load.initial_position_m[2]


def _descent(start: list[float], duration_s: float = 4.0) -> TrajectorySpec:
    end = [start[0], start[1], REST_Z]
    return TrajectorySpec("line", {"start_m": start, "end_m": end, "duration_s": duration_s})


def test_land_with_a_descent_lowers_the_load_with_the_dnmpc_then_lands_beside_it() -> None:
    f = _hover()  # the load measured at [0, 0, 1]
    spec = _descent([0.0, 0.0, 1.0])
    start = f.t + 0.5
    reply = f.m.command("land", f.step(), spec=spec, start_time_s=start)
    assert reply == Reply(True, "landing: lowering the load together")
    assert f.m.mode is Mode.LANDING and not f.m.lowering  # it holds until the start
    assert f.m.intent == Intent(IntentKind.POSITION_HOLD, target_m=HERE)
    flown = make_trajectory(spec).spec  # with its defaults filled in
    assert f.m.descent == (flown, start)
    f.m.update(start)
    assert f.m.lowering
    assert f.m.intent == Intent(IntentKind.RUN_DNMPC, reference=flown, start_time_s=start)
    expectation = f.m.team_expectation()  # the DNMPC never lowers it with a robot missing
    assert expectation is not None and "LANDING" in expectation.modes
    end = start + 4.0
    f.m.load_pose([0.0, 0.0, REST_Z + 0.2], [1.0, 0.0, 0.0, 0.0])
    f.m.update(end - MS)
    assert f.m.lowering
    f.m.update(end + MS)  # the descent ended, but the load does not rest yet
    assert f.m.lowering
    f.m.load_pose([0.0, 0.0, REST_Z + 0.01], [1.0, 0.0, 0.0, 0.0])
    f.m.update(end + 0.2)
    assert not f.m.lowering and f.m.intent == Intent(IntentKind.LAND)
    assert f.m.reason == "the load rests on the ground: each drone lands beside it"
    f.m.landed(f.step())
    assert f.m.mode is Mode.IDLE


def test_a_load_that_never_rests_still_lands_after_the_wait() -> None:
    f = _hover()
    start = f.t + 0.5
    assert f.m.command("land", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=start).ok
    f.m.update(start + 4.0 + 2.9)
    assert f.m.lowering
    f.m.update(start + 4.0 + 3.1)
    assert not f.m.lowering and "was lowered" in f.m.reason


def test_a_fault_while_lowering_lands_each_drone_at_once() -> None:
    f = _hover()
    assert f.m.command("land", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=f.t).ok
    f.m.fault(FaultKind.PEER_STOPPED, "agent 2 is in HOLD", f.step())
    assert f.m.mode is Mode.LANDING and f.m.intent == Intent(IntentKind.LAND)
    assert "the autopilot's Land instead" in f.m.reason


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        (TrajectorySpec("hover", {"position_m": [0, 0, 1]}), "the descent must end"),
        (
            TrajectorySpec("line", {"start_m": [0, 0, 1], "end_m": [0, 0, 0.5]}),
            "not at the load's resting height",
        ),
        (_descent([0.8, 0.0, 1.0]), "from the load"),
    ],
)
def test_a_descent_is_checked_like_a_start(spec: TrajectorySpec, why: str) -> None:
    f = _hover()
    reply = f.m.command("land", f.step(), spec=spec, start_time_s=f.t + 0.5)
    assert not reply.ok and why in reply.reason, reply.reason
    assert f.m.mode is Mode.HOVER


@pytest.mark.parametrize("mode", [Mode.TRACKING, Mode.HOLD])
def test_land_from_tracking_or_hold_stops_then_lowers_the_load(mode: Mode) -> None:
    """A descent that does not pass: from TRACKING (a team command) ``land`` is refused,
    all or nothing; from HOLD (it acts at once) it is the autopilot's Land, never refused."""
    f = REACH[mode]()
    start = f.t + 1.0
    reply = f.m.command("land", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=start)
    assert reply == Reply(True, "landing: lowering the load together")
    assert f.m.intent == Intent(IntentKind.POSITION_HOLD, target_m=HERE)
    g = REACH[mode]()
    reply = g.m.command("land", g.step(), spec=_descent([0.8, 0.0, 1.0]), start_time_s=start)
    if mode is Mode.TRACKING:
        assert not reply.ok and "from the load" in reply.reason and g.m.mode is Mode.TRACKING
    else:
        assert reply.ok and "the autopilot's Land" in reply.reason
        assert g.m.intent == Intent(IntentKind.LAND)


@pytest.mark.parametrize("mode", [Mode.HOVER, Mode.TRACKING, Mode.HOLD])
def test_abort_with_a_descent_lowers_the_load_together(mode: Mode) -> None:
    f = REACH[mode]()
    start = f.t + 1.0
    reply = f.m.command("abort", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=start)
    assert reply == Reply(True, "aborting: lowering the load together")
    assert f.m.mode is Mode.ABORT and f.m.descent is not None
    assert f.m.intent.kind is IntentKind.POSITION_HOLD  # every agent stops first ...
    f.m.update(start)
    assert f.m.intent.kind is IntentKind.RUN_DNMPC  # ... then the DNMPC lowers the load
    expectation = f.m.team_expectation()
    assert expectation is not None and {"ABORT", "LANDING"} <= expectation.modes
    f.m.update(start + 4.0 + 3.1)  # lowered: PX4's Land beside it, ABORT latched
    assert f.m.mode is Mode.ABORT and f.m.intent == Intent(IntentKind.LAND)
    f.m.landed(f.step())
    assert f.m.intent == Intent(IntentKind.DISARM)


def test_abort_takes_part_only_when_it_can() -> None:
    f = _takeoff()  # nothing to lower yet
    reply = f.m.command("abort", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=f.t)
    assert reply == Reply(True, "aborting") and f.m.intent == Intent(IntentKind.LAND)
    g = _hover()  # a descent that does not pass: the autopilot's Land, never a refusal
    reply = g.m.command("abort", g.step(), spec=_descent([0.8, 0.0, 1.0]), start_time_s=g.t)
    assert reply.ok and "from the load" in reply.reason
    assert g.m.mode is Mode.ABORT and g.m.intent == Intent(IntentKind.LAND)
    h = _hover()  # yielded to the pilot: PX4's Land takes the vehicle back
    h.m.flight_mode("OFFBOARD", "", h.step())
    h.m.flight_mode("POSCTL", "", h.step())
    assert h.m.command("abort", h.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=h.t).ok
    assert h.m.descent is None and h.m.intent == Intent(IntentKind.LAND)


def test_abort_while_lowering_goes_on_lowering_and_kill_still_kills() -> None:
    f = _hover()
    start = f.t + 0.5
    assert f.m.command("land", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=start).ok
    f.m.update(start)
    descent = f.m.descent
    assert f.m.abort(f.step()).ok  # no descent of its own: the team's goes on
    assert f.m.mode is Mode.ABORT and f.m.descent == descent and f.m.lowering
    assert f.m.abort(f.step(), kill=True) == Reply(True, "kill requested")
    assert f.m.intent == Intent(IntentKind.KILL)


def test_the_battery_does_not_end_a_coordinated_landing() -> None:
    f = _hold()
    assert f.m.command("land", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=f.t).ok
    for kind in (FaultKind.BATTERY_LOW, FaultKind.BATTERY_CRITICAL):
        f.m.fault(kind, "battery 18 %", f.step())
        assert f.m.descent is not None  # the landing is the answer to it
    f.m.fault(FaultKind.MOCAP_STALE, "no load pose for 0.6 s", f.step())
    assert f.m.descent is None and f.m.intent == Intent(IntentKind.LAND)


def _peer_descent(start: float) -> tuple[TrajectorySpec, float]:
    return make_trajectory(_descent([0.0, 0.05, 1.0])).spec, start


def test_a_hold_follows_a_peers_coordinated_landing() -> None:
    f = _hold()
    descent = _peer_descent(f.t + 1.0)
    f.m.peer_mode(2, "LANDING", f.step(), descent)
    assert f.m.mode is Mode.LANDING and f.m.descent == descent
    assert f.m.reason == "agent 2 lowers the load: the team lands together"
    assert f.m.intent == Intent(IntentKind.POSITION_HOLD, target_m=HERE)
    g = _hold()  # a descent that cannot be flown (it does not end): the autopilot's Land
    bad = (TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]}), g.t + 1.0)
    g.m.peer_mode(1, "ABORT", g.step(), bad)
    assert g.m.mode is Mode.LANDING and g.m.intent == Intent(IntentKind.LAND)
    assert "the descent must end: the autopilot's Land" in g.m.reason


def test_the_team_flies_the_earliest_descent() -> None:
    """Two agents that decide at once (their HOLDs time out together) end up on one
    descent: the earliest start, then the lowest index."""
    f = _hold()  # agent 0
    f.m.update(f.m.since_s + TEAM.safety.hold_timeout_s + 0.1)
    ours = f.m.descent
    assert ours is not None
    later = _peer_descent(ours[1] + 0.05)
    f.m.peer_mode(1, "LANDING", f.step(), later)
    assert f.m.descent == ours  # ours is earlier: agent 1 follows us
    earlier = _peer_descent(ours[1] - 0.05)
    f.m.peer_mode(2, "LANDING", f.step(), earlier)
    assert f.m.descent == earlier and f.m.mode is Mode.LANDING


def test_a_peer_landing_on_its_own_takes_the_descent_with_it() -> None:
    f = _hover()
    assert f.m.command("abort", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=f.t).ok
    f.m.peer_mode(1, "ABORT", f.step(), _peer_descent(f.t))
    assert f.m.descent is not None
    f.m.peer_mode(2, "ABORT", f.step())  # agent 2 could not take part
    assert f.m.mode is Mode.ABORT and f.m.intent == Intent(IntentKind.LAND)
    assert f.m.reason == "agent 2 lands on its own (the autopilot's Land): so does this one"


def test_a_pilot_taking_over_while_the_load_is_lowered_is_yielded_to() -> None:
    """Not landed by the service (that would take the vehicle back): HOLD sending nothing."""
    f = _hover()
    assert f.m.command("land", f.step(), spec=_descent([0.0, 0.0, 1.0]), start_time_s=f.t).ok
    f.m.flight_mode("OFFBOARD", "", f.step())
    f.m.flight_mode("POSCTL", "autopilot: INFO Pilot took over using sticks", f.step())
    assert f.m.mode is Mode.HOLD and f.m.yielded == "POSCTL"
    assert f.m.intent == Intent(IntentKind.NONE)
    f.m.fault(FaultKind.AUTOPILOT, "autopilot left OFFBOARD", f.step())
    assert f.m.intent == Intent(IntentKind.NONE)  # a fault does not take it back either
