"""In-process, lockstep closed loop: N agents (or the centralized MPC) and a plant.

The distributed team runs every agent's ADMM iterations with an in-memory
exchange (each agent hears exactly its graph neighbours); the centralized
controller solves (8) directly. Any plant with the small :class:`Plant`
interface works: the kinematic plant here, the MuJoCo lockstep world in SITL.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from onboard.config import CableCircle, TeamConfig
from onboard.control.agent import DistributedAgent
from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.mpc import LoadMeasurement, RobotMeasurement, centralized_mpc
from onboard.core.reference import ReferenceSample, Trajectory, sample_horizon
from onboard.core.solver import SolverOptions
from sitl.plants.vehicle import Setpoint

FloatArray = NDArray[np.float64]
ControllerKind = Literal["distributed", "centralized"]
SetpointTriple = tuple[FloatArray, FloatArray, FloatArray]


class Plant(Protocol):
    """What the closed loop needs from a simulated team."""

    @property
    def time_s(self) -> float: ...

    def robot_states(self) -> tuple[FloatArray, FloatArray]: ...

    def load_pose(self) -> tuple[FloatArray, FloatArray]: ...

    def command(self, i: int, setpoint: Setpoint) -> None: ...

    def step(self, dt_s: float) -> None: ...


@dataclass(frozen=True)
class TickResult:
    setpoints: list[SetpointTriple]
    #: Compute time of each agent this tick (the centralized one: one entry) [s].
    compute_s: list[float]
    #: Largest neighbour disagreement of the predicted load position [m].
    consensus_residual_m: float
    ok: bool


class DistributedTeam:
    """All N agents of the DNMPC, exchanging in memory."""

    def __init__(self, team: TeamConfig, options: SolverOptions | None = None) -> None:
        self.team = team
        self.agents = [DistributedAgent(team, i, options) for i in range(team.n_robots)]

    def tick(
        self, load: LoadMeasurement, robots: list[RobotMeasurement], ref: ReferenceSample
    ) -> TickResult:
        """One control tick; each agent's compute is its CPU time (as if on its own core)."""
        compute = [0.0] * len(self.agents)
        self.begin(load, robots, ref, compute)
        for _ in range(self.team.controller.iterations_per_tick):
            self.iterate(compute)
        lead = self.team.controller.setpoint_lead_s
        setpoints = [a.setpoint(lead) for a in self.agents]
        residual = self.load_position_disagreement()
        ok = all(a.last_info.ok for a in self.agents)
        for i, agent in enumerate(self.agents):
            t0 = time.thread_time()
            agent.end_tick(1.0 / self.team.controller.rate_hz)
            compute[i] += time.thread_time() - t0
        return TickResult(setpoints, compute, residual, ok)

    def begin(
        self,
        load: LoadMeasurement,
        robots: list[RobotMeasurement],
        ref: ReferenceSample,
        compute: list[float] | None = None,
    ) -> None:
        """Every agent's ``begin_tick``, each given the others' measured cable angles
        (its plan's separation cap, :meth:`onboard.core.mpc.Mpc.set_formation`).

        Adds each agent's CPU time to ``compute[i]`` when given.
        """
        for i, agent in enumerate(self.agents):
            t0 = time.thread_time()
            agent.mpc.set_formation({j: r.alpha for j, r in enumerate(robots) if j != i})
            agent.begin_tick(load, robots[i], ref)
            if compute is not None:
                compute[i] += time.thread_time() - t0

    def iterate(self, compute: list[float] | None = None) -> None:
        """One ADMM iteration of every agent: primal (16), exchange, dual (17).

        Pipelined schedule: the dual step (17) first, with the own and neighbours'
        vectors of the previous tick (shifted by ``end_tick``), then the primal (16);
        this tick's vectors are received for the next tick, as on the drones, where
        they arrive only after the solve.
        Adds each agent's CPU time to ``compute[i]`` when given.
        """
        pipelined = self.team.controller.schedule == "pipelined"
        zs = []
        for i, agent in enumerate(self.agents):
            t0 = time.thread_time()
            if pipelined:
                agent.dual()
            zs.append(agent.primal())
            if compute is not None:
                compute[i] += time.thread_time() - t0
        for agent in self.agents:
            for j in agent.neighbours:
                agent.receive(j, zs[j])
        if pipelined:
            return
        for i, agent in enumerate(self.agents):
            t0 = time.thread_time()
            agent.dual()
            if compute is not None:
                compute[i] += time.thread_time() - t0

    def load_position_disagreement(self) -> float:
        """max over edges and nodes of ||p_L,i − p_L,j|| in the agents' plans."""
        plans = [a.mpc.states()[1:, 0:3] for a in self.agents]
        worst = 0.0
        for i, agent in enumerate(self.agents):
            for j in agent.neighbours:
                worst = max(worst, float(np.max(np.linalg.norm(plans[i] - plans[j], axis=1))))
        return worst


