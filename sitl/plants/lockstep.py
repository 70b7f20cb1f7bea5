"""Lockstep plant: the MuJoCo world and its low-level controllers in one process.

No sockets, no MAVLink: setpoints go straight to each drone's low-level
controller (the same :class:`~sitl.plants.lowlevel.LowLevelController` the fake PX4
autopilot runs) and time advances only when :meth:`Lockstep.step` is called,
by whole physics steps. Deterministic for a given seed. This is the second
plant of the closed-loop benchmark (``--plant mujoco``) and the plant of the
physics and tracking benchmarks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.config import TeamConfig
from onboard.core import quaternion as quat
from onboard.core.model import robot_positions, team_circles
from onboard.core.reference import Trajectory
from sitl.plants.vehicle import Setpoint, VehicleState
from sitl.plants.world import (
    PLATE_HALF_THICKNESS_M,
    Mismatch,
    Truth,
    Wind,
    World,
    WorldVehicle,
    physics_timestep_for,
)

FloatArray = NDArray[np.float64]

#: Default lift: load height [m], phase durations [s], setpoint period [s].
LIFT_HEIGHT_M = 1.0
LIFT_TAUTEN_S = 2.5
LIFT_CLIMB_S = 3.0
LIFT_SETPOINT_DT_S = 0.02


def min_jerk(x: float) -> float:
    """Minimum-jerk blend 10x³ − 15x⁴ + 6x⁵ on [0, 1] (clamped outside)."""
    x = min(max(x, 0.0), 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


@dataclass(frozen=True)
class LiftPlan:
    """Position setpoints of a lift: start → cables just taut → load at height."""

    start_m: FloatArray  # (N, 3) drone positions at the start
    taut_m: FloatArray  # (N, 3) nominal positions over the grounded load
    final_m: FloatArray  # (N, 3) nominal positions over the lifted load
    tauten_s: float
    climb_s: float

    @property
    def duration_s(self) -> float:
        return self.tauten_s + self.climb_s

    def positions(self, t_s: float) -> FloatArray:
        """Drone position setpoints (N, 3) at ``t_s`` after the start of the lift."""
        if t_s < self.tauten_s:
            s = min_jerk(t_s / self.tauten_s)
            return self.start_m + s * (self.taut_m - self.start_m)
        s = min_jerk((t_s - self.tauten_s) / self.climb_s)
        return self.taut_m + s * (self.final_m - self.taut_m)


class Lockstep:
    """``world`` plus direct setpoint calls, stepped synchronously.

    ``step(dt_s)`` requires ``dt_s`` to be a whole multiple of the physics step
    (ValueError otherwise); the low-level controllers run on their own fixed
    schedule inside. All drones are armed at construction unless ``armed`` is
    False; armed drones without a setpoint idle on the ground.
    """

    def __init__(self, world: World, *, armed: bool = True) -> None:
        self.team = world.team
        self.world = world
        self._circles = team_circles(self.team)
        if armed:
            self.arm(True)

    @classmethod
    def for_rate(
        cls,
        team: TeamConfig,
        rate_hz: float,
        *,
        lowlevel_steps: int = 4,
        armed: bool = True,
        **kwargs: object,
    ) -> Lockstep:
        """A lockstep plant whose physics step divides the control period 1/``rate_hz``.

        The physics step is :func:`~sitl.plants.world.physics_timestep_for` (≤ 1 ms) and
        the low-level controllers run every ``lowlevel_steps`` physics steps
        (≈ 250 Hz by default). Other keyword arguments go to :class:`World`.
        """
        timestep = physics_timestep_for(rate_hz)
        world = World(
            team,
            timestep_s=timestep,
            lowlevel_rate_hz=1.0 / (lowlevel_steps * timestep),
            **kwargs,  # type: ignore[arg-type]
        )
        return cls(world, armed=armed)

    # -- plant API ----------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        return self.world.time_s

    @property
    def n_robots(self) -> int:
        return self.team.n_robots

    @property
    def vehicles(self) -> tuple[WorldVehicle, ...]:
        """The drones as :class:`~sitl.plants.vehicle.SimVehicle`."""
        return self.world.vehicles

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` (a whole multiple of the physics step)."""
        self.world.step(self.world.steps_for(dt_s))

    def command(self, i: int, setpoint: Setpoint) -> None:
        """Send ``setpoint`` to drone ``i``'s low-level controller."""
        self.world.vehicles[i].set_setpoint(setpoint)

    def arm(self, armed: bool = True) -> None:
        """Arm (or disarm) every drone."""
        for v in self.world.vehicles:
            v.set_armed(armed)

    def robot_states(self) -> tuple[FloatArray, FloatArray]:
        """Drone positions and velocities, each (N, 3), world ENU."""
        states = self.vehicle_states()
        return (
            np.array([s.position_m for s in states]),
            np.array([s.velocity_mps for s in states]),
        )

    def vehicle_states(self) -> tuple[VehicleState, ...]:
        """Full drone states (attitude, body rates, on-ground flag)."""
        return tuple(v.state() for v in self.world.vehicles)

    def load_pose(self) -> tuple[FloatArray, FloatArray]:
        """Load position [m] and attitude quaternion [w, x, y, z]."""
        return self.world.load_pose()

    def load_twist(self) -> tuple[FloatArray, FloatArray]:
        """Load velocity (world) and angular velocity (load frame)."""
        return self.world.load_twist()

    def truth(self) -> Truth:
        """Ground truth of the whole world."""
        return self.world.truth()

    # -- lift ---------------------------------------------------------------------

    def nominal_positions(
        self,
        p_load: ArrayLike,
        q_load: ArrayLike = quat.IDENTITY,
        alpha: ArrayLike | None = None,
    ) -> FloatArray:
        """Drone positions (N, 3) for a load pose at cable angles (default: nominal)."""
        if alpha is None:
            alpha = np.full(self.n_robots, self.team.controller.alpha_nominal_rad)
        return robot_positions(self._circles, p_load, q_load, alpha)

    def lift_plan(
        self,
        height_m: float = LIFT_HEIGHT_M,
        *,
        tauten_s: float = LIFT_TAUTEN_S,
        climb_s: float = LIFT_CLIMB_S,
        q_load: ArrayLike = quat.IDENTITY,
    ) -> LiftPlan:
        """Lift from the current state: climb until the cables are just taut over the
        grounded load, then raise the load to ``height_m`` (its centre) with
        attitude ``q_load`` (level by default; meant for small rotations)."""
        p_load, _ = self.load_pose()
        grounded = np.array([p_load[0], p_load[1], PLATE_HALF_THICKNESS_M])
        lifted = np.array([p_load[0], p_load[1], height_m])
        start, _ = self.robot_states()
        return LiftPlan(
            start_m=start,
            taut_m=self.nominal_positions(grounded),
            final_m=self.nominal_positions(lifted, q_load),
            tauten_s=tauten_s,
            climb_s=climb_s,
        )

    def lift(
        self,
        height_m: float = LIFT_HEIGHT_M,
        *,
        tauten_s: float = LIFT_TAUTEN_S,
        climb_s: float = LIFT_CLIMB_S,
        setpoint_dt_s: float = LIFT_SETPOINT_DT_S,
        q_load: ArrayLike = quat.IDENTITY,
        on_step: Callable[[Lockstep], None] | None = None,
    ) -> LiftPlan:
        """Lift the load with plain position setpoints (streamed every ≈ ``setpoint_dt_s``).

        Every drone flies to its nominal position over the load at ``height_m``
        and keeps holding it afterwards (the last setpoints stay active).
        ``on_step`` is called after every setpoint period. Returns the plan.
        """
        plan = self.lift_plan(height_m, tauten_s=tauten_s, climb_s=climb_s, q_load=q_load)
        t0 = self.time_s
        # Stream at the whole number of physics steps closest to setpoint_dt_s.
        ts = self.world.timestep_s
        dt = max(1, round(setpoint_dt_s / ts)) * ts
        for _ in range(round(plan.duration_s / dt)):
            targets = plan.positions(self.time_s - t0)
            self.hold(targets)
            self.step(dt)
            if on_step is not None:
                on_step(self)
        self.hold(plan.final_m)
        return plan

    def hold(self, positions: ArrayLike) -> None:
        """Plain position setpoints (yaw held) for every drone."""
        for i, p in enumerate(np.asarray(positions, dtype=float)):
            self.command(i, Setpoint(position_m=p.copy()))


def lifted_plant(
    team: TeamConfig,
    trajectory: Trajectory,
    *,
    seed: int = 0,
    settle_s: float = 2.0,
    mismatch: Mismatch | None = None,
    wind: Wind | None = None,
) -> Lockstep:
    """The MuJoCo plant of ``bench closed-loop --plant mujoco``, ready to track.

    The load starts on the ground below the trajectory's start position, is
    lifted to its start pose with plain position setpoints (cables at the
    nominal angle), and held for ``settle_s``. The physics step divides the
    control period 1/``team.controller.rate_hz`` (:meth:`Lockstep.for_rate`),
    so the closed loop can step the plant by whole control periods.
    """
    start = trajectory.sample(0.0)
    p0 = np.asarray(start.p, dtype=float)
    load = replace(team.load, initial_position_m=(float(p0[0]), float(p0[1]), 0.0))
    plant = Lockstep.for_rate(
        replace(team, load=load),
        team.controller.rate_hz,
        seed=seed,
        mismatch=mismatch,
        wind=wind,
    )
    plant.lift(float(p0[2]), q_load=quat.normalize(start.q))
    ts = plant.world.timestep_s
    plant.step(max(1, round(settle_s / ts)) * ts)
    return plant
