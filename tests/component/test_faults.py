"""Fault handling added for the fault matrix, and ``flycrane-sitl faults`` itself.

1. The supervisor's new detections, sans IO with exact numbers: a neighbour
   whose presence token went away, a neighbour's clock running ahead
   (CLOCK_SKEW), a neighbour that stopped flying with the team (PEER_STOPPED),
   our own autopilot out of OFFBOARD or silent (AUTOPILOT).
2. The same faults on three in-process services over the memory bus (the
   ``Team`` of ``tests/component/test_service.py``), plus loss on the in-process bus's
   fault injector and the test-only solver injector of ``flycrane-onboard``.
3. A tiny subset of the matrix through the command line: one loopback row and
   one row on networked test hosts (skipped with the reason without root /
   namespaces), on the line scenario.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from onboard.config import SafetyConfig
from onboard.control.agreement import TeamExpectation
from onboard.control.mission import Mode
from onboard.control.supervisor import (
    TELEMETRY_TIMEOUT_S,
    AlertKind,
    FaultKind,
    Supervisor,
)
from onboard.core.solver import StepInfo
from onboard.inject import FaultInjector
from onboard.io.bus.impair import Impairment
from onboard.io.clock import OffsetClock
from onboard.protocol import messages
from onboard.service import OnboardService
from tests.component.test_service import Team, run

T0 = 1000.0
SAFETY = SafetyConfig()


def _sup(tolerance_s: float = 0.018) -> Supervisor:
    return Supervisor(SAFETY, (1, 2), T0, skew_tolerance_s=tolerance_s)


def _healthy(sup: Supervisor, now: float) -> None:
    for j in sup.neighbours:
        sup.peer_heard(j, now)
    sup.mocap_sample(now)


# --- 1. supervisor ---------------------------------------------------------------------


def test_a_neighbour_that_leaves_is_lost_at_once_until_it_is_back() -> None:
    sup = _sup()
    _healthy(sup, T0 + 0.1)
    sup.peer_presence(2, False, T0 + 0.11)
    faults = sup.check(T0 + 0.12)
    assert [(f.kind, f.peer) for f in faults] == [(FaultKind.PEER_LOST, 2)]
    assert "liveliness token" in faults[0].detail
    assert sup.status(T0 + 0.12).peers_lost == (2,)
    sup.peer_presence(2, True, T0 + 0.2)  # restarted: its token is back
    _healthy(sup, T0 + 0.2)
    assert sup.check(T0 + 0.21) == []
    sup.peer_presence(7, False, T0 + 0.3)  # not a neighbour: ignored
    assert sup.check(T0 + 0.31) == []


def test_clock_skew_alert_past_the_tolerance_only() -> None:
    sup = _sup(tolerance_s=0.018)
    t = T0 + 0.1
    for k in range(30):  # a neighbour 5 ms ahead, 1 ms latency: lead 4 ms
        _healthy(sup, t + k * 0.011)
        sup.peer_clock(1, 0.004, t + k * 0.011)
    status = sup.status(t + 0.33)
    assert not [a for a in status.alerts if a.kind is AlertKind.CLOCK_SKEW]
    for k in range(30):  # 50 ms ahead: lead 49 ms
        now = t + 0.4 + k * 0.011
        _healthy(sup, now)
        sup.peer_clock(2, 0.049, now)
    alerts = [a for a in sup.status(t + 0.73).alerts if a.kind is AlertKind.CLOCK_SKEW]
    assert [a.peer for a in alerts] == [2]
    assert "49.0 ms ahead" in alerts[0].detail and "18.0 ms" in alerts[0].detail
    assert sup.status(t + 0.73).alert_counts["clock_skew"] == 1  # one activation
    assert sup.status(t + 0.73).peers_late == ()  # skew is not lateness
    # past the tolerance the team holds (the fault matrix's skew-50 row came within 0.47 m)
    assert [(f.kind, f.peer) for f in sup.check(t + 0.73)] == [(FaultKind.CLOCK_SKEW, 2)]
    # the window forgets: once the neighbour's clock is fixed the alert goes away
    for k in range(120):
        now = t + 0.8 + k * 0.011
        _healthy(sup, now)
        sup.peer_clock(2, -0.001, now)
    assert not [a for a in sup.status(t + 2.1).alerts if a.kind is AlertKind.CLOCK_SKEW]
    assert sup.clock_lead_s(2, t + 2.1) == pytest.approx(-0.001)


def test_non_positive_skew_tolerance_is_refused() -> None:
    with pytest.raises(ValueError, match="skew_tolerance_s"):
        Supervisor(SAFETY, (1,), T0, skew_tolerance_s=0.0)


def test_a_neighbour_in_hold_stops_the_team() -> None:
    sup = _sup()
    _healthy(sup, T0 + 0.1)
    # we fly the DNMPC: everyone must be in HOVER or TRACKING (the mission's expectation)
    formation = frozenset({"HOVER", "TRACKING"})
    sup.expect_team(TeamExpectation(formation, frozenset({"TAKEOFF"}), T0, 1.0, ""))
    sup.peer_mode(1, "TRACKING", T0 + 0.1)
    assert sup.check(T0 + 0.1) == []
    for mode in ("HOLD", "CONNECTING", "ABORT"):
        sup.peer_mode(1, mode, T0 + 0.1)
        faults = sup.check(T0 + 0.1)
        assert [(f.kind, f.peer) for f in faults] == [(FaultKind.PEER_STOPPED, 1)]
        assert mode in faults[0].detail
    assert sup.status(T0 + 0.1).peers_lost == ()  # stopped is not lost
    sup.peer_mode(1, "HOVER", T0 + 0.1)
    assert sup.check(T0 + 0.1) == []


def test_a_neighbour_whose_vectors_are_always_late_is_lost() -> None:
    sup = _sup()
    late = SAFETY.peer_late_s
    t = T0 + 0.1
    sup.consensus_expected(True, t)
    sup.peer_mode(1, "HOVER", t)
    sup.peer_mode(2, "TAKEOFF", t)  # not running the DNMPC yet: nothing expected of it
    steps = round((late + 0.1) / 0.01)
    for k in range(steps + 1):  # both heard all along (late messages are heard) ...
        now = t + k * 0.01
        _healthy(sup, now)
        if now <= t + 0.1 + 1e-9:
            sup.consensus_fresh([1], now)  # ... but agent 1's last in-time vector is at t + 0.1
    now = t + 0.1 + late
    assert sup.check(now) == []  # peer_late_s exactly: not yet
    _healthy(sup, now + 0.002)
    faults = sup.check(now + 0.002)
    assert [(f.kind, f.peer) for f in faults] == [(FaultKind.PEER_LOST, 1)]
    assert "no consensus vector in time" in faults[0].detail
    sup.consensus_fresh([1], now + 0.003)
    assert sup.check(now + 0.003) == []
    # when we stop running the DNMPC, nothing is expected any more; restarting it restarts
    # the grace
    sup.consensus_expected(False, now + 0.01)
    _healthy(sup, now + 2.0)
    assert sup.check(now + 2.0) == []
    sup.consensus_expected(True, now + 2.0)
    _healthy(sup, now + 2.4)
    assert sup.check(now + 2.4) == []


def test_own_autopilot_out_of_offboard_or_silent_while_flying() -> None:
    sup = _sup()
    now = T0 + 0.1
    _healthy(sup, now)
    sup.vehicle(True, "OFFBOARD", now, now)
    assert sup.check(now) == []
    sup.vehicle(True, "HOLD", now, now)  # the autopilot's failsafe took over
    faults = sup.check(now)
    assert [f.kind for f in faults] == [FaultKind.AUTOPILOT] and "HOLD" in faults[0].detail
    sup.vehicle(True, "OFFBOARD", now - TELEMETRY_TIMEOUT_S + 1e-3, now)
    assert sup.check(now) == []
    # silent at one report: maybe a stalled loop whose callbacks have not run yet
    sup.vehicle(True, "OFFBOARD", now - TELEMETRY_TIMEOUT_S - 1e-3, now)
    assert sup.check(now) == []
    # fresh again at the next tick: it was the loop
    sup.vehicle(True, "OFFBOARD", now + 0.03, now + 0.033)
    assert sup.check(now + 0.033) == []
    # silent at two reports in a row: the link
    sup.vehicle(True, "OFFBOARD", now, now + TELEMETRY_TIMEOUT_S + 0.01)
    assert sup.check(now + TELEMETRY_TIMEOUT_S + 0.01) == []
    sup.vehicle(True, "OFFBOARD", now, now + TELEMETRY_TIMEOUT_S + 0.04)
    faults = sup.check(now + TELEMETRY_TIMEOUT_S + 0.04)
    assert [f.kind for f in faults] == [FaultKind.AUTOPILOT] and "telemetry" in faults[0].detail
    sup.vehicle(False, "HOLD", now - 5.0, now)  # not flying the DNMPC: nothing to say
    assert sup.check(now) == []


# --- 2. services on the memory bus ------------------------------------------------------


class SkewedTeam(Team):
    """Agent 1 runs on the shared clock shifted by ``offset_s``."""

    def __init__(self, offset_s: float) -> None:
        super().__init__()
        self.offset_s = offset_s

    async def start(self) -> None:
        from onboard.io.bus.memory import MemoryNetwork

        self.net = MemoryNetwork()
        self.mocap = self.net.bus("mocap")
        for i, v in enumerate(self.vehicles):
            clock = OffsetClock(self.offset_s, self.clock) if i == 1 else self.clock
            s = OnboardService(self.cfg, i, v, self.net.bus(f"agent{i}"), clock)
            s.start_io()
            self.services.append(s)


def _skew_alerts(team: Team) -> list[str]:
    return [
        a.detail
        for s in team.services
        for a in s.supervisor.status(s.clock.time()).alerts
        if a.kind is AlertKind.CLOCK_SKEW
    ]


@pytest.mark.parametrize(("offset_s", "alerted"), [(-0.005, False), (-0.05, True)])
def test_clock_skew_on_the_bus(offset_s: float, alerted: bool) -> None:
    """Skewed from the start, the team still takes off (no consensus yet). 5 ms is
    tolerated; at 50 ms the agent whose clock is behind sees both others ahead once the
    DNMPC runs: the alert, and HOLD for the whole team."""

    async def body(t: Team) -> None:
        await t.armed()
        assert all(r.ok for r in await t.command("takeoff"))
        lifted = [Mode.HOVER] * 3
        await t.until(lambda: t.modes() == lifted or Mode.HOLD in t.modes(), 900, "take-off")
        await t.step(10)
        alerts = _skew_alerts(t)
        assert bool(alerts) == alerted, alerts
        if not alerted:
            assert t.modes() == lifted
            return
        s1 = t.services[1]
        status = s1.supervisor.status(s1.clock.time())
        assert {a.peer for a in status.alerts if a.kind is AlertKind.CLOCK_SKEW} == {0, 2}
        await t.until(lambda: t.modes() == [Mode.HOLD] * 3, 15, "the team holds")
        assert "clock_skew" in s1.mission.reason, s1.mission.reason

    run(body, SkewedTeam(offset_s))


def test_a_neighbour_in_hold_takes_the_team_to_hold() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        cmd = messages.Command(name="hold", request_id="x1")  # only agent 0 is told to hold
        reply = messages.CommandReply.from_json(await t.services[0]._on_command(cmd.to_json()))
        assert reply.ok, reply
        ticks = await t.until(lambda: t.modes() == [Mode.HOLD] * 3, 12, "team hold")
        assert ticks <= 6  # the next status of agent 0 (10 Hz) and one tick
        assert all("peer_stopped" in s.mission.reason for s in t.services[1:])

    run(body)


def test_a_neighbour_that_dies_is_lost_before_peer_lost_s() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        dead = t.services.pop(2)  # it stops ticking and publishing ...
        await dead.bus.close()  # ... and its session goes: the token disappears
        period = t.period
        ticks = await t.until(lambda: t.modes() == [Mode.HOLD] * 2, 20, "peers of a dead agent")
        assert ticks * period < t.cfg.safety.peer_lost_s / 2
        assert all("liveliness token" in s.mission.reason for s in t.services)

    run(body)


def test_own_autopilot_failsafe_holds_the_agent_and_then_the_team() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        t.vehicles[1].mode = "HOLD"  # the autopilot's offboard-loss failsafe fired
        await t.until(lambda: t.modes()[1] is Mode.HOLD, 3, "autopilot left offboard")
        assert "the autopilot switched to HOLD" in t.services[1].mission.reason
        await t.until(lambda: t.modes() == [Mode.HOLD] * 3, 12, "team hold")

    run(body)


def _impair_peer_links(t: Team, faults: Impairment) -> list[str]:
    """Impair every link between two agents (both ways); returns the agents' bus names."""
    names = [f"agent{i}" for i in range(3)]
    for a in names:
        for b in names:
            if a != b:
                t.net.set_faults(faults, sender=a, receiver=b)
    return names


