"""The onboard service in process: three agents on the in-memory bus, stepped tick
by tick on a manual clock, each over a kinematic vehicle.

``KinematicVehicle`` is a **test double** of the autopilot port: the vehicle is
wherever its last setpoint put it (in the air once it leaves the ground). The
load pose is the least-squares solution of (4) for the vehicles' positions,
published as MoCap samples. That is enough to reach HOVER and exercise the
failsafes that need control over MoCap and the solver (docs/design.md §8).
"""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest

from onboard.control.mission import Mode
from onboard.control.preflight import PARAMS_FILE
from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.reference import TrajectorySpec
from onboard.core.solver import StepInfo
from onboard.io.bus.memory import MemoryNetwork
from onboard.io.ports import AutopilotError, AutopilotIdentity, VehicleTelemetry
from onboard.protocol import keys, messages
from onboard.service import OnboardService
from sitl.px4 import params as px4_params
from tests.helpers import team

pytestmark = pytest.mark.timeout(120)


class ManualClock:
    def __init__(self, t_s: float) -> None:
        self.t_s = t_s

    def time(self) -> float:
        return self.t_s

    async def sleep_until(self, t_s: float) -> None:
        self.t_s = max(self.t_s, t_s)


#: What a PX4 set up as docs/px4-setup.md says answers: its defaults and the file.
SET_UP_PX4 = {s.name: float(s.default) for s in px4_params.SPECS} | px4_params.read_params_file(
    str(PARAMS_FILE)
)


class KinematicVehicle:
    """Test double of :class:`onboard.io.ports.Autopilot` (see the module docstring).

    Its parameters are those of a PX4 set up for the team (:data:`SET_UP_PX4`); a
    parameter removed from :attr:`params` does not exist."""

    def __init__(self, p: np.ndarray, clock: ManualClock, system_id: int = 1) -> None:
        self.params = dict(SET_UP_PX4)
        self.system_id = system_id
        self.version = (1, 15, 2)
        self.p, self.v = p.astype(float), np.zeros(3)
        self.clock = clock
        self.armed = self.in_air = False
        self.mode = "HOLD"
        self.connected = True
        self.setpoints = 0
        self.offboard_requests = 0
        self.kills = 0
        #: Remaining charge as the autopilot reports it [%] (None: unknown).
        self.battery_pct: float | None = 100.0
        #: The autopilot's newest message (time, text), as MAVSDK hands it on.
        self.status_text: tuple[float, str] | None = None
        #: How old the telemetry is when it is read (a busy computer) [s].
        self.telemetry_age_s = 0.0

    async def connect(self, timeout_s: float) -> None:
        self.connected = True

    def telemetry(self) -> VehicleTelemetry:
        age = self.telemetry_age_s
        return VehicleTelemetry(
            self.clock.time() - age, self.p - age * self.v, self.v.copy(), quat.IDENTITY.copy(),
            self.armed, self.in_air, self.mode, True, self.status_text, self.battery_pct,
        )  # fmt: skip

    async def arm(self) -> None:
        self.armed = True

    async def disarm(self) -> None:
        self.armed = False

    async def kill(self) -> None:
        self.kills += 1
        self.armed = False

    async def set_setpoint(
        self, position_m: np.ndarray, velocity_mps: np.ndarray, a: np.ndarray, yaw_rad: float
    ) -> None:
        assert np.all(np.isfinite(position_m)) and np.all(np.isfinite(velocity_mps))
        self.p, self.v = np.array(position_m, dtype=float), np.array(velocity_mps, dtype=float)
        self.in_air = self.in_air or self.p[2] > 0.05
        self.setpoints += 1

    async def start_offboard(self) -> None:
        self.offboard_requests += 1
        self.mode = "OFFBOARD"

    async def hold(self) -> None:
        self.mode = "HOLD"

    async def land(self) -> None:
        self.mode = "LAND"

    async def forward_vision(self, t_s: float, p: np.ndarray, q: np.ndarray) -> None:
        pass

    async def read_param(self, name: str, integer: bool) -> float:
        spec = px4_params.BY_NAME.get(name)
        if name not in self.params or spec is None:
            raise AutopilotError(f"param {name}", "DOES_NOT_EXIST")
        if integer != (spec.type is px4_params.ParamType.INT32):
            raise AutopilotError(f"param {name}", "WRONG_TYPE")
        return self.params[name]

    async def identity(self) -> AutopilotIdentity:
        return AutopilotIdentity(self.system_id, self.version)

    async def close(self) -> None:
        self.connected = False


