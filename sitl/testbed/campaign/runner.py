"""Flying the fault matrix: one row in a child process on a fresh stack, the matrix in the
parent, the table and the JSON (:mod:`sitl.testbed.campaign`)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from onboard.config import TEAMS_DIR, dump_team_toml, load_team
from onboard.core.reference import make_trajectory
from onboard.io.bus.impair import Impairment
from sitl.testbed.campaign.judge import Flight, first_holds, judge
from sitl.testbed.campaign.rows import (
    ARENA_REF_RADIUS_M,
    BATTERY_DRAIN_PCT_PER_MIN,
    BATTERY_START_PCT,
    CABLE_SLIP_M,
    FAULT_AT_S,
    GUST_AGENT,
    GUST_DV_MPS,
    LINK_CUT_S,
    LOAD_TIP_CABLES,
    LOAD_TIP_SLIP_M,
    MOCAP_CLOCK_S,
    MOCAP_DROPOUT_S,
    PRE_FAULT_RETRIES,
    RC_TAKEOFF_S,
    ROW_TIMEOUT_S,
    ROWS,
    ROWS_BY_NAME,
    SKEW_JUDGES,
    TAIL_S,
    VICTIM,
    Row,
)

# --- the flight of one row (child process) ---------------------------------------------


async def _sleep_until(t_s: float) -> None:
    await asyncio.sleep(max(0.0, t_s - time.time()))


class RowContext:
    """The row's fault actions on a running stack (network, processes, simulator)."""

    def __init__(self, row: Row, stack: Any, plan: Any, relay_config: Path | None) -> None:
        self.row = row
        self.stack = stack
        self.plan = plan
        self.relay_config = relay_config
        self.relay: subprocess.Popen[bytes] | None = None
        self.obs: Any = None
        #: The ground station's heartbeat (groundstation.heartbeat.Beating) while the row flies.
        self.beating: Any = None
        #: The scenario (and with it the fault) has started.
        self.scenario_started = False
        #: Per agent (packets from its peers, dropped) under the loss rule.
        self.loss_counters: dict[str, tuple[int, int]] = {}

    def impair(self, on: bool) -> None:
        if self.plan is None:
            return
        if self.row.loss_percent:
            if not on:  # what the rules saw under the fault (set_loss resets them)
                n = self.plan.n_agents
                self.loss_counters = {str(i): self.plan.loss_counters(i) for i in range(n)}
            self.plan.set_loss(self.row.loss_percent if on else 0.0)
        if self.row.relay.impaired and self.relay_config is not None and self.relay is not None:
            from sitl.testbed.relay import write_faults

            write_faults(self.relay_config, self.row.relay if on else Impairment())
            self.relay.send_signal(signal.SIGHUP)

    def signal_victim(self, sig: int) -> None:
        os.kill(self.stack.member(f"agent{VICTIM}").process.pid, sig)


