"""The per-drone onboard service (docs/design.md §1, §5–§8): asyncio around the sans-IO core.

One :class:`OnboardService` per drone. It owns robot i's
:class:`~onboard.control.agent.DistributedAgent` (or, with ``controller.kind =
"centralized"``, its :class:`~onboard.control.central.CentralizedAgent`), the
:class:`~onboard.control.mission.Mission` state machine and the
:class:`~onboard.control.supervisor.Supervisor`, and drives
them from three IO ports (:mod:`onboard.io.ports`): the autopilot, the team bus
and the shared clock. Per control tick k (starting at k·T on the shared clock):

1. read the newest autopilot telemetry and the load estimate (MoCap, latency
   compensated), feed mission events and the supervisor;
2. execute the mission's intent: arm / take-off ramp / DNMPC / hold / land;
3. for the DNMPC: K ADMM iterations, each a primal step (16), one consensus
   message out, the neighbours' messages in (deadline and stale policy of
   :mod:`onboard.control.exchange`), the dual update (17); the centralized baseline
   instead solves (8) once, exchanges nothing and watches its peers' status;
4. stream the setpoint (p, v, a from the plan at the time it applies).

Status (10 Hz) and plan (5 Hz) are published beside the loop; commands
arrive on the ``agent/<i>/cmd`` queryable. Nothing here blocks the loop for
longer than one primal solve (≈ 1 ms); no bad input reaches the control loop
(every decoder validates and counts).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from onboard.config import TeamConfig
from onboard.control import preflight
from onboard.control.central import make_agent
from onboard.control.exchange import ConsensusExchange, apply_policy
from onboard.control.mission import Intent as MissionIntent
from onboard.control.mission import IntentKind, LiftDetector, Mission, Mode, takeoff_targets
from onboard.control.supervisor import Supervisor
from onboard.control.tick import DnmpcTick
from onboard.core import admm, arena, formation, model
from onboard.core import quaternion as quat
from onboard.core.brake import Brake
from onboard.core.estimator import LoadEstimate, LoadEstimator, agent_measurement
from onboard.core.reference import Trajectory, TrajectorySpec, make_trajectory
from onboard.core.solver import SolverOptions
from onboard.io.ports import Autopilot, AutopilotError, Bus, Clock, Subscription, VehicleTelemetry
from onboard.protocol import codec, keys, messages

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

_Msg = TypeVar("_Msg")

#: Speed of the take-off ramp from the ground to the lifted configuration [m/s].
TAKEOFF_SPEED_MPS = 0.3
#: Commands carried out once per intent; a refused one is asked again after
#: ONE_SHOT_RETRY_S, not every tick (PX4 answers each with a STATUSTEXT) [s].
ONE_SHOT = frozenset({IntentKind.ARM, IntentKind.DISARM, IntentKind.KILL, IntentKind.LAND})
ONE_SHOT_RETRY_S = 1.0
#: An autopilot message this recent explains a flight-mode change (PX4 sends its
#: message with the change; the mode arrives with the next 1 Hz heartbeat) [s].
STATUS_TEXT_RECENT_S = 3.0
#: How many of the autopilot's messages the status carries.
AUTOPILOT_TEXTS = 5
STATUS_PERIOD_S = 0.1
#: Share of the control period the ADMM iterations may use; the rest is for
#: sending the setpoint and for scheduling jitter.
TICK_BUDGET = 0.9
PLAN_PERIOD_S = 0.2
#: Period of the event-loop lag probe [s].
LAG_PROBE_S = 0.01
#: Decimals of the consensus vectors in the tick log (1 µm, µm/s, µrad/s): writing
#: JSON's 17 digits of the own and two neighbours' vectors took 0.2 ms a tick.
LOG_DECIMALS = 6
#: A ``layout_mismatch`` alert stays in status this long after the last such message [s].
LAYOUT_ALERT_S = 5.0
#: A robot position (a peer's status) older than this is not used by the formation
#: guards and the separation cap [s].
POSITION_MAX_AGE_S = 0.5
#: Modes in which the formation guards (separation, α) act.
GUARDED_MODES = frozenset({Mode.TAKEOFF, Mode.HOVER, Mode.TRACKING})
#: Modes in which the load's tilt is judged (LOAD_TILT, LOAD_TIPPED).
TILT_MODES = frozenset({Mode.HOVER, Mode.TRACKING, Mode.HOLD})


@dataclass
class TickStats:
    """Figures of the last ticks, for status and the benchmarks."""

    ticks: int = 0
    late_ticks: int = 0
    #: The last DNMPC tick's primal solves: wall time, and CPU time of the loop's thread.
    solve_ms: float = 0.0
    solve_cpu_ms: float = 0.0
    iterations: int = 0
    #: Tick start → setpoint sent [s], last 1000 ticks.
    latency_s: list[float] = field(default_factory=list)
    #: Scheduling lag of the tick start [s], last 1000 ticks.
    lag_s: list[float] = field(default_factory=list)
    consensus_residual_m: float = 0.0
    #: DNMPC ticks run, and ADMM iterations in them that missed a deadline.
    dnmpc_ticks: int = 0
    missed_iterations: int = 0
    #: Longest event-loop stall seen by the lag probe since the last tick log [s].
    loop_lag_max_s: float = 0.0
    #: Longest stretch of the tick's own work between two awaits, in CPU time of
    #: the loop's thread (what our code holds the loop for, whatever the OS does) [s].
    block_max_s: float = 0.0
    #: DNMPC ticks flown on the plan's prediction of the load (MoCap gap).
    bridged_ticks: int = 0
    #: Setpoints clamped to the arena.
    clamped_setpoints: int = 0

    def push(self, latency_s: float, lag_s: float) -> None:
        self.latency_s.append(latency_s)
        self.lag_s.append(lag_s)
        del self.latency_s[:-1000], self.lag_s[:-1000]


class OnboardService:
    """Robot ``index``'s DNMPC service on IO ports."""

    def __init__(
        self,
        team: TeamConfig,
        index: int,
        autopilot: Autopilot,
        bus: Bus,
        clock: Clock,
        *,
        solver_options: SolverOptions | None = None,
        tick_log: Any = None,
        notify: Callable[..., None] | None = None,
        forward_vision: bool = False,
        system_id: int | None = None,
    ) -> None:
        self.team = team
        self.index = index
        #: The MAVLink system id this drone's autopilot must have (pre-flight).
        self.system_id = index + 1 if system_id is None else system_id
        self.autopilot = autopilot
        self.bus = bus
        self.clock = clock
        self.tick_log = tick_log
        self.forward_vision = forward_vision
        self._vision_tasks: set[asyncio.Task[None]] = set()
        self._notify = notify or (lambda **_: None)
        c = team.controller
        self.period_s = 1.0 / c.rate_hz
        self.circle = model.team_circles(team)[index]
        self.agent = make_agent(team, index, solver_options)  # controller.kind selects
        #: The sans-IO part of the DNMPC ticks (warm start, measurement, setpoint).
        self.dnmpc = DnmpcTick(team, self.agent, self.circle)
        #: Distributed mode: consensus exchange with the neighbours; centralized: none.
        self._consensus = c.kind == "distributed"
        log.info("agent %d: %s controller", index, c.kind)
        now = clock.time()
        self.mission = Mission(team, index, now)
        self._logged_transition: object = None
        # a neighbour's iterations still arrive in time while its clock lags ours by less
        skew_tolerance = TICK_BUDGET * self.period_s - c.iterations_per_tick * (
            team.safety.iteration_deadline_s
        )
        self._team = tuple(j for j in range(team.n_robots) if j != index)
        self.estimator = LoadEstimator()
        self.supervisor = Supervisor(
            team.safety,
            self.agent.neighbours,
            now,
            skew_tolerance_s=max(1e-3, skew_tolerance),
            team=self._team,
            arena_margin_m=team.arena.margin_m,
            # what the estimator refuses (future) or does not fly on (past)
            mocap_clock_bounds_s=(
                -self.estimator.max_future_s,
                self.estimator.max_extrapolation_s,
            ),
        )
        self.circles = model.team_circles(team)
        #: Where every robot takes off to (above where it must stand at ``arm``).
        self._takeoff_spots = takeoff_targets(team)
        #: Where every robot is: own autopilot, the others' statuses (10 Hz).
        self.positions = formation.RobotPositions(team.n_robots, POSITION_MAX_AGE_S)
        self.lift = LiftDetector(team.safety, team.load.initial_position_m[2])
        self.exchange = ConsensusExchange(
            codec.ConsensusDecoder.for_agent(team, index),
            self.agent.neighbours,
            c.iterations_per_tick,
        )
        self._consensus_arrived = asyncio.Event()
        self.team_hash = codec.team_hash(team)
        self.stats = TickStats()
        self.bad_messages: dict[str, int] = {}
        self._subs: list[Subscription] = []
        self._executed: MissionIntent | None = None
        self._ramp: tuple[float, Trajectory] | None = None
        #: TAKEOFF: OFFBOARD was requested (once per take-off; docs/design.md §8).
        self._offboard_requested = False
        #: When a refused one-shot command may be asked again (ONE_SHOT_RETRY_S).
        self._retry_after_s: dict[IntentKind, float] = {}
        #: HOLD: the intent it serves, when it began, the stop (:meth:`_hold_step`).
        self._brake: tuple[MissionIntent, float, Brake] | None = None
        self._announced: tuple[Mode, tuple[str, str], object] | None = None
        self._yaw_rad = 0.0
        self._tick = 0
        self._connected = False
        self._last_telemetry: VehicleTelemetry | None = None
        #: The autopilot's last messages (STATUSTEXT), oldest first.
        self._autopilot_texts: deque[tuple[float, str]] = deque(maxlen=AUTOPILOT_TEXTS)
        #: The last tick's timings after its start k·T [s]: the loop ran it, its inputs
        #: were ready for the first solve, then per iteration (vector sent, everyone heard).
        self._started_s = 0.0
        self._prepared_s = 0.0
        self._timeline: list[float] = []
        self._logged_mode: Mode | None = None
        #: This drone's newest MoCap pose (``mocap/uav<i>``) and its arrival time.
        self._own_pose: tuple[float, messages.PoseSample] | None = None
        #: The last pre-flight passed, on this autopilot link (``arm`` needs it).
        self._preflight_passed = False
        self._layout_mismatch_s: float | None = None  # last consensus with another team hash
        self._cpu_mark: tuple[int, float] | None = None  # (tick, process CPU s) last logged

    # -- wiring -----------------------------------------------------------------
    def start_io(self) -> None:
        """Subscriptions, the command queryable and the liveliness token."""
        name = self.team.name
        self._subs.append(self.bus.subscribe(keys.mocap_key(name, "load"), self._on_mocap))
        own = keys.mocap_key(name, f"uav{self.index}")
        self._subs.append(self.bus.subscribe(own, self._on_own_pose))
        if self._consensus:
            for j in self.agent.neighbours:
                key = keys.consensus_key(name, j)
                self._subs.append(self.bus.subscribe(key, self._on_consensus))
        for j in self._team:  # every agent: the team flies together or not at all
            self._subs.append(self.bus.subscribe(keys.status_key(name, j), self._on_status))
        self._subs.append(self.bus.subscribe(keys.gs_heartbeat_key(name), self._on_gs_heartbeat))
        self._subs.append(self.bus.serve(keys.cmd_key(name, self.index), self._on_command))
        self._subs.append(self.bus.liveliness(keys.alive_key(name, self.index)))
        for j in self._team:  # an agent whose process dies is lost at once
            self._subs.append(self.bus.watch_liveliness(keys.alive_key(name, j), self._on_presence))

    def stop_io(self) -> None:
        for sub in self._subs:
            try:
                sub.close()
            except Exception:  # closing is best effort; never mask the real exit
                log.exception("closing a subscription failed")
        self._subs.clear()

    def _count_bad(self, reason: str) -> None:
        self.bad_messages[reason] = self.bad_messages.get(reason, 0) + 1

    def _decode(self, decode: Callable[[bytes], _Msg], payload: bytes, reason: str) -> _Msg | None:
        """``decode(payload)``, or None for a malformed message (counted under ``reason``)."""
        try:
            return decode(payload)
        except messages.MessageError:
            self._count_bad(reason)
            return None

    def _on_mocap(self, key: str, payload: bytes) -> None:
        sample = self._decode(messages.PoseSample.from_json, payload, "mocap")
        if sample is None:
            return
        now = self.clock.time()
        self.supervisor.mocap_age(now - sample.t_s, now)
        accepted = self.estimator.add(sample.t_s, sample.p, sample.q, now)
        # fresh for the MOCAP_STALE rule only if it can be flown on: captured no longer
        # ago than the estimator extrapolates (a MoCap clock or a simulator that lags
        # behind ours would otherwise keep a team "fresh" that flies on the plan's
        # prediction of the load, open loop, for as long as it lasts)
        if accepted and now - sample.t_s <= self.estimator.max_extrapolation_s:
            self.supervisor.mocap_sample(now)

    def _on_own_pose(self, key: str, payload: bytes) -> None:
        """This drone's MoCap pose: kept for the pre-flight's identity check and, with
        ``forward_vision``, sent to the autopilot as external vision."""
        sample = self._decode(messages.PoseSample.from_json, payload, "mocap")
        if sample is None:
            return
        self._own_pose = (self.clock.time(), sample)
        if self.forward_vision:
            self._forward_vision(sample)

    def _forward_vision(self, sample: messages.PoseSample) -> None:
        if not self._connected or len(self._vision_tasks) > 4:
            return  # never queue up stale poses behind a slow link
        task = asyncio.ensure_future(self._send_vision(sample))
        self._vision_tasks.add(task)
        task.add_done_callback(self._vision_tasks.discard)

    async def _send_vision(self, sample: messages.PoseSample) -> None:
        try:
            await self.autopilot.forward_vision(sample.t_s, sample.p, sample.q)
        except (AutopilotError, ValueError) as exc:
            log.debug("vision forward failed: %s", exc)

    def _on_consensus(self, key: str, payload: bytes) -> None:
        mismatches = self.exchange.decoder.counters["layout_mismatch"]
        msg = self.exchange.on_payload(payload)
        if msg is not None:
            self._consensus_arrived.set()
            now = self.clock.time()
            self.supervisor.peer_heard(msg.agent_id, now)
            self.supervisor.peer_clock(msg.agent_id, msg.send_time_s - now, now)
        elif self.exchange.decoder.counters["layout_mismatch"] != mismatches:
            self._layout_mismatch_s = self.clock.time()

    def _layout_alerts(self, now: float) -> tuple[str, ...]:
        """docs/design.md §6 team hash: a peer with another layout is rejected *and* reported."""
        seen = self.exchange.decoder.last_layout_mismatch
        t = self._layout_mismatch_s
        if seen is None or t is None or now - t > LAYOUT_ALERT_S:
            return ()
        j, their = seen
        return (
            f"layout_mismatch: agent {j} sends team hash {their:#018x}, ours is "
            f"{self.team_hash:#018x} (N, graph, consensus parts or H differ); rejected",
        )

    def _on_presence(self, key: str, alive: bool) -> None:
        agent = key.rsplit("/", 1)[-1]
        if agent.isdigit():
            self.supervisor.peer_presence(int(agent), alive, self.clock.time())

    def _on_status(self, key: str, payload: bytes) -> None:
        status = self._decode(messages.AgentStatus.from_json, payload, "status")
        if status is None:
            return
        j = status.agent_id
        if j in self._team:
            now = self.clock.time()
            self.supervisor.peer_heard(j, now)
            self.supervisor.peer_mode(j, status.mode, now, status.command_id)
            self.mission.peer_command(j, status.command_id, now)
            descent = None
            if status.descent is not None and status.descent_start_s is not None:
                descent = (status.descent, status.descent_start_s)
            self.mission.peer_mode(j, status.mode, now, descent)
            if status.robot_p is not None:
                self.positions.update(j, status.robot_p, status.t_s, status.robot_v)

    def _on_gs_heartbeat(self, key: str, payload: bytes) -> None:
        """A running ground station is watching: the watchdog judges arrival time (a
        ground station's clock may be off; docs/design.md §8)."""
        if self._decode(messages.GsHeartbeat.from_json, payload, "gs_heartbeat") is not None:
            self.mission.gs_heartbeat(self.clock.time())

    async def _on_command(self, payload: bytes) -> bytes:
        now = self.clock.time()
        try:
            cmd = messages.Command.from_json(payload)
        except messages.MessageError as exc:
            self._count_bad("command")
            reply = messages.CommandReply(False, f"bad command: {exc}", self.mission.mode.value, "")
            return reply.to_json()
        if cmd.name == "preflight":
            return (await self._preflight(cmd.request_id)).to_json()
        refused = self._arm_refusal(cmd.force, now) if cmd.name == "arm" else None
        if refused is not None:
            log.warning("arm refused: %s", refused)
            reply = messages.CommandReply(False, refused, self.mission.mode.value, cmd.request_id)
            return reply.to_json()
        result = self.mission.command(
            cmd.name,
            now,
            spec=cmd.trajectory,
            start_time_s=cmd.start_time_s,
            request_id=cmd.request_id,
        )
        self._announce(now)  # the peers must see what we accepted now, not at the next status
        if self.tick_log is not None:
            self.tick_log.log("events", now, {"command": cmd.name, "ok": result.ok})
        reason = result.reason or ("ok" if result.ok else "refused")
        return messages.CommandReply(
            result.ok, reason, self.mission.mode.value, cmd.request_id
        ).to_json()

    def _arm_refusal(self, force: bool, now: float) -> str | None:
        """Why ``arm`` is refused before the mission sees it, or None: the team must stand
        where it takes off (:func:`~onboard.control.preflight.stand_problem`) and, unless
        ``force``, the last pre-flight must have passed (docs/px4-setup.md)."""
        misplaced = self._misplaced(now)
        if misplaced is not None:
            return misplaced
        if self._preflight_passed:
            return None
        if force:
            log.warning("arm FORCED without a passed pre-flight (operator's --force)")
            return None
        return "no passed pre-flight: run flycrane-gs preflight (or arm --force)"

    def _misplaced(self, now: float) -> str | None:
        """Why the team cannot take off from where this drone and the load are, or None
        (:func:`~onboard.control.preflight.stand_problem` on the autopilot's position)."""
        tel = self._last_telemetry
        if tel is None:
            return "no position from the autopilot: cannot check where the drone stands"
        return self._stand_problem(tel.position_m, now)

    def _stand_problem(self, position_m: FloatArray, now: float) -> str | None:
        """:func:`~onboard.control.preflight.stand_problem` of this drone at ``position_m``
        with the load as estimated now or, the load resting on the ground, as last seen
        within ``safety.mocap_timeout_s``: a short occlusion at the moment of the check
        (the realistic profile's MoCap) must not fail the pre-flight."""
        load = self.estimator.estimate(now)
        load_p = None if load is None else load.p
        newest = self.estimator.newest_time_s
        if (
            load_p is None
            and newest is not None
            and now - newest <= self.team.safety.mocap_timeout_s
        ):
            load_p = self.estimator.newest_position  # (too few samples since a gap to fit)
        return preflight.stand_problem(
            self.index,
            position_m,
            load_p,
            self._takeoff_spots,
            self.team.load.initial_position_m,
            self.team.safety.max_stand_offset_m,
        )

    async def _preflight(self, request_id: str) -> messages.CommandReply:
        """Read what the pre-flight judges (docs/px4-setup.md) and judge it; ``arm``
        needs the last one to have passed."""
        if self._connected:
            checks = preflight.evaluate(self.team, await self._preflight_facts())
        else:
            checks = [preflight.Check("autopilot link", "connected", "no autopilot heard", False)]
        failed = preflight.failures(checks)
        self._preflight_passed = self._connected and not failed  # (the link may drop meanwhile)
        now = self.clock.time()
        for c in failed:
            log.warning("pre-flight: %s", c.line())
        log.info("pre-flight: %d checks, %d failed", len(checks), len(failed))
        if self.tick_log is not None:
            self.tick_log.log("events", now, {"command": "preflight", "ok": not failed})
        reason = "passed" if not failed else "failed: " + "; ".join(c.name for c in failed)
        return messages.CommandReply(
            not failed,
            reason[: messages.MAX_TEXT_CHARS],
            self.mission.mode.value,
            request_id,
            checks=tuple((c.name, c.expected, c.actual, c.ok) for c in checks),
        )

    async def _preflight_facts(self) -> preflight.Facts:
        ap = self.autopilot
        params: dict[str, float | str] = {}
        for rule in preflight.PARAMS:
            try:
                params[rule.name] = await ap.read_param(rule.name, rule.integer)
            except AutopilotError as exc:
                params[rule.name] = exc.result
        version: tuple[int, int, int] | str
        system_id: int | str
        try:
            who = await ap.identity()
            version, system_id = who.version, who.system_id
        except AutopilotError as exc:
            version = system_id = exc.result
        tel = self._last_telemetry if self._connected else None
        return preflight.Facts(
            params=params,
            version=version,
            system_id=system_id,
            expected_system_id=self.system_id,
            battery_pct=None if tel is None else tel.battery_pct,
            healthy=tel is not None and tel.healthy,
            armed=tel is None or tel.armed,
            # judged now, after the reads: the load estimate refuses a time it has passed
            stand=self._stand(self.clock.time()),
        )

    def _stand(self, now: float) -> str | None:
        """The arm-time check (:meth:`_misplaced`), and the same for this drone's own
        MoCap body when it is fresh: a body map that names another drone ``uav<i>``
        puts it at another robot's place."""
        problem = self._misplaced(now)
        own = self._own_pose
        if problem is not None or own is None or now - own[0] > self.team.safety.mocap_timeout_s:
            return problem
        seen = self._stand_problem(own[1].p, now)
        return None if seen is None else f"MoCap body uav{self.index}: {seen}"

    # -- the control loop -------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Connect, then tick until ``stop`` is set."""
        self.start_io()
        publisher = asyncio.create_task(self._publish_loop(stop))
        lag_monitor = asyncio.create_task(self._lag_monitor(stop))
        try:
            await self._connect(stop)
            self._notify(READY=1, STATUS="connected")
            tick = math.floor(self.clock.time() / self.period_s) + 1
            while not stop.is_set():
                t_tick = tick * self.period_s
                await self.clock.sleep_until(t_tick)
                lag = self.clock.time() - t_tick
                if lag > self.period_s:  # we fell behind: skip to the current tick
                    self.stats.late_ticks += 1
                    tick = math.floor(self.clock.time() / self.period_s)
                    t_tick = tick * self.period_s
                await self.tick(tick, t_tick)
                self._notify(WATCHDOG=1)
                tick += 1
        finally:
            publisher.cancel()
            lag_monitor.cancel()
            self.stop_io()

    async def _connect(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            try:
                await self.autopilot.connect(timeout_s=5.0)
                return
            except (AutopilotError, TimeoutError, OSError) as exc:
                log.warning("autopilot not reachable yet: %s", exc)
                await asyncio.sleep(1.0)

    async def tick(self, tick: int, t_tick: float) -> None:
        """One control tick (never raises: a failing tick is logged and counted)."""
        self._tick = tick
        try:
            await self._tick_body(tick, t_tick)
        except Exception:
            log.exception("tick %d failed", tick)
            self.supervisor.solve_result(False, False, self.clock.time())
        self.stats.ticks += 1

    async def _tick_body(self, tick: int, t_tick: float) -> None:
        cpu0 = time.thread_time()
        now = self.clock.time()
        lag = now - t_tick
        self._started_s = lag
        telemetry = self._feed_autopilot(now)
        if telemetry is not None:  # our setpoints must still move the vehicle
            flying = self._flying_dnmpc()
            self.supervisor.vehicle(flying, telemetry.flight_mode, telemetry.t_s, now)
        load = self.estimator.estimate(now)
        if load is not None:
            self.mission.load_pose(load.p, load.q)
        if load is not None and self.mission.mode is Mode.TAKEOFF:
            if self.lift.sample(load.p, load.v, now):
                self.mission.load_lifted_and_settled(now)
            elif self.lift.lifted:
                self.mission.load_lifted(now)
        self._guard_formation(telemetry, load, now)
        self.supervisor.expect_team(self.mission.team_expectation())
        for fault in self.supervisor.check(now):
            self.mission.fault(fault.kind, fault.detail, now)
        intent = self.mission.update(now)
        if self.mission.mode is not self._logged_mode and self.tick_log is not None:
            self._logged_mode = self.mission.mode  # why each mode began, for post-mortems
            self.tick_log.log(
                "events", now, {"mode": self._logged_mode.value, "reason": self.mission.reason}
            )
        self._log_transitions()
        self._announce(now)
        if intent.kind is not IntentKind.RUN_DNMPC:
            self.dnmpc.stop()
            self.supervisor.consensus_expected(False, now)
        self._blocked(cpu0)
        await self._execute(intent, telemetry, now)
        if intent.kind is IntentKind.RUN_DNMPC and telemetry is not None:
            await self._dnmpc_tick(intent, telemetry, load, tick, t_tick)
        self.stats.push(self.clock.time() - t_tick, lag)

    def _announce(self, now: float) -> None:
        """Publish the status at once when the mode or the accepted team command changed:
        the peers hear of a HOLD, or of a command to agree on, now, not at the next status."""
        state = (self.mission.mode, self.mission.team_command, self.mission.descent)
        if state != self._announced:
            self._announced = state
            self._publish_status(now)

    def _guard_formation(
        self, telemetry: VehicleTelemetry | None, load: LoadEstimate | None, now: float
    ) -> None:
        """Feed the formation guards (separation, α) and the OCP's separation cap.

        Own position from the autopilot, the others' from their status (10 Hz;
        subscribing to every robot's 120 Hz MoCap would cost each agent a tenth
        of a core in decoding, :class:`onboard.core.formation.RobotPositions`); α from
        the load estimate. Outside the guarded modes (on the ground,
        landing, holding) neither guard acts.
        """
        if telemetry is not None:
            self.positions.update(
                self.index, telemetry.position_m, telemetry.t_s, telemetry.velocity_mps
            )
        guarded = self.mission.mode in GUARDED_MODES or self.mission.lowering
        s = self.team.safety
        closest = self.positions.closest_ahead(now, s.separation_lookahead_s)
        self.supervisor.separation(closest if guarded else None)
        alpha = None
        flying_dnmpc = self._flying_dnmpc()
        if load is not None and telemetry is not None and flying_dnmpc:
            alpha = agent_measurement(
                self.circle, load, _robot_at(telemetry, load.t_s), telemetry.velocity_mps
            )[1].alpha
            R = quat.to_rotation_matrix(load.q)
            self.agent.mpc.set_formation(
                {
                    j: self.circles[j].angle(R.T @ (p - load.p))
                    for j, p in self.positions.fresh(now).items()
                    if j != self.index
                }
            )
        c = self.team.controller
        self.supervisor.alpha_check(alpha, (c.alpha_min_rad, c.alpha_max_rad))
        self._guard_envelope(telemetry, load, now)

    def _guard_envelope(
        self, telemetry: VehicleTelemetry | None, load: LoadEstimate | None, now: float
    ) -> None:
        """Feed the battery, load-tilt and slack-cable guards (docs/design.md §8).

        The tilt is judged while the team carries the load (HOVER, TRACKING, and HOLD,
        where a tilt the HOLD does not right aborts); the slack while the DNMPC keeps
        the cables taut (HOVER, TRACKING: in TAKEOFF they are slack until the lift).
        Without a load estimate or telemetry neither is judged: MOCAP_STALE and
        AUTOPILOT are the faults for that.
        """
        mode = self.mission.mode
        if telemetry is not None:
            self.supervisor.battery(telemetry.battery_pct)
        flying = telemetry is not None and (mode in GUARDED_MODES or self.mission.lowering)
        self.supervisor.arena(
            arena.outside_by_m(telemetry.position_m, self.team.arena)
            if flying and telemetry is not None
            else None
        )
        carrying = load is not None and mode in TILT_MODES
        tilt = math.degrees(quat.tilt_rad(load.q)) if carrying and load is not None else None
        self.supervisor.load_tilt(tilt, now)
        slack = None
        if load is not None and telemetry is not None and self._flying_dnmpc():
            robot = self.team.robots[self.index]
            slack = model.cable_slack(
                _robot_at(telemetry, load.t_s),
                load.p,
                load.q,
                robot.attach_points_m,
                robot.cable_lengths_m,
            )
        self.supervisor.cable_slack(slack, now)

    def _flying_dnmpc(self) -> bool:
        """HOVER, TRACKING, or the coordinated landing lowering the load: the DNMPC flies."""
        return self.mission.mode in (Mode.HOVER, Mode.TRACKING) or self.mission.lowering

    def _nearest_robot_m(self, now: float) -> float | None:
        fresh = self.positions.fresh(now)
        own = fresh.pop(self.index, None)
        if own is None or not fresh:
            return None
        return min(float(np.linalg.norm(p - own)) for p in fresh.values())

    def _feed_autopilot(self, now: float) -> VehicleTelemetry | None:
        connected = self.autopilot.connected
        telemetry = self.autopilot.telemetry() if connected else None
        if connected and telemetry is not None and not self._connected:
            self._connected = True
            self.mission.autopilot_connected(telemetry.in_air, telemetry.armed, now)
        elif not connected and self._connected:
            self._connected = False
            self._preflight_passed = False  # the autopilot that comes back is checked anew
            self.mission.autopilot_lost(now)
            self._executed = None
        if telemetry is not None:
            self._autopilot_said(telemetry.status_text)
            self.mission.armed(telemetry.armed, now)
            self.mission.in_air(telemetry.in_air, now)
            self.mission.robot_position(telemetry.position_m, now)
            self.mission.flight_mode(telemetry.flight_mode, _recent_text(telemetry, now), now)
        self._last_telemetry = telemetry
        return telemetry

    def _autopilot_said(self, text: tuple[float, str] | None) -> None:
        """Keep the autopilot's newest message (the adapter logs each): the status carries
        the last few."""
        if text is not None and (not self._autopilot_texts or self._autopilot_texts[-1] != text):
            self._autopilot_texts.append(text)

    async def _execute(
        self, intent: MissionIntent, telemetry: VehicleTelemetry | None, now: float
    ) -> None:
        """Carry out the mission's intent; one-shot actions only when it changes."""
        changed = intent != self._executed
        kind = intent.kind
        if kind in ONE_SHOT and now < self._retry_after_s.get(kind, -math.inf):
            return  # refused a moment ago: PX4 is asked again once a second, not every tick
        try:
            if kind is IntentKind.ARM and changed:
                await self.autopilot.arm()
            elif kind is IntentKind.DISARM and changed:
                await self.autopilot.disarm()
            elif kind is IntentKind.KILL and changed:
                await self.autopilot.kill()
            elif kind is IntentKind.LAND and changed:
                await self.autopilot.land()
            elif kind is IntentKind.TAKEOFF_TO and telemetry is not None:
                await self._takeoff_step(intent, telemetry, now, changed)
            elif kind is IntentKind.POSITION_HOLD and intent.target_m is not None:
                await self._hold_step(intent, telemetry, now)
        except AutopilotError as exc:
            if kind is IntentKind.ARM:
                text = _recent_text(telemetry, now) if telemetry is not None else ""
                self.mission.arm_refused(text or str(exc))
            log.warning("%s failed: %s", kind.value, exc)
            if kind in ONE_SHOT:
                self._retry_after_s[kind] = now + ONE_SHOT_RETRY_S
            self._executed = None  # try again (one-shot commands: ONE_SHOT_RETRY_S later)
            return
        self._executed = intent

    async def _send_setpoint(self, p: FloatArray, v: FloatArray, a: FloatArray) -> None:
        """Every setpoint goes out clamped to the arena (docs/design.md §8): on an axis
        where the position was clamped, velocity and acceleration are zeroed."""
        inside = arena.clamp(p, self.team.arena)
        moved = inside != np.asarray(p, dtype=float)
        if np.any(moved):
            self.stats.clamped_setpoints += 1
            v, a = np.where(moved, 0.0, v), np.where(moved, 0.0, a)
        await self.autopilot.set_setpoint(inside, v, a, self._yaw_rad)

    async def _hold_step(
        self, intent: MissionIntent, telemetry: VehicleTelemetry | None, now: float
    ) -> None:
        """HOLD: brake to a stop from where HOLD began, then hold there (onboard.core.brake)."""
        if self._brake is None or self._brake[0] != intent:
            assert intent.target_m is not None
            v0 = telemetry.velocity_mps if telemetry is not None else np.zeros(3)
            brake = Brake.start(intent.target_m, v0, self.team.safety.hold_decel_mps2)
            self._brake = (intent, now, brake)
        _, t0, brake = self._brake
        p, v, a = brake.sample(now - t0)
        await self._send_setpoint(p, v, a)

    async def _takeoff_step(
        self, intent: MissionIntent, telemetry: VehicleTelemetry, now: float, changed: bool
    ) -> None:
        if changed or self._ramp is None:
            start = telemetry.position_m
            target = np.array(intent.target_m, dtype=float)
            duration = max(2.0, float(np.linalg.norm(target - start)) / TAKEOFF_SPEED_MPS * 1.9)
            spec = TrajectorySpec(
                "line",
                {"start_m": start.tolist(), "end_m": target.tolist(), "duration_s": duration},
            )
            self._ramp = (now, make_trajectory(spec))
            self._yaw_rad = float(quat.to_euler(telemetry.attitude)[2])
            self.lift.reset()
            self._offboard_requested = False
        t0, ramp = self._ramp
        s = ramp.sample(now - t0)
        await self._send_setpoint(s.p, s.v, s.a)
        if not self._offboard_requested:  # once: a mode someone else picks later stands
            await self.autopilot.start_offboard()  # (a refusal raises: retried next tick)
            self._offboard_requested = True

    async def _dnmpc_tick(
        self,
        intent: MissionIntent,
        telemetry: VehicleTelemetry,
        load: LoadEstimate | None,
        tick: int,
        t_tick: float,
    ) -> None:
        """One DNMPC tick: measurement, K ADMM iterations (Alg. 1), setpoint.

        The decisions are :class:`onboard.control.tick.DnmpcTick`'s; this performs
        the IO: the consensus exchange with its deadlines, the setpoint, the log.
        Without a load estimate and no plan to predict it from, the tick does
        nothing and the supervisor turns a lasting MoCap gap into HOLD.
        """
        c = self.team.controller
        dnmpc = self.dnmpc
        if not dnmpc.can_start(load):
            return
        assert intent.reference is not None and intent.start_time_s is not None
        now = self.clock.time()
        start = dnmpc.begin(
            intent.reference,
            intent.start_time_s,
            load,
            _robot_at(telemetry, now),
            telemetry.velocity_mps,
            t_tick,
            now,
            self.estimator.newest_time_s,
            learn=self.mission.descent is None,
        )
        self._prepared_s = self.clock.time() - t_tick
        self.stats.bridged_ticks = dnmpc.bridged_ticks
        if start.entered:
            self.supervisor.consensus_expected(self._consensus, now)
        loop = asyncio.get_running_loop()
        solve_s = solve_cpu_s = 0.0
        missed_iterations = 0
        timeline: list[float] = []  # per iteration: sent, heard everyone (s after tick start)
        pipelined = self._consensus and c.schedule == "pipelined"
        for it in range(start.iterations):
            if pipelined:  # (17) with the pair of tick k − 1 both ends hold, then (16)
                neighbours, missing = self._pipelined_inputs(tick)
                missed_iterations += 1 if missing else 0
                dnmpc.dual(neighbours)
            # the CPU interval nests inside the wall one (the wall clock is read before and
            # after the CPU clock): a steal or interrupt between reads counts in both
            t0, cpu0 = time.perf_counter(), time.thread_time()
            z, _ = dnmpc.primal()
            solve_cpu_s += self._blocked(cpu0)
            solve_s += time.perf_counter() - t0
            if not self._consensus:
                continue  # nothing to exchange: every agent solves the same problem (8)
            self._send_consensus(tick, it, z, last=it == start.iterations - 1)
            timeline.append(self.clock.time() - t_tick)
            if pipelined:  # nothing waits: the neighbours use z in the next tick
                timeline.append(self.clock.time() - t_tick)
                continue
            self.exchange.begin(tick, it)
            await self._gather(self._deadline(loop, t_tick, it), loop)
            timeline.append(self.clock.time() - t_tick)
            missing = self.exchange.record_misses()
            late = self._shift_late(tick, self.exchange.take_late())
            missed_iterations += 1 if missing else 0
            dnmpc.dual(self._settle(self.exchange.fresh(), late, missing))
        ok = dnmpc.ok
        self.supervisor.solve_result(ok, ok, self.clock.time())
        self.stats.solve_ms = 1e3 * solve_s
        self.stats.solve_cpu_ms = 1e3 * solve_cpu_s
        self.stats.iterations = start.iterations
        self.stats.consensus_residual_m = self.agent.disagreement()
        lead = self.clock.time() - t_tick + c.setpoint_lead_s
        setpoint = dnmpc.finish(self.supervisor.reuse_plan(self.clock.time()), lead)
        if setpoint is not None:
            await self._send_setpoint(*setpoint)
        latency = self.clock.time() - t_tick
        self._timeline = timeline
        self.stats.dnmpc_ticks += 1
        self.stats.missed_iterations += missed_iterations
        self._log_tick(
            tick,
            t_tick,
            start.load,
            start.robot,
            ok,
            start.reference.p[0],
            setpoint is not None,
            missed_iterations,
            latency,
        )

    def _shift_late(
        self, tick: int, late: dict[int, codec.ConsensusMessage]
    ) -> dict[int, FloatArray]:
        """The neighbours' vectors ``late`` (:meth:`ConsensusExchange.take_late` or
        :meth:`~ConsensusExchange.take_previous`), each shifted from its tick to ``tick``
        like the plan (:func:`admm.shift_nodes`)."""
        nodes_per_tick = self.period_s / self.team.controller.dt_s
        return {j: admm.shift_nodes(m.z, (tick - m.tick) * nodes_per_tick) for j, m in late.items()}

    def _settle(
        self,
        fresh: dict[int, FloatArray],
        late: dict[int, FloatArray],
        missing: tuple[int, ...],
    ) -> dict[int, FloatArray]:
        """An exchange slot is over: tell the supervisor who was in time and who missed,
        and return the neighbours' vectors the deadline policy keeps (either schedule)."""
        now = self.clock.time()
        self.supervisor.consensus_fresh(self.exchange.in_time(), now)
        if missing:
            self.supervisor.deadline_missed(missing, now)
        policy = self.team.controller.deadline_policy
        return apply_policy(policy, fresh, late, missing, self.agent.z_neighbours)

    def _pipelined_inputs(self, tick: int) -> tuple[dict[int, FloatArray], tuple[int, ...]]:
        """Pipelined schedule: the neighbours' vectors of tick − 1
        (:meth:`ConsensusExchange.take_previous`), shifted to ``tick``, taken without
        waiting; a neighbour without one is a miss and the deadline policy decides.
        Returns the vectors to use and the neighbours that missed."""
        ex = self.exchange
        ex.begin(tick, 0)
        previous = self._shift_late(tick, ex.take_previous())
        missing = ex.record_misses(tuple(j for j in self.agent.neighbours if j not in previous))
        return self._settle(previous, {}, missing), missing

    async def _gather(self, deadline: float, loop: asyncio.AbstractEventLoop) -> None:
        """Wait until every neighbour's vector of the exchange's slot is here, or ``deadline``."""
        while self.exchange.missing():
            remaining = deadline - loop.time()
            if remaining <= 0:
                return
            self._consensus_arrived.clear()
            try:
                await asyncio.wait_for(self._consensus_arrived.wait(), remaining)
            except TimeoutError:
                return

    def _deadline(self, loop: asyncio.AbstractEventLoop, t_tick: float, it: int) -> float:
        """Loop time until which iteration ``it``'s neighbour messages are awaited.

        The K iterations share :data:`TICK_BUDGET` of the tick; each later
        iteration keeps ``iteration_deadline_s`` for itself, so a neighbour
        whose solve ran late (a busy core) costs the early iterations' slack
        first and the tick still ends on time (docs/design.md §6).
        """
        c = self.team.controller
        later = c.admm_iterations - 1 - it
        if c.deadline_policy == "wait":
            later = 0
        slot_end = t_tick + TICK_BUDGET * self.period_s
        slot_end -= later * self.team.safety.iteration_deadline_s
        return loop.time() + max(0.0, slot_end - self.clock.time())

    def _send_consensus(self, tick: int, it: int, z: FloatArray, last: bool) -> None:
        if not np.all(np.isfinite(z)):
            return  # never put a non-finite vector on the wire
        msg = codec.ConsensusMessage(
            agent_id=self.index,
            team_hash=self.team_hash,
            tick=tick,
            iteration=it,
            last_iteration=last,
            send_time_s=self.clock.time(),
            z=z,
        )
        key = keys.consensus_key(self.team.name, self.index)
        self.bus.publish(key, codec.encode_consensus(msg))

    def _log_tick(
        self,
        tick: int,
        t_tick: float,
        load_m: Any,
        robot_m: Any,
        ok: bool,
        ref_p: FloatArray,
        sent: bool,
        missed_iterations: int,
        latency_s: float,
    ) -> None:
        if self.tick_log is None:
            return
        self.tick_log.log(
            "tick",
            t_tick,
            {
                "tick": tick,
                "ok": ok,
                "load_p": load_m.p,
                "ref_p": ref_p,
                "load_offset_m": self.agent.mpc.load_offset_m,
                "alpha_offset_rad": self.agent.mpc.alpha_offset_of(self.index),
                "load_q": load_m.q,
                "robot_p": robot_m.p,
                "robot_v": robot_m.v,
                "alpha": robot_m.alpha,
                "solve_ms": self.stats.solve_ms,
                "solve_cpu_ms": self.stats.solve_cpu_ms,
                "z": None if self.agent.z is None else np.round(self.agent.z, LOG_DECIMALS),
                "neighbours": {
                    str(j): np.round(z, LOG_DECIMALS) for j, z in self.agent.z_neighbours.items()
                },
                "missing": list(self.exchange.stats.last_missing),
                "missed_iterations": missed_iterations,
                "iterations": self.stats.iterations,
                "qp_iterations": self.agent.last_info.qp_iterations,
                "controller": self.team.controller.kind,
                "setpoint_sent": sent,
                "latency_s": latency_s,
                "started_s": self._started_s,
                "prepared_s": self._prepared_s,
                "timeline_s": self._timeline,
                "loop_lag_max_s": self.stats.loop_lag_max_s,
                "block_max_s": self.stats.block_max_s,
                "cpu_ms": self._cpu_ms_per_tick(tick),
            },
        )
        self.stats.loop_lag_max_s = self.stats.block_max_s = 0.0

    def _cpu_ms_per_tick(self, tick: int) -> float | None:
        """The process's CPU time (every thread: solver, callbacks, MAVSDK, Zenoh) per tick
        period since the last logged tick; None for the first one."""
        now, mark = time.process_time(), self._cpu_mark
        self._cpu_mark = (tick, now)
        if mark is None or tick <= mark[0]:
            return None
        return 1e3 * (now - mark[1]) / (tick - mark[0])

    async def _lag_monitor(self, stop: asyncio.Event) -> None:
        """Measure how late the event loop runs a 10 ms timer (wall time: this
        includes the OS running other processes on a busy machine)."""
        loop = asyncio.get_running_loop()
        while not stop.is_set():
            t0 = loop.time()
            await asyncio.sleep(LAG_PROBE_S)
            lag = loop.time() - t0 - LAG_PROBE_S
            self.stats.loop_lag_max_s = max(self.stats.loop_lag_max_s, lag)

    def _log_transitions(self) -> None:
        """Log every mode change since the last call, with its reason (HOLD/ABORT as warnings)."""
        history = self.mission.transitions
        if not history or history[-1] is self._logged_transition:
            return
        new = list(history)
        if self._logged_transition in new:
            new = new[new.index(self._logged_transition) + 1 :]
        for t in new:
            level = logging.WARNING if t.target in (Mode.HOLD, Mode.ABORT) else logging.INFO
            log.log(level, "%s -> %s: %s", t.source.value, t.target.value, t.reason)
        self._logged_transition = history[-1]

    def _blocked(self, cpu0_s: float) -> float:
        """Account a section that ran without yielding to the loop; returns its thread
        CPU time [s] since ``cpu0_s``."""
        cpu_s = time.thread_time() - cpu0_s
        self.stats.block_max_s = max(self.stats.block_max_s, cpu_s)
        return cpu_s

    # -- publications -----------------------------------------------------------
    async def _publish_loop(self, stop: asyncio.Event) -> None:
        next_plan = 0.0
        while not stop.is_set():
            now = self.clock.time()
            self._publish_status(now)
            try:
                name = self.team.name
                if now >= next_plan and self.agent.mpc.w is not None and self.dnmpc.active:
                    self.bus.publish(keys.plan_key(name, self.index), self.plan(now))
                    next_plan = now + PLAN_PERIOD_S
            except Exception:
                log.exception("publishing the plan failed")
            await asyncio.sleep(STATUS_PERIOD_S)

    def _publish_status(self, now: float) -> None:
        try:
            self.bus.publish(keys.status_key(self.team.name, self.index), self.status(now))
        except Exception:
            log.exception("publishing status failed")

    def status(self, now: float) -> bytes:
        sup = self.supervisor.status(now)
        tel = self._last_telemetry
        load = self.estimator.estimate(now)
        descent = self.mission.descent
        # the robot where it is at ``now`` (the status's time), not where the newest
        # telemetry found it: on a busy computer that is tenths of a second older, and
        # a peer judging separation from it sees a moving robot where it was
        robot_p = (
            None
            if tel is None
            else formation.carried(
                tel.position_m, tel.velocity_mps, tel.t_s, now, POSITION_MAX_AGE_S
            )
        )
        alpha = None
        if tel is not None and robot_p is not None and load is not None:
            alpha = agent_measurement(self.circle, load, robot_p, tel.velocity_mps)[1].alpha
        rejected = {k: v for k, v in self.exchange.decoder.counters.items() if k != "accepted"}
        rejected |= self.bad_messages
        jumps = self.estimator.counters["jump"]
        if jumps:  # load poses out of the load's reach (onboard.core.gate)
            rejected["mocap_jump"] = jumps
        return messages.AgentStatus(
            agent_id=self.index,
            mode=self.mission.mode.value,
            t_s=now,
            tick=self._tick,
            deadline_policy=self.team.controller.deadline_policy,
            health={
                "autopilot": self._connected,
                # the autopilot's own health: sensors, local position and, disarmed, its
                # pre-arm checks (PX4 says why in its messages); the pre-flight needs it
                "autopilot_health": self._connected and tel is not None and tel.healthy,
                # a usable load pose within mocap_timeout_s (the MOCAP_STALE rule)
                "mocap_fresh": sup.mocap_age_s <= self.team.safety.mocap_timeout_s,
                # every other member heard within peer_lost_s (the PEER_LOST rule)
                "peers": not sup.peers_lost,
                # a ground station heard within safety.gs_timeout_s (or the watchdog off)
                "ground_station": self.mission.gs_ok(now),
            },
            alerts=tuple(f"{f.kind.value}: {f.detail}" for f in sup.faults)
            + tuple(f"{a.kind.value}: {a.detail}" for a in sup.alerts)
            + self._layout_alerts(now)
            + self._team_notices(now),
            solve_ms=self.stats.solve_ms,
            admm_iterations=self.stats.iterations,
            deadline_misses=self.exchange.stats.deadline_misses,
            consensus_residual_m=self.stats.consensus_residual_m,
            rejected_messages=rejected,
            robot_p=robot_p,
            robot_v=None if robot_p is None or tel is None else tel.velocity_mps,
            alpha_rad=alpha,
            load_p=None if load is None else load.p,
            load_q=None if load is None else load.q,
            armed=None if tel is None else tel.armed,
            reason=self.mission.reason[: messages.MAX_TEXT_CHARS],
            command=self.mission.team_command[0],
            command_id=self.mission.team_command[1],
            nearest_robot_m=self._nearest_robot_m(now),
            mode_since_s=self.mission.since_s,
            descent=None if descent is None else descent[0],
            descent_start_s=None if descent is None else descent[1],
            autopilot_texts=tuple(
                (t, text[: messages.MAX_TEXT_CHARS]) for t, text in self._autopilot_texts
            ),
        ).to_json()

    def _team_notices(self, now: float) -> tuple[str, ...]:
        """A team command dropped lately (not accepted by every agent in time)."""
        notice = self.mission.notice(now)
        return () if notice is None else (f"team_command: {notice}"[: messages.MAX_TEXT_CHARS],)

    def plan(self, now: float) -> bytes:
        states = self.agent.mpc.states()
        ix = self.agent.mpc.layout.robot_x(self.agent.mpc.robots.index(self.index))
        return messages.AgentPlan(
            agent_id=self.index,
            tick=self._tick,
            t0_s=self._tick * self.period_s,
            dt_s=self.team.controller.dt_s,
            robot_p=states[:, ix : ix + 3],
            load_p=states[:, 0:3],
            load_q=states[:, 3:7] / np.linalg.norm(states[:, 3:7], axis=1, keepdims=True),
        ).to_json()


def _recent_text(telemetry: VehicleTelemetry, now_s: float) -> str:
    """The autopilot's newest message if it is recent enough to explain a mode change."""
    text = telemetry.status_text
    if text is None or not now_s - text[0] <= STATUS_TEXT_RECENT_S:
        return ""
    return f"autopilot: {text[1]}"


def _robot_at(telemetry: VehicleTelemetry, t_s: float) -> FloatArray:
    """Where the robot is at ``t_s``: its newest telemetry carried along its velocity
    (:func:`onboard.core.formation.carried`). A busy computer reads telemetry late; a
    robot at 1.5 m/s is 15 cm from where telemetry 0.1 s old found it, which with the
    load estimate (taken at ``t_s``) would make a wrong α."""
    p = formation.carried(
        telemetry.position_m, telemetry.velocity_mps, telemetry.t_s, t_s, math.inf
    )
    assert p is not None  # never too old for an infinite age
    return p
