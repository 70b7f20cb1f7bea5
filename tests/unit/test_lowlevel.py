"""Tests of the drones' low-level controller (sitl.plants.lowlevel), alone and on MuJoCo."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from onboard.config import regular_team
from onboard.core import quaternion as quat
from sitl.plants.lowlevel import (
    GRAVITY_MPS2,
    Airframe,
    Gains,
    LowLevelController,
    team_airframes,
    yaw_of,
)
from sitl.plants.vehicle import Setpoint, VehicleState
from sitl.plants.world import SoloDrone
from sitl.testbed.bench.tracking import circle_tracking

AIRFRAME: Airframe = team_airframes(regular_team(3))[0]
HOVER = np.array([0.0, 0.0, 1.5])


def _state(
    p: tuple[float, float, float] = (0.0, 0.0, 1.0),
    v: tuple[float, float, float] = (0.0, 0.0, 0.0),
    q: np.ndarray | None = None,
    on_ground: bool = False,
) -> VehicleState:
    return VehicleState(
        t_s=0.0,
        position_m=np.array(p, dtype=float),
        velocity_mps=np.array(v, dtype=float),
        attitude=quat.IDENTITY.copy() if q is None else q,
        body_rates_radps=np.zeros(3),
        on_ground=on_ground,
    )


def _tilt(q: np.ndarray) -> float:
    return math.acos(min(1.0, float(quat.to_rotation_matrix(q)[2, 2])))


def _fly_to(sim: SoloDrone, target: np.ndarray, seconds: float, yaw: float = 0.0) -> None:
    v = sim.vehicles[0]
    v.set_armed(True)
    v.set_setpoint(Setpoint(position_m=target, yaw_rad=yaw))
    sim.step_to(sim.time_s + seconds)


def test_disarmed_zero_and_armed_idle() -> None:
    c = LowLevelController(AIRFRAME)
    assert np.all(c.update(_state()) == 0.0)
    c.set_setpoint(Setpoint(position_m=HOVER))
    assert np.all(c.update(_state()) == 0.0)  # disarmed ignores setpoints
    c.set_armed(True)
    idle = c.update(_state(on_ground=True))
    assert np.all(idle > 0.0)
    assert idle.sum() < 0.1 * AIRFRAME.mass_kg * GRAVITY_MPS2
    c.set_armed(False)
    assert np.all(c.update(_state()) == 0.0)


def test_hover_wrench_is_mixed_exactly() -> None:
    c = LowLevelController(AIRFRAME)
    c.set_armed(True)
    c.set_setpoint(Setpoint(position_m=np.array([0.0, 0.0, 1.0]), yaw_rad=0.0))
    rotors = c.update(_state())
    assert rotors == pytest.approx(np.full(4, AIRFRAME.mass_kg * GRAVITY_MPS2 / 4))
    # A yaw error produces pure yaw torque, and the allocation reproduces the wrench.
    c.set_setpoint(Setpoint(position_m=np.array([0.0, 0.0, 1.0]), yaw_rad=0.2))
    rotors = c.update(_state())
    wrench = AIRFRAME.allocation_matrix() @ rotors
    out = c.output
    assert wrench[0] == pytest.approx(out.collective_thrust_n)
    assert wrench[1:] == pytest.approx(out.body_torque_nm, abs=1e-12)
    assert out.body_torque_nm[2] > 0 and abs(out.body_torque_nm[0]) < 1e-9


def test_tilt_and_thrust_saturation() -> None:
    gains = Gains(max_tilt_rad=math.radians(35.0))
    c = LowLevelController(AIRFRAME, gains=gains)
    c.set_armed(True)
    c.set_setpoint(Setpoint(position_m=np.array([50.0, -30.0, 1.0])))
    rotors = c.update(_state())
    assert c.output.saturated
    assert c.output.commanded_tilt_rad == pytest.approx(math.radians(35.0))
    assert np.all(rotors >= 0.0) and np.all(rotors <= AIRFRAME.max_thrust_per_rotor_n)
    # Straight up, hard: thrust clamps at the maximum.
    c.set_setpoint(Setpoint(acceleration_mps2=np.array([0.0, 0.0, 100.0])))
    c.update(_state())
    assert c.output.collective_thrust_n == pytest.approx(AIRFRAME.max_thrust_n)
    # Upside-down demand: never negative rotor thrust.
    c.set_setpoint(Setpoint(acceleration_mps2=np.array([0.0, 0.0, -30.0])))
    rotors = c.update(_state(q=quat.from_euler(2.0, 0.0, 0.0)))
    assert np.all(rotors >= 0.0)


def test_tilt_limit_holds_in_flight() -> None:
    """A 4 m step sideways: the airframe's tilt stays near the configured limit."""
    limit = math.radians(35.0)
    sim = SoloDrone(AIRFRAME, gains=Gains(max_tilt_rad=limit))
    _fly_to(sim, HOVER, 4.0)
    sim.vehicles[0].set_setpoint(Setpoint(position_m=HOVER + np.array([4.0, 0.0, 0.0])))
    worst = 0.0
    for _ in range(500):
        sim.step(4)
        worst = max(worst, _tilt(sim.vehicles[0].state().attitude))
    assert math.radians(25.0) < worst < limit + math.radians(3.0)
    assert sim.vehicles[0].state().position_m[2] > 1.3  # kept altitude while tilted


