"""``flycrane-sitl bench physics``: real-time factor of the lockstep world.

For every team size N the regular N-robot team is built, the load is lifted
(not timed), and then the world is stepped for ``--seconds`` simulated seconds
with every drone's low-level controller running (drones hovering, holding
plain position setpoints, load lifted). The real-time factor is simulated
seconds per wall-clock second of that hover.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass

from onboard.config import regular_team
from sitl.plants.lockstep import Lockstep
from sitl.plants.world import World

#: Period of the outer step loop (what a 50 Hz setpoint stream would use) [s].
STEP_DT_S = 0.02


@dataclass(frozen=True)
class PhysicsFigure:
    """Timing of one team size."""

    n_robots: int
    simulated_s: float
    wall_s: float
    physics_step_s: float
    lowlevel_rate_hz: float

    @property
    def real_time_factor(self) -> float:
        return self.simulated_s / self.wall_s


def measure(n_robots: int, seconds: float, *, seed: int = 0) -> PhysicsFigure:
    """Lift the load with ``n_robots`` drones, then time ``seconds`` of hover."""
    plant = Lockstep(World(regular_team(n_robots, name=f"bench{n_robots}"), seed=seed))
    plant.lift()
    steps = max(1, round(seconds / STEP_DT_S))
    t0 = time.perf_counter()
    for _ in range(steps):
        plant.step(STEP_DT_S)
    wall = time.perf_counter() - t0
    world = plant.world
    return PhysicsFigure(
        n_robots, steps * STEP_DT_S, wall, world.timestep_s, world.controllers[0].rate_hz
    )


def _agents(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers: {text!r}") from exc
    if not values or any(n < 3 for n in values):
        raise argparse.ArgumentTypeError("every team needs at least 3 robots")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; prints a table and optionally writes JSON."""
    parser = argparse.ArgumentParser(prog="flycrane-sitl bench physics", description=__doc__)
    parser.add_argument("--agents", type=_agents, default=[3, 6, 12], help="e.g. 3,6,12")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated hover per N")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.seconds <= 0:
        parser.error("--seconds must be > 0")
    figures = [measure(n, args.seconds, seed=args.seed) for n in args.agents]
    print(f"{'N':>4} {'sim [s]':>9} {'wall [s]':>9} {'RTF':>8}")
    for f in figures:
        print(f"{f.n_robots:>4} {f.simulated_s:>9.2f} {f.wall_s:>9.3f} {f.real_time_factor:>8.2f}")
    if args.json:
        doc = {
            "real_time_factor": {str(f.n_robots): f.real_time_factor for f in figures},
            "simulated_s": args.seconds,
            "physics_step_s": figures[0].physics_step_s,
            "lowlevel_rate_hz": figures[0].lowlevel_rate_hz,
        }
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
            fh.write("\n")
    return 0