async def fly_row(row: Row, scenario: str, stack: Any, ctx: RowContext) -> Flight:
    """Fly ``row`` on a running stack; returns what was seen (MissionError if a step fails)."""
    from groundstation import flight as gs_flight
    from groundstation.heartbeat import heartbeat
    from onboard.io.bus.zenoh import ZenohBus
    from onboard.io.zenoh_config import load_config
    from sitl.testbed.demo import SCENARIOS
    from sitl.testbed.mission import MissionError, Observer

    team = stack.team
    flight = Flight()
    async with (
        ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus,
        heartbeat(bus, team, "campaign") as beating,
    ):
        obs = Observer(bus, team)
        ctx.obs, ctx.beating = obs, beating
        flight.statuses, flight.truth = obs.history, obs.truth
        await obs.wait_modes({"IDLE"}, 120.0, "start-up")
        if row.judge == "pilot_takeoff":
            await _pilot_in_takeoff(obs, ctx, flight)
            _pilot_after(ctx, flight)
            return flight
        launch_s = time.time()
        try:
            await gs_flight.launch(bus, obs.watch)
        except gs_flight.FlightError as exc:
            if row.judge not in SKEW_JUDGES:
                raise
            # skewed from the start: the team may rightly give the take-off up (it sees
            # the skew once the first agents run the DNMPC); watch it come down
            flight.notes["stopped"] = f"take-off: {exc}"
            flight.notes["takeoff_given_up"] = True
            flight.fault_s = flight.hover_s = launch_s
            await asyncio.sleep(10.0)
            flight.end_s = time.time()
            return flight
        flight.hover_s = time.time()
        if row.judge == "refused":
            await _refused_reference(obs, flight)
            return flight
        try:
            await _scenario(row, scenario, obs, ctx, flight, SCENARIOS[scenario].spec)
        except MissionError as exc:
            if row.judge not in SKEW_JUDGES:
                raise
            # skewed from the start: the team may rightly refuse to fly on
            flight.notes["stopped"] = str(exc)
            await asyncio.sleep(3.0)
        if row.host == "netns":
            flight.fault_end_s = time.time()
            ctx.impair(False)
        flight.end_s = time.time()
        if row.judge in SKEW_JUDGES and not math.isfinite(flight.fault_s):
            flight.fault_s = flight.hover_s
        if row.judge == "kill":
            await _restart(obs, ctx, flight)
        if row.judge == "link_cut":
            _link_cut_after(obs, ctx, flight)
        if row.judge == "pilot":
            _pilot_after(ctx, flight)
    return flight


async def _scenario(
    row: Row,
    scenario: str,
    obs: Any,
    ctx: RowContext,
    flight: Flight,
    spec: Any,
) -> None:
    """Hover, transfer to the scenario's start, settle, fly it with the fault."""
    from groundstation import flight as gs_flight

    await asyncio.sleep(3.0)
    transfer = gs_flight.transfer_spec(
        obs.load_position(), spec, gs_flight.TRANSFER_PEAK_MPS, gs_flight.TRANSFER_MIN_S
    )
    if transfer is not None:
        await gs_flight.follow(
            obs.watch, await gs_flight.start(obs.bus, obs.watch, transfer, 1.0), "the transfer"
        )
        await asyncio.sleep(gs_flight.SETTLE_S)
    start_in = 1.0
    if row.host == "netns":  # the network is bad from the scenario's start
        ctx.impair(True)
        flight.fault_s = time.time()
        start_in = 0.5
    ref = await gs_flight.start(obs.bus, obs.watch, spec, start_in)
    obs.references.append(ref)
    ctx.scenario_started = True
    flight.reference = ref
    end = ref.start_time_s + make_trajectory(spec).duration_s
    await _act(row, obs, ctx, flight, ref.start_time_s)
    await _sleep_until(end + TAIL_S)
    if row.together:  # watched until every drone is down (the judge says whether in time)
        with contextlib.suppress(gs_flight.FlightError):
            await obs.watch.until(_all_down, DOWN_WAIT_S, "the landing")
        await asyncio.sleep(TAIL_S)


#: How long a "together" row waits after the scenario for every drone to be down [s].
DOWN_WAIT_S = 40.0


def _all_down(statuses: Any) -> bool:
    return bool(statuses) and all(
        s.mode == "IDLE" or (s.mode == "ABORT" and s.armed is False) for s in statuses.values()
    )


