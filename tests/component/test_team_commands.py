"""Team commands in process (three services on the memory bus): all or nothing.

The operator-flow failures this guards against: one agent not getting or not
carrying out ``takeoff`` while the others lift the load without it; a robot
dropping out during the take-off while the others go on.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from onboard.control.mission import LiftDetector, Mode
from onboard.core.reference import descent_spec, make_trajectory
from onboard.io.ports import AutopilotError
from onboard.protocol import messages
from tests.component.test_service import KinematicVehicle, Team, run

pytestmark = pytest.mark.timeout(180)


class RefusingVehicle(KinematicVehicle):
    """An autopilot that refuses to arm (as PX4 does with a failing pre-arm check)."""

    arm_requests = 0

    async def arm(self) -> None:
        self.arm_requests += 1
        self.status_text = (self.clock.time(), "WARNING Arming denied: sensor fault (gyro)")
        raise AutopilotError("arm", "COMMAND_DENIED")


def test_agents_act_only_together_and_a_late_one_joins() -> None:
    """A command sent to two agents only: they accept and wait; nothing moves. The
    third accepting it later (a retry, within team_agree_s) completes the agreement."""

    async def body(t: Team) -> None:
        await t.ready()
        first = await t.command("arm", only=(0, 1))
        assert all(r.ok and "carried out once agents" in r.reason for r in first), first
        assert all("2 accepted it too" in r.reason for r in first), first
        await t.step(5)
        assert t.modes() == [Mode.IDLE] * 3 and not any(v.armed for v in t.vehicles)
        rid = t.services[0].mission.team_command[1]
        late = await t.command("arm", only=(2,), request_id=rid)
        assert late[0].ok
        await t.until(lambda: all(v.armed for v in t.vehicles), 10, "arming together")

    run(body)


def test_a_command_half_received_is_dropped_by_everyone() -> None:
    async def body(t: Team) -> None:
        await t.armed()
        await t.command("takeoff", only=(0, 1))  # agent 2 never hears it
        agree = t.cfg.safety.team_agree_s
        await t.step(round(1.5 * agree / t.period))
        assert t.modes() == [Mode.ARMED] * 3
        assert all(not v.in_air and v.setpoints == 0 for v in t.vehicles)
        dropped = [s.mission.notice(t.clock.time()) for s in t.services[:2]]
        assert all(n is not None and "agent 2 did not accept" in n for n in dropped), dropped

    run(body)


def test_an_autopilot_refusing_to_arm_lifts_nobody() -> None:
    async def body(t: Team) -> None:
        v = t.vehicles[2]
        t.vehicles[2] = RefusingVehicle(v.p, t.clock, v.system_id)
        await t.ready()
        assert all(r.ok for r in await t.command("arm"))
        # agent 2 gives up after its arm timeout; the others see it IDLE and disarm
        await t.until(
            lambda: "did not arm" in t.services[2].mission.reason, 30 * 8, "agent 2 gives up"
        )
        assert t.modes()[2] is Mode.IDLE
        assert "Arming denied: sensor fault" in t.services[2].mission.reason  # PX4's words
        refusing = t.vehicles[2]
        assert isinstance(refusing, RefusingVehicle)
        assert refusing.arm_requests <= 7  # asked once a second, not every tick
        await t.until(lambda: t.modes() == [Mode.IDLE] * 3, 30 * 3, "the others disarm")
        assert not any(x.armed for x in t.vehicles)
        replies = await t.command("takeoff")
        assert not any(r.ok for r in replies)
        await t.step(30)
        assert all(not x.in_air and x.setpoints == 0 for x in t.vehicles)

    run(body)


def test_a_robot_dropping_out_of_the_takeoff_makes_the_others_land() -> None:
    async def body(t: Team) -> None:
        await t.taking_off()
        await t.step(10)  # climbing, the cables not yet taut
        t.vehicles[1].armed = False  # PX4 disarmed robot 1 (a failsafe, a pilot, a crash)
        t.vehicles[1].in_air = False
        await t.until(
            lambda: t.modes()[0] is Mode.LANDING and t.modes()[2] is Mode.LANDING,
            round(1.5 / t.period),
            "the others give the take-off up",
        )
        for s in (t.services[0], t.services[2]):
            assert "take-off given up" in s.mission.reason
        heights = [float(x.p[2]) for x in t.vehicles]
        assert max(heights) < 1.0, heights  # well before the load (1 m lift) hangs from them

    run(body)


def test_an_agent_slow_to_judge_the_load_settled_follows_the_others_into_hover() -> None:
    """Agent 0's calm period needs 3 s more than the others' (as a MoCap occlusion that
    restarts one agent's and not another's): the others hover first, and agent 0,
    seeing the load lifted, follows them at once instead of holding the team up
    until they hold and the take-off is given up (a realistic line campaign's seed 3)."""

    async def body(t: Team) -> None:
        await t.armed()
        slow = t.services[0]
        safety = dataclasses.replace(t.cfg.safety, load_settled_s=t.cfg.safety.load_settled_s + 3.0)
        slow.lift = LiftDetector(safety, t.cfg.load.initial_position_m[2])
        assert all(r.ok for r in await t.command("takeoff")), t.modes()
        await t.until(lambda: Mode.HOVER in t.modes(), 30 * 30, "take-off")
        assert t.modes()[0] is Mode.TAKEOFF  # the others first
        await t.until(lambda: t.modes() == [Mode.HOVER] * 3, 10, "agent 0 follows")
        assert "judged it settled" in slow.mission.reason, slow.mission.reason
        await t.step(60)  # two seconds: nobody holds
        assert t.modes() == [Mode.HOVER] * 3, [s.mission.reason for s in t.services]

    run(body)


def test_two_robots_too_close_hold_the_team() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        # robot 1 is reported right beside robot 0 (its status): the guard trips
        gap = 0.5 * t.cfg.safety.min_separation_m
        t.vehicles[1].p = t.vehicles[0].p + np.array([gap, 0.0, 0.0])
        await t.until(lambda: all(m is Mode.HOLD for m in t.modes()), 20, "separation guard")
        reasons = [s.mission.reason for s in t.services]
        assert any("separation" in r for r in reasons), reasons

    # the in-process load follows the robots: squeezed together they tilt it, and the
    # tilt guard would hold the team first; this test is about the separation guard
    t = Team()
    t.cfg = dataclasses.replace(
        t.cfg, safety=dataclasses.replace(t.cfg.safety, max_load_tilt_deg=179.0)
    )
    run(body, t)


def test_a_robot_closing_fast_holds_the_team_before_it_is_too_close() -> None:
    """Robot 1 still 0.7 m from robot 0 (beyond min_separation_m) holds nobody; closing on
    it at 1.2 m/s it could not stop in time, so the team holds while it is still that far."""

    async def body(t: Team) -> None:
        await t.hover()
        p0 = t.vehicles[0].p.copy()
        toward = p0 - t.vehicles[1].p
        toward /= np.linalg.norm(toward)
        near = p0 - 0.7 * toward

        def place(speed_mps: float) -> None:
            t.vehicles[1].p, t.vehicles[1].v = near.copy(), speed_mps * toward

        for _ in range(30):  # a second at 0.7 m, at rest
            place(0.0)
            await t.step()
        assert t.modes() == [Mode.HOVER] * 3, [s.mission.reason for s in t.services]
        for _ in range(30):
            place(1.2)
            await t.step()
            if all(m is Mode.HOLD for m in t.modes()):
                break
        assert all(m is Mode.HOLD for m in t.modes()), t.modes()
        reasons = [s.mission.reason for s in t.services]
        assert any("0.70 m apart and closing to" in r for r in reasons), reasons

    run(body)


def test_killing_one_agent_stops_its_motors_and_holds_the_others() -> None:
    """``flycrane-gs kill --agent 1``: agent 1's autopilot gets flight termination once,
    its ABORT makes the others hold (PEER_STOPPED) instead of dragging the load on."""

    async def body(t: Team) -> None:
        await t.hover()
        await t.start_line([0.5, 0.0, 0.0], 5.0)
        await t.step(10)
        assert t.modes() == [Mode.TRACKING] * 3
        cmd = messages.Command(name="kill", request_id="k1")
        reply = messages.CommandReply.from_json(await t.services[1]._on_command(cmd.to_json()))
        assert reply.ok and reply.mode == "ABORT", reply
        await t.until(lambda: t.modes() == [Mode.HOLD, Mode.ABORT, Mode.HOLD], 15, "others hold")
        assert t.vehicles[1].kills == 1 and not t.vehicles[1].armed
        assert [v.kills for v in (t.vehicles[0], t.vehicles[2])] == [0, 0]
        assert all(v.armed for v in (t.vehicles[0], t.vehicles[2]))
        await t.step(30)
        assert t.vehicles[1].kills == 1  # a one-shot: not repeated every tick
        assert "kill" in t.services[1].mission.reason

    run(body)


def test_the_coordinated_landing_lowers_the_load_together_then_lands_beside_it() -> None:
    """``land`` with the ground station's descent: every agent lowers the load with the
    DNMPC (the cables stay on their circles: α near α^d), and once it rests each drone
    lands beside it (PX4's Land)."""

    async def body(t: Team) -> None:
        await t.hover()
        p, q = t.load_pose()
        spec = descent_spec(p, q, t.cfg.load.initial_position_m[2])
        start = t.clock.time() + 0.5
        replies = await t.command("land", trajectory=spec, start_time_s=start)
        assert all(r.ok for r in replies), replies
        await t.until(lambda: all(s.mission.lowering for s in t.services), 30, "lowering")
        alpha0 = t.alpha.copy()
        lowest = [float(v.p[2]) for v in t.vehicles]
        duration = make_trajectory(spec).duration_s
        await t.until(lambda: not any(s.mission.lowering for s in t.services), 30 * 12, "down")
        assert all(v.mode == "LAND" for v in t.vehicles)  # the autopilot's Land, each
        assert all(float(v.p[2]) < z - 0.5 for v, z in zip(t.vehicles, lowest, strict=True))
        np.testing.assert_allclose(t.alpha, alpha0, atol=0.1)  # the formation kept its shape
        assert t.p_load[2] == pytest.approx(t.cfg.load.initial_position_m[2], abs=0.05)
        assert duration >= 3.0

    run(body)


async def _lowered_together(t: Team, mode: Mode) -> None:
    """Every agent in ``mode`` on one descent, the DNMPC lowering the load, then each drone
    in PX4's Land beside the rested load."""
    await t.until(lambda: all(s.mission.lowering for s in t.services), 30 * 5, "lowering")
    assert t.modes() == [mode] * 3
    descents = [s.mission.descent for s in t.services]
    assert descents[0] is not None and descents.count(descents[0]) == 3  # one descent
    await t.until(lambda: not any(s.mission.lowering for s in t.services), 30 * 15, "down")
    assert t.modes() == [mode] * 3 and all(v.mode == "LAND" for v in t.vehicles)
    assert t.p_load[2] == pytest.approx(t.cfg.load.initial_position_m[2], abs=0.05)


def test_a_hold_that_times_out_lowers_the_load_together() -> None:
    """No ground station decides: the first agent whose HOLD times out computes the
    descent from the load it measures, the others follow it from its status."""
    t = Team()
    t.cfg = dataclasses.replace(t.cfg, safety=dataclasses.replace(t.cfg.safety, hold_timeout_s=2.0))

    async def body(t: Team) -> None:
        await t.hover()
        replies = await t.command("hold")
        assert all(r.ok for r in replies), replies
        await t.step(30)
        assert t.modes() == [Mode.HOLD] * 3
        await _lowered_together(t, Mode.LANDING)
        assert "safety.hold_timeout_s" in " ".join(s.mission.reason for s in t.services) or any(
            "hold_timeout_s" in tr.reason for s in t.services for tr in s.mission.transitions
        )

    run(body, t)


def test_abort_while_tracking_stops_and_lowers_the_load_together() -> None:
    """``flycrane-gs abort`` on a tracking team: every agent holds where it stops, then
    the DNMPC lowers the load from where the abort found it; ABORT stays latched."""

    async def body(t: Team) -> None:
        await t.hover()
        await t.start_line([0.5, 0.0, 0.0], 5.0)
        await t.step(30)
        assert t.modes() == [Mode.TRACKING] * 3
        p, q = t.load_pose()
        spec = descent_spec(p, q, t.cfg.load.initial_position_m[2])
        replies = await t.command("abort", trajectory=spec, start_time_s=t.clock.time() + 1.0)
        assert all(r.ok for r in replies), replies
        await _lowered_together(t, Mode.ABORT)
        for v in t.vehicles:  # PX4's Land touches down and disarms (the kinematic one does not)
            v.p[2], v.in_air, v.armed = 0.0, False, False
        await t.step(10)
        assert t.modes() == [Mode.ABORT] * 3  # latched until the next arm ...
        replies = await t.command("arm")  # ... which every agent carries out together
        assert all(r.ok for r in replies), replies
        await t.step(30)
        assert t.modes() == [Mode.ARMED] * 3

    run(body)