def test_loss_on_the_bus_is_ridden_through_and_reported() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        names = _impair_peer_links(t, Impairment(loss=0.2, seed=7))

        def peer_links() -> tuple[int, int]:  # (lost, sent) between agents so far
            stats = [st for (a, b), st in t.net.all_link_stats().items() if {a, b} <= set(names)]
            return sum(st.lost for st in stats), sum(st.sent for st in stats)

        before = peer_links()
        misses0 = [s.exchange.stats.deadline_misses for s in t.services]
        await t.step(60)
        assert t.modes() == [Mode.HOVER] * 3
        misses = [
            s.exchange.stats.deadline_misses - m for s, m in zip(t.services, misses0, strict=True)
        ]
        assert all(m > 0 for m in misses), misses  # counted: the loss shows in status
        lost, sent = (now - then for now, then in zip(peer_links(), before, strict=True))
        assert 0.1 < lost / sent < 0.3  # of what was sent while the links were lossy

    run(body)


def _synchronous(t: Team) -> None:
    """Fly ``t`` on the paper's synchronous schedule (its deadlines and slow-link rule)."""
    ctl = dataclasses.replace(t.cfg.controller, schedule="synchronous")
    t.cfg = dataclasses.replace(t.cfg, controller=ctl)


def test_a_wire_slower_than_an_iteration_pipelines_the_consensus() -> None:
    """Synchronous schedule, 40 ms on every peer link: the vectors miss their
    iterations' deadlines, but tick k's last vectors arrive within tick k + 1 and are
    flown on there (the slow-link rule), so the team keeps flying past
    ``peer_late_s`` (it used to hold) and reports the misses.

    (In lockstep the clock stands still during a tick while the deadlines run in
    loop time, so a tick whose iterations all miss lasts about 80 ms of loop time:
    the delays here are relative to that, not to T. The three agents' ticks also
    share one event loop, so whether one vector beats its deadline depends on how
    long the other agents' solves held the loop: on a machine at half speed 263 of
    264 iterations missed. The test counts the misses, not that every one missed.)"""

    async def body(t: Team) -> None:
        _synchronous(t)
        await t.hover()
        _impair_peer_links(t, Impairment(delay_s=0.04))
        misses0 = [s.stats.missed_iterations for s in t.services]
        n = round(1.5 * t.cfg.safety.peer_late_s / t.period)
        await t.step(n)
        assert t.modes() == [Mode.HOVER] * 3
        for s, m0 in zip(t.services, misses0, strict=True):
            assert s.stats.missed_iterations - m0 >= n - 2  # the misses are counted
            assert s.exchange.in_time() == s.agent.neighbours  # ... yet flown on in time
            assert s.stats.consensus_residual_m < 0.01

    run(body)


