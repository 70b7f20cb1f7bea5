"""The centralized MPC (8) as one robot's controller, sans IO (docs/design.md §4: the baseline).

With ``controller.kind = "centralized"`` every agent of the team solves the
*whole* problem (8) — the load and all N robots, cost N·ℓ_L + Σ ℓ_i — on its
own computer, and applies only its own robot's part of the plan. Its inputs:

* the load: the shared MoCap measurement, as in the distributed mode;
* its own robot: its measurement, with the tolerance rule of
  :meth:`onboard.core.mpc.Mpc.set_state` (own shifted plan while within
  ``robot_state_tolerance_m``);
* every other robot: never measured here, always its shifted plan; at the
  first tick its nominal configuration under the measured load, which the own
  robot also starts from when it is within the tolerance of it.

So every agent solves the same problem from the same inputs and, with the
same warm start, gets the same plan: the team agrees without exchanging
anything. No consensus messages are sent or expected, and a tick is one solve
(K, ρ, the deadline policy and the graph do not matter). The agents agree
exactly only while every robot stays within ``robot_state_tolerance_m`` of the
plan (else only that robot's own agent resets it to its measurement) and while
they start from the same tick and the same load estimate; otherwise their
plans differ by what the RTI has not contracted yet.

:class:`CentralizedAgent` has the tick interface of
:class:`onboard.control.agent.DistributedAgent`, so the service drives either::

    agent.begin_tick(load, robot, reference)
    z = agent.primal()               # one solve of (8)
    p, v, a = agent.setpoint(t_ahead)
    agent.end_tick(T_ctrl)           # warm-start shift

``receive`` and ``dual`` exist for that interface and do nothing: (8) has no
consensus constraint and no dual variable.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from onboard.config import TeamConfig
from onboard.control.agent import AgentBase, DistributedAgent
from onboard.core import admm
from onboard.core.mpc import LoadMeasurement, RobotMeasurement, centralized_mpc
from onboard.core.reference import ReferenceSample
from onboard.core.solver import SolverOptions

FloatArray = NDArray[np.float64]


class CentralizedAgent(AgentBase):
    """Robot ``index`` flying its share of the centralized plan (8).

    Its neighbours are the agents whose liveness it depends on: every other
    robot, since the plan assumes each of them flies its part (the graph is not
    used). z is the configured consensus parts of the load plan, for logs and
    comparisons; q stays zero ((8) has no dual variable; same shape as the
    distributed q_i) and ``z_neighbours`` empty (nothing is received). After
    :meth:`reset` the next tick starts from the nominal configuration.
    """

    def __init__(self, team: TeamConfig, index: int, options: SolverOptions | None = None) -> None:
        if not 0 <= index < team.n_robots:
            raise IndexError(f"robot index {index} out of range 0..{team.n_robots - 1}")
        others = tuple(j for j in range(team.n_robots) if j != index)
        super().__init__(team, index, centralized_mpc(team, options), others)

    def begin_tick(
        self,
        load: LoadMeasurement,
        robot: RobotMeasurement,
        reference: ReferenceSample,
        learn: bool = True,
    ) -> None:
        """Initial state: the load and own robot measured, the others from the plan
        (``learn``: see :meth:`DistributedAgent.begin_tick`).

        Before the first plan, the own robot too starts from its nominal
        configuration if its measurement is within ``robot_state_tolerance_m``
        of it, so that every agent starts from the same state.
        """
        robots: list[RobotMeasurement | None] = [None] * len(self.mpc.robots)
        if self.mpc.w is not None or not self._near_nominal(load, robot):
            robots[self.index] = robot
        self.mpc.set_state(load, robots)
        self._set_reference(reference, learn)

    def _near_nominal(self, load: LoadMeasurement, robot: RobotMeasurement) -> bool:
        nominal = self.mpc.nominal_robot_state(self.index, load)
        tol = self.mpc.team.controller.robot_state_tolerance_m
        return bool(np.linalg.norm(nominal[0:3] - robot.p) < tol)

    def primal(self) -> FloatArray:
        """One solve of (8) in the configured mode; returns the load plan's consensus parts."""
        assert self.z is not None, "begin_tick first"
        return self._solve()

    def receive(self, j: int, z: FloatArray) -> None:
        """Nothing to agree on: another agent's vector is ignored."""

    def dual(self) -> None:
        """No dual update: (8) has no consensus constraint."""

    def disagreement(self) -> float:
        """0: no neighbour vectors are held (the plans agree by construction, see above)."""
        return 0.0

    def setpoint(self, t_ahead_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p, v, a) of this agent's robot from the centralized plan."""
        return self.mpc.robot_setpoint(self.index, t_ahead_s)

    def end_tick(self, dt_s: float) -> None:
        """Shift the plan ``dt_s`` ahead (warm start), and the logged load parts with it."""
        self.mpc.shift(dt_s)
        if self.z is not None:
            self.z = admm.shift_nodes(self.z, dt_s / self.mpc.team.controller.dt_s)


#: Either controller, as the onboard service holds it.
Agent = DistributedAgent | CentralizedAgent


def make_agent(team: TeamConfig, index: int, options: SolverOptions | None = None) -> Agent:
    """Robot ``index``'s controller of the kind ``team.controller.kind`` selects."""
    if team.controller.kind == "centralized":
        return CentralizedAgent(team, index, options)
    return DistributedAgent(team, index, options)