@pytest.mark.parametrize("mass_scale", [0.75, 1.25])
def test_integrator_absorbs_wrong_mass_guess(mass_scale: float) -> None:
    sim = SoloDrone(AIRFRAME, mass_guess_kg=mass_scale * AIRFRAME.mass_kg)
    _fly_to(sim, HOVER, 8.0)
    errors = []
    for _ in range(100):
        sim.step(10)
        errors.append(float(np.linalg.norm(sim.vehicles[0].state().position_m - HOVER)))
    assert max(errors) < 0.02
    expected = (1.0 / mass_scale - 1.0) * GRAVITY_MPS2
    assert sim.controllers[0].integral_mps2[2] == pytest.approx(expected, rel=0.05)


def test_without_integrator_the_mass_error_shows() -> None:
    """Control for the test above: with the integrator off the drone sags."""
    no_i = dataclasses.replace(Gains(), vel_i_xy=0.0, vel_i_z=0.0)
    sim = SoloDrone(AIRFRAME, mass_guess_kg=0.75 * AIRFRAME.mass_kg, gains=no_i)
    _fly_to(sim, HOVER, 8.0)
    assert HOVER[2] - sim.vehicles[0].state().position_m[2] > 0.1


def test_integrator_is_clamped_and_frozen_on_ground() -> None:
    c = LowLevelController(AIRFRAME)
    c.set_armed(True)
    c.set_setpoint(Setpoint(position_m=np.array([0.0, 0.0, -1.0])))  # below ground
    for _ in range(1000):
        c.update(_state(p=(0.0, 0.0, 0.09), on_ground=True))
    assert np.all(c.integral_mps2 == 0.0)
    c.set_setpoint(Setpoint(velocity_mps=np.array([0.0, 0.0, 0.5])))
    for _ in range(5000):  # stuck in the air at zero speed: integrator saturates
        c.update(_state())
    assert c.integral_mps2[2] == pytest.approx(Gains().integral_limit_z_mps2)


def test_yaw_and_velocity_tracking() -> None:
    sim = SoloDrone(AIRFRAME)
    _fly_to(sim, HOVER, 3.0, yaw=1.0)
    s = sim.vehicles[0].state()
    assert yaw_of(s.attitude) == pytest.approx(1.0, abs=0.02)
    # Velocity only, yaw omitted: keeps the current yaw, reaches the speed.
    sim.vehicles[0].set_setpoint(Setpoint(velocity_mps=np.array([0.8, -0.4, 0.0])))
    sim.step_to(sim.time_s + 2.0)
    s = sim.vehicles[0].state()
    assert s.velocity_mps == pytest.approx([0.8, -0.4, 0.0], abs=0.03)
    assert yaw_of(s.attitude) == pytest.approx(1.0, abs=0.02)


def test_circle_tracking_rms_within_3cm() -> None:
    """The bench's circle at reduced length (one scored lap)."""
    result = circle_tracking(laps=1.0, ramp_s=3.0, takeoff_s=4.0)
    assert result.circle_rms_pos_m < 0.03
    assert result.circle_max_pos_m < 0.05