async def _act(row: Row, obs: Any, ctx: RowContext, flight: Flight, start_s: float) -> None:
    """The timed part of the fault, FAULT_AT_S into the scenario."""
    at = start_s + FAULT_AT_S
    if row.judge == "kill":
        await _sleep_until(at)
        flight.fault_s = time.time()
        ctx.signal_victim(signal.SIGKILL)
    elif row.name in MOCAP_DROPOUT_S:
        await _sleep_until(at)
        payload = json.dumps({"mocap_dropout_s": MOCAP_DROPOUT_S[row.name]}).encode()
        from sitl.run import control_key

        flight.fault_s = time.time()
        obs.bus.publish(control_key(obs.team.name), payload)
        flight.fault_end_s = flight.fault_s + MOCAP_DROPOUT_S[row.name]
    elif row.judge == "mocap_clock":
        await _sleep_until(at)
        from sitl.run import control_key

        flight.fault_s = time.time()
        obs.bus.publish(
            control_key(obs.team.name), json.dumps({"mocap_clock_s": MOCAP_CLOCK_S}).encode()
        )
    elif row.judge == "link_cut":
        await _sleep_until(at)
        flight.fault_s = time.time()
        ctx.plan.cut_mavlink(VICTIM, True)
        await asyncio.sleep(LINK_CUT_S)
        ctx.plan.cut_mavlink(VICTIM, False)
        flight.fault_end_s = time.time()
    elif row.judge == "solver_nan":
        await _sleep_until(at)
        flight.fault_s = time.time()
        ctx.signal_victim(signal.SIGUSR1)
    elif row.judge == "pilot":
        await _sleep_until(at)
        flight.fault_s = time.time()
        _rc_override(obs)
    elif row.judge in SKEW_JUDGES:
        flight.fault_s = start_s  # skewed from the start; judged over the scenario
    elif row.judge == "stop":
        if row.name == "arena-gust" and flight.reference is not None:
            at = start_s + _gust_at_s(obs.team, flight.reference.trajectory)
        await _sleep_until(at)
        flight.fault_s = time.time()
        await _stop_fault(row, obs, ctx)


async def _refused_reference(obs: Any, flight: Flight) -> None:
    """The arena-ref row: ``run`` a circle out of the arena (the ground station must refuse
    it), then send its ``start`` to the agents directly (each must nack); watch 3 s."""
    from groundstation import commands
    from groundstation import flight as gs_flight
    from onboard.core.reference import TrajectorySpec

    spec = TrajectorySpec("circle", {"radius_m": ARENA_REF_RADIUS_M})
    flight.fault_s = time.time()
    try:
        await gs_flight.run_trajectory(obs.bus, obs.watch, spec)
        flight.notes["gs_refusal"] = ""
    except gs_flight.FlightError as exc:
        flight.notes["gs_refusal"] = str(exc)[:300]
    answers = await commands.send_command(
        obs.bus, obs.team, "start", trajectory=spec, start_time_s=time.time() + 1.0
    )
    flight.notes["agent_answers"] = [a.line()[:200] for a in answers]
    flight.notes["agents_refused"] = sum(
        a.reply is not None and not a.reply.ok and "arena" in a.reply.reason for a in answers
    )
    await asyncio.sleep(3.0)
    flight.end_s = time.time()


async def _stop_fault(row: Row, obs: Any, ctx: RowContext) -> None:
    """The fault of a "stop" row, through the path an operator or the world would use."""
    from groundstation import commands
    from groundstation import flight as gs_flight
    from sitl.run import control_key

    if row.name == "kill-agent":  # what flycrane-gs kill --agent VICTIM --yes sends
        answers = await commands.send_command(obs.bus, obs.team, "kill", agents=[VICTIM])
        if not commands.all_acked(answers):
            raise RuntimeError(f"kill not acked: {[a.line() for a in answers]}")
    elif row.name == "gs-silent":
        ctx.beating.stop()
    elif row.name == "abort-track":  # flycrane-gs abort
        answers = await gs_flight.abort(obs.bus, obs.watch)
        if not commands.all_acked(answers):
            raise RuntimeError(f"abort not acked: {[a.line() for a in answers]}")
    elif row.name == "hold-timeout":  # flycrane-gs hold
        answers = await commands.send_command(obs.bus, obs.team, "hold")
        if not commands.all_acked(answers):
            raise RuntimeError(f"hold not acked: {[a.line() for a in answers]}")
    elif row.name == "battery-low":
        battery = {
            "vehicle": VICTIM,
            "remaining_pct": BATTERY_START_PCT,
            "drain_pct_per_min": BATTERY_DRAIN_PCT_PER_MIN,
        }
        obs.bus.publish(control_key(obs.team.name), json.dumps({"battery": battery}).encode())
    elif row.name == "load-tip":
        for vehicle, cable in LOAD_TIP_CABLES:
            slip = {"cable_slip": {"vehicle": vehicle, "cable": cable, "dl_m": LOAD_TIP_SLIP_M}}
            obs.bus.publish(control_key(obs.team.name), json.dumps(slip).encode())
    elif row.name == "arena-gust":
        push = {"push": {"vehicle": GUST_AGENT, "dv_mps": [GUST_DV_MPS, 0.0, 0.0]}}
        obs.bus.publish(control_key(obs.team.name), json.dumps(push).encode())
    elif row.name == "slack-cable":
        slip = {"cable_slip": {"vehicle": VICTIM, "cable": 0, "dl_m": CABLE_SLIP_M}}
        obs.bus.publish(control_key(obs.team.name), json.dumps(slip).encode())
    else:
        raise ValueError(f"row {row.name!r}: no fault action")


