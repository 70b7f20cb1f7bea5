"""Fault detector of docs/design.md §8 (onboard.control.supervisor): every threshold at ±1 ms."""

from __future__ import annotations

import json
import math

import pytest

from onboard.config import SafetyConfig
from onboard.control.agreement import TeamExpectation
from onboard.control.supervisor import AlertKind, Fault, FaultKind, Supervisor
from onboard.core.formation import Closest

T0 = 1000.0  # supervisor start [s]
MS = 1e-3
SAFETY = SafetyConfig()
BOUNDS = (math.pi / 4, 2 * math.pi / 3)


def _sup(neighbours: tuple[int, ...] = (1, 2), safety: SafetyConfig = SAFETY) -> Supervisor:
    return Supervisor(safety, neighbours, T0)


def _kinds(faults: list[Fault]) -> list[tuple[FaultKind, int | None]]:
    return [(f.kind, f.peer) for f in faults]


def _feed_all(sup: Supervisor, now: float) -> None:
    """Everything healthy at ``now``."""
    for j in sup.neighbours:
        sup.peer_heard(j, now)
    sup.mocap_sample(now)
    sup.solve_result(True, True, now)


def test_nothing_is_wrong_at_the_start() -> None:
    sup = _sup()
    assert sup.check(T0) == []
    status = sup.status(T0)
    assert status.faults == status.alerts == ()
    assert not status.reusing_plan and status.solver_failing_s is None
    assert status.peer_silence_s == {1: 0.0, 2: 0.0}
    assert sup.neighbours == (1, 2)


def test_duplicate_neighbours_are_rejected() -> None:
    with pytest.raises(ValueError, match="distinct"):
        Supervisor(SAFETY, (1, 1), T0)


# --- PEER_LOST ----------------------------------------------------------------


def test_peer_lost_exactly_past_peer_lost_s() -> None:
    sup = _sup()
    t = T0 + 0.2
    _feed_all(sup, t)
    sup.peer_heard(1, t + 1.0)
    sup.mocap_sample(t + 1.0)
    # Agent 2 last heard at t; agent 1 at t + 1.0.
    _feed_all(sup, t + 0.3)
    sup.peer_heard(1, t + 0.6)
    last2 = t + 0.3
    assert sup.check(last2 + SAFETY.peer_lost_s - MS) == []
    assert sup.check(last2 + SAFETY.peer_lost_s) == []  # strictly "past" the threshold
    faults = sup.check(last2 + SAFETY.peer_lost_s + MS)
    assert _kinds(faults) == [(FaultKind.PEER_LOST, 2)]
    assert "agent 2 silent" in faults[0].detail and "peer_lost_s = 0.5" in faults[0].detail


def test_peers_never_heard_get_the_grace_period_from_start() -> None:
    sup = _sup()
    sup.mocap_sample(T0 + 0.4)
    assert sup.check(T0 + SAFETY.peer_lost_s - MS) == []
    faults = sup.check(T0 + SAFETY.peer_lost_s + MS)
    assert _kinds(faults) == [(FaultKind.PEER_LOST, 1), (FaultKind.PEER_LOST, 2)]
    assert all("not heard since start" in f.detail for f in faults)


def test_lost_peer_recovers_and_activations_are_counted_once() -> None:
    sup = _sup(neighbours=(3,))
    t = T0 + SAFETY.peer_lost_s + MS
    for k in range(5):  # repeated checks of the same loss
        sup.mocap_sample(t + k * MS)
        assert _kinds(sup.check(t + k * MS)) == [(FaultKind.PEER_LOST, 3)]
    assert sup.status(t + 5 * MS).fault_counts["peer_lost"] == 1
    sup.peer_heard(3, t + 0.01)
    sup.mocap_sample(t + 0.01)
    assert sup.check(t + 0.01) == []
    sup.mocap_sample(t + 0.52)
    assert _kinds(sup.check(t + 0.52)) == [(FaultKind.PEER_LOST, 3)]
    assert sup.status(t + 0.52).fault_counts == {k.value: 0 for k in FaultKind} | {"peer_lost": 2}


def test_messages_from_non_neighbours_are_ignored_and_counted() -> None:
    sup = _sup(neighbours=(1,))
    sup.peer_heard(7, T0 + 0.4)
    sup.mocap_sample(T0 + 0.5)
    assert _kinds(sup.check(T0 + 0.5 + MS)) == [(FaultKind.PEER_LOST, 1)]
    assert sup.status(T0 + 0.5 + MS).unknown_peer_messages == 1