def test_a_network_too_slow_for_the_deadlines_holds_the_team() -> None:
    """Synchronous schedule, 300 ms on every peer link (several lockstep ticks, see
    above): every vector is older than the previous tick's last one when it arrives,
    so the team holds instead of running ADMM on stale copies.

    (Pipelined ticks wait for nothing, so in lockstep 300 ms of loop time would be
    dozens of ticks of the manual clock and the statuses too would come "seconds"
    late: the pipelined case is the full stack's ``delay-50`` fault row.)"""

    async def body(t: Team) -> None:
        _synchronous(t)
        await t.hover()
        _impair_peer_links(t, Impairment(delay_s=0.3))
        late_s = t.cfg.safety.peer_late_s
        max_ticks = round(late_s / t.period) + 15
        ticks = await t.until(lambda: t.modes() == [Mode.HOLD] * 3, max_ticks, "slow network")
        assert ticks * t.period >= late_s  # heard all along: only the consensus check fires
        assert all("no consensus vector in time" in s.mission.reason for s in t.services)

    run(body)


def test_solver_injector_is_off_until_activated() -> None:
    with pytest.raises(ValueError, match="unknown fault 'nope'"):
        FaultInjector(["nope"])

    class Solver:
        def rti_step(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, StepInfo]:
            return w + 1.0, StepInfo(True, 1, 0.0)

    class Mpc:
        solver = Solver()

    mpc = Mpc()
    inj = FaultInjector(["solver-nan"])
    inj.install(mpc)
    w = np.zeros(4)
    assert np.array_equal(mpc.solver.rti_step(w, w)[0], np.ones(4))
    inj.set_active(True)
    out, info = mpc.solver.rti_step(w, w)
    assert np.all(np.isnan(out)) and info.ok and inj.injected == 1
    inj.set_active(False)
    assert np.array_equal(mpc.solver.rti_step(w, w)[0], np.ones(4))
    assert not FaultInjector([])  # nothing armed: nothing installed