def _rc_override(obs: Any) -> None:
    """Agent VICTIM's pilot moves the sticks (the simulator's ``rc_override`` control)."""
    from sitl.run import control_key

    payload = json.dumps({"rc_override": {"vehicle": VICTIM}}).encode()
    obs.bus.publish(control_key(obs.team.name), payload)


async def _pilot_in_takeoff(obs: Any, ctx: RowContext, flight: Flight) -> None:
    """Launch; RC_TAKEOFF_S into agent VICTIM's take-off its pilot takes over; watch the
    team give the take-off up (the launch must fail) until everyone else is down."""
    from groundstation import flight as gs_flight

    launch = asyncio.create_task(gs_flight.launch(obs.bus, obs.watch))
    try:
        deadline = time.monotonic() + 60.0
        while not (s := obs.status.get(VICTIM)) or s.mode != "TAKEOFF":
            if launch.done() or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.05)
        await asyncio.sleep(RC_TAKEOFF_S)
        flight.fault_s = flight.hover_s = time.time()
        ctx.scenario_started = True
        _rc_override(obs)
        try:
            await asyncio.wait_for(asyncio.shield(launch), gs_flight.TAKEOFF_TIMEOUT_S)
            flight.notes["launch"] = "hovering"
        except (gs_flight.FlightError, TimeoutError) as exc:
            flight.notes["launch"] = f"failed: {exc}"[:300]
        others = [j for j in range(obs.team.n_robots) if j != VICTIM]
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            if all((s := obs.status.get(j)) and s.mode == "IDLE" for j in others):
                break
            await asyncio.sleep(0.1)
        await asyncio.sleep(TAIL_S)
    finally:
        launch.cancel()
        with contextlib.suppress(BaseException):
            await launch
    flight.end_s = time.time()


def _pilot_after(ctx: RowContext, flight: Flight) -> None:
    """From the simulator's log, the autopilot's own mode log: did vehicle VICTIM's
    autopilot take the pilot's sticks, and did it enter OFFBOARD again after that?"""
    log = ctx.stack.member("sitl").log_path.read_text(errors="replace").splitlines()
    took = [k for k, line in enumerate(log) if f"vehicle {VICTIM}: Pilot took over" in line]
    notes = flight.notes
    notes["override_logged"] = bool(took)
    after = log[took[0] :] if took else []
    entry = f"vehicle {VICTIM}: mode "
    modes = [ln.split(entry, 1)[1] for ln in after if entry in ln]
    notes["victim_modes_after_override"] = modes
    notes["offboard_after_override"] = sum(m.endswith("-> FlightMode.OFFBOARD") for m in modes)


