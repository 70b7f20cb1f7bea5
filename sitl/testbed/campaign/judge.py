"""What was seen in one row's flight, its figures, and the verdict against the row's
expectation (:mod:`sitl.testbed.campaign`)."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from groundstation import report as gs_report
from onboard.config import TeamConfig
from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.reference import make_trajectory
from onboard.protocol import messages
from sitl.testbed.campaign.rows import (
    HEARTBEAT_S,
    KILL_HOLD_S,
    MIN_HEIGHT_M,
    MIN_SEPARATION_M,
    MOCAP_CLOCK_S,
    PILOT_STOP_S,
    TAIL_S,
    VICTIM,
    Row,
)
from sitl.testbed.mission import landing_figures

# --- what one row's flight saw -----------------------------------------------------------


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


# --- judging -----------------------------------------------------------------------------


def _first_mode(flight: Flight, j: int, modes: frozenset[str], after_s: float) -> Any:
    """Agent ``j``'s first status in one of ``modes`` after ``after_s`` (time, status)."""
    seen = ((t, s) for t, s in flight.statuses if t >= after_s and s.agent_id == j)
    return next(((t, s) for t, s in seen if s.mode in modes), None)


def _first_hold(flight: Flight, agents: Sequence[int], after_s: float) -> dict[int, float]:
    """When each of ``agents`` first reported HOLD after ``after_s`` (those that did)."""
    firsts = {j: _first_mode(flight, j, frozenset({"HOLD"}), after_s) for j in agents}
    return {j: first[0] for j, first in firsts.items() if first is not None}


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
    alphas, seps, heights, tilts, others_heights = [], [], [], [], []
    for p in poses:
        if not start <= p.t_s <= flight.end_s:
            continue
        alphas.append(model.cable_angles(circles, p.load_p, p.load_q, p.robots_p))
        tilts.append(math.degrees(quat.tilt_rad(p.load_q)))
        r = p.robots_p
        d = [np.linalg.norm(r[i] - r[j]) for i in range(len(r)) for j in range(i + 1, len(r))]
        seps.append(min(d))
        heights.append(float(r[:, 2].min()))
        others_heights.append(float(np.delete(r[:, 2], VICTIM).min()))
    a = np.array(alphas) if alphas else np.full((1, team.n_robots), np.nan)
    out["alpha_min_rad"] = float(np.nanmin(a))
    out["alpha_max_rad"] = float(np.nanmax(a))
    out["alpha_violations_all"] = int(np.sum((a < c.alpha_min_rad) | (a > c.alpha_max_rad)))
    out["min_separation_m"] = float(min(seps)) if seps else math.nan
    out["min_height_m"] = float(min(heights)) if heights else math.nan
    out["min_height_others_m"] = float(min(others_heights)) if others_heights else math.nan
    #: The load's largest tilt from level over the same span [deg].
    out["max_tilt_deg"] = float(max(tilts)) if tilts else math.nan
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
        f"min z {f['min_height_m']:.2f} m, load tilt up to {f['max_tilt_deg']:.0f} deg"
    )


def _judge_pilot(
    row: Row, team: TeamConfig, flight: Flight, f: dict[str, Any], words: list[str]
) -> tuple[bool, bool]:
    """The pilot rows: VICTIM yields (HOLD, reason naming POSCTL), its autopilot never
    back in OFFBOARD; the others stop within PILOT_STOP_S (tracking: HOLD; take-off:
    LANDING, then down). Returns (pass, safe); take-off safety is separation alone."""
    t0 = flight.fault_s
    held = _first_mode(flight, VICTIM, frozenset({"HOLD"}), t0)
    seen = ((t, s) for t, s in flight.statuses if t >= t0 and s.agent_id == VICTIM)
    yielded = next(((t, s) for t, s in seen if s.mode == "HOLD" and "POSCTL" in s.reason), None)
    ok_yield = yielded is not None and yielded[0] - t0 <= PILOT_STOP_S + HEARTBEAT_S
    if held is not None:
        words.append(f"agent {VICTIM} HOLD after {held[0] - t0:.2f} s ({held[1].reason[:60]})")
    words.append(
        f"yielded after {yielded[0] - t0:.2f} s" if yielded else f"agent {VICTIM} never yielded"
    )
    again = f.get("offboard_after_override")
    logged = bool(f.get("override_logged"))
    words.append(
        f"its autopilot: {f.get('victim_modes_after_override')} after the override"
        if logged
        else "the override is NOT in the autopilot's log"
    )
    stop = frozenset({"HOLD"} if row.judge == "pilot" else {"LANDING", "IDLE"})
    others = [j for j in range(team.n_robots) if j != VICTIM]
    stopped = {j: _first_mode(flight, j, stop, t0) for j in others}
    delays = {j: round(x[0] - t0, 2) for j, x in stopped.items() if x is not None}
    f["others_stopped_after_s"] = {str(j): d for j, d in delays.items()}
    words.append(f"others {'/'.join(sorted(stop))} after {f['others_stopped_after_s']} s")
    timely = len(delays) == len(others) and all(d <= PILOT_STOP_S for d in delays.values())
    # The pilot's stop bends the formation before PX4's heartbeat tells anyone (α leaves
    # its bounds while tracking fast): safe here is no collision and no crash; α and
    # the load's tilt are reported.
    safe = f["min_separation_m"] >= MIN_SEPARATION_M
    if row.judge == "pilot":
        safe = safe and f["min_height_m"] >= MIN_HEIGHT_M
        extra = True
    else:
        down = all(_first_mode(flight, j, frozenset({"IDLE"}), t0) for j in others)
        words.append(f"launch {f.get('launch', '?')}; the others {'down' if down else 'NOT down'}")
        extra = down and not str(f.get("launch", "")).startswith("hovering")
    f["safe"] = safe
    passed = ok_yield and logged and again == 0 and timely and extra and safe
    return passed, safe


