"""Low-level flight controller of the simulated drone (the fake PX4's "firmware" part).

It tracks a :class:`~sitl.plants.vehicle.Setpoint` (any subset of position, velocity
and feed-forward acceleration, plus yaw) and produces the four rotor thrusts of
an X quadrotor. Structure, PX4-style cascade with a geometric attitude law:

1. position P loop → velocity setpoint (plus velocity feed-forward), clamped;
2. velocity PI loop → acceleration setpoint (plus acceleration feed-forward);
   the integrator absorbs what the drone does not model, notably the
   cable-tension share of the load. Anti-windup: no integration while the
   force is saturated or the drone is on the ground, the integrator's input is
   clipped (bounded windup on setpoint jumps) and its output is clamped;
3. desired force f = m̂ (a_sp + g e_z), saturated in tilt and total thrust with
   vertical priority (like PX4's ``MPC_TILTMAX_AIR`` / ``MPC_THR_MAX``);
4. geometric SO(3) attitude control (Lee et al., 2010) → body torques;
   collective thrust is f projected on the current body z axis;
5. mixer: wrench → rotor thrusts, yaw authority dropped first on saturation.

Everything runs at one rate, :attr:`LowLevelController.rate_hz` (default
250 Hz, PX4's attitude-loop rate); the rotor commands are held between updates
and the motors' first-order lag is simulated by the plant. Pure NumPy: the
MuJoCo world (``sitl.plants.world``) wires it to the physics. World ENU / body FLU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from onboard.config import TeamConfig
from onboard.core.model import GRAVITY_MPS2
from sitl.plants.vehicle import Setpoint, VehicleState

FloatArray = NDArray[np.float64]

#: Default ratio max thrust / hover weight share (drone + its share of the load).
THRUST_TO_WEIGHT = 2.5


@dataclass(frozen=True)
class Airframe:
    """Physical parameters of one X quadrotor (a ~0.45 m motor-to-motor class quad).

    Rotor j sits at angle 45° + 90° j in the body xy-plane, ``arm_length_m``
    from the centre, and produces thrust T_j along body z and a drag torque
    ``yaw_sign[j] * yaw_moment_coeff_m * T_j`` about body z.
    """

    mass_kg: float
    max_thrust_per_rotor_n: float
    inertia_kgm2: tuple[float, float, float] = (0.0125, 0.0125, 0.0230)
    arm_length_m: float = 0.225
    #: Rotor drag torque per unit thrust [N m / N].
    yaw_moment_coeff_m: float = 0.016
    #: First-order motor (thrust) time constant [s].
    motor_time_constant_s: float = 0.03
    yaw_sign: tuple[float, float, float, float] = (1.0, -1.0, 1.0, -1.0)

    @property
    def max_thrust_n(self) -> float:
        """Total thrust with all rotors saturated [N]."""
        return 4.0 * self.max_thrust_per_rotor_n

    def rotor_positions_m(self) -> FloatArray:
        """Rotor positions in the body frame, shape (4, 3)."""
        angles = [math.pi / 4 + j * math.pi / 2 for j in range(4)]
        a = self.arm_length_m
        return np.array([[a * math.cos(t), a * math.sin(t), 0.0] for t in angles])

    def allocation_matrix(self) -> FloatArray:
        """A with [T, τx, τy, τz] = A @ rotor_thrusts."""
        r = self.rotor_positions_m()
        return np.array(
            [
                np.ones(4),
                r[:, 1],
                -r[:, 0],
                self.yaw_moment_coeff_m * np.asarray(self.yaw_sign),
            ]
        )


def team_airframes(team: TeamConfig, thrust_to_weight: float = THRUST_TO_WEIGHT) -> list[Airframe]:
    """One airframe per robot: the configured mass, thrust sized for its load share.

    Max thrust = ``thrust_to_weight`` × (m_i + m_L / N) g, split over four rotors.
    """
    share = team.load.mass_kg / team.n_robots
    return [
        Airframe(
            mass_kg=r.mass_kg,
            max_thrust_per_rotor_n=thrust_to_weight * (r.mass_kg + share) * GRAVITY_MPS2 / 4.0,
        )
        for r in team.robots
    ]


@dataclass(frozen=True)
class Gains:
    """Controller gains (per axis group: horizontal ``xy`` and vertical ``z``)."""

    pos_p_xy: float = 2.0  # [1/s]
    pos_p_z: float = 2.5
    vel_p_xy: float = 5.0  # [1/s]
    vel_p_z: float = 6.0
    vel_i_xy: float = 4.0  # [1/s²]
    vel_i_z: float = 6.0
    #: Integrator clamp [m/s²]: up to this much unmodelled acceleration is absorbed.
    integral_limit_xy_mps2: float = 3.0
    integral_limit_z_mps2: float = 5.0
    #: Velocity error fed to the integrator is clipped to ± this [m/s].
    integral_input_limit_mps: float = 0.5
    #: Velocity setpoint clamps of the position loop [m/s].
    max_speed_xy_mps: float = 4.0
    max_speed_up_mps: float = 2.5
    max_speed_down_mps: float = 1.5
    #: Attitude loop natural frequencies [rad/s] and damping ratio.
    att_freq_rp_radps: float = 18.0
    att_freq_yaw_radps: float = 6.0
    att_damping: float = 0.9
    #: Tilt limit of the thrust vector from vertical [rad] (PX4 MPC_TILTMAX_AIR).
    max_tilt_rad: float = math.radians(40.0)
    #: Minimum collective thrust in flight, fraction of max (PX4 MPC_THR_MIN).
    min_thrust_fraction: float = 0.05
    #: Rotor thrust when armed without a setpoint, fraction of max (idle spin).
    idle_thrust_fraction: float = 0.02


@dataclass
class ControllerOutput:
    """Diagnostics of the last update (all world ENU / body FLU)."""

    rotor_thrusts_n: FloatArray = field(default_factory=lambda: np.zeros(4))
    collective_thrust_n: float = 0.0
    body_torque_nm: FloatArray = field(default_factory=lambda: np.zeros(3))
    #: Saturated desired force direction: angle from vertical [rad].
    commanded_tilt_rad: float = 0.0
    saturated: bool = False


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """a × b for 3-vectors (cheaper than ``np.cross`` on tiny arrays)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _rotation(q: FloatArray) -> FloatArray:
    """R(q), body → world, for a unit quaternion [w, x, y, z]."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_of(q: FloatArray) -> float:
    """ENU yaw [rad] of a body → world quaternion."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class LowLevelController:
    """Position/velocity/acceleration + yaw tracking for one quadrotor.

    ``mass_guess_kg`` is what the controller believes it weighs (defaults to
    the airframe mass); the velocity integrator makes up for the difference
    and for external forces such as cable tension. Call :meth:`update` at
    :attr:`rate_hz` with the vehicle's current state.
    """

    def __init__(
        self,
        airframe: Airframe,
        *,
        mass_guess_kg: float | None = None,
        gains: Gains | None = None,
        rate_hz: float = 250.0,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.airframe = airframe
        self.gains = gains or Gains()
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self.mass_guess_kg = airframe.mass_kg if mass_guess_kg is None else float(mass_guess_kg)
        self._inertia = np.asarray(airframe.inertia_kgm2, dtype=float)
        self._alloc_inv = np.linalg.inv(airframe.allocation_matrix())
        g = self.gains
        self._kp = np.array([g.pos_p_xy, g.pos_p_xy, g.pos_p_z])
        self._kv = np.array([g.vel_p_xy, g.vel_p_xy, g.vel_p_z])
        self._ki = np.array([g.vel_i_xy, g.vel_i_xy, g.vel_i_z])
        self._att_k = np.array([g.att_freq_rp_radps, g.att_freq_rp_radps, g.att_freq_yaw_radps])
        self._tan_tilt = math.tan(g.max_tilt_rad)
        self._armed = False
        self._setpoint: Setpoint | None = None
        self._yaw_hold: float | None = None
        self.integral_mps2 = np.zeros(3)
        self.output = ControllerOutput()

    # -- commands -----------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def setpoint(self) -> Setpoint | None:
        return self._setpoint

    def set_armed(self, armed: bool) -> None:
        """Arm (idle until a setpoint arrives) or disarm (motors off, state reset)."""
        if armed and not self._armed:
            self.reset()
        self._armed = bool(armed)
        if not armed:
            self.reset()

    def set_setpoint(self, setpoint: Setpoint | None) -> None:
        """Track ``setpoint`` from the next update on (None: back to idle)."""
        if setpoint is not None and setpoint.yaw_rad is not None:
            self._yaw_hold = None
        self._setpoint = setpoint

    def reset(self) -> None:
        """Clear the setpoint, the integrator and the held yaw."""
        self._setpoint = None
        self._yaw_hold = None
        self.integral_mps2 = np.zeros(3)
        self.output = ControllerOutput()

    # -- control ------------------------------------------------------------------

    def update(self, state: VehicleState) -> FloatArray:
        """One control step: the four rotor thrust commands [N] for ``state``."""
        if not self._armed:
            self.output = ControllerOutput()
            return self.output.rotor_thrusts_n
        sp = self._setpoint
        if sp is None:
            idle = self.gains.idle_thrust_fraction * self.airframe.max_thrust_per_rotor_n
            self.output = ControllerOutput(rotor_thrusts_n=np.full(4, idle))
            return self.output.rotor_thrusts_n
        force, saturated, e_v = self._desired_force(state, sp)
        if e_v is not None and not saturated and not state.on_ground:
            self._integrate(e_v)
        yaw_sp = self._yaw_setpoint(state, sp)
        return self._attitude_and_mix(state, force, yaw_sp, saturated)

    def _desired_force(
        self, state: VehicleState, sp: Setpoint
    ) -> tuple[FloatArray, bool, FloatArray | None]:
        """Saturated desired force (world) and the velocity error fed to the integrator."""
        g = self.gains
        if sp.position_m is not None:
            v_sp = self._kp * (np.asarray(sp.position_m, dtype=float) - state.position_m)
            if sp.velocity_mps is not None:
                v_sp = v_sp + np.asarray(sp.velocity_mps, dtype=float)
            v_sp = self._clamp_velocity(v_sp)
        elif sp.velocity_mps is not None:
            v_sp = np.asarray(sp.velocity_mps, dtype=float)
        else:
            v_sp = None
        acc = np.zeros(3) if sp.acceleration_mps2 is None else np.asarray(sp.acceleration_mps2)
        e_v = None
        if v_sp is not None:
            e_v = v_sp - state.velocity_mps
            acc = acc + self._kv * e_v + self.integral_mps2
        f = self.mass_guess_kg * acc
        f[2] += self.mass_guess_kg * GRAVITY_MPS2
        t_max = self.airframe.max_thrust_n
        t_min = g.min_thrust_fraction * t_max
        fz = min(max(float(f[2]), t_min), t_max)
        saturated = fz != f[2]
        fxy_norm = math.hypot(f[0], f[1])
        fxy_max = min(fz * self._tan_tilt, math.sqrt(max(t_max * t_max - fz * fz, 0.0)))
        if fxy_norm > fxy_max:
            scale = fxy_max / fxy_norm
            f = np.array([f[0] * scale, f[1] * scale, fz])
            saturated = True
        else:
            f = np.array([f[0], f[1], fz])
        return f, saturated, e_v

    def _clamp_velocity(self, v: FloatArray) -> FloatArray:
        g = self.gains
        vxy = math.hypot(v[0], v[1])
        if vxy > g.max_speed_xy_mps:
            s = g.max_speed_xy_mps / vxy
            v = np.array([v[0] * s, v[1] * s, v[2]])
        if v[2] > g.max_speed_up_mps or v[2] < -g.max_speed_down_mps:
            v = np.array([v[0], v[1], min(max(v[2], -g.max_speed_down_mps), g.max_speed_up_mps)])
        return v

    def _integrate(self, e_v: FloatArray) -> None:
        # Clipping the input bounds the windup a large setpoint jump causes while
        # still integrating any steady error (at a bounded rate).
        clip = self.gains.integral_input_limit_mps
        e = np.clip(e_v, -clip, clip)
        i = self.integral_mps2 + self._ki * e * self.dt_s
        lim_xy, lim_z = self.gains.integral_limit_xy_mps2, self.gains.integral_limit_z_mps2
        nxy = math.hypot(i[0], i[1])
        if nxy > lim_xy:
            i[0] *= lim_xy / nxy
            i[1] *= lim_xy / nxy
        i[2] = min(max(i[2], -lim_z), lim_z)
        self.integral_mps2 = i

    def _yaw_setpoint(self, state: VehicleState, sp: Setpoint) -> float:
        if sp.yaw_rad is not None:
            return float(sp.yaw_rad)
        if self._yaw_hold is None:
            self._yaw_hold = yaw_of(state.attitude)
        return self._yaw_hold

    def _attitude_and_mix(
        self, state: VehicleState, force: FloatArray, yaw_sp: float, saturated: bool
    ) -> FloatArray:
        R = _rotation(state.attitude)
        fnorm = math.sqrt(float(force @ force))
        b3d = force / fnorm
        b1c = np.array([math.cos(yaw_sp), math.sin(yaw_sp), 0.0])
        b2d = _cross(b3d, b1c)
        b2d /= math.sqrt(float(b2d @ b2d))
        b1d = _cross(b2d, b3d)
        E = np.array((b1d, b2d, b3d)) @ R  # Rdᵀ R (rows of Rdᵀ are b1d, b2d, b3d)
        E = 0.5 * (E - E.T)  # = ½ (Rdᵀ R − Rᵀ Rd)
        e_R = np.array([E[2, 1], E[0, 2], E[1, 0]])
        w = state.body_rates_radps
        k = self._att_k
        J = self._inertia
        torque = J * (-(k * k) * e_R - 2.0 * self.gains.att_damping * k * w)
        torque = torque + _cross(w, J * w)
        collective = min(max(float(force @ R[:, 2]), 0.0), self.airframe.max_thrust_n)
        rotors = self._mix(collective, torque)
        self.output = ControllerOutput(
            rotor_thrusts_n=rotors,
            collective_thrust_n=collective,
            body_torque_nm=torque,
            commanded_tilt_rad=math.acos(min(1.0, force[2] / fnorm)),
            saturated=saturated,
        )
        return rotors

    def _mix(self, collective: float, torque: FloatArray) -> FloatArray:
        """Rotor thrusts for the wrench; on saturation yaw is sacrificed first, then clipped."""
        A = self._alloc_inv
        t_max = self.airframe.max_thrust_per_rotor_n
        base = A[:, 0] * collective + A[:, 1] * torque[0] + A[:, 2] * torque[1]
        yaw = A[:, 3] * torque[2]
        out = base + yaw
        if out.min() < 0.0 or out.max() > t_max:
            scale = 1.0
            for b, y in zip(base, yaw, strict=True):
                if y > 0 and b + y > t_max:
                    scale = min(scale, max(t_max - b, 0.0) / y)
                elif y < 0 and b + y < 0.0:
                    scale = min(scale, max(b, 0.0) / -y)
            out = np.clip(base + scale * yaw, 0.0, t_max)
        return out