async def _restart(obs: Any, ctx: RowContext, flight: Flight) -> None:
    """Restart the killed agent; record the modes it reports once connected."""
    member = ctx.stack.member(f"agent{VICTIM}")
    member.process.wait()
    ctx.stack.restart(member.name)
    restart_s = time.time()
    flight.notes["restart_s"] = restart_s
    deadline = time.monotonic() + 90.0
    while time.monotonic() < deadline:
        modes = [s.mode for t, s in flight.statuses if t > restart_s and s.agent_id == VICTIM]
        if any(m != "CONNECTING" for m in modes):
            break
        await asyncio.sleep(0.1)
    await asyncio.sleep(2.0)
    flight.notes["restarted_modes"] = sorted(
        {s.mode for t, s in flight.statuses if t > restart_s and s.agent_id == VICTIM}
    )


def _link_cut_after(obs: Any, ctx: RowContext, flight: Flight) -> None:
    status = obs.status.get(VICTIM)
    truth = obs.truth[-1][1] if obs.truth else {}
    notes = flight.notes
    notes["autopilot_health_after"] = bool(status and status.health.get("autopilot"))
    if status is not None and status.robot_p is not None and f"uav{VICTIM}" in truth:
        err = float(np.linalg.norm(np.asarray(status.robot_p) - truth[f"uav{VICTIM}"].p))
        notes["telemetry_error_after_m"] = err
    log = ctx.stack.member("sitl").log_path.read_text(errors="replace")
    notes["failsafe_logged"] = f"vehicle {VICTIM}: offboard signal lost" in log


# --- child: one row ----------------------------------------------------------------------


def _row_arena(row: Row, scenario: str, team: Any) -> Any:
    """The row's arena: the team file's, or with its +x wall ``row.arena_wall_m`` beyond
    the farthest body of the nominal formation over the take-off and the scenario."""
    from onboard.control.mission import takeoff_targets
    from onboard.core.arena import nominal_bodies
    from sitl.testbed.demo import SCENARIOS

    if row.arena_wall_m is None:
        return team.arena
    _, flown = nominal_bodies(make_trajectory(SCENARIOS[scenario].spec), team)
    far = max(float(flown[:, :, 0].max()), max(p[0] for p in takeoff_targets(team)))
    hi = team.arena.max_m
    return dataclasses.replace(
        team.arena,
        max_m=(far + row.arena_wall_m, hi[1], hi[2]),
        margin_m=row.arena_margin_m if row.arena_margin_m is not None else team.arena.margin_m,
    )


def _gust_at_s(team: Any, spec: Any) -> float:
    """When, FAULT_AT_S or later into the scenario, agent GUST_AGENT's nominal place is
    farthest along +x (nearest the arena-gust row's wall) [s]."""
    from onboard.core.arena import nominal_bodies

    t, bodies = nominal_bodies(make_trajectory(spec), team)
    later = t >= FAULT_AT_S
    return float(t[later][int(np.argmax(bodies[later, 1 + GUST_AGENT, 0]))])