class Team:
    """Three services, their vehicles, the bus and a MoCap publisher."""

    def __init__(self) -> None:
        self.cfg = team(3)
        self.clock = ManualClock(1_800_000_000.0)
        self.circles = model.team_circles(self.cfg)
        alpha = np.full(3, self.cfg.controller.alpha_nominal_rad)
        # on the ground beside the resting load: below its nominal lifted position
        self.p_load = np.array(self.cfg.load.initial_position_m, dtype=float)
        self.q_load = quat.IDENTITY.copy()
        self.alpha = alpha
        starts = model.robot_positions(self.circles, self.p_load, self.q_load, alpha)
        starts[:, 2] = 0.0
        self.vehicles = [KinematicVehicle(p, self.clock, i + 1) for i, p in enumerate(starts)]
        self.services: list[OnboardService] = []
        self.mocap_on = True
        #: A ground station's heartbeat (groundstation.heartbeat) goes out every 0.5 s.
        self.gs_on = True
        self.period = 1.0 / self.cfg.controller.rate_hz
        self.tick = round(self.clock.time() / self.period)

    async def start(self) -> None:
        self.net = MemoryNetwork()
        self.mocap = self.net.bus("mocap")
        for i, v in enumerate(self.vehicles):
            bus = self.net.bus(f"agent{i}")
            s = OnboardService(self.cfg, i, v, bus, self.clock)
            s.start_io()
            self.services.append(s)

    def load_pose(self) -> tuple[np.ndarray, np.ndarray]:
        robots = np.array([v.p for v in self.vehicles])
        if min(r[2] for r in robots) < 0.5:  # cables slack: the load rests on the ground
            return self.p_load, self.q_load
        self.p_load, self.q_load, self.alpha = model.load_pose_from_robots(
            self.circles, robots, self.p_load, self.q_load, self.alpha
        )
        return self.p_load, self.q_load

    def publish_load(self, t_capture: float, p: np.ndarray, q: np.ndarray) -> None:
        """The load's MoCap sample, captured at ``t_capture``, on the bus."""
        sample = messages.PoseSample(t_s=t_capture, p=p, q=q)
        self.mocap.publish(keys.mocap_key(self.cfg.name, "load"), sample.to_json())

    async def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.tick += 1
            t = self.tick * self.period
            self.clock.t_s = t
            if self.mocap_on:
                self.publish_load(t - 0.01, *self.load_pose())
            if self.gs_on and self.tick % 15 == 0:
                beat = messages.GsHeartbeat(t_s=t, source="test")
                self.mocap.publish(keys.gs_heartbeat_key(self.cfg.name), beat.to_json())
            if self.tick % 3 == 0:  # the services' 10 Hz status (their publisher task)
                for s in self.services:
                    s.bus.publish(keys.status_key(self.cfg.name, s.index), s.status(t))
            await asyncio.sleep(0.002)  # let the bus deliver
            await asyncio.gather(*(s.tick(self.tick, t) for s in self.services))

    async def command(
        self,
        name: str,
        *,
        only: tuple[int, ...] | None = None,
        request_id: str | None = None,
        **kw: Any,
    ) -> list[messages.CommandReply]:
        """``name`` to every agent (or ``only`` these) with one request id, as the ground
        station sends a team command (each agent acts once every other one accepted it)."""
        rid = request_id or uuid.uuid4().hex[:8]
        cmd = messages.Command(name=name, request_id=rid, **kw)  # type: ignore[arg-type]
        out = []
        for s in self.services:
            if only is None or s.index in only:
                out.append(messages.CommandReply.from_json(await s._on_command(cmd.to_json())))
        return out

    async def start_line(
        self, offset_m: list[float], duration_s: float
    ) -> tuple[TrajectorySpec, float]:
        """Command a line from the load's position to ``offset_m`` past it, two ticks
        from now; every agent must accept. Returns the spec and its start time."""
        p0 = self.p_load.copy()
        spec = TrajectorySpec(
            "line",
            {
                "start_m": p0.tolist(),
                "end_m": (p0 + np.array(offset_m)).tolist(),
                "duration_s": duration_s,
            },
        )
        start = self.clock.time() + 2 * self.period
        replies = await self.command("start", trajectory=spec, start_time_s=start)
        assert all(r.ok for r in replies), replies
        return spec, start

    def modes(self) -> list[Mode]:
        return [s.mission.mode for s in self.services]

    async def until(self, pred: Callable[[], bool], max_ticks: int, what: str) -> int:
        for k in range(max_ticks):
            if pred():
                return k
            await self.step()
        raise AssertionError(f"{what}: modes {self.modes()}")

    async def stays_put(self, ticks: int = 10) -> None:
        """Over ``ticks`` more ticks no vehicle moves."""
        rest = [v.p.copy() for v in self.vehicles]
        await self.step(ticks)
        for v, p in zip(self.vehicles, rest, strict=True):
            np.testing.assert_allclose(v.p, p, atol=1e-12)

    async def ready(self) -> None:
        """Start the services; a ground station heard, the load seen, the pre-flight
        passed on every agent (``arm`` needs it)."""
        await self.start()
        await self.step(15)
        replies = await self.command("preflight")
        assert all(r.ok for r in replies), [r.reason for r in replies]

    async def armed(self) -> None:
        """Start the services and arm the team."""
        await self.ready()
        assert self.modes() == [Mode.IDLE] * 3
        assert all(r.ok for r in await self.command("arm"))
        await self.until(lambda: all(v.armed for v in self.vehicles), 10, "arming")
        await self.step()  # the mission sees the armed telemetry

    async def taking_off(self) -> None:
        """Start, arm and take off: every agent in TAKEOFF."""
        await self.armed()
        assert all(r.ok for r in await self.command("takeoff"))
        await self.until(lambda: self.modes() == [Mode.TAKEOFF] * 3, 10, "take-off")

    async def hover(self) -> None:
        await self.armed()
        assert all(r.ok for r in await self.command("takeoff")), self.modes()
        await self.until(lambda: self.modes() == [Mode.HOVER] * 3, 30 * 30, "take-off")
        await self.step(15)
        assert self.modes() == [Mode.HOVER] * 3