def test_late_timestamp_does_not_unhear_a_peer() -> None:
    sup = _sup(neighbours=(1,))
    sup.peer_heard(1, T0 + 0.4)
    sup.peer_heard(1, T0 + 0.1)  # out of order: the newest time counts
    sup.mocap_sample(T0 + 0.8)
    assert sup.check(T0 + 0.9 - MS) == []
    assert _kinds(sup.check(T0 + 0.9 + MS)) == [(FaultKind.PEER_LOST, 1)]


# --- MOCAP_STALE --------------------------------------------------------------


def test_mocap_stale_exactly_past_mocap_timeout_s() -> None:
    sup = _sup(neighbours=())
    sup.mocap_sample(T0 + 2.0)
    assert sup.check(T0 + 2.0 + SAFETY.mocap_timeout_s - MS) == []
    assert sup.check(T0 + 2.0 + SAFETY.mocap_timeout_s) == []
    faults = sup.check(T0 + 2.0 + SAFETY.mocap_timeout_s + MS)
    assert _kinds(faults) == [(FaultKind.MOCAP_STALE, None)]
    assert "mocap_timeout_s = 0.5" in faults[0].detail
    sup.mocap_sample(T0 + 2.3)
    assert sup.check(T0 + 2.3) == []


def test_mocap_grace_from_start() -> None:
    sup = _sup(neighbours=())
    assert sup.check(T0 + SAFETY.mocap_timeout_s - MS) == []
    assert _kinds(sup.check(T0 + SAFETY.mocap_timeout_s + MS)) == [(FaultKind.MOCAP_STALE, None)]
    status = sup.status(T0 + 0.3)
    assert status.mocap_age_s == pytest.approx(0.3)
    assert status.fault_counts["mocap_stale"] == 1


# --- SOLVER_FAILED and the plan-reuse window ----------------------------------


@pytest.mark.parametrize(("ok", "finite"), [(False, True), (True, False), (False, False)])
def test_solver_failed_exactly_past_plan_reuse_s(ok: bool, finite: bool) -> None:
    sup = _sup(neighbours=())
    t_fail = T0 + 0.1
    sup.solve_result(ok, finite, t_fail)
    sup.mocap_sample(t_fail + SAFETY.plan_reuse_s)
    assert sup.reuse_plan(t_fail)
    assert sup.reuse_plan(t_fail + SAFETY.plan_reuse_s - MS)
    assert sup.check(t_fail + SAFETY.plan_reuse_s - MS) == []
    assert sup.reuse_plan(t_fail + SAFETY.plan_reuse_s)
    assert sup.check(t_fail + SAFETY.plan_reuse_s) == []
    assert not sup.reuse_plan(t_fail + SAFETY.plan_reuse_s + MS)
    faults = sup.check(t_fail + SAFETY.plan_reuse_s + MS)
    assert _kinds(faults) == [(FaultKind.SOLVER_FAILED, None)]
    assert "plan_reuse_s = 0.3" in faults[0].detail


def test_plan_reuse_window_runs_from_the_first_failure_and_a_good_solve_ends_it() -> None:
    sup = _sup(neighbours=())
    tick = 1.0 / 30.0
    t = T0 + 0.05
    for k in range(8):  # failing every tick for 8 ticks = 0.267 s < 0.3 s
        now = t + k * tick
        sup.solve_result(False, True, now)
        sup.mocap_sample(now)
        assert sup.reuse_plan(now), k
        assert sup.check(now) == []
    status = sup.status(t + 7 * tick)
    assert status.reusing_plan and status.solver_failing_s == pytest.approx(7 * tick)
    assert [a.kind for a in status.alerts] == [AlertKind.PLAN_REUSED]
    assert status.solver_failures == 8
    # One good solve ends the run; the next failure starts a fresh window.
    sup.solve_result(True, True, t + 8 * tick)
    assert not sup.reuse_plan(t + 8 * tick)
    assert sup.status(t + 8 * tick).solver_failing_s is None
    t2 = t + 9 * tick
    sup.solve_result(True, False, t2)
    sup.mocap_sample(t2 + 0.299)
    assert sup.reuse_plan(t2 + 0.299) and sup.check(t2 + 0.299) == []
    sup.solve_result(False, False, t2 + 0.2)  # later failures do not move the start
    assert _kinds(sup.check(t2 + 0.301)) == [(FaultKind.SOLVER_FAILED, None)]
    assert sup.status(t2 + 0.301).alert_counts["plan_reused"] == 2


