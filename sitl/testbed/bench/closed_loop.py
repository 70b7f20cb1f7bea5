"""``flycrane-sitl bench closed-loop``: tracking figures of a lockstep closed loop.

The controller (distributed DNMPC with in-memory exchange, or the centralized
MPC) runs at the configured rate on a plant: the kinematic plant, or the
MuJoCo world with its low-level controllers in lockstep (``--plant mujoco``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from onboard.config import GraphConfig, Obstacle, TeamConfig, load_team, regular_team
from onboard.core.reference import Trajectory, TrajectorySpec, make_trajectory
from onboard.core.solver import SolverOptions
from sitl.plants.kinematic import KinematicPlant, cableless
from sitl.testbed.closed_loop import (
    ClosedLoopLog,
    Plant,
    initial_plant_state,
    make_controller,
    metrics,
    run_closed_loop,
    with_controller,
)

#: Scenario → (trajectory spec, duration [s]) of the paper's §IV runs.
SCENARIOS: dict[str, tuple[TrajectorySpec, float]] = {
    "hover": (TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]}), 6.0),
    "circle": (TrajectorySpec("circle", {}), 20.0),
    "spiral": (TrajectorySpec("spiral", {}), 20.0),
    "line": (TrajectorySpec("line", {}), 12.0),
    "obstacle": (TrajectorySpec("line", {}), 12.0),
    "yaw": (TrajectorySpec("yaw_rotation", {}), 24.0),
}

#: The paper's obstacle (§IV-B2): sphere at [0.6, 3, 1], r = 0.5, 1 m from its centre.
PAPER_OBSTACLE = Obstacle(center_m=(0.6, 3.0, 1.0), radius_m=0.5, safe_distance_m=1.0)


def scenario_team(base: TeamConfig, scenario: str) -> TeamConfig:
    if scenario != "obstacle":
        return base
    ctl = dataclasses.replace(base.controller, obstacles=(PAPER_OBSTACLE,))
    return dataclasses.replace(base, controller=ctl)


def make_plant(kind: str, team: TeamConfig, trajectory: Trajectory, seed: int) -> Plant:
    if kind == "kinematic":
        return KinematicPlant(team, *initial_plant_state(team, trajectory))
    if kind == "mujoco":
        from sitl.plants.lockstep import lifted_plant  # the simulator extra is needed only here

        return lifted_plant(team, trajectory, seed=seed)
    raise ValueError(f"unknown plant {kind!r}")


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.team:
        base = load_team(args.team)
    else:
        base = regular_team(args.agents, graph=GraphConfig(args.graph))
    base = with_controller(
        base, admm_iterations=args.admm_iterations, schedule=args.schedule, rate_hz=args.rate_hz
    )
    team = scenario_team(base, args.scenario)
    if args.plant == "kinematic":
        team = cableless(team)
    spec, duration = SCENARIOS[args.scenario]
    trajectory = make_trajectory(spec)
    plant = make_plant(args.plant, team, trajectory, args.seed)
    options = SolverOptions(compile=not args.no_compile)
    controller = make_controller(args.controller, team, options)
    log = run_closed_loop(team, trajectory, plant, controller, args.duration or duration)
    out: dict[str, Any] = metrics(team, log)
    out |= {
        "plant": args.plant,
        "scenario": args.scenario,
        "controller": args.controller,
        "agents": team.n_robots,
        "graph": team.graph.kind,
        "rate_hz": team.controller.rate_hz,
        "admm_iterations": team.controller.admm_iterations,
        "schedule": team.controller.schedule,
    }
    if team.controller.obstacles:
        out["min_obstacle_distance_m"] = min_obstacle_distance(team, log)
    return out


def min_obstacle_distance(team: TeamConfig, log: ClosedLoopLog) -> float:
    """Closest any robot came to any obstacle centre [m]."""
    robots = np.array(log.p_robots)  # (T, N, 3)
    return float(
        min(
            np.min(np.linalg.norm(robots - np.array(o.center_m), axis=2))
            for o in team.controller.obstacles
        )
    )


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl bench closed-loop", description=__doc__)
    ap.add_argument("--plant", choices=["kinematic", "mujoco"], default="kinematic")
    ap.add_argument("--scenario", choices=sorted(SCENARIOS), default="circle")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--controller", choices=["distributed", "centralized"], default="distributed")
    ap.add_argument("--graph", choices=["complete", "ring", "line"], default="complete")
    ap.add_argument("--team", help="team TOML file (overrides --agents/--graph)")
    ap.add_argument("--admm-iterations", type=int, default=0, help="override K")
    ap.add_argument("--schedule", choices=["synchronous", "pipelined"], help="override")
    ap.add_argument("--rate-hz", type=float, default=0.0, help="override controller.rate_hz")
    ap.add_argument("--duration", type=float, default=0.0, help="seconds (default: scenario)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-compile", action="store_true", help="do not compile to C")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(list(argv))
    result = run(args)
    for key, value in result.items():
        print(f"{key:>24}: {value:.4g}" if isinstance(value, float) else f"{key:>24}: {value}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0