def run(test: Callable[[Team], Awaitable[None]], team: Team | None = None) -> None:
    """``test`` on ``team`` (default: a new :class:`Team`); its services stop after."""

    async def main() -> None:
        t = Team() if team is None else team
        try:
            await test(t)
        finally:
            for s in t.services:
                s.stop_io()

    asyncio.run(main())


def test_illegal_command_is_refused_and_changes_nothing() -> None:
    async def body(t: Team) -> None:
        await t.start()
        await t.step()
        replies = await t.command("takeoff")
        assert not any(r.ok for r in replies)
        assert all("takeoff" in r.reason or "ARMED" in r.reason for r in replies), replies
        assert t.modes() == [Mode.IDLE] * 3
        bad = await t.services[0]._on_command(b'{"kind": "command", "name": 3}')
        assert not messages.CommandReply.from_json(bad).ok
        assert t.services[0].bad_messages["command"] == 1

    run(body)


def test_a_status_places_its_robot_at_the_status_time_not_the_telemetry_time() -> None:
    """Telemetry read 0.2 s late of a robot moving at 1 m/s: the status carries the
    position to its own time, so that a peer does not judge separation from where the
    robot was (a false separation HOLD on a busy machine); older than 0.5 s: left out."""

    async def body(t: Team) -> None:
        await t.start()
        v = t.vehicles[0]
        v.v = np.array([1.0, 0.0, 0.0])
        v.telemetry_age_s = 0.2
        await t.step()
        now = t.clock.time()
        status = messages.AgentStatus.from_json(t.services[0].status(now))
        assert status.t_s == now and status.robot_p is not None
        np.testing.assert_allclose(status.robot_p, v.p, atol=1e-9)
        v.telemetry_age_s = 0.6
        await t.step()
        status = messages.AgentStatus.from_json(t.services[0].status(t.clock.time()))
        assert status.robot_p is None and status.robot_v is None

    run(body)


def test_mocap_dropout_sends_the_team_to_hold() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        t.mocap_on = False
        timeout = t.cfg.safety.mocap_timeout_s
        ticks = await t.until(lambda: t.modes() == [Mode.HOLD] * 3, 60, "mocap dropout")
        assert (ticks - 2) * t.period <= timeout + 0.1
        assert all("mocap_stale" in s.mission.reason for s in t.services)
        held = [v.p.copy() for v in t.vehicles]
        await t.step(10)  # HOLD from hover: stops within a tick (mm/s), then holds
        for v, p in zip(t.vehicles, held, strict=True):
            np.testing.assert_allclose(v.p, p, atol=1e-4)
            assert not v.v.any()
        await t.stays_put()

    run(body)