def test_no_plan_reuse_while_the_solver_succeeds() -> None:
    sup = _sup(neighbours=())
    sup.solve_result(True, True, T0)
    assert not sup.reuse_plan(T0 + 10.0)


# --- status: deadlines, late peers, alpha -------------------------------------


def test_deadline_misses_are_counted_and_mark_peers_late() -> None:
    sup = _sup(neighbours=(1, 2))
    t = T0 + 0.1
    _feed_all(sup, t)
    sup.deadline_missed((), t)  # own overrun: counted, nobody late
    sup.deadline_missed((2,), t + 0.01)
    sup.deadline_missed((2, 9), t + 0.02)  # 9 is not a neighbour: not attributed
    status = sup.status(t + 0.02)
    assert status.deadline_misses == 3
    assert status.deadline_misses_by_peer == {1: 0, 2: 2}
    assert status.peers_late == (2,)
    assert [(a.kind, a.peer) for a in status.alerts] == [(AlertKind.PEER_LATE, 2)]
    assert status.alert_counts["peer_late"] == 1  # one activation for two misses
    # Late for peer_lost_s after its last miss, then the alert clears.
    _feed_all(sup, t + 0.3)
    assert sup.status(t + 0.02 + SAFETY.peer_lost_s - MS).peers_late == (2,)
    assert sup.status(t + 0.02 + SAFETY.peer_lost_s + MS).peers_late == ()


def test_a_lost_peer_is_not_listed_as_late() -> None:
    sup = _sup(neighbours=(1,))
    sup.deadline_missed((1,), T0 + 0.45)
    sup.mocap_sample(T0 + 0.5)
    status = sup.status(T0 + 0.5 + MS)
    assert status.peers_lost == (1,) and status.peers_late == ()


def test_alpha_check_at_its_margin() -> None:
    sup = _sup(neighbours=())
    lo, hi = BOUNDS
    m = SAFETY.alpha_margin_rad
    assert not sup.alpha_check((lo + hi) / 2, BOUNDS)
    assert not sup.alpha_check(lo + m + MS, BOUNDS)
    assert sup.alpha_check(lo + m - MS, BOUNDS)
    assert sup.alpha_check(lo - 0.1, BOUNDS)  # beyond the bound
    assert not sup.alpha_check(hi - m - MS, BOUNDS)
    assert sup.alpha_check(hi - m + MS, BOUNDS)
    assert sup.alpha_check(math.nan, BOUNDS)
    status = sup.status(T0 + 0.1)
    assert [a.kind for a in status.alerts] == [AlertKind.ALPHA_NEAR_BOUND]
    assert status.alpha_rad is not None and math.isnan(status.alpha_rad)
    assert status.alert_counts["alpha_near_bound"] == 2  # two entries into the margin
    assert not sup.alpha_check(1.2, BOUNDS)
    assert sup.status(T0 + 0.1).alerts == ()


def test_status_is_json_ready_and_faults_come_in_a_fixed_order() -> None:
    sup = _sup(neighbours=(2, 1))
    sup.solve_result(False, True, T0)
    sup.alpha_check(0.8, BOUNDS)
    sup.deadline_missed((1,), T0 + 0.4)
    status = sup.status(T0 + 0.6)
    assert [f.kind for f in status.faults] == [
        FaultKind.PEER_LOST,
        FaultKind.PEER_LOST,
        FaultKind.MOCAP_STALE,
        FaultKind.SOLVER_FAILED,
    ]
    assert status.peers_lost == (1, 2)
    d = json.loads(json.dumps(status.to_dict()))
    assert d["faults"][0] == {"kind": "peer_lost", "detail": status.faults[0].detail, "peer": 1}
    assert d["deadline_misses"] == 1 and d["deadline_misses_by_peer"] == {"1": 1, "2": 0}
    assert d["alerts"][0]["kind"] == "alpha_near_bound"


