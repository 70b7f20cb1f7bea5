"""``flycrane-sitl bench kick``: does the formation come back after a kick?

The team hovers at [0, 0, 1] on the lockstep MuJoCo plant for 3 s (before), then
is kicked and flown for 40 s: ``far-start`` hands it the demo's circle, which
starts 1.36 m from the load (what ``flycrane-gs run`` did before it flew a
transfer first); ``push`` adds [1.2, 0, 0.4] m/s to robot 1 while it hovers.
Printed per window (before: the 3 s hover; during: the first 30 s after the
kick; after: 30–40 s after it): the minimum robot separation and the range of
every cable angle α (eq. 4), which the formation guards of ``docs/design.md``
§7 hold on.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from onboard.config import TEAMS_DIR, TeamConfig, load_team
from onboard.core import formation
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.core.solver import SolverOptions
from sitl.testbed.bench.closed_loop import SCENARIOS
from sitl.testbed.closed_loop import (
    ClosedLoopLog,
    make_controller,
    run_closed_loop,
)

HOVER = SCENARIOS["hover"][0]
#: The velocity the ``push`` kick adds to robot 1 [m/s].
PUSH_M_S = (1.2, 0.0, 0.4)
#: Windows (name, from, to) [s] after the kick.
WINDOWS = (("during", 0.0, 30.0), ("after", 30.0, 40.0))


def hovering_plant(team: TeamConfig) -> Any:
    """The lockstep MuJoCo plant with the team lifted and hovering at [0, 0, 1]."""
    from sitl.plants.lockstep import lifted_plant  # the simulator extra is needed only here

    return lifted_plant(team, make_trajectory(HOVER))


def window(log: ClosedLoopLog, lo: float, hi: float) -> dict[str, float]:
    """Minimum separation and α range of the samples ``lo ≤ t < hi`` of ``log``."""
    t = np.array(log.t)
    k = (t >= lo) & (t < hi)
    sep = [formation.min_separation(p) for p in np.array(log.p_robots)[k]]
    alpha = np.array(log.alpha)[k]
    return {
        "min_separation_m": float(min(sep)),
        "alpha_min_rad": float(alpha.min()),
        "alpha_max_rad": float(alpha.max()),
    }


def run(team: TeamConfig, controller: str, kick: str, no_compile: bool) -> dict[str, Any]:
    options = SolverOptions(compile=not no_compile)
    ctl = make_controller(controller, team, options)
    plant = hovering_plant(team)
    before = run_closed_loop(team, make_trajectory(HOVER), plant, ctl, 3.0)
    if kick == "push":
        plant.world.push(1, list(PUSH_M_S))
        after = run_closed_loop(team, make_trajectory(HOVER), plant, ctl, 40.0)
    else:
        after = run_closed_loop(
            team, make_trajectory(TrajectorySpec("circle", {})), plant, ctl, 40.0
        )
    out: dict[str, Any] = {
        "controller": controller,
        "kick": kick,
        "before": window(before, 0.0, 3.0),
    }
    out |= {name: window(after, lo, hi) for name, lo, hi in WINDOWS}
    out["solver_failures"] = before.failures + after.failures
    return out


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl bench kick", description=__doc__)
    ap.add_argument("--kick", choices=["far-start", "push"], default="far-start")
    ap.add_argument("--controller", choices=["distributed", "centralized"], default="distributed")
    ap.add_argument("--team", default=str(TEAMS_DIR / "paper3.toml"), help="team TOML file")
    ap.add_argument("--no-compile", action="store_true", help="do not compile to C")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(list(argv))
    result = run(load_team(args.team), args.controller, args.kick, args.no_compile)
    print(f"{args.controller} / {args.kick}  (solver failures: {result['solver_failures']})")
    for name in ("before", "during", "after"):
        w = result[name]
        print(
            f"  {name:>6}: min separation {w['min_separation_m']:.3f} m,"
            f" α {w['alpha_min_rad']:.3f} … {w['alpha_max_rad']:.3f} rad"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0
