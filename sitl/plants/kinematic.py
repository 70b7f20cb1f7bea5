"""Kinematic plant for lockstep closed-loop runs (issue: kinematic closed loop).

Robots integrate their commanded accelerations exactly (double integrator
(1)); the load pose is whatever best explains the robots' positions: the
least-squares solution of the geometric constraint (4). It is the model the
MPC uses, so it isolates the controller from any dynamics mismatch. It has no
cables, so the controller must not add their force to the acceleration
setpoints: run it with :func:`cableless` teams.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from onboard.config import TeamConfig
from onboard.core import model
from sitl.plants.vehicle import Setpoint

FloatArray = NDArray[np.float64]


def cableless(team: TeamConfig) -> TeamConfig:
    """``team`` with ``controller.cable_feedforward`` off, as the kinematic plant needs."""
    ctl = dataclasses.replace(team.controller, cable_feedforward=False)
    return dataclasses.replace(team, controller=ctl)


class KinematicPlant:
    """N double integrators with the load pose solved from (4)."""

    def __init__(
        self, team: TeamConfig, p_load: FloatArray, q_load: FloatArray, alpha: FloatArray
    ) -> None:
        if team.controller.cable_feedforward:
            raise ValueError(
                "controller.cable_feedforward: must be false on the kinematic plant "
                "(it has no cables; use sitl.plants.kinematic.cableless(team))"
            )
        self.circles = model.team_circles(team)
        self.time_s = 0.0
        self._p_load = np.asarray(p_load, dtype=float).copy()
        self._q_load = np.asarray(q_load, dtype=float).copy()
        self._alpha = np.asarray(alpha, dtype=float).copy()
        self._p = model.robot_positions(self.circles, self._p_load, self._q_load, self._alpha)
        self._v = np.zeros_like(self._p)
        self._a = np.zeros_like(self._p)

    def robot_states(self) -> tuple[FloatArray, FloatArray]:
        return self._p.copy(), self._v.copy()

    def load_pose(self) -> tuple[FloatArray, FloatArray]:
        return self._p_load.copy(), self._q_load.copy()

    def command(self, i: int, setpoint: Setpoint) -> None:
        """Only the acceleration feed-forward acts on a kinematic robot."""
        if setpoint.acceleration_mps2 is None:
            raise ValueError("the kinematic plant needs an acceleration setpoint")
        self._a[i] = setpoint.acceleration_mps2

    def step(self, dt_s: float) -> None:
        self._p, self._v = model.discretize_robot(self._p, self._v, self._a, dt_s)
        self._p_load, self._q_load, self._alpha = model.load_pose_from_robots(
            self.circles, self._p, self._p_load, self._q_load, self._alpha
        )
        self.time_s += dt_s