def test_reset_restarts_the_grace_periods_and_the_solver_window() -> None:
    sup = _sup()
    sup.solve_result(False, True, T0)
    assert len(sup.check(T0 + 1.0)) == 4
    sup.reset(T0 + 1.0)
    assert sup.check(T0 + 1.0 + SAFETY.mocap_timeout_s - MS) == []
    assert not sup.reuse_plan(T0 + 1.0)
    kinds = _kinds(sup.check(T0 + 1.0 + SAFETY.mocap_timeout_s + MS))
    assert (FaultKind.MOCAP_STALE, None) in kinds
    # only the grace periods restarted at the reset end here (peer_lost_s may equal
    # mocap_timeout_s); the solver window restarted too
    assert {k for k, _ in kinds} <= {FaultKind.MOCAP_STALE, FaultKind.PEER_LOST}
    assert sup.status(T0 + 1.3).fault_counts["solver_failed"] == 1  # counters kept


def test_thresholds_come_from_the_config() -> None:
    safety = SafetyConfig(peer_lost_s=2.0, mocap_timeout_s=1.0, plan_reuse_s=0.5)
    sup = Supervisor(safety, (1,), T0)
    sup.solve_result(False, True, T0)
    assert _kinds(sup.check(T0 + 0.5 - MS)) == []
    assert _kinds(sup.check(T0 + 0.5 + MS)) == [(FaultKind.SOLVER_FAILED, None)]
    assert _kinds(sup.check(T0 + 1.0 + MS)) == [
        (FaultKind.MOCAP_STALE, None),
        (FaultKind.SOLVER_FAILED, None),
    ]
    assert (FaultKind.PEER_LOST, 1) in _kinds(sup.check(T0 + 2.0 + MS))


# --------------------------------------------------------------------------
# The team flies together; the formation guards
# --------------------------------------------------------------------------


def _expect(modes: set[str], joining: set[str], since: float, cid: str = "") -> TeamExpectation:
    return TeamExpectation(frozenset(modes), frozenset(joining), since, 1.0, cid)


def test_team_members_outside_the_graph_are_watched_too() -> None:
    sup = Supervisor(SAFETY, (1,), T0, team=(1, 2))  # a line graph: 2 is no neighbour of 0
    t = T0 + SAFETY.peer_lost_s + MS
    sup.peer_heard(1, t)
    sup.mocap_sample(t)
    assert _kinds(sup.check(t)) == [(FaultKind.PEER_LOST, 2)]
    with pytest.raises(ValueError, match="members of the team"):
        Supervisor(SAFETY, (1, 3), T0, team=(1, 2))


def test_a_peer_not_where_the_team_is_stops_it_after_the_joining_grace() -> None:
    sup = _sup()
    _feed_all(sup, T0 + 1.0)
    sup.expect_team(_expect({"HOVER", "TRACKING"}, {"TAKEOFF"}, T0 + 1.0))
    sup.peer_mode(1, "HOVER", T0 + 1.0)
    sup.peer_mode(2, "TAKEOFF", T0 + 1.0)  # still settling its take-off: joining
    assert sup.check(T0 + 1.5) == []
    _feed_all(sup, T0 + 2.0)
    faults = sup.check(T0 + 2.0 + MS)  # past the grace: the DNMPC never runs a robot short
    assert _kinds(faults) == [(FaultKind.PEER_STOPPED, 2)] and "TAKEOFF" in faults[0].detail
    sup.peer_mode(2, "LANDING", T0 + 2.0)
    assert _kinds(sup.check(T0 + 2.0)) == [(FaultKind.PEER_STOPPED, 2)]


def test_a_peer_acting_on_the_same_team_command_is_not_stopped() -> None:
    sup = _sup()
    _feed_all(sup, T0 + 1.0)
    sup.expect_team(_expect({"HOVER", "TRACKING"}, {"TAKEOFF"}, T0 + 1.0, cid="land-7"))
    sup.peer_mode(1, "LANDING", T0 + 1.0, "land-7")  # it agreed a moment before us
    sup.peer_mode(2, "HOVER", T0 + 1.0, "land-7")
    assert sup.check(T0 + 1.2) == []
    sup.peer_mode(1, "LANDING", T0 + 1.0, "other")
    assert _kinds(sup.check(T0 + 1.2)) == [(FaultKind.PEER_STOPPED, 1)]
    sup.expect_team(None)  # e.g. we are landing ourselves: anything goes
    assert sup.check(T0 + 1.2) == []