def run_row(
    row: Row, scenario: str, team_file: Path, workdir: Path, plan_file: Path | None
) -> dict[str, Any]:
    """Run one row here (in the harness namespace for netns rows); the row's result."""
    from sitl.testbed.netns import read_plan
    from sitl.testbed.stack import Stack

    team = load_team(team_file)
    if row.safety or row.arena_wall_m is not None:  # the row's own team file, beside its logs
        safety = dataclasses.replace(team.safety, **dict(row.safety))
        team = dataclasses.replace(team, safety=safety, arena=_row_arena(row, scenario, team))
        workdir.mkdir(parents=True, exist_ok=True)
        team_file = workdir / "team.toml"
        team_file.write_text(dump_team_toml(team))
    plan = read_plan(plan_file) if plan_file is not None else None
    relay_config = workdir / "relay.json" if plan is not None else None
    agent_args = {VICTIM: row.victim_args} if row.victim_args else {}
    stack = Stack(
        team_file, workdir, onboard_args=("--no-compile",), network=plan, agent_args=agent_args
    )
    ctx = RowContext(row, stack, plan, relay_config)
    result: dict[str, Any] = {"name": row.name}
    try:
        if plan is not None and plan.via_relay and relay_config is not None:
            ctx.relay = _start_relay(plan, relay_config, workdir)
        with stack:
            flight = asyncio.run(fly_row(row, scenario, stack, ctx))
        # the services' tick logs say why each mode began (readable once stopped)
        flight.notes["mode_changes"] = mode_changes(workdir / "logs")
        if ctx.loss_counters:
            result["loss_counters"] = ctx.loss_counters
        passed, observed, figs = judge(row, team, flight)
        result |= {"pass": passed, "observed": observed, "figures": figs}
    except Exception as exc:
        changes = _safe_mode_changes(workdir / "logs")
        hold = [e for e in changes if isinstance(e, dict) and e["mode"] == "HOLD"][:1]
        why = f"; first HOLD: {hold[0]['agent']}: {hold[0]['reason']}" if hold else ""
        result |= {
            "pass": False,
            "pre_fault": not ctx.scenario_started,
            "observed": f"row did not complete: {type(exc).__name__}: {exc}{why}",
            "error": traceback.format_exc()[-3000:],
            "statuses": _last_statuses(ctx.obs),
            "mode_changes": changes,
            "logs": stack.logs(1500),
        }
    finally:
        if ctx.relay is not None:
            ctx.relay.terminate()
            try:
                ctx.relay.wait(5.0)
            except subprocess.TimeoutExpired:
                ctx.relay.kill()
                ctx.relay.wait()
            stats = workdir / "relay-stats.json"
            if stats.exists():
                result["relay"] = json.loads(stats.read_text())
    return result


def mode_changes(log_dir: Path) -> list[dict[str, Any]]:
    """Every agent's mode changes with their reasons, from the tick logs, in time order."""
    from onboard.io.mcap import read_records

    if not log_dir.exists():
        return []
    out = []
    for rec in read_records(log_dir, topics=["events"]):
        if "mode" in rec.record:
            agent = Path(rec.path).name.split("-", 1)[0]
            out.append({"agent": agent, "t_s": rec.t_s, **rec.record})
    return sorted(out, key=lambda e: e["t_s"])


def _safe_mode_changes(log_dir: Path) -> list[dict[str, Any]] | str:
    try:
        return mode_changes(log_dir)
    except Exception as exc:  # a diagnosis must not hide the row's own error
        return f"unreadable: {exc}"


def _last_statuses(obs: Any) -> dict[str, Any]:
    """Mode and alerts of each agent's last status (for a row that did not complete)."""
    if obs is None:
        return {}
    out: dict[str, Any] = {
        str(i): {"mode": s.mode, "alerts": list(s.alerts), "rejected": dict(s.rejected_messages)}
        for i, s in obs.status.items()
    }
    out["first_holds"] = first_holds(Flight(statuses=obs.history))
    out["truth_samples"] = len(obs.truth)
    out["last_truth_age_s"] = time.time() - obs.truth[-1][0] if obs.truth else None
    return out


def _start_relay(plan: Any, config: Path, workdir: Path) -> subprocess.Popen[bytes]:
    from sitl.testbed.relay import write_faults

    write_faults(config, Impairment())
    log = (workdir / "relay.log").open("wb")
    # the relay stands for network hardware: it must not queue behind the agents
    argv = ["nice", "-n", "-10", sys.executable, "-m", "sitl.testbed.relay"]
    argv += ["--upstream-host", plan.relay_ip]
    for route in plan.relay_routes():
        argv += ["--route", route]
    argv += ["--config", str(config), "--stats", str(workdir / "relay-stats.json")]
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    log.close()
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        if "relay ready" in (workdir / "relay.log").read_text(errors="replace"):
            return proc
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"relay did not start: {(workdir / 'relay.log').read_text()[-2000:]}")


# --- parent: the matrix ------------------------------------------------------------------