def test_a_short_mocap_gap_rides_through_on_the_plan() -> None:
    """A 0.3 s gap (the fault matrix's row) outlasts the estimator's extrapolation: the
    agents keep flying on the plan's prediction of the load, setpoints keep
    coming, nobody leaves HOVER, and the estimate takes over again after."""

    async def body(t: Team) -> None:
        await t.hover()
        gap = 0.3
        assert t.services[0].estimator.max_extrapolation_s < gap < t.cfg.safety.mocap_timeout_s
        sent = [v.setpoints for v in t.vehicles]
        t.mocap_on = False
        await t.step(round(gap / t.period))
        assert t.modes() == [Mode.HOVER] * 3
        bridged = [s.stats.bridged_ticks for s in t.services]
        # ticks past the 0.1 s extrapolation (the last sample is 10 ms old at the gap's start)
        assert all(b >= round((gap - 0.11) / t.period) for b in bridged), bridged
        assert all(
            v.setpoints - n >= round(gap / t.period) - 1
            for v, n in zip(t.vehicles, sent, strict=True)
        )
        t.mocap_on = True
        await t.step(10)
        assert t.modes() == [Mode.HOVER] * 3
        # the window needs min_samples fresh samples before the estimate is back
        after = [s.stats.bridged_ticks for s in t.services]
        limit = t.services[0].estimator.min_samples
        assert all(0 <= a - b <= limit for a, b in zip(after, bridged, strict=True)), (
            bridged,
            after,
        )
        await t.step(5)
        assert [s.stats.bridged_ticks for s in t.services] == after
        assert all(np.isfinite(v.p).all() for v in t.vehicles)

    run(body)


def test_hold_while_tracking_brakes_to_a_stop_then_holds() -> None:
    """A hold command mid-line: each robot's setpoints slow down at
    ``safety.hold_decel_mps2`` along its velocity (never a jump to zero) and
    come to rest at the stopping point, where they stay."""

    async def body(t: Team) -> None:
        await t.hover()
        await t.start_line([3.0, 0.0, 0.0], 4.0)
        await t.step(round(2.0 / t.period))  # mid-line, near top speed
        assert t.modes() == [Mode.TRACKING] * 3
        v_hold = [v.v.copy() for v in t.vehicles]
        assert min(float(np.linalg.norm(v)) for v in v_hold) > 0.5
        assert all(r.ok for r in await t.command("hold"))
        decel = t.cfg.safety.hold_decel_mps2
        speeds: list[list[float]] = []
        for _ in range(round(1.5 * 1.2 / decel / t.period)):
            await t.step()
            speeds.append([float(np.linalg.norm(v.v)) for v in t.vehicles])
        assert t.modes() == [Mode.HOLD] * 3
        sp = np.array(speeds)
        # first HOLD tick: the speed it had, then down by decel·period a tick, to rest
        np.testing.assert_allclose(sp[0], [np.linalg.norm(v) for v in v_hold], atol=0.2)
        steps = np.diff(sp, axis=0)
        assert np.all(steps <= 1e-9), steps.max()
        assert np.all(steps >= -decel * t.period * (1 + 1e-5)), steps.min(axis=1)
        assert np.all(sp[-1] == 0.0)
        await t.stays_put()

    run(body)


def test_non_finite_solver_output_reuses_the_plan_then_holds() -> None:
    async def body(t: Team) -> None:
        await t.hover()
        broken = t.services[0].agent.mpc
        inner = broken.solver

        class NanSolver:
            def __getattr__(self, name: str) -> Any:  # bounds, layout: the real solver's
                return getattr(inner, name)

            def rti_step(
                self, w: np.ndarray, p: np.ndarray, *_: Any
            ) -> tuple[np.ndarray, StepInfo]:
                return np.full_like(w, np.nan), StepInfo(True, 1, float("nan"))

        broken.solver = NanSolver()  # type: ignore[assignment]
        sent_before = t.vehicles[0].setpoints
        reuse = t.cfg.safety.plan_reuse_s
        await t.step(int(0.5 * reuse / t.period))
        assert t.services[0].mission.mode is Mode.HOVER  # rides on the shifted plan
        assert t.vehicles[0].setpoints > sent_before
        assert np.all(np.isfinite(t.vehicles[0].p))
        await t.until(lambda: t.modes()[0] is Mode.HOLD, 30, "solver failure")
        assert "solver_failed" in t.services[0].mission.reason
        # nothing non-finite ever reached the wire or the autopilot
        for s in t.services[1:]:
            assert s.exchange.decoder.counters["non_finite"] == 0

    run(body)


