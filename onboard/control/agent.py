"""One robot's distributed controller, sans IO (paper §III-B, docs/design.md §5).

:class:`DistributedAgent` owns robot i's local MPC (16), its dual q_i and the
last consensus vectors heard from its neighbours. Whoever drives it supplies
measurements, the reference and the neighbours' messages, and carries its
z_i to the neighbours: the in-memory lockstep loop in tests and benchmarks,
the Zenoh service on the drone. A tick is::

    agent.begin_tick(load, robot, reference)
    for k in range(K):               # K = 1 on the pipelined schedule
        z = agent.primal()           # (16) — send z to the neighbours
        agent.receive(j, z_j) …      # from each neighbour
        agent.dual()                 # (17)
    p, v, a = agent.setpoint(t_ahead)
    agent.end_tick(T_ctrl)           # warm-start shift
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from onboard.config import TeamConfig
from onboard.config.graph import graph_edges, neighbours
from onboard.core import admm
from onboard.core.mpc import LoadMeasurement, Mpc, RobotMeasurement, local_mpc
from onboard.core.reference import ReferenceSample
from onboard.core.solver import SolverOptions, StepInfo

FloatArray = NDArray[np.float64]


class AgentBase:
    """What either kind of agent holds: the MPC that robot ``index``'s computer
    solves, the consensus parts z of its load plan, the dual q (one row per
    node), the neighbours' latest z_j, and the figures of the last solve."""

    def __init__(
        self, team: TeamConfig, index: int, mpc: Mpc, agent_neighbours: tuple[int, ...]
    ) -> None:
        self.index = index
        self.mpc = mpc
        self.consensus = admm.ConsensusLayout.from_parts(team.controller.consensus)
        self.neighbours = agent_neighbours
        self.q = np.zeros((team.controller.horizon_steps, self.consensus.n_z))
        self.z: FloatArray | None = None
        self.z_neighbours: dict[int, FloatArray] = {}
        self.last_info = StepInfo(False, 0, float("nan"), "not solved yet")

    def reset(self) -> None:
        """Forget the plan, the consensus copies, the dual and the disturbance estimate:
        the next tick starts clean."""
        self.mpc.w = None
        if self.mpc.offset is not None:
            self.mpc.offset.reset()
        self.z = None
        self.z_neighbours = {}
        self.q[:] = 0.0

    def _set_reference(self, reference: ReferenceSample, learn: bool) -> None:
        """The tick's reference (after its initial state; ``learn``: see
        :meth:`Mpc.set_reference`); z from the plan, the first time."""
        self.mpc.set_reference(reference, learn)
        if self.z is None:
            self.z = self.consensus.select(self.mpc.consensus_full())

    def _solve(self) -> FloatArray:
        """Solve the MPC as it is set up; returns the new z."""
        self.last_info = self.mpc.step()
        self.z = self.consensus.select(self.mpc.consensus_full())
        return self.z


class DistributedAgent(AgentBase):
    """Robot ``index``'s share of the DNMPC; q is q_i of (16)-(17)."""

    def __init__(self, team: TeamConfig, index: int, options: SolverOptions | None = None) -> None:
        edges = graph_edges(team.graph, team.n_robots)
        super().__init__(
            team, index, local_mpc(team, index, options), neighbours(edges, team.n_robots)[index]
        )

    def begin_tick(
        self,
        load: LoadMeasurement,
        robot: RobotMeasurement,
        reference: ReferenceSample,
        learn: bool = True,
    ) -> None:
        """Initial state and reference of this tick's (16); ``learn``: whether the load is
        a measurement the disturbance estimate may learn from (:meth:`Mpc.set_reference`)."""
        self.mpc.set_state(load, [robot])
        self._set_reference(reference, learn)

    def _neighbour_z(self) -> list[FloatArray]:
        assert self.z is not None
        # A neighbour not heard from yet counts as agreeing with us.
        return [self.z_neighbours.get(j, self.z) for j in self.neighbours]

    def primal(self) -> FloatArray:
        """Primal step (16); returns the new z_i to send to the neighbours."""
        assert self.z is not None, "begin_tick first"
        W, G = admm.primal_terms(self.consensus, self.q, self.z, self._neighbour_z())
        self.mpc.set_admm(W, G)
        return self._solve()

    def receive(self, j: int, z: FloatArray) -> None:
        """A neighbour's consensus vector for the current iteration."""
        if j in self.neighbours:
            self.z_neighbours[j] = z

    def dual(self) -> None:
        """Dual step (17) with the latest own and neighbour vectors."""
        assert self.z is not None
        self.q = admm.dual_update(self.consensus, self.q, self.z, self._neighbour_z())

    def disagreement(self) -> float:
        """Largest difference between z_i and a neighbour's z_j (∞-norm)."""
        assert self.z is not None
        return admm.disagreement(self.z, self._neighbour_z())

    def setpoint(self, t_ahead_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p, v, a) for the autopilot from the local plan."""
        return self.mpc.robot_setpoint(0, t_ahead_s)

    def end_tick(self, dt_s: float) -> None:
        """Shift plan and consensus copies ``dt_s`` ahead (warm start); the dual restarts at 0
        (synchronous schedule) or is shifted likewise and fades (pipelined).

        Synchronous: each tick's K iterations of (16)-(17) start from q_i = 0. Carrying q_i
        over would be a warm start too, but it buys nothing measurable (lockstep
        MuJoCo spiral: 10.7 mm RMS with it, 10.2 mm without; consensus residual
        2.2 vs 2.4 mm) and it makes lost or late messages costly: with a stale
        z_j on one side of an edge the two dual steps no longer cancel, Σ_i q_i
        drifts, and a drift that is carried over never decays — it acts as a
        standing force on the agreed load plan (full stack at 38 % deadline
        misses: the load held 45 cm short of the line's end). Restarted, a lost
        message can bias one tick only.

        Pipelined: one iteration per tick cannot start from q_i = 0 (the dual
        would never act), so q_i carries over, shifted with the plan, and is
        multiplied by exp(−dt/``dual_memory_s``): Σ_i q_i, zero while every
        vector arrives (each edge's two dual steps cancel), decays by the same
        factor after a lost or late vector instead of holding its offset.
        """
        c = self.mpc.team.controller
        nodes = dt_s / c.dt_s
        self.mpc.shift(dt_s)
        if c.schedule == "pipelined":
            self.q = admm.shift_nodes(self.q, nodes) * math.exp(-dt_s / c.dual_memory_s)
        else:
            self.q[:] = 0.0
        if self.z is not None:
            self.z = admm.shift_nodes(self.z, nodes)
        self.z_neighbours = {j: admm.shift_nodes(z, nodes) for j, z in self.z_neighbours.items()}