class CentralizedTeam:
    """The centralized MPC (8) commanding every robot."""

    def __init__(self, team: TeamConfig, options: SolverOptions | None = None) -> None:
        self.team = team
        self.mpc = centralized_mpc(team, options)

    def tick(
        self, load: LoadMeasurement, robots: list[RobotMeasurement], ref: ReferenceSample
    ) -> TickResult:
        t0 = time.thread_time()
        self.mpc.set_state(load, robots)
        self.mpc.set_reference(ref)
        info = self.mpc.step()
        setpoints = [
            self.mpc.robot_setpoint(k, self.team.controller.setpoint_lead_s)
            for k in range(self.team.n_robots)
        ]
        self.mpc.shift(1.0 / self.team.controller.rate_hz)
        return TickResult(setpoints, [time.thread_time() - t0], 0.0, info.ok)


def measure(
    team: TeamConfig, plant: Plant, circles: tuple[CableCircle, ...]
) -> tuple[LoadMeasurement, list[RobotMeasurement]]:
    """What each agent would estimate: load pose, robot p/v and α from (4)."""
    p_load, q_load = plant.load_pose()
    p_r, v_r = plant.robot_states()
    alpha = model.cable_angles(circles, p_load, q_load, p_r)
    robots = [RobotMeasurement(p_r[i], v_r[i], float(alpha[i])) for i in range(team.n_robots)]
    return LoadMeasurement(p_load, q_load), robots


@dataclass
class ClosedLoopLog:
    """Per-tick samples of a closed-loop run."""

    t: list[float] = field(default_factory=list)
    p_load: list[FloatArray] = field(default_factory=list)
    q_load: list[FloatArray] = field(default_factory=list)
    p_ref: list[FloatArray] = field(default_factory=list)
    q_ref: list[FloatArray] = field(default_factory=list)
    a_ref: list[FloatArray] = field(default_factory=list)
    alpha: list[FloatArray] = field(default_factory=list)
    p_robots: list[FloatArray] = field(default_factory=list)
    compute_s: list[list[float]] = field(default_factory=list)
    consensus_residual_m: list[float] = field(default_factory=list)
    failures: int = 0


def make_controller(
    kind: str, team: TeamConfig, options: SolverOptions | None = None
) -> DistributedTeam | CentralizedTeam:
    """The team's controller by ``kind``: ``distributed`` (16)-(17) or ``centralized`` (8)."""
    return (
        DistributedTeam(team, options) if kind == "distributed" else CentralizedTeam(team, options)
    )


#: What the autopilot's tracking lag takes off half a period in the best lead [s]
#: (lockstep MuJoCo; the full stack at 100 Hz agrees, docs/results.md).
LEAD_LAG_S = 0.0067


def lead_for_rate(rate_hz: float) -> float:
    """The setpoint lead that suits ``rate_hz`` (``controller.setpoint_lead_s``):
    max(0, T/2 − 6.7 ms), 10 ms at 30 Hz, 3.3 ms at 50 Hz, 0 at 100 Hz [s]."""
    return round(max(0.0, 0.5 / rate_hz - LEAD_LAG_S), 4)


def with_controller(team: TeamConfig, **overrides: Any) -> TeamConfig:
    """``team`` with the controller keys given (None, 0 or "" leave a key as it is),
    validated like a team file's (a bad value raises ``ConfigError`` naming the key).

    A new ``rate_hz`` brings its own ``setpoint_lead_s`` (:func:`lead_for_rate`) when
    the team's lead is the one its own rate brings (the default 10 ms at 30 Hz) and no
    lead is given: at 100 Hz the 30 Hz lead doubled the spiral's error on the full
    stack. A team file that chose another lead keeps it.
    """
    given = {k: v for k, v in overrides.items() if v}
    if not given:
        return team
    c = team.controller
    rate = given.get("rate_hz")
    if (
        isinstance(rate, int | float)
        and rate > 0
        and rate != c.rate_hz
        and "setpoint_lead_s" not in given
        and c.setpoint_lead_s == lead_for_rate(c.rate_hz)
    ):
        given["setpoint_lead_s"] = lead_for_rate(rate)
    ctl = dataclasses.replace(team.controller, **given)
    return dataclasses.replace(team, controller=ctl)


def with_disturbance(team: TeamConfig, enabled: bool | None) -> TeamConfig:
    """``team`` with ``controller.disturbance.enabled`` set (None: as the team has it)."""
    if enabled is None:
        return team
    d = dataclasses.replace(team.controller.disturbance, enabled=enabled)
    return dataclasses.replace(team, controller=dataclasses.replace(team.controller, disturbance=d))


def on_off(text: str) -> bool:
    """``--disturbance on|off`` as a bool (argparse ``type``)."""
    if text not in ("on", "off"):
        raise ValueError(f"expected on or off, got {text!r}")
    return text == "on"


def add_rate_option(ap: argparse.ArgumentParser) -> None:
    """``--rate-hz R`` (``args.rate_hz``: None when not given), the override that
    :func:`with_controller` applies, the setpoint lead with it: one option for demo,
    benches and mission."""
    ap.add_argument(
        "--rate-hz",
        type=float,
        help="override controller.rate_hz; a team at its rate's setpoint lead gets the new "
        "rate's, max(0, T/2 - 6.7 ms)",
    )