def test_a_mocap_clock_behind_is_named_and_the_team_holds() -> None:
    """The MoCap computer's clock 0.3 s behind the agents': every pose arrives 0.31 s
    after its capture time. The agents hold within mocap_timeout_s instead of flying on
    the plan's prediction of the load, and name the offset in their status once the
    last poses of the clock in step have left the estimate's 1 s window."""

    async def body(t: Team) -> None:
        await t.hover()
        real = t.publish_load
        t.publish_load = lambda t_capture, p, q: real(t_capture - 0.3, p, q)  # type: ignore[method-assign]
        timeout = t.cfg.safety.mocap_timeout_s
        ticks = await t.until(lambda: t.modes() == [Mode.HOLD] * 3, 60, "mocap clock behind")
        assert (ticks - 2) * t.period <= timeout + 0.1
        assert all("mocap_stale" in s.mission.reason for s in t.services)
        await t.step(round(1.0 / t.period))  # the in-step poses leave the 1 s window
        for s in t.services:
            status = messages.AgentStatus.from_json(s.status(t.clock.time()))
            (alert,) = [a for a in status.alerts if a.startswith("mocap_clock")]
            assert "arrive >= 310 ms after their capture time" in alert, alert

    run(body)


def test_the_autopilots_messages_reach_the_status_oldest_first() -> None:
    """PX4's STATUSTEXT, as MAVSDK hands on the newest one: each new message is kept
    once, and the status carries the last few for the monitor."""

    async def body(t: Team) -> None:
        await t.start()
        v, s = t.vehicles[0], t.services[0]
        first = (t.clock.time(), "CRITICAL Preflight Fail: ekf2 missing data")
        v.status_text = first
        await t.step(3)  # read on every tick, kept once
        second = (t.clock.time(), "WARNING Arming denied: throttle above center")
        v.status_text = second
        await t.step()
        status = messages.AgentStatus.from_json(s.status(t.clock.time()))
        assert status.autopilot_texts == (first, second)
        for k in range(10):
            v.status_text = (t.clock.time() + k, f"INFO message {k}")
            await t.step()
        status = messages.AgentStatus.from_json(s.status(t.clock.time()))
        assert [text for _, text in status.autopilot_texts] == [
            f"INFO message {k}" for k in range(5, 10)
        ]

    run(body)


def test_arm_is_refused_while_two_drones_stand_in_each_others_place() -> None:
    """Drones 0 and 1 put down in each other's place would cross during take-off: both
    refuse ``arm`` naming the place they stand at, so the team does not arm. Put back
    (within max_stand_offset_m of their places), the team arms."""

    async def body(t: Team) -> None:
        await t.ready()
        v0, v1 = t.vehicles[0], t.vehicles[1]
        home0, home1 = v0.p.copy(), v1.p.copy()
        v0.p, v1.p = home1.copy(), home0.copy()
        await t.step()
        replies = await t.command("arm")
        assert [r.ok for r in replies] == [False, False, True]
        assert "drone 0 stands" in replies[0].reason and "at robot 1's place" in replies[0].reason
        assert "at robot 0's place" in replies[1].reason
        await t.step(40)
        assert not any(v.armed for v in t.vehicles)
        v0.p, v1.p = home0 + np.array([0.2, 0.1, 0.0]), home1.copy()  # 0.22 m: within 0.3
        await t.step()
        assert all(r.ok for r in await t.command("preflight"))
        assert all(r.ok for r in await t.command("arm"))
        await t.until(lambda: all(v.armed for v in t.vehicles), 10, "arming")

    run(body)


def test_arm_is_refused_without_a_load_pose_to_check_the_places_against() -> None:
    async def body(t: Team) -> None:
        t.mocap_on = False
        await t.start()
        await t.step(15)
        replies = await t.command("arm")
        assert not any(r.ok for r in replies)
        assert all("no fresh load pose" in r.reason for r in replies)

    run(body)


