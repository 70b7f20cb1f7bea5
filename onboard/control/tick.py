"""The sans-IO part of one DNMPC tick (paper Alg. 1, docs/design.md §5): what the
service decides, as calls that return data; the service performs the IO.

A tick, as :meth:`onboard.service.OnboardService` drives it::

    step = tick.begin(reference, start_time_s, load, robot_p, robot_v, t_tick, now)
    for it in range(step.iterations):
        z, ok = tick.primal()             # (16)
        ... send z, gather the neighbours' (the service: async, deadlines)
        tick.dual(policy_vectors)         # (17) with what the deadline policy keeps
    setpoint = tick.finish(ok, reuse_allowed, lead_s)   # None: send nothing

:class:`DnmpcTick` owns the agent (distributed (16)-(17) or centralized (8),
:func:`onboard.control.central.make_agent`), the trajectory being flown, and the
warm start across ticks: on (re)entering the DNMPC the agent restarts clean;
otherwise its plan and copies move to this tick's time (ticks may have been
skipped on a busy machine: never one period assumed). Without a load estimate
(a MoCap gap shorter than ``mocap_timeout_s``) the tick flies on the plan's
own prediction of the load at this tick (:meth:`_bridge`, after the plan moved),
counted in ``bridged_ticks``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from onboard.config import CableCircle, TeamConfig
from onboard.control.central import Agent
from onboard.core.estimator import LoadEstimate, agent_measurement
from onboard.core.mpc import LoadMeasurement, RobotMeasurement
from onboard.core.reference import (
    ReferenceSample,
    Trajectory,
    TrajectorySpec,
    make_trajectory,
    sample_horizon,
)

FloatArray = NDArray[np.float64]
Setpoint = tuple[FloatArray, FloatArray, FloatArray]


@dataclass(frozen=True)
class TickStart:
    """What :meth:`DnmpcTick.begin` measured and set up (for the tick log)."""

    load: LoadMeasurement
    robot: RobotMeasurement
    reference: ReferenceSample
    #: True when the DNMPC starts (again) this tick: the agent restarted clean.
    entered: bool
    #: Primal solves this tick (K synchronous, 1 pipelined or centralized).
    iterations: int


class DnmpcTick:
    """Robot ``index``'s DNMPC across ticks (see the module docstring)."""

    def __init__(self, team: TeamConfig, agent: Agent, circle: CableCircle) -> None:
        self.team = team
        self.agent = agent
        self.circle = circle
        #: Whether the DNMPC ran last tick (False: the next begin restarts the agent).
        self.active = False
        #: Wall time of node 0 of the agent's plan.
        self.plan_t_s = 0.0
        self.bridged_ticks = 0
        self._trajectory: tuple[TrajectorySpec, Trajectory] | None = None
        self._ok = True

    def can_start(self, load: LoadEstimate | None) -> bool:
        """A tick needs a load estimate, or a plan to predict the load from."""
        return load is not None or (self.active and self.agent.mpc.w is not None)

    def stop(self) -> None:
        """The DNMPC does not run this tick (another intent): the next one restarts."""
        self.active = False

    def begin(
        self,
        reference: TrajectorySpec,
        start_time_s: float,
        load: LoadEstimate | None,
        robot_p: FloatArray,
        robot_v: FloatArray,
        t_tick: float,
        now: float,
        newest_sample_s: float | None = None,
        learn: bool = True,
    ) -> TickStart:
        """Warm start (or restart), measure, sample the reference, begin the agent's tick.

        Without a load estimate (``load`` None) the load is bridged from the plan
        *after* it moved to this tick's time: node 0 of the unshifted plan is the
        load of the previous tick (``newest_sample_s``: the newest MoCap capture,
        for the estimate's age). The disturbance estimate learns from measured
        loads only, and not at all when ``learn`` is False (the coordinated
        landing, whose load stops on the ground).
        """
        c = self.team.controller
        if self._trajectory is None or self._trajectory[0] != reference:
            self._trajectory = (reference, make_trajectory(reference))
        ref = sample_horizon(self._trajectory[1], now - start_time_s, c.dt_s, c.horizon_steps + 1)
        entered = not self.active
        if entered:
            self.agent.reset()
            self.active = True
        elif t_tick > self.plan_t_s:
            self.agent.end_tick(t_tick - self.plan_t_s)
        self.plan_t_s = t_tick
        measured = load is not None
        if load is None:
            load = self._bridge(now, newest_sample_s)
        load_m, robot_m = agent_measurement(self.circle, load, robot_p, robot_v)
        self.agent.begin_tick(load_m, robot_m, ref, learn=learn and measured)
        self._ok = True
        iterations = c.iterations_per_tick
        return TickStart(load_m, robot_m, ref, entered, iterations)

    def _bridge(self, now: float, newest_sample_s: float | None = None) -> LoadEstimate:
        """The load as the shifted plan predicts it now (:meth:`Mpc.predicted_load`).

        Rides a MoCap gap longer than the estimator's extrapolation but shorter
        than ``mocap_timeout_s`` (docs/design.md §8): the robots keep their own
        measured state, the load follows the model (1)-(2).
        """
        p, q, v, omega = self.agent.mpc.predicted_load()
        self.bridged_ticks += 1
        age = now - newest_sample_s if newest_sample_s is not None else float("inf")
        return LoadEstimate(now, p, q, v, omega, age_s=age, n_samples=0)

    def primal(self) -> tuple[FloatArray, bool]:
        """One primal step (16) (centralized: a solve of (8)); z and whether it is good."""
        z = self.agent.primal()
        good = bool(self.agent.last_info.ok and np.all(np.isfinite(z)))
        self._ok = self._ok and good
        return z, good

    def dual(self, neighbours: dict[int, FloatArray]) -> None:
        """The dual step (17) with the neighbours' vectors the deadline policy kept."""
        self.agent.z_neighbours = neighbours
        self.agent.dual()

    @property
    def ok(self) -> bool:
        """Every primal step of this tick succeeded with a finite result."""
        return self._ok

    def finish(self, reuse_allowed: bool, lead_s: float) -> Setpoint | None:
        """The setpoint to send (``lead_s`` into the plan), or None: nothing to send.

        A tick whose solves failed sends the shifted previous plan while the
        supervisor allows it (``reuse_allowed``, ``safety.plan_reuse_s``).
        """
        if not (self._ok or reuse_allowed):
            return None
        return self.agent.setpoint(lead_s)
