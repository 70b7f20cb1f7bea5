"""A formation that comes back (lockstep MuJoCo plant): after a kick, separation and α
return to nominal, distributed and centralized, also with consensus vectors missing.

The kick of the operator-flow issue: the team hovers at [0, 0, 1] and is handed the
demo's circle, which starts 1.36 m away. Before P_α = 1 and the separation cap the
distributed team's cable angles crept together for good (robots 0.32 m apart after
40 s and closing) and the centralized one collided and diverged.
"""

from __future__ import annotations

import numpy as np
import pytest

from onboard.config import TEAMS_DIR, load_team
from onboard.core import formation
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.core.solver import SolverOptions
from sitl.testbed.bench.kick import hovering_plant
from sitl.testbed.closed_loop import (
    ClosedLoopLog,
    DistributedTeam,
    make_controller,
    run_closed_loop,
)

pytestmark = pytest.mark.timeout(600)

TEAM = load_team(TEAMS_DIR / "paper3.toml")
C = TEAM.controller
OPTIONS = SolverOptions(compile=False)
#: Separation of the nominal formation (α = α^d everywhere) [m].
NOMINAL_SEPARATION_M = 0.886


def _hovering_plant() -> object:
    return hovering_plant(TEAM)


def _separations(log: ClosedLoopLog) -> np.ndarray:
    return np.array([formation.min_separation(p) for p in log.p_robots])


def _assert_came_back(log: ClosedLoopLog, last_s: float = 2.0) -> None:
    sep, alpha, t = _separations(log), np.array(log.alpha), np.array(log.t)
    assert sep.min() >= TEAM.safety.min_separation_m, sep.min()
    end = t >= t[-1] - last_s
    assert np.abs(alpha[end] - C.alpha_nominal_rad).max() < 0.04, alpha[end].min(axis=0)
    assert np.abs(sep[end] - NOMINAL_SEPARATION_M).max() < 0.05, sep[end]


@pytest.mark.parametrize("kind", ["distributed", "centralized"])
def test_the_formation_comes_back_after_a_far_start(kind: str) -> None:
    plant = _hovering_plant()
    circle = make_trajectory(TrajectorySpec("circle", {}))  # starts 1.36 m from the load
    team = make_controller(kind, TEAM, OPTIONS)
    log = run_closed_loop(TEAM, circle, plant, team, 28.0)  # the circle, then 8 s at its end
    assert log.failures == 0
    _assert_came_back(log)


class LossyTeam(DistributedTeam):
    """The distributed team with a share of the consensus vectors lost (each agent
    flies on its last copy of the neighbour's, as ``deadline_policy = reuse_last``)."""

    def __init__(self, loss: float, seed: int = 1) -> None:
        super().__init__(TEAM, OPTIONS)
        self.loss = loss
        self.rng = np.random.default_rng(seed)
        self.lost = self.sent = 0

    def iterate(self, compute: list[float] | None = None) -> None:
        zs = [agent.primal() for agent in self.agents]
        for agent in self.agents:
            for j in agent.neighbours:
                self.sent += 1
                if self.rng.random() < self.loss:
                    self.lost += 1
                    continue
                agent.receive(j, zs[j])
        for agent in self.agents:
            agent.dual()


def test_a_pushed_robot_comes_back_with_a_third_of_the_vectors_lost() -> None:
    plant = _hovering_plant()
    hover = make_trajectory(TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]}))
    team = LossyTeam(loss=0.3)
    run_closed_loop(TEAM, hover, plant, team, 1.0)
    plant.world.push(1, [1.2, 0.0, 0.4])  # type: ignore[attr-defined]
    log = run_closed_loop(TEAM, hover, plant, team, 18.0)
    assert 0.25 < team.lost / team.sent < 0.35
    assert log.failures == 0
    kicked = np.array(log.alpha)[:, 1]
    assert np.abs(kicked - C.alpha_nominal_rad).max() > 0.05  # the push did move it
    _assert_came_back(log)
