"""ADMM (17)–(20) over whole teams: the distributed plans reach the centralized solution.

Many solver calls per case (hundreds of iterations of N agents), hence this tier.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from onboard.config import ConsensusPart, GraphConfig
from onboard.control.agent import DistributedAgent
from onboard.core import quaternion as quat
from onboard.core.mpc import centralized_mpc
from tests.helpers import hover_reference, hover_state, team


def run_admm(t, target, yaw, iterations):  # type: ignore[no-untyped-def]
    load, robots = hover_state(t)
    ref = hover_reference(t, target, yaw)
    agents = [DistributedAgent(t, i) for i in range(t.n_robots)]
    for i, a in enumerate(agents):
        a.begin_tick(load, robots[i], ref)
    for _ in range(iterations):
        zs = [a.primal() for a in agents]
        assert all(a.last_info.ok for a in agents)
        for a in agents:
            for j in a.neighbours:
                a.receive(j, zs[j])
        for a in agents:
            a.dual()
    return agents, load, robots, ref


# The fixed point does not depend on ρ, only the speed of getting there does.
# Position consensus acts on the first inputs only through ρ Δt², so with the
# paper's ρ_p = 20 the disagreement is still ~2 cm after 400 iterations; a
# stiffer ρ reaches the fixed point in a test's time.
STIFF_POSITION = (ConsensusPart("position", 1000.0), ConsensusPart("angular_velocity", 100.0))
PAPER_VELOCITY = (ConsensusPart("velocity", 8.0), ConsensusPart("angular_velocity", 10.0))


@pytest.mark.parametrize(
    ("parts", "graph", "n", "iterations"),
    [
        (STIFF_POSITION, "complete", 3, 160),
        (PAPER_VELOCITY, "complete", 3, 120),
        (STIFF_POSITION, "ring", 4, 200),
    ],
)
def test_distributed_reaches_the_centralized_solution(parts, graph, n, iterations) -> None:  # type: ignore[no-untyped-def]
    t = team(n, consensus=parts, solve_mode="converged")
    t = dataclasses.replace(t, graph=GraphConfig(graph))
    target, yaw = (0.3, -0.2, 1.2), 0.35
    agents, load, robots, ref = run_admm(t, target, yaw, iterations)

    central = centralized_mpc(t)
    central.set_state(load, robots)
    central.set_reference(ref)
    assert central.converge().ok
    p_c = central.states()[1:, 0:3]
    q_c = central.states()[1:, 3:7]
    for a in agents:
        p_i, q_i = a.mpc.states()[1:, 0:3], a.mpc.states()[1:, 3:7]
        assert np.max(np.linalg.norm(p_i - p_c, axis=1)) < 0.01
        assert (
            max(np.degrees(quat.angle_between(x, y)) for x, y in zip(q_i, q_c, strict=True)) < 1.0
        )
        for j in a.neighbours:
            p_j = agents[j].mpc.states()[1:, 0:3]
            assert np.max(np.linalg.norm(p_i - p_j, axis=1)) < 1e-3
        # robot i's own plan also matches its plan in the centralized solution
        L = central.layout
        ix = L.robot_x(a.index)
        np.testing.assert_allclose(
            a.mpc.states()[:, 7:10], central.states()[:, ix : ix + 3], atol=0.01
        )
