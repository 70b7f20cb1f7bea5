"""``flycrane-sitl campaign``: seeded Monte-Carlo flights on a realism profile.

::

    flycrane-sitl campaign [--profile realistic] [--scenario circle|line|yaw] [--runs 20]
                           [--seed 0] [--controller distributed|centralized] [--agents 3]
                           [--team FILE] [--disturbance on|off] [--plant stack|mujoco]
                           [--out DIR] [--json PATH] [--compile]

Run r flies the demo's full stack (:mod:`sitl.testbed.demo`: ``flycrane-sitl run``,
N ``flycrane-onboard``, launch, transfer, the scenario, land, recorded and reported)
with ``flycrane-sitl run --profile P --seed K + r``: each run its own draw of what the
world gets wrong (:mod:`sitl.profile`). ``--plant mujoco`` flies the scenario on the
lockstep MuJoCo plant instead (``bench closed-loop --plant mujoco --profile P --seed
K + r``), which applies the profile's world effects only
(:data:`~sitl.testbed.bench.closed_loop.LOCKSTEP_EFFECTS`), in a fraction of the
time. ``--disturbance`` switches the disturbance estimate (same seeds: the same
draws, so on and off compare run by run). Runs go one after another (two cores) and the
command prints each as it ends. One row per run: the report's figures, the drawn
perturbation, whether the team was safe and whether the run met :data:`ACCEPTANCE`;
then the summary: p50 and p95 of the RMS and maximum position error and of the
maximum orientation error, the worst run, α violations, unsafe runs and the share
that met the acceptance. ``--json`` writes ``{"rows": [...], "summary": {...}}``.

Safe: the flight completed (landed, disarmed), robots never closer than
:data:`MIN_SEPARATION_M` and no α violation. Exit 0 when every run was safe, else 1.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from onboard.config import ConfigError, TeamConfig
from onboard.core.solver import SolverOptions
from sitl.profile import parse_profile
from sitl.testbed.bench.closed_loop import fly, lockstep_draw
from sitl.testbed.closed_loop import add_disturbance_option, with_disturbance
from sitl.testbed.demo import (
    CONTROLLERS,
    SCENARIOS,
    Criterion,
    DemoError,
    Run,
    build_team,
    fly_run,
    score_run,
)

#: A run meets the campaign's acceptance (issue 18's hardware-like figures) when ...
ACCEPTANCE = (
    Criterion("rms_pos_m", "<=", 0.05),
    Criterion("max_pos_m", "<=", 0.10),
    Criterion("max_ori_deg", "<=", 8.0),
    Criterion("alpha_violations", "<=", 0),
)
#: Closest two robots may come in a safe run [m].
MIN_SEPARATION_M = 0.5
#: The report keys a row keeps.
ROW_KEYS = (
    "rms_pos_m",
    "max_pos_m",
    "rms_ori_deg",
    "max_ori_deg",
    "alpha_violations",
    "min_separation_m",
    "deadline_miss_ratio",
    "completed",
    "error",
)


def row_of(seed: int, report: dict[str, Any]) -> dict[str, Any]:
    """One run's row: its figures, its draw, safe, met."""
    row: dict[str, Any] = {"seed": seed, **{k: report.get(k) for k in ROW_KEYS}}
    row["perturbation"] = report.get("perturbation")
    sep = report.get("min_separation_m")
    row["safe"] = bool(
        report.get("completed")
        and isinstance(sep, int | float)
        and sep >= MIN_SEPARATION_M
        and report.get("alpha_violations") == 0
    )
    checks = [c.check(report.get(c.key), bool(report.get("completed"))) for c in ACCEPTANCE]
    row["met_acceptance"] = row["safe"] and all(c["ok"] for c in checks)
    return row