def _lowered_together(
    team: TeamConfig, flight: Flight, t0: float, f: dict[str, Any], words: list[str]
) -> float | None:
    """A "together" row: did every agent's status show one and the same descent after
    ``t0``, and when was it last shown (the load rested, PX4's Land began)? Adds the
    touchdown figures. None when the team did not lower the load together."""
    shown: dict[int, set[tuple[str, float]]] = {}
    last_s = -math.inf
    for t, s in flight.statuses:
        if t >= t0 and s.descent is not None and s.descent_start_s is not None:
            key = (json.dumps(s.descent.to_dict(), sort_keys=True), s.descent_start_s)
            shown.setdefault(s.agent_id, set()).add(key)
            last_s = max(last_s, t)
    common = set.intersection(*shown.values()) if len(shown) == team.n_robots else set()
    f["descents_shown"] = {str(j): len(v) for j, v in sorted(shown.items())}
    if not common:
        words.append(f"NOT lowered together (descents shown per agent: {f['descents_shown']})")
        return None
    _, start = min(common, key=lambda k: k[1])
    land = landing_figures(team, flight.truth, [], start)
    f["lowered_from_s"] = round(start - t0, 2)
    f["touchdown_after_start_s"] = land["touchdown_s"]
    f["touchdown_speed_mps"] = land["touchdown_speed_mps"]
    f["load_first"] = land.get("load_first")
    f["robots_down_after_start_s"] = land["robots_down_s"]
    speed = land["touchdown_speed_mps"]
    words.append(
        f"lowered together from {start - t0:.1f} s; load down "
        + ("never" if speed is None else f"at {speed:.3f} m/s, first: {land.get('load_first')}")
    )
    return last_s if land["touchdown_s"] is not None else None