def add_disturbance_option(ap: argparse.ArgumentParser) -> None:
    """``--disturbance on|off`` (``args.disturbance``: None when not given), the override
    that :func:`with_disturbance` applies: one option for demo, bench and campaign."""
    ap.add_argument(
        "--disturbance",
        type=on_off,
        metavar="on|off",
        help="override controller.disturbance.enabled",
    )


def run_closed_loop(
    team: TeamConfig,
    trajectory: Trajectory,
    plant: Plant,
    controller: DistributedTeam | CentralizedTeam,
    duration_s: float,
) -> ClosedLoopLog:
    """Run ``controller`` on ``plant`` at the configured rate for ``duration_s``."""
    c = team.controller
    period = 1.0 / c.rate_hz
    circles = model.team_circles(team)
    log = ClosedLoopLog()
    n_ticks = round(duration_s * c.rate_hz)
    for k in range(n_ticks):
        t = k * period
        load, robots = measure(team, plant, circles)
        ref = sample_horizon(trajectory, t, c.dt_s, c.horizon_steps + 1)
        result = controller.tick(load, robots, ref)
        now = trajectory.sample(t)
        log.t.append(t)
        log.p_load.append(load.p)
        log.q_load.append(load.q)
        log.p_ref.append(np.asarray(now.p))
        log.q_ref.append(np.asarray(now.q))
        log.a_ref.append(np.asarray(now.a))
        log.alpha.append(np.array([r.alpha for r in robots]))
        log.p_robots.append(np.array([r.p for r in robots]))
        log.compute_s.append(result.compute_s)
        log.consensus_residual_m.append(result.consensus_residual_m)
        log.failures += 0 if result.ok else 1
        for i, (p, v, a) in enumerate(result.setpoints):
            plant.command(i, Setpoint(position_m=p, velocity_mps=v, acceleration_mps2=a))
        plant.step(period)
    return log


#: ``bench closed-loop`` scores the tracking from this far into the flight on [s].
SCORED_AFTER_S = 2.0


def metrics(
    team: TeamConfig, log: ClosedLoopLog, skip_s: float = SCORED_AFTER_S
) -> dict[str, float]:
    """The figures of ``bench closed-loop`` (tracking after ``skip_s``)."""
    c = team.controller
    t = np.array(log.t)
    keep = t >= skip_s
    pos_err = np.linalg.norm(np.array(log.p_load) - np.array(log.p_ref), axis=1)[keep]
    ori_err = np.degrees(
        [quat.angle_between(q, qr) for q, qr in zip(log.q_load, log.q_ref, strict=True)]
    )[keep]
    alpha = np.array(log.alpha)
    tol = 1e-3  # rad: what the plant's least-squares pose solve can resolve
    violations = int(np.sum((alpha < c.alpha_min_rad - tol) | (alpha > c.alpha_max_rad + tol)))
    compute_ms = 1e3 * np.array(log.compute_s)
    return {
        "mean_radial_error_m": mean_radial_error(log, keep),
        "rms_pos_m": float(np.sqrt(np.mean(pos_err**2))),
        "max_pos_m": float(np.max(pos_err)),
        "rms_ori_deg": float(np.sqrt(np.mean(ori_err**2))),
        "max_ori_deg": float(np.max(ori_err)),
        "alpha_violations": violations,
        "consensus_residual_m": float(np.median(log.consensus_residual_m)),
        "step_ms": float(np.median(compute_ms)),
        "solver_failures": log.failures,
        "ticks": len(log.t),
        "duration_s": float(t[-1] + 1.0 / c.rate_hz) if len(t) else 0.0,
    }


#: Ticks count for the radial error where the reference turns at least this hard [m/s²].
TURNING_MPS2 = 0.2


def mean_radial_error(log: ClosedLoopLog, keep: NDArray[np.bool_]) -> float:
    """Mean of the load's position error along the outward normal of the turn, −a_d/|a_d|
    horizontally, over the kept ticks where the reference turns (|a_d,xy| ≥
    :data:`TURNING_MPS2`): > 0 when the load flies a wider circle. NaN without a turn."""
    a = np.array(log.a_ref)[:, 0:2]
    e = (np.array(log.p_load) - np.array(log.p_ref))[:, 0:2]
    norm = np.linalg.norm(a, axis=1)
    turning = keep & (norm >= TURNING_MPS2)
    if not np.any(turning):
        return float("nan")
    outward = -a[turning] / norm[turning, None]
    return float(np.mean(np.sum(e[turning] * outward, axis=1)))


def initial_plant_state(
    team: TeamConfig, trajectory: Trajectory
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Load at the reference's start pose, every cable at its nominal angle."""
    start = trajectory.sample(0.0)
    alpha = np.full(team.n_robots, team.controller.alpha_nominal_rad)
    return np.asarray(start.p), quat.normalize(start.q), alpha


__all__ = [
    "CentralizedTeam",
    "ClosedLoopLog",
    "DistributedTeam",
    "Plant",
    "add_disturbance_option",
    "initial_plant_state",
    "metrics",
    "on_off",
    "run_closed_loop",
    "with_disturbance",
]