def test_a_short_occlusion_of_the_resting_load_does_not_fail_the_preflight() -> None:
    """The load lies still on the ground: its pose last seen 0.3 s ago (within
    ``safety.mocap_timeout_s``) is where it lies; one seen 0.6 s ago is not fresh."""

    async def body(t: Team) -> None:
        await t.start()
        await t.step(15)
        t.mocap_on = False
        await t.step(9)  # 0.3 s without a load pose
        replies = await t.command("preflight")
        assert all(r.ok for r in replies), [r.reason for r in replies]
        t.publish_load(t.clock.t_s - 0.01, t.p_load, t.q_load)  # one pose after the gap:
        await t.step(1)  # too few in the window to fit a twist, enough to tell where it lies
        assert all(s.estimator.estimate(t.clock.t_s) is None for s in t.services)
        replies = await t.command("preflight")
        assert all(r.ok for r in replies), [r.reason for r in replies]
        await t.step(18)
        replies = await t.command("preflight")
        assert not any(r.ok for r in replies)
        assert all("no fresh load pose" in str(r.checks) for r in replies)

    run(body)


def test_arm_is_refused_while_the_load_lies_away_from_where_the_team_lifts_it() -> None:
    """TAKEOFF flies to the places over ``load.initial_position_m``: with the load put
    down 0.5 m away the team would fly sideways with it on its cables."""

    async def body(t: Team) -> None:
        t.p_load = t.p_load + np.array([0.5, 0.0, 0.0])
        await t.start()
        await t.step(15)
        replies = await t.command("arm")
        assert not any(r.ok for r in replies)
        assert all("the load lies 0.50 m from where the team lifts it" in r.reason for r in replies)

    run(body)


def test_arm_needs_a_passed_preflight_on_the_current_link_or_force(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """No pre-flight: every agent refuses ``arm``. A PX4 not set up (drone 1's
    COM_RC_OVERRIDE at PX4's default) fails its pre-flight naming the parameter and
    refuses ``arm``, so the team does not arm; ``arm --force`` arms it, logged. A link
    that drops takes the passed pre-flight with it."""

    async def body(t: Team) -> None:
        await t.start()
        await t.step(15)
        replies = await t.command("arm")
        assert all("no passed pre-flight" in r.reason for r in replies), replies
        t.vehicles[1].params["COM_RC_OVERRIDE"] = 1
        replies = await t.command("preflight")
        assert [r.ok for r in replies] == [True, False, True]
        assert replies[1].reason == "failed: COM_RC_OVERRIDE"
        row = next(c for c in replies[1].checks if c[0] == "COM_RC_OVERRIDE")
        assert row[2:] == ("1", False) and "override during offboard mode" in row[1]
        assert len(replies[0].checks) == len(replies[1].checks) >= 19
        replies = await t.command("arm")
        assert [r.ok for r in replies] == [True, False, True]
        await t.step(40)
        assert not any(v.armed for v in t.vehicles)
        with caplog.at_level("WARNING", logger="onboard.service"):
            assert all(r.ok for r in await t.command("arm", force=True))
        assert "arm FORCED without a passed pre-flight" in caplog.text
        await t.until(lambda: all(v.armed for v in t.vehicles), 10, "arming")
        await t.command("abort")  # back on the ground, disarmed

    run(body)


def test_a_dropped_link_voids_the_preflight_and_an_unlinked_agent_says_so() -> None:
    async def body(t: Team) -> None:
        await t.ready()
        v = t.vehicles[0]
        v.connected = False
        await t.step(3)
        v.connected = True  # the link is back: maybe another PX4, or a rebooted one
        await t.step(3)
        replies = await t.command("arm")
        assert [r.ok for r in replies] == [False, True, True]
        assert "no passed pre-flight" in replies[0].reason
        v.connected = False
        await t.step(3)
        (reply,) = await t.command("preflight", only=(0,))
        assert not reply.ok and reply.checks == (
            ("autopilot link", "connected", "no autopilot heard", False),
        )

    run(body)


def test_the_preflight_judges_the_stand_after_its_reads_not_before() -> None:
    """Reading the parameters takes time (a round trip each) while MoCap poses keep
    coming: the stand check must use the load estimate at its end, not at the request
    (the estimator refuses a time it has moved past by more than its 0.1 s)."""

    async def body(t: Team) -> None:
        await t.start()
        await t.step(15)
        for v in t.vehicles:
            original = v.read_param

            async def slow(name: str, integer: bool, original: Any = original) -> float:
                t.clock.t_s += 0.02  # 14 reads: 0.28 s, MoCap at 50 Hz meanwhile
                t.publish_load(t.clock.t_s - 0.01, t.p_load, t.q_load)
                await asyncio.sleep(0.002)
                return float(await original(name, integer))

            v.read_param = slow  # type: ignore[method-assign]
        replies = await t.command("preflight")
        assert all(r.ok for r in replies), [r.reason for r in replies]

    run(body)