def test_two_robots_too_close_is_a_fault_until_they_part() -> None:
    sup = _sup()
    _feed_all(sup, T0 + 1.0)
    far = SAFETY.min_separation_m + MS
    sup.separation(Closest(far, far, T0, 0, 1))
    assert sup.check(T0 + 1.0) == []
    near = SAFETY.min_separation_m - MS
    sup.separation(Closest(near, near, T0, 0, 2))
    faults = sup.check(T0 + 1.0)
    assert _kinds(faults) == [(FaultKind.SEPARATION, None)]
    assert "robots 0 and 2" in faults[0].detail
    sup.separation(None)  # on the ground: not judged
    assert sup.check(T0 + 1.0) == []


def test_robots_that_would_close_below_the_minimum_while_braking_are_a_fault_now() -> None:
    sup = _sup()
    _feed_all(sup, T0 + 1.0)
    apart = SAFETY.min_separation_m + 0.2  # still far enough apart, but closing
    sup.separation(Closest(apart, SAFETY.min_separation_m - MS, T0, 1, 2))
    faults = sup.check(T0 + 1.0)
    assert _kinds(faults) == [(FaultKind.SEPARATION, None)]
    assert "closing to" in faults[0].detail


def test_alpha_beyond_its_bound_by_the_margin_is_a_fault() -> None:
    sup = _sup()
    _feed_all(sup, T0 + 1.0)
    lo, hi = BOUNDS
    m = SAFETY.alpha_margin_rad
    sup.alpha_check(hi + m - MS, BOUNDS)
    assert sup.check(T0 + 1.0) == []  # near (an alert), not out
    sup.alpha_check(hi + m + MS, BOUNDS)
    assert _kinds(sup.check(T0 + 1.0)) == [(FaultKind.ALPHA_BOUND, None)]
    sup.alpha_check(lo - m - MS, BOUNDS)
    assert _kinds(sup.check(T0 + 1.0)) == [(FaultKind.ALPHA_BOUND, None)]
    sup.alpha_check(float("nan"), BOUNDS)
    assert _kinds(sup.check(T0 + 1.0)) == [(FaultKind.ALPHA_BOUND, None)]
    sup.alpha_check(None, BOUNDS)  # the cables carry nothing yet: not judged
    assert sup.check(T0 + 1.0) == []


# --------------------------------------------------------------------------
# The envelope: battery, load tilt, slack cables, clock skew (docs/design.md §8)
# --------------------------------------------------------------------------


def _envelope_kinds(sup: Supervisor, now_s: float) -> list[FaultKind]:
    envelope = {
        FaultKind.BATTERY_LOW,
        FaultKind.BATTERY_CRITICAL,
        FaultKind.LOAD_TILT,
        FaultKind.LOAD_TIPPED,
        FaultKind.SLACK_CABLE,
    }
    return [f.kind for f in sup.check(now_s) if f.kind in envelope]


def test_battery_holds_below_hold_pct_and_lands_below_land_pct() -> None:
    sup = _sup()
    s = SafetyConfig()
    t = T0 + 0.1
    sup.battery(s.battery_hold_pct + 1.0)
    assert _envelope_kinds(sup, t) == []
    sup.battery(s.battery_hold_pct - 1.0)
    (fault,) = [f for f in sup.check(t) if f.kind is FaultKind.BATTERY_LOW]
    assert fault.detail == "battery 29 % < battery_hold_pct = 30 %"
    sup.battery(s.battery_land_pct - 1.0)
    assert _envelope_kinds(sup, t) == [FaultKind.BATTERY_CRITICAL]
    sup.battery(None)  # unknown: an alert, never a fault (PX4's failsafe is the backstop)
    assert _envelope_kinds(sup, t) == []
    alerts = [a for a in sup.status(t).alerts if a.kind is AlertKind.BATTERY_UNKNOWN]
    assert len(alerts) == 1
    sup.battery(math.nan)
    assert _envelope_kinds(sup, t) == [] and sup.status(t).alerts


def test_a_tilted_load_holds_then_aborts_if_it_stays_tilted() -> None:
    sup = _sup()
    s = SafetyConfig()
    sup.load_tilt(s.max_load_tilt_deg - 1.0, T0)
    assert _envelope_kinds(sup, T0) == []
    sup.load_tilt(s.max_load_tilt_deg + 5.0, T0 + 0.1)
    assert _envelope_kinds(sup, T0 + 0.1) == [FaultKind.LOAD_TILT]
    sup.load_tilt(s.max_load_tilt_deg + 5.0, T0 + 0.1 + s.load_tilt_abort_s + MS)
    (fault,) = [
        f for f in sup.check(T0 + 0.1 + s.load_tilt_abort_s + MS) if f.kind is FaultKind.LOAD_TIPPED
    ]
    assert fault.detail.startswith("load tilted 35 deg > max_load_tilt_deg = 30 for 2.0 s")
    sup.load_tilt(None, T0 + 5.0)  # not judged (landing, no estimate): nothing
    assert _envelope_kinds(sup, T0 + 5.0) == []
    sup.load_tilt(s.max_load_tilt_deg + 5.0, T0 + 6.0)  # a new excursion starts over
    assert _envelope_kinds(sup, T0 + 6.0) == [FaultKind.LOAD_TILT]