def summarize(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The campaign's summary over ``rows`` (module docstring)."""

    def quantile(key: str, q: float) -> float | None:
        values = [r[key] for r in rows if isinstance(r.get(key), int | float)]
        finite = [float(v) for v in values if math.isfinite(v)]
        return float(np.quantile(finite, q)) if finite else None

    flown = [r for r in rows if isinstance(r.get("rms_pos_m"), int | float)]
    worst = max(flown, key=lambda r: r["rms_pos_m"], default=None)
    return {
        "runs": len(rows),
        "rms_pos_m_p50": quantile("rms_pos_m", 0.5),
        "rms_pos_m_p95": quantile("rms_pos_m", 0.95),
        "max_pos_m_p50": quantile("max_pos_m", 0.5),
        "max_pos_m_p95": quantile("max_pos_m", 0.95),
        "max_ori_deg_p95": quantile("max_ori_deg", 0.95),
        "alpha_violations": sum(int(r.get("alpha_violations") or 0) for r in rows),
        "unsafe_runs": sum(not r["safe"] for r in rows),
        "met_acceptance": sum(r["met_acceptance"] for r in rows) / len(rows) if rows else 0.0,
        "worst_seed": None if worst is None else worst["seed"],
    }


def _fmt(x: Any, scale: float = 1.0) -> str:
    return "-" if not isinstance(x, int | float) else f"{x * scale:.1f}"


def _line(row: dict[str, Any]) -> str:
    return (
        f"seed {row['seed']:>4}: rms {_fmt(row['rms_pos_m'], 1e3)} mm, "
        f"max {_fmt(row['max_pos_m'], 1e3)} mm, ori {_fmt(row['max_ori_deg'])}°, "
        f"α viol {row['alpha_violations']}, min sep {_fmt(row['min_separation_m'], 1e2)} cm, "
        f"{'safe' if row['safe'] else 'UNSAFE'}, {'met' if row['met_acceptance'] else 'not met'}"
    )


def lockstep_report(
    team: TeamConfig, scenario: str, controller: str, profile: str, seed: int
) -> dict[str, Any]:
    """One ``--plant mujoco`` run as a report :func:`row_of` reads (it always completes)."""
    flight = fly(
        team,
        scenario,
        controller,
        "mujoco",
        seed,
        lockstep_draw(team, profile, seed),
        SolverOptions(compile=True),
    )
    return {**flight, "completed": True, "error": None, "deadline_miss_ratio": None}


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl campaign", description=__doc__.split("\n")[0])
    ap.add_argument("--profile", default="realistic", help="sitl.profile (default realistic)")
    ap.add_argument("--scenario", choices=("circle", "line", "yaw"), default="circle")
    ap.add_argument("--runs", type=int, default=20, help="seeded flights (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first run (K)")
    ap.add_argument("--controller", choices=CONTROLLERS, default="distributed")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--team", metavar="FILE", help="fly this team file (default: the scenario's)")
    add_disturbance_option(ap)
    ap.add_argument(
        "--plant",
        choices=("stack", "mujoco"),
        default="stack",
        help="the full SITL stack (default) or the lockstep MuJoCo plant",
    )
    ap.add_argument("--out", help="output directory (default ./campaign-out/<scenario>)")
    ap.add_argument("--json", metavar="PATH", help="also write rows and summary here")
    ap.add_argument("--compile", action="store_true", help="compile the OCP to C onboard")
    args = ap.parse_args(list(argv))
    try:
        parse_profile(args.profile)
        if args.runs < 1:
            raise ValueError(f"--runs: must be >= 1, got {args.runs}")
        scenario = SCENARIOS[args.scenario]
        team = build_team(args.agents, "complete", args.controller, scenario, args.team)
        team = with_disturbance(team, args.disturbance)
    except (ValueError, DemoError, ConfigError) as exc:
        ap.error(str(exc))
    out_dir = Path(args.out or f"campaign-out/{scenario.name}")
    rows: list[dict[str, Any]] = []
    for r in range(args.runs):
        seed = args.seed + r
        t0 = time.monotonic()
        if args.plant == "mujoco":
            report = lockstep_report(team, args.scenario, args.controller, args.profile, seed)
        else:
            run = Run(scenario, args.controller, team, out_dir / f"seed{seed}")
            fly_run(run, args.compile, sys.stderr, ("--profile", args.profile, "--seed", str(seed)))
            report = score_run(run)
        row = row_of(seed, report)
        rows.append(row)
        print(f"[{r + 1}/{args.runs}] {_line(row)} ({time.monotonic() - t0:.0f} s)", flush=True)
    summary = summarize(rows)
    summary |= {
        "plant": args.plant,
        "profile": args.profile,
        "scenario": scenario.name,
        "controller": args.controller,
        "disturbance_estimate": team.controller.disturbance.enabled,
        "seeds": [args.seed, args.seed + args.runs - 1],
    }
    estimate = "on" if team.controller.disturbance.enabled else "off"
    print(
        f"{scenario.name}, {args.profile}, {args.controller}, {args.plant}, disturbance "
        f"estimate {estimate}, {len(rows)} runs: "
        f"RMS p50 {_fmt(summary['rms_pos_m_p50'], 1e3)} / p95 "
        f"{_fmt(summary['rms_pos_m_p95'], 1e3)} mm, max p95 "
        f"{_fmt(summary['max_pos_m_p95'], 1e3)} mm, orientation p95 "
        f"{_fmt(summary['max_ori_deg_p95'])}°, α violations {summary['alpha_violations']}, "
        f"unsafe {summary['unsafe_runs']}, met {summary['met_acceptance']:.0%}, "
        f"worst seed {summary['worst_seed']}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "summary": summary}, indent=2) + "\n")
    return 0 if summary["unsafe_runs"] == 0 else 1