def run_matrix(
    rows: Sequence[Row], scenario: str, team_file: Path, workdir: Path
) -> list[dict[str, Any]]:
    from sitl.testbed.netns import TestNet, unavailable_reason, write_plan

    team = load_team(team_file)
    netns_reason = unavailable_reason() if any(r.host == "netns" for r in rows) else None
    results = []
    for row in rows:
        row_dir = workdir / row.name
        row_dir.mkdir(parents=True, exist_ok=True)
        base = {
            "name": row.name,
            "fault": row.fault,
            "expected": row.expected,
            "host": row.host,
            "counted": row.counted,
        }
        if row.host == "netns" and netns_reason is not None:
            results.append(
                base
                | {
                    "pass": None,
                    "skipped": netns_reason,
                    "observed": f"skipped: {netns_reason}",
                }
            )
            _print_progress(results[-1])
            continue
        argv = [
            sys.executable,
            "-m",
            "sitl.cli",
            "faults",
            "--run-row",
            row.name,
            "--scenario",
            scenario,
            "--team",
            str(team_file),
            "--workdir",
            str(row_dir),
        ]
        t0 = time.monotonic()
        load0 = os.getloadavg()[0]
        earlier: list[str] = []
        for attempt in range(1 + PRE_FAULT_RETRIES):
            attempt_dir = row_dir if attempt == 0 else row_dir / f"retry{attempt}"
            attempt_dir.mkdir(parents=True, exist_ok=True)
            args = [*argv[:-1], str(attempt_dir)]
            if row.host == "netns":
                with TestNet(team.n_robots, team.edges(), via_relay=row.relay.impaired) as net:
                    plan_file = attempt_dir / "netplan.json"
                    write_plan(net.plan, plan_file)
                    prefix = net.plan.exec_prefix("gs")
                    result = _child([*prefix, *args, "--plan", str(plan_file)], attempt_dir)
            else:
                result = _child(args, attempt_dir)
            if not result.get("pre_fault"):
                break
            # the team failed before the fault began (e.g. a starved process on a busy
            # machine): that says nothing about the fault, so the row runs once more
            earlier.append(str(result.get("observed", "")))
        result = base | result
        if earlier:
            result["earlier_attempts"] = earlier
        result["duration_s"] = round(time.monotonic() - t0, 1)
        # the machine's 1-min load average before and after (2 cores: > 2 means waiting)
        result["load_average"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
        results.append(result)
        _print_progress(result)
    return results


def _child(argv: list[str], row_dir: Path) -> dict[str, Any]:
    out = row_dir / "result.json"
    out.unlink(missing_ok=True)
    with (row_dir / "row.log").open("wb") as log:
        proc = subprocess.Popen(
            [*argv, "--out", str(out)], stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        try:
            proc.wait(ROW_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(15.0)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            return {"pass": False, "observed": f"row timed out after {ROW_TIMEOUT_S:g} s"}
    if not out.exists():
        tail = (row_dir / "row.log").read_text(errors="replace")[-2000:]
        rc = proc.returncode
        how = f"killed by signal {-rc}" if rc < 0 else f"exited {rc}"
        return {
            "pass": False,
            # a row process killed from outside never ran its fault: run it again
            "pre_fault": rc < 0,
            "observed": f"row process {how} without a result",
            "error": tail,
        }
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def _print_progress(r: dict[str, Any]) -> None:
    verdict = "SKIP" if r.get("pass") is None else ("pass" if r["pass"] else "FAIL")
    print(f"[{verdict}] {r['name']}: {r.get('observed', '')}", flush=True)


def _fmt(x: Any, scale: float = 1.0, digits: int = 1) -> str:
    if not isinstance(x, int | float) or not math.isfinite(x):
        return "-"
    return f"{x * scale:.{digits}f}"


def table(results: Sequence[dict[str, Any]]) -> str:
    head = (
        f"{'fault':<46} {'result':<6} {'rms cm':>6} {'max cm':>6} {'ori°':>5} {'αviol':>5}  "
        "expected / observed"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        f = r.get("figures", {})
        verdict = "skip" if r.get("pass") is None else ("pass" if r["pass"] else "FAIL")
        lines.append(
            f"{r['fault'][:46]:<46} {verdict:<6} {_fmt(f.get('rms_pos_m'), 100):>6} "
            f"{_fmt(f.get('max_pos_m'), 100):>6} {_fmt(f.get('max_ori_deg')):>5} "
            f"{_fmt(f.get('alpha_violations'), digits=0):>5}  expected: {r['expected']}"
        )
        lines.append(f"{'':<76}observed: {r.get('observed', '')}")
    return "\n".join(lines)


def summary(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    counted = [r for r in results if r.get("counted", True) and r.get("pass") is not None]
    return {
        "survived": sum(1 for r in counted if r["pass"]),
        "tried": len(counted),
        "skipped": sum(1 for r in results if r.get("pass") is None),
    }


def json_rows(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for r in results:
        f = r.get("figures", {})
        row = {
            "name": r["name"],
            "fault": r["fault"],
            "expected": r["expected"],
            "observed": r.get("observed", ""),
            "pass": r.get("pass"),
            "rms_pos_m": _none_if_nan(f.get("rms_pos_m")),
            "max_pos_m": _none_if_nan(f.get("max_pos_m")),
            "max_ori_deg": _none_if_nan(f.get("max_ori_deg")),
            "alpha_violations": f.get("alpha_violations"),
            "host": r.get("host"),
            "counted": r.get("counted", True),
        }
        keys = ("skipped", "duration_s", "load_average", "earlier_attempts", "error", "relay")
        for key in (*keys, "loss_counters"):
            if key in r:
                row[key] = r[key]
        row["figures"] = {k: _none_if_nan(v) for k, v in f.items()}
        out.append(row)
    return out


def _none_if_nan(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="flycrane-sitl faults",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--scenario", choices=("circle", "line"), default="circle")
    ap.add_argument("--rows", help=f"comma-separated subset of: {', '.join(ROWS_BY_NAME)}")
    ap.add_argument("--team", default=str(TEAMS_DIR / "paper3.toml"))
    ap.add_argument("--workdir", help="keep each row's logs here (default: a temporary directory)")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--list", action="store_true", help="list the rows and exit")
    ap.add_argument("--run-row", help=argparse.SUPPRESS)
    ap.add_argument("--plan", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(list(argv))
    if args.list:
        for r in ROWS:
            print(f"{r.name:<12} [{r.host}] {r.fault} -> {r.expected}")
        return 0
    if args.run_row:
        row = ROWS_BY_NAME[args.run_row]
        result = run_row(
            row,
            args.scenario,
            Path(args.team),
            Path(args.workdir),
            Path(args.plan) if args.plan else None,
        )
        Path(args.out).write_text(json.dumps(result, indent=1, default=_json_default))
        return 0
    names = args.rows.split(",") if args.rows else list(ROWS_BY_NAME)
    unknown = [n for n in names if n not in ROWS_BY_NAME]
    if unknown:
        ap.error(f"--rows: unknown row {unknown[0]!r}; expected some of {list(ROWS_BY_NAME)}")
    rows = [ROWS_BY_NAME[n] for n in names]
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(args.workdir or tmp).resolve()
        results = run_matrix(rows, args.scenario, Path(args.team).resolve(), workdir)
    print()
    print(table(results))
    s = summary(results)
    print(
        f"\nfaults survived / tried: {s['survived']} / {s['tried']} "
        f"(skipped {s['skipped']}); scenario {args.scenario}"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"rows": json_rows(results), **s, "scenario": args.scenario},
                indent=2,
                default=_json_default,
            )
        )
    ran = [r for r in results if r.get("pass") is not None]
    return 0 if all(r["pass"] for r in ran) else 1


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
