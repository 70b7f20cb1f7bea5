"""Shared builders for the core tests (plain functions, no fixtures magic)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from hypothesis import HealthCheck, settings

from onboard.config import ControllerConfig, TeamConfig, regular_team
from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.mpc import LoadMeasurement, Mpc, RobotMeasurement
from onboard.core.reference import TrajectorySpec, make_trajectory, sample_horizon


def fuzz_settings(*suppress: HealthCheck) -> settings:
    """Hypothesis settings of the property tests: ``FLYCRANE_FUZZ_EXAMPLES`` examples
    each (default 200), no deadline, no example database, derandomized on CI;
    ``suppress`` these health checks."""
    return settings(
        max_examples=int(os.environ.get("FLYCRANE_FUZZ_EXAMPLES", "200")),
        deadline=None,
        derandomize=bool(os.environ.get("CI")),
        database=None,
        suppress_health_check=list(suppress),
    )


def team(n: int = 3, **controller: object) -> TeamConfig:
    return regular_team(n, controller=dataclasses.replace(ControllerConfig(), **controller))


def hover_state(
    t: TeamConfig, p_load: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> tuple[LoadMeasurement, list[RobotMeasurement]]:
    """Load at ``p_load``, level, every cable at its nominal angle, at rest."""
    circles = model.team_circles(t)
    alpha = np.full(t.n_robots, t.controller.alpha_nominal_rad)
    p = np.array(p_load)
    robots = model.robot_positions(circles, p, quat.IDENTITY, alpha)
    return LoadMeasurement(p, quat.IDENTITY.copy()), [
        RobotMeasurement(robots[i], np.zeros(3), float(alpha[i])) for i in range(t.n_robots)
    ]


def hover_reference(t: TeamConfig, position: tuple[float, float, float], yaw_rad: float = 0.0):  # type: ignore[no-untyped-def]
    traj = make_trajectory(
        TrajectorySpec("hover", {"position_m": list(position), "yaw_rad": yaw_rad})
    )
    c = t.controller
    return sample_horizon(traj, 0.0, c.dt_s, c.horizon_steps + 1)


def setup(
    mpc: Mpc, t: TeamConfig, robots: tuple[int, ...], target, start=(0.0, 0.0, 1.0), yaw_rad=0.0
):  # type: ignore[no-untyped-def]
    load, meas = hover_state(t, start)
    mpc.set_state(load, [meas[i] for i in robots])
    mpc.set_reference(hover_reference(t, target, yaw_rad))
