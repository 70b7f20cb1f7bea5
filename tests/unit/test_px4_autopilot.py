"""The sans-IO autopilot core (sitl.px4.autopilot), driven in lockstep with a test double."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from onboard.core.quaternion import from_euler
from sitl.plants.vehicle import Setpoint, VehicleState
from sitl.px4.autopilot import (
    AutopilotConfig,
    AutopilotCore,
    BatteryWarning,
    CommandResult,
    FlightMode,
    LandedState,
    OffboardCommand,
    Severity,
    StatusText,
)
from sitl.px4.params import ParamTable, ParamType, decode_param_value, encode_param_value
from tests.conftest import PointMassVehicle

pytestmark = pytest.mark.timeout(30)

DT = 0.002


class StaticVehicle:
    """Test double with a state set by the test (for arming checks)."""

    def __init__(self, state: VehicleState) -> None:
        self.current = state
        self.armed = False
        self.setpoints: list[Setpoint] = []

    @property
    def index(self) -> int:
        return 0

    def state(self) -> VehicleState:
        return self.current

    def set_armed(self, armed: bool) -> None:
        self.armed = armed

    def set_setpoint(self, setpoint: Setpoint) -> None:
        self.setpoints.append(setpoint)


def landed(**changes: object) -> VehicleState:
    base = VehicleState(
        t_s=0.0,
        position_m=np.zeros(3),
        velocity_mps=np.zeros(3),
        attitude=np.array([1.0, 0.0, 0.0, 0.0]),
        body_rates_radps=np.zeros(3),
        on_ground=True,
    )
    return replace(base, **changes)  # type: ignore[arg-type]


class Sim:
    """Steps a point mass and ticks the core every physics step."""

    def __init__(self, config: AutopilotConfig | None = None) -> None:
        self.vehicle = PointMassVehicle(0)
        self.core = AutopilotCore(self.vehicle, config)
        self.t = 0.0

    def run(self, seconds: float, setpoint_hz: float = 0.0, command: object = None) -> None:
        n = round(seconds / DT)
        every = round(1.0 / (setpoint_hz * DT)) if setpoint_hz else 0
        for k in range(n):
            if every and k % every == 0:
                assert isinstance(command, OffboardCommand)
                self.core.offboard_setpoint(self.t, command)
            self.vehicle.step(DT)
            self.t += DT
            self.core.tick(self.t)

    def run_until(self, pred: object, timeout_s: float) -> float:
        start = self.t
        while not pred():  # type: ignore[operator]
            assert self.t - start < timeout_s, "condition not reached"
            self.run(DT)
        return self.t - start


def hover_command(z: float = 1.0) -> OffboardCommand:
    return OffboardCommand(Setpoint(position_m=np.array([0.0, 0.0, z]), yaw_rad=0.0))


# --- arming ------------------------------------------------------------------------------


def test_arming_succeeds_landed_level_and_healthy() -> None:
    vehicle = StaticVehicle(landed(position_m=np.array([1.0, 2.0, 0.0])))
    core = AutopilotCore(vehicle)
    assert core.health(0.0).armable
    assert core.arm(0.0).result is CommandResult.ACCEPTED
    assert vehicle.armed and core.armed
    assert np.allclose(core.home_position_m, [1.0, 2.0, 0.0])
    # HOLD on the ground stays landed: the setpoint presses below the ground
    assert vehicle.setpoints[-1].position_m is not None
    assert vehicle.setpoints[-1].position_m[2] < 0.0
    assert core.arm(0.1).accepted  # idempotent


@pytest.mark.parametrize(
    "state, reason",
    [
        (landed(on_ground=False, position_m=np.array([0.0, 0.0, 1.0])), "not landed"),
        (landed(attitude=from_euler(math.radians(30), 0.0, 0.0)), "tilted"),
        (landed(position_m=np.array([np.nan, 0.0, 0.0])), "no valid state"),
    ],
)
def test_arming_is_refused_when_unsafe(state: VehicleState, reason: str) -> None:
    vehicle = StaticVehicle(state)
    core = AutopilotCore(vehicle)
    decision = core.arm(0.0)
    assert decision.result is CommandResult.DENIED and reason in decision.reason
    assert not vehicle.armed and not core.health(0.0).armable
    assert any(reason in s.text for s in core.drain_status_texts())
    assert core.arm(0.0, force=True).accepted  # PX4's force-arm skips the checks


def test_sensor_fault_blocks_arming_and_shows_in_health() -> None:
    core = AutopilotCore(StaticVehicle(landed()))
    core.inject_fault("mag")
    health = core.health(0.0)
    assert not health.mag_ok and health.gyro_ok and not health.armable
    assert core.arm(0.0).result is CommandResult.DENIED
    core.inject_fault("mag", faulty=False)
    assert core.arm(0.0).accepted
    with pytest.raises(ValueError):
        core.inject_fault("lidar")


def test_required_vision_feeds_local_position_health_and_arming() -> None:
    core = AutopilotCore(StaticVehicle(landed()), AutopilotConfig(vision_timeout_s=0.5))
    assert not core.health(0.0).local_position_ok
    assert core.arm(0.0).result is CommandResult.DENIED
    core.vision_estimate(1.0)
    assert core.health(1.2).local_position_ok and core.stats.vision_estimates == 1
    assert not core.health(1.6).local_position_ok  # stale after vision_timeout_s
    core.vision_estimate(2.0)
    assert core.arm(2.1).accepted
    # without the requirement the simulator's state is the estimate
    assert AutopilotCore(StaticVehicle(landed())).health(0.0).local_position_ok


def test_disarm_in_air_needs_force() -> None:
    vehicle = StaticVehicle(landed())
    core = AutopilotCore(vehicle)
    core.arm(0.0)
    vehicle.current = landed(on_ground=False, position_m=np.array([0.0, 0.0, 2.0]))
    assert core.disarm(1.0).result is CommandResult.DENIED
    assert core.armed
    assert core.disarm(1.0, force=True).accepted
    assert not core.armed and not vehicle.armed


def test_armed_without_takeoff_disarms_after_preflight_timeout() -> None:
    sim = Sim(AutopilotConfig(preflight_disarm_s=1.0))
    sim.core.arm(0.0)
    sim.run(0.9)
    assert sim.core.armed
    sim.run(0.2)
    assert not sim.core.armed


# --- takeoff, hold, land ---------------------------------------------------------------


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds() -> None:
    sim = Sim()
    assert sim.core.takeoff(0.0).result is CommandResult.DENIED  # disarmed
    sim.core.arm(0.0)
    assert sim.core.takeoff(0.0).accepted
    assert sim.core.mode is FlightMode.TAKEOFF
    assert sim.core.landed_state() is LandedState.TAKEOFF
    sim.run_until(lambda: sim.core.mode is FlightMode.HOLD, 6.0)
    sim.run(2.0)
    assert sim.vehicle.p[2] == pytest.approx(2.5, abs=0.02)
    assert sim.core.landed_state() is LandedState.IN_AIR
    assert sim.core.armed


def test_takeoff_to_explicit_altitude() -> None:
    sim = Sim()
    sim.core.arm(0.0)
    sim.core.takeoff(0.0, altitude_m=1.0)
    sim.run_until(lambda: sim.core.mode is FlightMode.HOLD, 4.0)
    sim.run(1.5)
    assert sim.vehicle.p[2] == pytest.approx(1.0, abs=0.02)


def _flying_offboard(sim: Sim, velocity: list[float]) -> OffboardCommand:
    """Arm, take OFFBOARD and fly ``velocity`` for 1.5 s (climbing off the ground)."""
    sim.core.arm(0.0)
    cmd = OffboardCommand(Setpoint(velocity_mps=np.array(velocity), yaw_rad=0.0))
    sim.core.offboard_setpoint(0.0, cmd)
    assert sim.core.set_mode(0.0, FlightMode.OFFBOARD).accepted
    sim.run(1.5, setpoint_hz=20, command=cmd)
    return cmd


def test_hold_brakes_to_px4s_stop_point_instead_of_stepping_back() -> None:
    sim = Sim()
    _flying_offboard(sim, [1.2, 0.0, 0.5])
    p0, v0 = sim.vehicle.p.copy(), sim.vehicle.v.copy()
    assert v0[0] == pytest.approx(1.2, abs=0.05)
    assert sim.core.hold(sim.t).accepted
    xs = []
    for _ in range(200):
        sim.run(0.02)
        xs.append(sim.vehicle.p[0])
    # along its velocity only: never back towards where HOLD began
    assert min(xs) >= p0[0] - 1e-3
    assert np.all(np.diff(xs) >= -1e-3)
    stop_x = p0[0] + v0[0] ** 2 / (2.0 * sim.core.config.brake_mps2)  # MPC_ACC_HOR: 0.24 m
    assert sim.vehicle.p[0] == pytest.approx(stop_x, abs=0.01)
    assert sim.vehicle.p[2] == pytest.approx(p0[2], abs=0.01)  # the height HOLD began at
    assert np.linalg.norm(sim.vehicle.v) < 0.01


def test_hold_at_rest_holds_where_it_is() -> None:
    sim = Sim()
    cmd = _flying_offboard(sim, [0.0, 0.0, 0.5])
    sim.core.offboard_setpoint(sim.t, replace(cmd, setpoint=Setpoint(velocity_mps=np.zeros(3))))
    sim.run(1.0)
    here = sim.vehicle.p.copy()
    sim.core.hold(sim.t)
    sim.run(2.0)
    assert np.linalg.norm(sim.vehicle.p - here) < 0.01


def test_land_brakes_then_descends_over_the_stop_point() -> None:
    sim = Sim()
    _flying_offboard(sim, [1.2, 0.0, 0.5])
    p0, v0 = sim.vehicle.p.copy(), sim.vehicle.v.copy()
    assert sim.core.land(sim.t).accepted
    sim.run_until(lambda: sim.vehicle.on_ground, 5.0)
    stop_x = p0[0] + v0[0] ** 2 / (2.0 * sim.core.config.brake_mps2)
    assert sim.vehicle.p[0] == pytest.approx(stop_x, abs=0.01)
    sim.run_until(lambda: not sim.core.armed, 3.0)
    # re-armed on the ground, it stays where it stands, not at the old stop point
    here = sim.vehicle.p.copy()
    assert sim.core.arm(sim.t).accepted
    sim.run(1.0)
    assert np.linalg.norm(sim.vehicle.p[:2] - here[:2]) < 1e-3


def test_land_descends_and_disarms_two_seconds_after_touchdown() -> None:
    sim = Sim()
    sim.core.arm(0.0)
    sim.core.takeoff(0.0, altitude_m=1.0)
    sim.run_until(lambda: sim.core.mode is FlightMode.HOLD, 4.0)
    assert sim.core.land(sim.t).accepted
    assert sim.core.landed_state() is LandedState.LANDING
    sim.run(0.8)
    assert sim.vehicle.v[2] == pytest.approx(-0.7, abs=0.05)  # MPC_LAND_SPEED
    sim.run_until(lambda: sim.vehicle.on_ground, 3.0)
    on_ground_for = sim.run_until(lambda: not sim.core.armed, 3.0)
    assert on_ground_for == pytest.approx(2.0, abs=0.01)
    assert sim.core.mode is FlightMode.HOLD
    assert sim.core.landed_state() is LandedState.ON_GROUND


def test_land_is_denied_when_disarmed() -> None:
    core = AutopilotCore(StaticVehicle(landed()))
    assert core.land(0.0).result is CommandResult.DENIED
    assert core.set_mode(0.0, FlightMode.LAND).result is CommandResult.DENIED


# --- offboard ----------------------------------------------------------------------------


def test_offboard_needs_a_setpoint_stream_faster_than_2_hz() -> None:
    sim = Sim()
    assert not sim.core.offboard_available(0.0)
    assert sim.core.set_mode(0.0, FlightMode.OFFBOARD).result is CommandResult.DENIED
    cmd = hover_command()
    # 1 Hz stream: too slow, even right after a setpoint
    sim.run(2.01, setpoint_hz=1.0, command=cmd)  # setpoints at t = 0, 1, 2
    assert sim.core.set_mode(sim.t, FlightMode.OFFBOARD).result is CommandResult.DENIED
    # 4 Hz stream: accepted
    sim.run(1.0, setpoint_hz=4.0, command=cmd)
    assert sim.core.set_mode(sim.t, FlightMode.OFFBOARD).accepted
    assert sim.core.mode is FlightMode.OFFBOARD


def test_first_setpoint_of_a_stream_allows_offboard() -> None:
    sim = Sim()
    sim.core.offboard_setpoint(0.0, hover_command())  # MAVSDK: set_*() then start()
    assert sim.core.set_mode(0.01, FlightMode.OFFBOARD).accepted
    sim.core.hold(0.02)
    assert not sim.core.offboard_available(0.7)  # stale


def test_offboard_tracks_setpoints_only_when_armed_and_in_offboard() -> None:
    sim = Sim()
    sim.core.arm(0.0)
    before = sim.vehicle.setpoints_received
    sim.core.offboard_setpoint(0.0, hover_command(1.0))
    assert sim.vehicle.setpoints_received == before  # HOLD: stored, not applied
    sim.core.set_mode(0.0, FlightMode.OFFBOARD)
    assert sim.vehicle.setpoint.position_m is not None
    assert np.allclose(sim.vehicle.setpoint.position_m, [0.0, 0.0, 1.0])
    sim.run(4.0, setpoint_hz=20.0, command=hover_command(1.0))
    assert sim.vehicle.p == pytest.approx([0.0, 0.0, 1.0], abs=0.01)


@pytest.mark.parametrize("action, expected", [("hold", FlightMode.HOLD), ("land", FlightMode.LAND)])
@pytest.mark.parametrize("timeout_s", [0.3, 1.0])
def test_offboard_loss_failsafe(action: str, expected: FlightMode, timeout_s: float) -> None:
    cfg = AutopilotConfig(offboard_loss_timeout_s=timeout_s, offboard_loss_action=action)  # type: ignore[arg-type]
    sim = Sim(cfg)
    sim.core.arm(0.0)
    cmd = hover_command(1.0)
    sim.core.offboard_setpoint(0.0, cmd)
    sim.core.set_mode(0.0, FlightMode.OFFBOARD)
    sim.run(3.0, setpoint_hz=20.0, command=cmd)
    last = sim.core.last_setpoint_s
    assert last is not None
    sim.run_until(lambda: sim.core.mode is not FlightMode.OFFBOARD, timeout_s + 0.1)
    assert sim.t - last == pytest.approx(timeout_s, abs=2 * DT)
    assert sim.core.mode is expected
    assert sim.core.stats.failsafes == 1
    assert any("Failsafe" in s.text for s in sim.core.drain_status_texts())
    # new setpoints do not take the vehicle out of the failsafe by themselves
    sim.run(0.5, setpoint_hz=20.0, command=cmd)
    assert sim.core.mode is expected
    if action == "land":
        sim.run_until(lambda: not sim.core.armed, 5.0)
    else:
        assert sim.core.set_mode(sim.t, FlightMode.OFFBOARD).accepted


def test_the_pilots_sticks_take_offboard_over_and_setpoints_never_take_it_back() -> None:
    sim = Sim()
    assert not sim.core.rc_override(0.0).accepted  # disarmed: nothing to take over
    sim.core.arm(0.0)
    cmd = hover_command(1.0)
    sim.core.offboard_setpoint(0.0, cmd)
    sim.core.set_mode(0.0, FlightMode.OFFBOARD)
    sim.run(3.0, setpoint_hz=20.0, command=cmd)
    sim.core.drain_status_texts()
    # PX4's default COM_RC_OVERRIDE (1) lets the sticks override the auto modes only
    assert not sim.core.rc_override(sim.t).accepted
    assert sim.core.mode is FlightMode.OFFBOARD
    sim.core.reconfigure(rc_override_mask=3)  # the indoor set-up (docs/px4-setup.md)
    assert sim.core.rc_override(sim.t).accepted
    assert sim.core.mode is FlightMode.POSCTL
    assert [s.text for s in sim.core.drain_status_texts()] == ["Pilot took over using sticks"]
    here = sim.vehicle.p.copy()
    sim.run(2.0, setpoint_hz=20.0, command=hover_command(2.0))  # the service streams on
    assert sim.core.mode is FlightMode.POSCTL  # ... in vain
    assert np.linalg.norm(sim.vehicle.p - here) < 0.05  # sticks centred: it holds
    assert sim.core.stats.failsafes == 0


def test_position_mode_brakes_at_mpc_acc_hor_and_holds_where_it_stopped() -> None:
    sim = Sim(AutopilotConfig(rc_override_mask=3))
    sim.vehicle.p[2] = 1.0  # in the air
    sim.core.arm(0.0, force=True)
    cmd = OffboardCommand(Setpoint(velocity_mps=np.array([1.5, 0.0, 0.0]), yaw_rad=0.0))
    sim.core.offboard_setpoint(0.0, cmd)
    sim.core.set_mode(0.0, FlightMode.OFFBOARD)
    sim.run(3.0, setpoint_hz=20.0, command=cmd)
    v0 = sim.vehicle.v.copy()
    assert v0[0] == pytest.approx(1.5, abs=0.05)
    p0 = sim.vehicle.p.copy()
    sim.core.rc_override(sim.t)
    stop = v0[0] ** 2 / (2.0 * sim.core.config.brake_mps2)  # 0.375 m
    sim.run(0.25)
    assert 0.0 < sim.vehicle.v[0] < 1.5  # braking, not stopped dead
    sim.run(3.0)
    assert sim.vehicle.p[0] - p0[0] == pytest.approx(stop, abs=0.1)
    assert np.linalg.norm(sim.vehicle.v) < 0.02
    assert sim.core.stats.failsafes == 0
    assert sim.core.set_mode(sim.t, FlightMode.LAND).accepted  # a mode command leaves it


def test_a_second_client_may_select_position_mode() -> None:
    sim = Sim()
    sim.core.arm(0.0)
    assert sim.core.set_mode(0.0, FlightMode.POSCTL).accepted
    assert sim.core.mode is FlightMode.POSCTL
    assert sim.core.landed_state() is LandedState.ON_GROUND


def test_arming_in_offboard_needs_the_stream() -> None:
    vehicle = StaticVehicle(landed())
    core = AutopilotCore(vehicle)
    core.offboard_setpoint(0.0, hover_command())
    assert core.set_mode(0.0, FlightMode.OFFBOARD).accepted
    core.tick(0.2)
    assert core.arm(0.2).accepted
    assert vehicle.setpoints[-1].position_m is not None
    assert np.allclose(vehicle.setpoints[-1].position_m, [0.0, 0.0, 1.0])


def test_disarmed_offboard_without_stream_falls_back_to_hold() -> None:
    core = AutopilotCore(StaticVehicle(landed()))
    core.offboard_setpoint(0.0, hover_command())
    core.set_mode(0.0, FlightMode.OFFBOARD)
    core.tick(1.5)
    assert core.mode is FlightMode.HOLD
    assert core.stats.failsafes == 0


def test_yaw_rate_is_integrated_and_missing_yaw_is_held() -> None:
    sim = Sim()
    sim.core.arm(0.0)
    cmd = OffboardCommand(Setpoint(velocity_mps=np.zeros(3)), yaw_rate_radps=0.5)
    sim.core.offboard_setpoint(0.0, cmd)
    sim.core.set_mode(0.0, FlightMode.OFFBOARD)
    sim.run(1.0, setpoint_hz=20.0, command=cmd)
    assert sim.vehicle.setpoint.yaw_rad == pytest.approx(0.5, abs=0.01)
    no_yaw = OffboardCommand(Setpoint(velocity_mps=np.zeros(3)))
    sim.run(0.5, setpoint_hz=20.0, command=no_yaw)
    assert sim.vehicle.setpoint.yaw_rad == pytest.approx(0.5, abs=0.01)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="offboard_loss_timeout_s"):
        AutopilotConfig(offboard_loss_timeout_s=0.0)
    with pytest.raises(ValueError, match="offboard_loss_action"):
        AutopilotConfig(offboard_loss_action="rtl")  # type: ignore[arg-type]


# --- battery -----------------------------------------------------------------------------

#: PX4's failsafe notices (commander/failsafe/framework.cpp).
LOW_TEXT = "Low battery level, return advised"
CRITICAL_TEXT = "Critical battery level, land now"
EMERGENCY_TEXT = "Emergency battery level, land immediately"


def battery_texts(core: AutopilotCore) -> list[StatusText]:
    return [s for s in core.drain_status_texts() if "battery" in s.text]


def ground_core(**config: object) -> AutopilotCore:
    """A landed vehicle that stays armed on the ground (no pre-flight auto-disarm)."""
    cfg = AutopilotConfig(preflight_disarm_s=0.0, **config)  # type: ignore[arg-type]
    return AutopilotCore(StaticVehicle(landed()), cfg)


def tick_until(core: AutopilotCore, t0: float, t1: float, dt: float = 0.5) -> float:
    t = t0
    while t < t1 - 1e-9:
        t = min(t1, t + dt)
        core.tick(t)
    return t


def test_battery_drains_at_the_set_rate_while_armed_only() -> None:
    core = ground_core()  # default 8 %/min, from 100 %
    assert core.battery_remaining_pct == 100.0
    assert core.battery_voltage_v == pytest.approx(4 * 4.2)
    tick_until(core, 0.0, 30.0)  # disarmed: kept
    assert core.battery_remaining_pct == 100.0
    assert core.arm(30.0).accepted
    tick_until(core, 30.0, 90.0)  # one armed minute
    assert core.battery_remaining_pct == pytest.approx(92.0)
    assert core.battery_voltage_v == pytest.approx(4 * (3.5 + 0.7 * 0.92))
    assert core.disarm(90.0).accepted
    tick_until(core, 90.0, 300.0)  # disarmed again: kept, no recharge
    assert core.battery_remaining_pct == pytest.approx(92.0)
    assert core.battery_warning is BatteryWarning.NONE
    assert battery_texts(core) == []


def test_a_three_minute_flight_on_the_defaults_stays_above_every_threshold() -> None:
    core = ground_core()
    assert core.arm(0.0).accepted
    tick_until(core, 0.0, 180.0)
    assert core.battery_remaining_pct == pytest.approx(76.0)
    assert core.battery_warning is BatteryWarning.NONE and battery_texts(core) == []


def test_each_threshold_sends_px4s_notice_once_and_changes_no_mode() -> None:
    core = ground_core(battery_drain_pct_per_min=60.0)  # 1 %/s
    core.set_battery(0.0, remaining_pct=20.0)
    assert core.arm(0.0).accepted
    mode = core.mode
    tick_until(core, 0.0, 30.0, dt=0.1)  # 20 % → 0 %
    assert core.battery_remaining_pct == 0.0
    texts = battery_texts(core)
    assert [(s.severity, s.text) for s in texts] == [
        (Severity.WARNING, LOW_TEXT),
        (Severity.CRITICAL, CRITICAL_TEXT),
        (Severity.EMERGENCY, EMERGENCY_TEXT),
    ]
    # strictly below BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07, BAT_EMERGEN_THR 0.05, at 1 %/s
    assert [s.t_s for s in texts] == pytest.approx([5.1, 13.1, 15.1], abs=0.11)
    assert core.battery_warning is BatteryWarning.EMERGENCY
    assert core.armed and core.mode is mode  # COM_LOW_BAT_ACT 0: warn only
    # armed, the warning only rises: more charge neither clears nor repeats it
    core.set_battery(31.0, remaining_pct=50.0)
    tick_until(core, 31.0, 32.0)
    assert core.battery_warning is BatteryWarning.EMERGENCY and battery_texts(core) == []


def test_a_jump_sends_only_the_worst_notice_and_disarmed_the_warning_follows() -> None:
    core = ground_core()
    core.set_battery(0.0, remaining_pct=6.0)  # straight to CRITICAL
    assert [s.text for s in battery_texts(core)] == [CRITICAL_TEXT]
    core.set_battery(1.0, remaining_pct=40.0)  # disarmed: follows the charge
    assert core.battery_warning is BatteryWarning.NONE
    core.set_battery(2.0, remaining_pct=10.0)
    assert [s.text for s in battery_texts(core)] == [LOW_TEXT]


def test_a_pack_that_boots_low_is_announced_on_the_first_tick() -> None:
    core = ground_core(battery_start_pct=4.0)
    assert core.battery_remaining_pct == 4.0
    core.tick(0.02)
    assert [s.text for s in battery_texts(core)] == [EMERGENCY_TEXT]


def test_arming_is_refused_at_critical_battery_and_allowed_at_low() -> None:
    core = ground_core()
    core.set_battery(0.0, remaining_pct=6.5)
    decision = core.arm(0.0)
    assert decision.result is CommandResult.DENIED and decision.reason == (
        "Arming denied: Low battery"
    )
    assert not core.health(0.0).armable
    core.set_battery(0.0, remaining_pct=10.0)  # LOW only warns
    assert core.health(0.0).armable and core.arm(0.0).accepted


def test_set_battery_changes_the_rate_from_now_and_checks_its_values() -> None:
    core = ground_core()
    assert core.arm(0.0).accepted
    tick_until(core, 0.0, 30.0)
    core.set_battery(30.0, drain_pct_per_min=0.0)  # 4 % drained at 8 %/min so far
    tick_until(core, 30.0, 90.0)
    assert core.battery_remaining_pct == pytest.approx(96.0)
    assert core.config.battery_drain_pct_per_min == 0.0
    with pytest.raises(ValueError, match="remaining_pct"):
        core.set_battery(90.0, remaining_pct=101.0)
    with pytest.raises(ValueError, match="battery_drain_pct_per_min"):
        core.set_battery(90.0, drain_pct_per_min=-1.0)
    assert core.battery_remaining_pct == pytest.approx(96.0)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"battery_start_pct": 120.0}, "battery_start_pct"),
        ({"battery_drain_pct_per_min": math.nan}, "battery_drain_pct_per_min"),
        ({"battery_critical_frac": 0.2}, "battery_low_frac"),  # low must stay above critical
        ({"battery_emergency_frac": 0.07}, "battery_critical_frac"),
        ({"battery_emergency_frac": 0.0}, "battery_emergency_frac"),
    ],
)
def test_battery_config_validation(changes: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AutopilotConfig(**changes)  # type: ignore[arg-type]


def test_battery_params_are_px4s() -> None:
    core = AutopilotCore(StaticVehicle(landed()))
    table = ParamTable(core, system_id=1)

    def index(name: str) -> int:
        i = table.index_of(name)
        assert i is not None, name
        return i

    defaults = {"BAT_LOW_THR": 0.15, "BAT_CRIT_THR": 0.07, "BAT_EMERGEN_THR": 0.05}
    for name, value in defaults.items():
        assert table.value(index(name)) == pytest.approx(value)
    assert table.set(index("BAT_LOW_THR"), 0.3) and core.config.battery_low_frac == 0.3
    assert not table.set(index("BAT_CRIT_THR"), 0.04)  # below PX4's range
    assert table.set(index("BAT_CRIT_THR"), 0.2)
    assert not table.set(index("BAT_EMERGEN_THR"), 0.11)  # above PX4's range
    assert table.set(index("BAT_EMERGEN_THR"), 0.1) and core.config.battery_emergency_frac == 0.1
    assert not table.set(index("BAT_LOW_THR"), 0.15)  # would fall below critical (0.2)
    assert core.config.battery_low_frac == 0.3
    drain = index("SIM_BAT_DRAIN")
    assert table.value(drain) == pytest.approx(750.0)  # 8 %/min: 100 % in 750 s
    assert table.set(drain, 60.0) and core.config.battery_drain_pct_per_min == pytest.approx(100)
    assert table.set(drain, 0.0) and core.config.battery_drain_pct_per_min == 0.0
    assert table.value(drain) == 0.0
    act = index("COM_LOW_BAT_ACT")
    assert table.spec(act).type is ParamType.INT32 and table.value(act) == 0
    assert not table.set(act, 2)  # only PX4's default (warning) is implemented


# --- parameters --------------------------------------------------------------------------


def test_param_table_reads_and_writes_the_config() -> None:
    core = AutopilotCore(StaticVehicle(landed()))
    table = ParamTable(core, system_id=3)
    i = table.index_of("MIS_TAKEOFF_ALT")
    assert i is not None and table.value(i) == pytest.approx(2.5)
    assert table.set(i, 4.0) and core.config.takeoff_altitude_m == 4.0
    assert not table.set(i, -1.0) and core.config.takeoff_altitude_m == 4.0
    j = table.index_of("COM_OBL_RC_ACT")
    assert j is not None and table.spec(j).type is ParamType.INT32
    assert table.set(j, 4) and core.config.offboard_loss_action == "land"
    assert not table.set(j, 3)  # RTL is not implemented
    k = table.index_of("MAV_SYS_ID")
    assert k is not None and table.value(k) == 3 and not table.set(k, 7)


@pytest.mark.parametrize("value", [0, 1, 4, 5, 255, -1, 2**31 - 1])
def test_int32_params_use_bytewise_encoding(value: int) -> None:
    raw = encode_param_value(ParamType.INT32, value)
    assert decode_param_value(ParamType.INT32, raw) == value
    assert encode_param_value(ParamType.REAL32, 1.5) == 1.5
