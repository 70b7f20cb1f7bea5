"""All-or-nothing team commands (onboard.control.agreement, .mission): nobody acts alone."""

from __future__ import annotations

import dataclasses

import pytest

from onboard.config import regular_team
from onboard.control.agreement import Proposal, TeamAgreement, Verdict
from onboard.control.mission import Mission, Mode
from onboard.control.supervisor import FaultKind
from onboard.core.reference import TrajectorySpec

_T = regular_team(3, name="t")
#: The ground-station watchdog off: these tests are about the agents' agreement.
TEAM = dataclasses.replace(_T, safety=dataclasses.replace(_T.safety, gs_timeout_s=0.0))
T0 = 1000.0
AGREE = TEAM.safety.team_agree_s
HOVER_AT = (0.0, 0.0, 1.0)


def test_a_proposal_acts_only_once_every_peer_shows_its_id() -> None:
    a = TeamAgreement((1, 2), timeout_s=1.0)
    a.propose(Proposal("arm", "r1", T0))
    assert a.poll(T0) is Verdict.WAIT and a.waiting_for() == (1, 2)
    a.peer(1, "r1")
    assert a.poll(T0 + 0.1) is Verdict.WAIT and a.waiting_for() == (2,)
    a.peer(2, "other")  # a different command is no agreement
    assert a.poll(T0 + 0.2) is Verdict.WAIT
    a.peer(2, "r1")
    assert a.poll(T0 + 0.3) is Verdict.ACT
    a.done()
    assert a.pending is None and a.accepted == ("arm", "r1")


def test_a_proposal_not_confirmed_in_time_expires_and_is_withdrawn() -> None:
    a = TeamAgreement((1, 2), timeout_s=1.0)
    a.propose(Proposal("takeoff", "r2", T0))
    a.peer(1, "r2")
    assert a.poll(T0 + 1.01) is Verdict.EXPIRED
    a.cancel()
    # a late peer then finds our status without the id: it can never find the team agreed
    assert a.accepted == ("", "")
    with pytest.raises(ValueError):
        TeamAgreement((1,), timeout_s=0.0)


# --------------------------------------------------------------------------
# Mission: team commands through the state machine
# --------------------------------------------------------------------------


def _idle(index: int = 0) -> Mission:
    m = Mission(TEAM, index, T0)
    m.autopilot_connected(in_air=False, armed=False, now_s=T0 + 0.1)
    return m


def _others_accept(m: Mission, rid: str, now_s: float, peers: tuple[int, ...] = (1, 2)) -> None:
    for j in peers:
        m.peer_command(j, rid, now_s)


def _takeoff_proposed() -> Mission:
    """Armed with the team (request a1); ``takeoff`` (t1) proposed at T0 + 2."""
    m = _idle()
    assert m.command("arm", T0 + 1.0, request_id="a1").ok
    _others_accept(m, "a1", T0 + 1.1)
    m.armed(True, T0 + 1.5)
    assert m.command("takeoff", T0 + 2.0, request_id="t1").ok
    return m


def test_arm_waits_for_the_team_then_arms() -> None:
    m = _idle()
    reply = m.command("arm", T0 + 1.0, request_id="a1")
    assert reply.ok and "agents 1, 2" in reply.reason
    assert m.mode is Mode.IDLE and m.team_command == ("arm", "a1")
    _others_accept(m, "a1", T0 + 1.1, peers=(1,))
    assert m.mode is Mode.IDLE  # agent 2 has not accepted it
    _others_accept(m, "a1", T0 + 1.2, peers=(2,))
    assert m.mode is Mode.ARMED and m.pending_command is None


def test_one_agent_refusing_takeoff_lifts_nobody() -> None:
    m = _takeoff_proposed()
    # agent 1 accepts; agent 2 refused (its status keeps the arm's id)
    m.peer_command(1, "t1", T0 + 2.1)
    m.peer_command(2, "a1", T0 + 2.1)
    m.update(T0 + 2.0 + AGREE / 2)
    assert m.mode is Mode.ARMED
    m.update(T0 + 2.0 + AGREE + 0.01)
    assert m.mode is Mode.ARMED and m.pending_command is None
    assert m.team_command == ("", "")  # withdrawn
    notice = m.notice(T0 + 2.0 + AGREE + 0.02)
    assert notice is not None and "takeoff" in notice and "agent 2 did not accept" in notice
    # agent 2 accepting late finds nobody to agree with: still nothing happens
    m.peer_command(2, "t1", T0 + 4.0)
    assert m.mode is Mode.ARMED


def test_a_command_that_can_no_longer_be_carried_out_is_dropped() -> None:
    m = _takeoff_proposed()
    m.armed(False, T0 + 2.1)  # PX4 disarmed (COM_DISARM_PRFLT) meanwhile
    _others_accept(m, "t1", T0 + 2.2)
    assert m.mode is Mode.IDLE and m.pending_command is None