def _judge_stop(
    row: Row, team: TeamConfig, flight: Flight, f: dict[str, Any], words: list[str]
) -> tuple[bool, bool]:
    """A "stop" row: every agent (but a falling victim) in one of ``row.stop`` within
    ``row.stop_s`` of the fault, then in one of ``row.then``. Returns (pass, safe)."""
    t0 = flight.fault_s
    agents = [j for j in range(team.n_robots) if not (row.victim_falls and j == VICTIM)]
    stopped = {j: _first_mode(flight, j, frozenset(row.stop), t0) for j in agents}
    delays = {j: round(x[0] - t0, 2) for j, x in stopped.items() if x is not None}
    f["stopped_after_s"] = {str(j): d for j, d in delays.items()}
    words.append(f"{'/'.join(row.stop)} after {f['stopped_after_s']} s")
    for j, x in sorted(stopped.items()):
        if x is not None and j == min(delays, key=lambda k: delays[k]):
            words.append(f"agent {j}: {x[1].reason[:90]}")
    passed = len(delays) == len(agents) and all(d <= row.stop_s for d in delays.values())
    span = f  # the figures safety is judged on (until a landing, below)
    landing_s: float | None = None
    if row.then:
        then = {j: _first_mode(flight, j, frozenset(row.then), t0) for j in agents}
        later = {j: round(x[0] - t0, 2) for j, x in then.items() if x is not None}
        f["then_after_s"] = {str(j): d for j, d in later.items()}
        words.append(f"then {'/'.join(row.then)} after {f['then_after_s']} s")
        passed = passed and len(later) == len(agents)
        if later:  # PX4's Land of each drone puts the load down anyhow (α, heights):
            landing_s = t0 + min(later.values())  # judged up to it, separation over the row
    if row.together:
        rested_s = _lowered_together(team, flight, t0, f, words)
        passed = passed and rested_s is not None
        landing_s = rested_s  # the DNMPC keeps the formation until the load rests
    if landing_s is not None:
        before = figures(team, dataclasses.replace(flight, end_s=landing_s))
        f["safe_until_landing"] = before["safe"]
        f["alpha_until_landing_rad"] = [before["alpha_min_rad"], before["alpha_max_rad"]]
        words.append(
            f"until the landing: alpha {before['alpha_min_rad']:.2f}-"
            f"{before['alpha_max_rad']:.2f} rad, min z {before['min_height_m']:.2f} m"
        )
        span = before
    apart = f["min_separation_m"] >= MIN_SEPARATION_M  # over the whole row
    if row.victim_falls:
        victim = _first_mode(flight, VICTIM, frozenset({"ABORT"}), t0)
        disarmed = any(
            t >= t0 and s.agent_id == VICTIM and s.armed is False for t, s in flight.statuses
        )
        words.append(
            f"agent {VICTIM} {'ABORT' if victim else 'NOT in ABORT'}, "
            f"{'disarmed' if disarmed else 'NOT disarmed'}"
        )
        passed = passed and victim is not None and disarmed
        # its vehicle falls: safe is no collision and the others up
        safe = apart and span["min_height_others_m"] >= MIN_HEIGHT_M
    elif not row.alpha_judged:  # the fault itself bends the formation: α is reported
        safe = apart and span["min_height_m"] >= MIN_HEIGHT_M
    else:
        safe = apart and span["safe"]
    return passed and safe, safe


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
    elif row.judge == "mocap_clock":
        limit = team.safety.mocap_timeout_s + 0.3
        holds = _first_hold(flight, range(team.n_robots), flight.fault_s)
        delays = {i: round(t - flight.fault_s, 3) for i, t in holds.items()}
        f["hold_after_clock_s"] = {str(i): d for i, d in delays.items()}
        alerts = {
            s.agent_id: a
            for t, s in flight.statuses
            if t >= flight.fault_s
            for a in s.alerts
            if a.startswith("mocap_clock")
        }
        f["mocap_clock_alerts"] = {str(i): a for i, a in sorted(alerts.items())}
        offset_ms = round(-1e3 * MOCAP_CLOCK_S)
        named = len(alerts) == team.n_robots and all(
            _alert_ms(a) >= offset_ms for a in alerts.values()
        )
        words.append(f"HOLD after {f['hold_after_clock_s']} s")
        words.append(
            f"mocap_clock alert from {sorted(alerts)}" if alerts else "NO mocap_clock alert"
        )
        in_time = len(holds) == team.n_robots and all(d <= limit for d in delays.values())
        passed = in_time and named and safe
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
        t0 = flight.fault_s
        after = [s for t, s in flight.statuses if t >= t0]
        skew = any(a.startswith("clock_skew") for s in after for a in s.alerts)
        words.append("clock_skew alert" if skew else "NO clock_skew alert")
        stop = frozenset({"HOLD", "LANDING"})
        stopped = {j: _first_mode(flight, j, stop, t0) for j in range(team.n_robots)}
        f["stopped_after_s"] = {
            str(j): round(x[0] - t0, 2) for j, x in stopped.items() if x is not None
        }
        team_stopped = len(f["stopped_after_s"]) == team.n_robots
        words.append(
            f"HOLD/LANDING after {f['stopped_after_s']} s" if team_stopped else "team NOT stopped"
        )
        if f.get("takeoff_given_up"):  # stopped in the take-off: no collision is safe
            safe = f["min_separation_m"] >= MIN_SEPARATION_M
        passed = skew and team_stopped and safe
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
    elif row.judge in ("pilot", "pilot_takeoff"):
        passed, safe = _judge_pilot(row, team, flight, f, words)
    elif row.judge == "stop":
        passed, safe = _judge_stop(row, team, flight, f, words)
    elif row.judge == "refused":
        refusal = str(f.get("gs_refusal", ""))
        words.append(f"ground station: {refusal[:120] or 'NOT refused'}")
        words.append(f"{f.get('agents_refused', 0)} of {team.n_robots} agents nacked it (arena)")
        left = {s.mode for t, s in flight.statuses if t >= flight.fault_s} - {"HOVER"}
        words.append("the team hovered on" if not left else f"modes seen: {sorted(left)}")
        passed = (
            "leave the arena" in refusal
            and f.get("agents_refused") == team.n_robots
            and not left
            and safe
        )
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
    words.append(("safe: " if safe else "UNSAFE: ") + _safety_text(f))
    f["safe"] = safe
    return passed, "; ".join(words), f


def _alert_ms(alert: str) -> float:
    """The offset a ``mocap_clock`` alert names (``arrive >= 310 ms after``) [ms]; 0 if none."""
    m = re.search(r">= (\d+) ms", alert)
    return float(m.group(1)) if m else 0.0