def test_a_slack_cable_is_an_alert_then_holds_if_it_lasts() -> None:
    sup = _sup()
    s = SafetyConfig()
    t = T0 + 0.1
    sup.cable_slack((0.01, -0.002), t)  # taut within measurement error
    assert _envelope_kinds(sup, t) == [] and not any(
        a.kind is AlertKind.SLACK_CABLE for a in sup.status(t).alerts
    )
    sup.cable_slack((0.01, 0.12), t)
    (alert,) = [a for a in sup.status(t).alerts if a.kind is AlertKind.SLACK_CABLE]
    assert alert.detail == "cable 1 12 cm short of taut (margin 0.05 m)"
    assert _envelope_kinds(sup, t + s.slack_cable_s - MS) == []
    later = t + s.slack_cable_s + MS
    sup.cable_slack((0.01, 0.12), later)
    assert _envelope_kinds(sup, later) == [FaultKind.SLACK_CABLE]
    sup.cable_slack((0.0, 0.0), later + MS)
    assert _envelope_kinds(sup, later + MS) == []
    assert sup.status(later).alert_counts["slack_cable"] == 1
    sup.cable_slack((-0.15, 0.0), later + 2 * MS)  # taut, but longer than the file says
    (alert,) = [a for a in sup.status(later).alerts if a.kind is AlertKind.SLACK_CABLE]
    assert alert.detail == "cable 0 15 cm longer than the team file says (margin 0.05 m)"


def test_a_skewed_neighbour_clock_is_a_fault_as_well_as_an_alert() -> None:
    sup = Supervisor(SafetyConfig(), (1, 2), T0, skew_tolerance_s=0.018)
    sup.peer_clock(1, 0.005, T0 + 0.1)
    assert not [f for f in sup.check(T0 + 0.1) if f.kind is FaultKind.CLOCK_SKEW]
    sup.peer_clock(1, 0.045, T0 + 0.2)
    (fault,) = [f for f in sup.check(T0 + 0.2) if f.kind is FaultKind.CLOCK_SKEW]
    assert fault.peer == 1 and "45.0 ms ahead" in fault.detail
    assert [a.kind for a in sup.status(T0 + 0.2).alerts].count(AlertKind.CLOCK_SKEW) == 1


def test_a_mocap_clock_off_is_an_alert_naming_the_offset() -> None:
    sup = Supervisor(SafetyConfig(), (1, 2), T0, mocap_clock_bounds_s=(-0.05, 0.1))
    for k in range(30):  # 120 Hz, 8-12 ms old: a clock in step
        sup.mocap_age(0.008 + 0.004 * (k % 2), T0 + k / 120)
    assert not [a for a in sup.status(T0 + 0.25).alerts if a.kind is AlertKind.MOCAP_CLOCK]
    t = T0 + 1.5  # the MoCap computer's clock now 0.3 s behind: the window forgets the old
    for k in range(130):
        sup.mocap_age(0.31 + 0.004 * (k % 2), t + k / 120)
    now = t + 129 / 120
    (alert,) = [a for a in sup.status(now).alerts if a.kind is AlertKind.MOCAP_CLOCK]
    assert "arrive >= 310 ms after their capture time" in alert.detail
    assert "older than 100 ms are not flown on" in alert.detail
    assert sup.status(now).alert_counts["mocap_clock"] == 1
    t = now + 2.0  # then 0.2 s ahead
    for k in range(130):
        sup.mocap_age(-0.2, t + k / 120)
    (alert,) = [a for a in sup.status(t + 1.1).alerts if a.kind is AlertKind.MOCAP_CLOCK]
    assert "stamped >= 200 ms ahead of our clock" in alert.detail
    sup.mocap_age(float("nan"), t + 1.2)  # ignored, never raised