def _hovering(index: int = 0) -> Mission:
    m = _idle(index)
    assert m.command("arm", T0 + 1.0, request_id="a1").ok
    _others_accept(m, "a1", T0 + 1.1, peers=tuple(j for j in range(3) if j != index))
    m.armed(True, T0 + 1.2)
    assert m.command("takeoff", T0 + 1.3, request_id="t1").ok
    _others_accept(m, "t1", T0 + 1.4, peers=tuple(j for j in range(3) if j != index))
    m.in_air(True, T0 + 2.0)
    m.robot_position((0.5, 0.0, 2.0), T0 + 2.0)
    m.load_lifted_and_settled(T0 + 10.0)
    m.load_pose(HOVER_AT, (1.0, 0.0, 0.0, 0.0))
    assert m.mode is Mode.HOVER
    return m


LINE = TrajectorySpec("line", {"start_m": list(HOVER_AT), "end_m": [1.0, 0.0, 1.0]})


def test_start_waits_for_the_team_and_is_dropped_at_its_start_time() -> None:
    m = _hovering()
    start = T0 + 12.0
    assert m.command("start", T0 + 11.0, spec=LINE, start_time_s=start, request_id="s1").ok
    assert m.mode is Mode.HOVER
    _others_accept(m, "s1", T0 + 11.2)
    assert m.mode is Mode.TRACKING

    m2 = _hovering()
    assert m2.command("start", T0 + 11.0, spec=LINE, start_time_s=start, request_id="s1").ok
    m2.peer_command(1, "s1", T0 + 11.1)
    m2.update(T0 + 11.0 + AGREE + 0.01)
    assert m2.mode is Mode.HOVER and m2.pending_command is None


def test_a_reference_far_from_the_load_is_refused() -> None:
    m = _hovering()
    circle = TrajectorySpec("circle", {})  # starts 1.3 m from its centre, at [0, 0, 0.6]
    reply = m.command("start", T0 + 11.0, spec=circle, start_time_s=T0 + 12.0, request_id="c")
    assert not reply.ok and "from the load" in reply.reason and "transfer" in reply.reason
    assert m.mode is Mode.HOVER and m.team_command[1] != "c"
    turned = TrajectorySpec(
        "line", {"start_m": list(HOVER_AT), "end_m": [1.0, 0.0, 1.0], "yaw_rad": 1.0}
    )
    reply = m.command("start", T0 + 11.0, spec=turned, start_time_s=T0 + 12.0, request_id="y")
    assert not reply.ok and "turned" in reply.reason


def test_land_from_a_formation_waits_for_the_team_from_hold_it_acts_at_once() -> None:
    m = _hovering()
    assert m.command("land", T0 + 11.0, request_id="l1").ok
    assert m.mode is Mode.HOVER
    _others_accept(m, "l1", T0 + 11.1)
    assert m.mode is Mode.LANDING

    m2 = _hovering()
    assert m2.hold(T0 + 11.0).ok
    assert m2.command("land", T0 + 11.5, request_id="l2").ok
    assert m2.mode is Mode.LANDING and m2.team_command == ("land", "l2")


def test_a_repeated_request_id_is_acknowledged_once() -> None:
    m = _idle()
    assert m.command("arm", T0 + 1.0, request_id="a1").ok
    again = m.command("arm", T0 + 1.1, request_id="a1")
    assert again.ok and "already accepted" in again.reason
    assert m.pending_command is not None and m.pending_command.since_s == T0 + 1.0


def test_faults_in_takeoff_land_and_in_armed_disarm() -> None:
    m = _idle()
    assert m.command("arm", T0 + 1.0, request_id="a1").ok
    _others_accept(m, "a1", T0 + 1.1)
    m.armed(True, T0 + 1.2)
    m.fault(FaultKind.PEER_STOPPED, "agent 2 is in IDLE", T0 + 3.0)
    assert m.mode is Mode.IDLE  # disarms: agent 2 will not fly

    m = _idle()
    assert m.command("arm", T0 + 1.0, request_id="a1").ok
    _others_accept(m, "a1", T0 + 1.1)
    m.armed(True, T0 + 1.2)
    assert m.command("takeoff", T0 + 1.3, request_id="t1").ok
    _others_accept(m, "t1", T0 + 1.4)
    m.in_air(True, T0 + 2.0)
    m.fault(FaultKind.PEER_LOST, "agent 1 silent", T0 + 3.0)
    assert m.mode is Mode.LANDING and "take-off given up" in m.reason


def test_team_expectation_follows_the_mode() -> None:
    m = _idle()
    assert m.team_expectation() is None
    assert m.command("arm", T0 + 1.0, request_id="a1").ok
    _others_accept(m, "a1", T0 + 1.1)
    e = m.team_expectation()
    assert e is not None and e.modes == {"ARMED", "TAKEOFF"}
    assert e.joining == {"IDLE", "ABORT"}  # an arm also ends an abort that is over
    assert e.command_id == "" and e.grace_s == AGREE  # nothing pending: no one ahead of us
    m.armed(True, T0 + 1.2)
    assert m.command("takeoff", T0 + 1.3, request_id="t1").ok
    e = m.team_expectation()
    assert e is not None and e.command_id == "t1"  # a peer already in TAKEOFF is fine
    h = _hovering()
    e = h.team_expectation()
    assert e is not None and e.modes == {"HOVER", "TRACKING"} and e.joining == {"TAKEOFF"}
