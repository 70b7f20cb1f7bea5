"""``flycrane-sitl bench closed-loop``: tracking figures of a lockstep closed loop.

The controller (distributed DNMPC with in-memory exchange, or the centralized
MPC) runs at the configured rate on a plant: the kinematic plant, or the
MuJoCo world with its low-level controllers in lockstep (``--plant mujoco``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from onboard.config import (
    ConfigError,
    GraphConfig,
    Obstacle,
    TeamConfig,
    load_team,
    regular_team,
)
from onboard.core.reference import Trajectory, TrajectorySpec, make_trajectory
from onboard.core.solver import SolverOptions
from sitl.mocap import MocapConfig
from sitl.plants.kinematic import KinematicPlant, cableless
from sitl.profile import Perturbation, draw, parse_profile
from sitl.testbed.closed_loop import (
    SCORED_AFTER_S,
    ClosedLoopLog,
    Plant,
    add_disturbance_option,
    add_rate_option,
    initial_plant_state,
    make_controller,
    metrics,
    run_closed_loop,
    with_controller,
    with_disturbance,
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

#: The effects of a realism profile a lockstep plant applies (sitl.profile).
LOCKSTEP_EFFECTS = ("wind", "masses", "cables", "thrust")

#: The paper's obstacle (§IV-B2): sphere at [0.6, 3, 1], r = 0.5, 1 m from its centre.
PAPER_OBSTACLE = Obstacle(center_m=(0.6, 3.0, 1.0), radius_m=0.5, safe_distance_m=1.0)


def scenario_team(base: TeamConfig, scenario: str) -> TeamConfig:
    if scenario != "obstacle":
        return base
    ctl = dataclasses.replace(base.controller, obstacles=(PAPER_OBSTACLE,))
    return dataclasses.replace(base, controller=ctl)


def make_plant(
    kind: str,
    team: TeamConfig,
    trajectory: Trajectory,
    seed: int,
    perturbation: Perturbation | None = None,
) -> Plant:
    """The ``kind`` plant for ``team`` (the MuJoCo one with ``perturbation``'s world)."""
    if kind == "kinematic":
        if perturbation is not None and perturbation.effects:
            raise ValueError("--profile: the kinematic plant has no world to perturb")
        return KinematicPlant(team, *initial_plant_state(team, trajectory))
    if kind == "mujoco":
        from sitl.plants.lockstep import lifted_plant  # the simulator extra is needed only here

        if perturbation is None:
            return lifted_plant(team, trajectory, seed=seed)
        return lifted_plant(
            team, trajectory, seed=seed, mismatch=perturbation.mismatch, wind=perturbation.wind
        )
    raise ValueError(f"unknown plant {kind!r}")


def lockstep_draw(team: TeamConfig, profile: str, seed: int) -> Perturbation | None:
    """The profile's draw for a lockstep plant, which applies its world effects only
    (:data:`LOCKSTEP_EFFECTS`: the plant is measured exactly and has no autopilot EKF
    or battery). None for the nominal world."""
    effects = [e for e in parse_profile(profile) if e in LOCKSTEP_EFFECTS]
    return draw(team, effects, seed, MocapConfig()) if effects else None


def fly(
    team: TeamConfig,
    scenario: str,
    controller: str,
    plant_kind: str,
    seed: int,
    perturbation: Perturbation | None = None,
    options: SolverOptions | None = None,
    duration_s: float = 0.0,
) -> dict[str, Any]:
    """One lockstep flight of ``scenario`` (its own duration unless ``duration_s``):
    :func:`metrics` plus the closest robots, the obstacle distance and what was flown."""
    spec, duration = SCENARIOS[scenario]
    if duration_s and not (math.isfinite(duration_s) and duration_s > SCORED_AFTER_S):
        raise ValueError(
            f"--duration: the first {SCORED_AFTER_S:g} s are not scored; fly longer than "
            f"that, got {duration_s:g} s"
        )
    team = scenario_team(team, scenario)
    if plant_kind == "kinematic":
        team = cableless(team)
    trajectory = make_trajectory(spec)
    plant = make_plant(plant_kind, team, trajectory, seed, perturbation)
    ctl = make_controller(controller, team, options)
    log = run_closed_loop(team, trajectory, plant, ctl, duration_s or duration)
    out: dict[str, Any] = metrics(team, log)
    out |= {
        "min_separation_m": min_separation(log),
        "plant": plant_kind,
        "scenario": scenario,
        "controller": controller,
        "agents": team.n_robots,
        "graph": team.graph.kind,
        "rate_hz": team.controller.rate_hz,
        "admm_iterations": team.controller.admm_iterations,
        "schedule": team.controller.schedule,
        "disturbance_estimate": team.controller.disturbance.enabled,
    }
    if perturbation is not None:
        out["perturbation"] = perturbation.summary()
    if team.controller.obstacles:
        out["min_obstacle_distance_m"] = min_obstacle_distance(team, log)
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.team:
        base = load_team(args.team)
    else:
        base = regular_team(args.agents, graph=GraphConfig(args.graph))
    base = with_controller(
        base, admm_iterations=args.admm_iterations, schedule=args.schedule, rate_hz=args.rate_hz
    )
    team = with_disturbance(base, args.disturbance)
    perturbation = lockstep_draw(team, args.profile, args.seed)
    options = SolverOptions(compile=not args.no_compile)
    return fly(
        team,
        args.scenario,
        args.controller,
        args.plant,
        args.seed,
        perturbation,
        options,
        args.duration,
    )


def min_separation(log: ClosedLoopLog) -> float:
    """Closest two robots came [m]."""
    robots = np.array(log.p_robots)  # (T, N, 3)
    n = robots.shape[1]
    gaps = [np.linalg.norm(robots[:, i] - robots[:, j], axis=1) for i in range(n) for j in range(i)]
    return float(np.min(gaps)) if gaps else float("inf")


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
    add_rate_option(ap)
    add_disturbance_option(ap)
    ap.add_argument("--duration", type=float, default=0.0, help="seconds (default: scenario)")
    ap.add_argument("--seed", type=int, default=0, help="the plant's and the profile's seed")
    ap.add_argument(
        "--profile",
        default="nominal",
        help="realism profile of the MuJoCo world (sitl.profile; its "
        + ", ".join(LOCKSTEP_EFFECTS)
        + " effects)",
    )
    ap.add_argument("--no-compile", action="store_true", help="do not compile to C")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(list(argv))
    try:
        result = run(args)
    except (ValueError, ConfigError) as exc:
        ap.error(str(exc))
    for key, value in result.items():
        print(f"{key:>24}: {value:.4g}" if isinstance(value, float) else f"{key:>24}: {value}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0
