"""``flycrane-sitl faults``: the fault matrix on the full stack (issue 7, DESIGN §8).

::

    flycrane-sitl faults [--scenario circle|line] [--rows NAME,...] [--team FILE]
                         [--workdir DIR] [--json PATH] [--list]

Each row flies a fresh team — ``flycrane-sitl run`` + N ``flycrane-onboard``
(:class:`sitl.testbed.stack.Stack`) — through arm → take-off → hover → transfer to the
scenario's start → settle → the scenario (the demo's circle or line,
:data:`sitl.testbed.demo.SCENARIOS`), provokes its fault, and judges what happened
from the simulator's ground truth (``sim/truth``) and the agents' statuses as
a ground station receives them. No landing: the row ends 2 s after the
scenario. Rows run one after the other, each in a child process (so a hung
row is killed and the next one starts clean). A row whose team fails before
its fault begins (on a busy machine a starved process can send the team to
HOLD during the transfer) says nothing about the fault: it is run once more,
and the first attempt is kept in the JSON (``earlier_attempts``).

Where a row runs:

``netns``
    The network rows and the autopilot-link cut run on networked test hosts
    (:mod:`sitl.testbed.netns`): each onboard process in its own network namespace,
    peers talking over UDP through the delay relay (:mod:`sitl.testbed.relay`), loss
    and the link cut made by nftables. They need root, iproute2 and nftables;
    without them they are reported **skipped** with the reason (never passed).
``loopback``
    The other rows use the loopback stack (TCP between all peers); they act
    on a process, the simulator or an agent's clock, not on the network.

Rows (:data:`ROWS`; the fault starts when the scenario starts for the network
rows, :data:`FAULT_AT_S` into the scenario for the others):

- ``loss-5``, ``loss-20``: packet loss 5 % / 20 % on every peer link (each
  direction); ``delay-20``: 20 ms ± 5 ms (uniform 15–25 ms, order kept);
  ``delay-50``: 50 ms; ``reorder``: 0.5–4.5 ms, each datagram on its own, so later
  ones overtake (Zenoh's transport drops a datagram older than one it already
  delivered, so on the wire reordering becomes loss of the overtaken message).
- ``kill``: SIGKILL of agent 1; its neighbours must be in HOLD within
  :data:`KILL_HOLD_S` (upper bound: arrival of the first HOLD status), α
  inside its bounds and no robot–robot distance below :data:`MIN_SEPARATION_M`
  until the end; restarted, agent 1 must come back in IDLE or HOLD, never
  TRACKING.
- ``mocap-0.3``, ``mocap-2``: MoCap silent for 0.3 s (rides through: nobody
  leaves TRACKING) / 2 s (every agent in HOLD within ``mocap_timeout_s`` + 0.3 s),
  via the simulator control ``sim/control`` (:mod:`sitl.run`).
- ``mavlink-cut``: agent 1's MAVLink link dropped for 2 s: the autopilot's
  offboard-loss failsafe holds the vehicle (the simulator logs it), and after
  the cut agent 1 has its autopilot link and fresh telemetry again.
- ``skew-5``, ``skew-50``: agent 1's clock 5 ms / 50 ms behind the others
  (``flycrane-onboard --clock-offset-s``): 5 ms is within what the tick
  alignment tolerates (the demo figures hold, no alert); 50 ms is not, and a
  ``clock_skew`` alert must be in the statuses.
- ``solver-nan``: agent 1's solver returns NaN (``--inject solver-nan``, on at
  SIGUSR1): it flies its shifted plan for ``plan_reuse_s``, then HOLD; nothing
  non-finite reaches a peer.
- ``baseline``: no fault, on the netns hosts (the reference for the others;
  not counted in "survived / tried").

Judged figures. *Demo acceptance* (``loss-5``, ``delay-20``, ``reorder``,
``skew-5``, ``baseline``): the demo's tracking criteria
(:data:`sitl.testbed.demo.TRACKING`: load RMS ≤ 3 cm, max ≤ 6 cm, orientation max ≤ 5°,
no α violation) over the scenario, and nobody in HOLD. *Safe*: from the
scenario's start to the end, every α_i within [α_min, α_max], every pair of
robots at least :data:`MIN_SEPARATION_M` apart and every robot above
:data:`MIN_HEIGHT_M`. *Reported*: the agents' statuses show it (a
``peer_late`` alert, or missed ADMM deadlines). Tracking figures (``rms_pos_m``
…) are over the scenario until the first HOLD, if any.

Table on stdout; ``--json PATH`` writes ``{"rows": [{"fault", "expected",
"observed", "pass", "rms_pos_m", ...}], "survived", "tried", ...}`` (``pass`` is
``null`` for a skipped row, with ``skipped``: the reason). Exit 0 when every
row that ran passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from groundstation import report as gs_report
from onboard.config import TEAMS_DIR, TeamConfig, load_team
from onboard.core import model
from onboard.core.reference import make_trajectory
from onboard.io.bus.impair import Impairment
from onboard.protocol import messages

#: Into the scenario when a timed fault starts [s].
FAULT_AT_S = 5.0
#: The scenario is followed this long after it ends [s].
TAIL_S = 2.0
#: Neighbours of a killed agent must be in HOLD this soon [s].
KILL_HOLD_S = 0.5
#: Closest two robots may come [m].
MIN_SEPARATION_M = 0.5
#: Lowest a robot may go after take-off (no crash) [m].
MIN_HEIGHT_M = 0.3
#: Agent the single-agent faults act on.
VICTIM = 1
#: Longest a row may take before its child process is killed [s].
ROW_TIMEOUT_S = 420.0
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
        "clock_skew alert in status; team safe",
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
)
ROWS_BY_NAME = {r.name: r for r in ROWS}
MOCAP_DROPOUT_S = {"mocap-0.3": 0.3, "mocap-2": 2.0}
#: Rows whose fault is there from the processes' start.
SKEW_JUDGES = ("skew_ok", "skew_alert")
LINK_CUT_S = 2.0


# --- the flight of one row (child process) ---------------------------------------------


@dataclass
class Flight:
    """What the ground station saw during one row (UNIX times, receive times for statuses)."""

    statuses: list[tuple[float, messages.AgentStatus]] = field(default_factory=list)
    truth: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    reference: messages.ReferenceAnnouncement | None = None
    fault_s: float = math.nan
    fault_end_s: float = math.nan
    end_s: float = math.nan
    #: When every agent hovered after take-off.
    hover_s: float = math.nan
    notes: dict[str, Any] = field(default_factory=dict)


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
    from onboard.io.bus.zenoh import ZenohBus
    from onboard.io.zenoh_config import load_config
    from sitl.testbed.demo import SCENARIOS
    from sitl.testbed.mission import MissionError, Observer

    team = stack.team
    flight = Flight()
    async with ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus:
        obs = Observer(bus, team)
        ctx.obs = obs
        flight.statuses, flight.truth = obs.history, obs.truth
        await obs.wait_modes({"IDLE"}, 120.0, "start-up")
        await gs_flight.launch(bus, obs.watch)
        flight.hover_s = time.time()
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
    elif row.judge in SKEW_JUDGES:
        flight.fault_s = start_s  # skewed from the start; judged over the scenario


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


# --- judging -----------------------------------------------------------------------------


def _first_hold(flight: Flight, agents: Sequence[int], after_s: float) -> dict[int, float]:
    out: dict[int, float] = {}
    for t, s in flight.statuses:
        if t >= after_s and s.agent_id in agents and s.agent_id not in out and s.mode == "HOLD":
            out[s.agent_id] = t
    return out


def first_holds(flight: Flight, after_s: float = -math.inf) -> list[dict[str, Any]]:
    """Per agent, its first HOLD status after ``after_s``: when, and the alerts it gave
    (the earliest one is the root cause; the others usually say ``peer_stopped``)."""
    seen: dict[int, dict[str, Any]] = {}
    for t, s in flight.statuses:
        if t >= after_s and s.mode == "HOLD" and s.agent_id not in seen:
            seen[s.agent_id] = {"agent": s.agent_id, "t_s": t, "alerts": list(s.alerts)}
    return sorted(seen.values(), key=lambda h: h["t_s"])


def figures(team: TeamConfig, flight: Flight) -> dict[str, Any]:
    """Tracking (until the first HOLD), safety (whole scenario) and status figures."""
    ref = flight.reference
    if ref is not None:
        start = ref.start_time_s
        end = start + make_trajectory(ref.trajectory).duration_s
    else:  # the team stopped before the scenario: judged from the hover on
        start = end = flight.hover_s
    poses = gs_report.poses_from_truth(flight.truth, team.n_robots)
    holds = _first_hold(flight, range(team.n_robots), start)
    cut = min([end, *holds.values()])
    scored = [s for t, s in flight.statuses if start <= t <= cut]
    refs = [ref] if ref is not None else []
    m = gs_report.metrics_from_samples(team, [p for p in poses if p.t_s <= cut], refs, scored)
    out: dict[str, Any] = {
        k: getattr(m, k)
        for k in ("rms_pos_m", "max_pos_m", "max_ori_deg", "alpha_violations", "tracking_samples")
    }
    out["deadline_miss_ratio"] = m.deadline_miss_ratio
    out["tracked_until_s"] = cut - start
    c = team.controller
    circles = model.team_circles(team)
    alphas, seps, heights = [], [], []
    for p in poses:
        if not start <= p.t_s <= flight.end_s:
            continue
        alphas.append(model.cable_angles(circles, p.load_p, p.load_q, p.robots_p))
        r = p.robots_p
        d = [np.linalg.norm(r[i] - r[j]) for i in range(len(r)) for j in range(i + 1, len(r))]
        seps.append(min(d))
        heights.append(float(r[:, 2].min()))
    a = np.array(alphas) if alphas else np.full((1, team.n_robots), np.nan)
    out["alpha_min_rad"] = float(np.nanmin(a))
    out["alpha_max_rad"] = float(np.nanmax(a))
    out["alpha_violations_all"] = int(np.sum((a < c.alpha_min_rad) | (a > c.alpha_max_rad)))
    out["min_separation_m"] = float(min(seps)) if seps else math.nan
    out["min_height_m"] = float(min(heights)) if heights else math.nan
    out["safe"] = bool(
        alphas
        and out["alpha_violations_all"] == 0
        and out["min_separation_m"] >= MIN_SEPARATION_M
        and out["min_height_m"] >= MIN_HEIGHT_M
    )
    out["hold_after_start_s"] = {str(i): round(t - start, 3) for i, t in sorted(holds.items())}
    roots = first_holds(flight, start)
    if roots:
        out["first_hold"] = roots[0] | {"after_start_s": round(roots[0]["t_s"] - start, 3)}
    alerts: set[str] = set()
    for t, s in flight.statuses:
        if start <= t <= flight.end_s:
            alerts |= {a.split(":", 1)[0] for a in s.alerts}
    out["alerts"] = sorted(alerts)
    from_s = flight.fault_s if math.isfinite(flight.fault_s) else start
    under_fault = [s for t, s in flight.statuses if from_s <= t <= flight.end_s]
    out["deadline_misses_under_fault"] = _counter_growth(under_fault, "deadline_misses")
    non_finite = max(
        [int(s.rejected_messages.get("non_finite", 0)) for _, s in flight.statuses] or [0]
    )
    out["non_finite_rejected"] = non_finite
    return out


def _counter_growth(statuses: Sequence[messages.AgentStatus], attr: str) -> int:
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    for s in statuses:
        first.setdefault(s.agent_id, int(getattr(s, attr)))
        last[s.agent_id] = int(getattr(s, attr))
    return sum(max(0, last[i] - first[i]) for i in last)


def _acceptance(f: dict[str, Any]) -> tuple[bool, list[str]]:
    from sitl.testbed.demo import TRACKING

    failed = [
        f"{c.key} {f.get(c.key)!r} > {c.limit:g}"
        for c in TRACKING
        if not c.check(f.get(c.key))["ok"]
    ]
    if f["hold_after_start_s"]:
        failed.append(f"HOLD: {f['hold_after_start_s']}")
    return not failed, failed


def _safety_text(f: dict[str, Any]) -> str:
    return (
        f"alpha {f['alpha_min_rad']:.2f}-{f['alpha_max_rad']:.2f} rad "
        f"({f['alpha_violations_all']} out), min sep {f['min_separation_m']:.2f} m, "
        f"min z {f['min_height_m']:.2f} m"
    )


def judge(row: Row, team: TeamConfig, flight: Flight) -> tuple[bool, str, dict[str, Any]]:
    """(pass, observed behaviour in words, figures)."""
    f = figures(team, flight)
    f.update(flight.notes)
    start = flight.reference.start_time_s if flight.reference is not None else flight.hover_s
    safe = f["safe"]
    words: list[str] = []
    if row.judge in ("acceptance", "skew_ok"):
        ok, failed = _acceptance(f)
        words.append("acceptance met" if ok else "acceptance missed: " + "; ".join(failed))
        if row.judge == "skew_ok":
            skew = "clock_skew" in f["alerts"]
            words.append("clock_skew alert" if skew else "no clock_skew alert")
            ok = ok and not skew
        passed = ok and safe
    elif row.judge == "safe_reported":
        reported = "peer_late" in f["alerts"] or f["deadline_misses_under_fault"] > 0
        words.append(
            f"{f['deadline_misses_under_fault']} missed ADMM iterations, alerts {f['alerts']}"
        )
        if f["hold_after_start_s"]:
            words.append(f"HOLD at {f['hold_after_start_s']} s")
        passed = safe and reported
    elif row.judge == "kill":
        peers = list(team.neighbours(VICTIM))
        holds = _first_hold(flight, peers, flight.fault_s)
        delays = {j: holds[j] - flight.fault_s for j in holds}
        f["hold_after_kill_s"] = {str(j): round(d, 3) for j, d in delays.items()}
        all_held = len(holds) == len(peers) and all(d <= KILL_HOLD_S for d in delays.values())
        modes = f.get("restarted_modes", [])
        rejoin = bool(modes) and "TRACKING" not in modes and bool({"IDLE", "HOLD"} & set(modes))
        words.append(f"others HOLD after {f['hold_after_kill_s']} s (first HOLD status)")
        words.append(f"restarted agent reported {modes}")
        passed = all_held and rejoin and safe
    elif row.judge == "mocap_ride":
        held = _first_hold(flight, range(team.n_robots), start)
        words.append("no HOLD" if not held else f"HOLD at {f['hold_after_start_s']} s")
        passed = not held and safe
    elif row.judge == "mocap_hold":
        limit = team.safety.mocap_timeout_s + 0.3
        holds = _first_hold(flight, range(team.n_robots), flight.fault_s)
        delays = {i: round(t - flight.fault_s, 3) for i, t in holds.items()}
        f["hold_after_dropout_s"] = {str(i): d for i, d in delays.items()}
        words.append(f"HOLD after {f['hold_after_dropout_s']} s")
        passed = len(holds) == team.n_robots and all(d <= limit for d in delays.values()) and safe
    elif row.judge == "link_cut":
        ok = bool(f.get("failsafe_logged")) and bool(f.get("autopilot_health_after"))
        err = f.get("telemetry_error_after_m", math.inf)
        words.append(
            f"failsafe {'logged' if f.get('failsafe_logged') else 'NOT logged'}, autopilot link "
            f"{'up' if f.get('autopilot_health_after') else 'DOWN'} after, telemetry error "
            f"{err:.3f} m"
        )
        if f["hold_after_start_s"]:
            words.append(f"HOLD at {f['hold_after_start_s']} s")
        passed = ok and err < 0.1 and safe
    elif row.judge == "skew_alert":
        skew = "clock_skew" in f["alerts"]
        words.append("clock_skew alert" if skew else "NO clock_skew alert")
        if f["hold_after_start_s"]:
            words.append(f"HOLD at {f['hold_after_start_s']} s")
        passed = skew and safe
    elif row.judge == "solver_nan":
        reuse = team.safety.plan_reuse_s
        hold = _first_hold(flight, [VICTIM], flight.fault_s).get(VICTIM)
        delay = None if hold is None else hold - flight.fault_s
        f["victim_hold_after_s"] = delay
        rest = _first_hold(flight, [j for j in range(team.n_robots) if j != VICTIM], flight.fault_s)
        words.append(
            f"agent {VICTIM} HOLD after {delay:.3f} s"
            if delay is not None
            else f"agent {VICTIM} never HOLD"
        )
        words.append(
            f"others HOLD after { {j: round(t - flight.fault_s, 3) for j, t in rest.items()} } s"
        )
        words.append(f"{f['non_finite_rejected']} non-finite messages rejected by peers")
        timely = delay is not None and reuse - 0.1 <= delay <= reuse + 0.4
        passed = timely and f["non_finite_rejected"] == 0 and safe
    else:
        raise ValueError(f"unknown judge {row.judge!r}")
    # the first HOLD while the row watched (not while the stack was being stopped)
    watched = (start - TAIL_S, flight.end_s + 0.5)
    hold_events = [
        e
        for e in f.get("mode_changes", [])
        if e["mode"] == "HOLD" and watched[0] <= e["t_s"] <= watched[1]
    ]
    if hold_events:
        words.append(f"first HOLD: {hold_events[0]['agent']}: {hold_events[0]['reason']}")
    if "stopped" in f:
        words.append(f"team stopped before the scenario ({f['stopped'][:80]})")
    words.append("safe" if safe else "UNSAFE: " + _safety_text(f))
    return passed, "; ".join(words), f


# --- child: one row ----------------------------------------------------------------------


def run_row(
    row: Row, scenario: str, team_file: Path, workdir: Path, plan_file: Path | None
) -> dict[str, Any]:
    """Run one row here (in the harness namespace for netns rows); the row's result."""
    from sitl.testbed.netns import read_plan
    from sitl.testbed.stack import Stack

    team = load_team(team_file)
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
