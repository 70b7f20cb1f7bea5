"""The real MAVSDK client (native ``mavsdk`` ≥ 4, asyncio API) against the fake PX4.

The fake autopilot runs in-process (background loop, see ``conftest.start_sitl``)
on a point-mass stand-in vehicle, on a free UDP port. MAVSDK listens with
``udpin://127.0.0.1:<port>`` exactly like the onboard service does.
"""

from __future__ import annotations

import asyncio
import math
import os
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    OffboardAsync,
    OffboardError,
    PositionNedYaw,
    VelocityBodyYawspeed,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from onboard.core import frames
from sitl.px4 import frames as sim_frames
from sitl.px4.autopilot import AutopilotConfig, OffboardLossAction
from sitl.px4.autopilot import FlightMode as CoreMode

pytestmark = pytest.mark.timeout(60)


@asynccontextmanager
async def connected(port: int) -> AsyncIterator[tuple[Mavsdk, Any, int]]:
    """A MAVSDK instance connected to the vehicle on ``port`` (destroyed on exit)."""
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    mavsdk = Mavsdk(config)
    try:
        handle = await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "no autopilot discovered"
        yield mavsdk, system, handle
    finally:
        mavsdk.destroy()


async def wait_for(gen: AsyncIterator[Any], pred: Callable[[Any], bool], timeout_s: float) -> Any:
    """First item of an async generator that satisfies ``pred``."""

    async def scan() -> Any:
        async for item in gen:
            if pred(item):
                return item
        raise AssertionError("stream ended")

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    finally:
        await gen.aclose()  # type: ignore[attr-defined]


async def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


def _ned(pv: Any) -> np.ndarray:
    return np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])


async def _arm_and_start_offboard(system: Any, target_ned: np.ndarray) -> Any:
    """Health → arm → stream a position setpoint → offboard → reach it; returns telemetry."""
    telemetry = TelemetryAsync(system)
    action = ActionAsync(system)
    offboard = OffboardAsync(system)
    await wait_for(telemetry.subscribe_health_all_ok(), bool, 10.0)
    await wait_for(telemetry.subscribe_health(), lambda h: h.is_armable, 5.0)
    await action.arm()
    await wait_for(telemetry.subscribe_armed(), bool, 5.0)
    with pytest.raises(OffboardError):  # no setpoint yet: MAVSDK refuses locally
        await offboard.start()
    await offboard.set_position_ned(PositionNedYaw(*target_ned.tolist(), 90.0))
    await offboard.start()
    await wait_for(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5.0)
    await wait_for(
        telemetry.subscribe_position_velocity_ned(),
        lambda pv: bool(np.linalg.norm(_ned(pv) - target_ned) < 0.03),
        15.0,
    )
    return telemetry


def test_mavsdk_flies_offboard_and_telemetry_matches_truth(start_sitl: Any) -> None:
    sitl = start_sitl()
    vehicle = sitl.world.vehicles[0]
    target_ned = np.array([1.0, 2.0, -1.5])

    async def main() -> None:
        async with connected(sitl.base_port) as (_mavsdk, system, _handle):
            telemetry = await _arm_and_start_offboard(system, target_ned)
            await asyncio.sleep(1.0)  # settle
            pv = await wait_for(telemetry.subscribe_position_velocity_ned(), bool, 2.0)
            q = await wait_for(telemetry.subscribe_attitude_quaternion(), bool, 2.0)
            euler = await wait_for(telemetry.subscribe_attitude_euler(), bool, 2.0)
            home = await wait_for(telemetry.subscribe_home(), bool, 5.0)
            truth = sitl.call(vehicle.state)
            # NED telemetry, converted back at the boundary, equals the ENU truth
            # within MoCap noise (0.5 mm), plus float32 rounding.
            noise = 3 * 0.0005 + 1e-5
            assert np.allclose(frames.ned_to_enu(_ned(pv)), truth.position_m, atol=noise)
            v_ned = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
            assert np.allclose(frames.ned_to_enu(v_ned), truth.velocity_mps, atol=0.01)
            q_enu = frames.quat_ned_frd_to_enu_flu([q.w, q.x, q.y, q.z])
            assert abs(abs(float(np.dot(q_enu, truth.attitude))) - 1.0) < 1e-5
            # commanded heading 90 deg (east) in NED is 0 rad in ENU
            assert abs(frames.yaw_from_quat_enu(truth.attitude)) < 0.02
            assert abs(euler.yaw_deg - 90.0) < 1.5
            assert np.linalg.norm(truth.position_m - frames.ned_to_enu(target_ned)) < 0.03
            # home is where the vehicle armed (the origin), at the SITL origin lat/lon
            origin = sim_frames.GeodeticOrigin()
            assert home.latitude_deg == pytest.approx(origin.latitude_deg, abs=1e-6)
            assert home.relative_altitude_m == pytest.approx(0.0, abs=0.01)

    asyncio.run(main())
    kinds = sitl.call(lambda: set(sitl.service.endpoints[0].stats.setpoint_kinds))
    assert (1, 2552) in kinds  # position + yaw, LOCAL_NED


@pytest.mark.parametrize("action", ["hold", "land"])
def test_stopping_setpoints_triggers_the_failsafe(
    start_sitl: Any, action: OffboardLossAction
) -> None:
    sitl = start_sitl(config=AutopilotConfig(offboard_loss_action=action))
    core = sitl.service.cores[0]
    vehicle = sitl.world.vehicles[0]
    target_ned = np.array([0.5, 0.0, -1.2])

    async def main() -> float:
        async with connected(sitl.base_port) as (mavsdk, system, handle):
            await _arm_and_start_offboard(system, target_ned)
            await mavsdk.remove_connection(handle)  # the onboard side goes silent
            return time.monotonic()

    silent_since = asyncio.run(main())
    expected = CoreMode.HOLD if action == "hold" else CoreMode.LAND
    deadline = silent_since + 10.0  # a bound on the wait; the timing is checked below
    while sitl.call(lambda: core.mode) is CoreMode.OFFBOARD:
        assert time.monotonic() < deadline, "no failsafe"
        time.sleep(0.02)
    assert sitl.call(lambda: core.mode) is expected
    stats = sitl.call(lambda: core.stats)
    last_setpoint_s = sitl.call(lambda: core.last_setpoint_s)
    assert stats.failsafes == 1 and stats.last_failsafe_s is not None
    assert last_setpoint_s is not None
    # COM_OF_LOSS_T = 1.0 s after the last setpoint, to within one autopilot tick
    assert stats.last_failsafe_s - last_setpoint_s == pytest.approx(1.0, abs=0.01)
    if action == "hold":
        for _ in range(15):
            p = sitl.call(vehicle.state).position_m
            assert np.linalg.norm(p - frames.ned_to_enu(target_ned)) < 0.05
            time.sleep(0.1)
        assert sitl.call(lambda: core.armed)
    else:
        deadline = time.monotonic() + 8.0
        while sitl.call(lambda: core.armed):  # 1.2 m at 0.7 m/s, then 2 s on the ground
            assert time.monotonic() < deadline, "did not land and disarm"
            time.sleep(0.05)
        assert sitl.call(vehicle.state).on_ground


def test_mavsdk_takeoff_hold_land_and_params(start_sitl: Any) -> None:
    sitl = start_sitl()
    core = sitl.service.cores[0]

    async def main() -> None:
        async with connected(sitl.base_port) as (_mavsdk, system, _handle):
            telemetry = TelemetryAsync(system)
            action = ActionAsync(system)
            await wait_for(telemetry.subscribe_health_all_ok(), bool, 10.0)
            await action.set_takeoff_altitude(1.0)  # PARAM_SET MIS_TAKEOFF_ALT
            assert await action.get_takeoff_altitude() == pytest.approx(1.0)
            assert sitl.call(lambda: core.config.takeoff_altitude_m) == pytest.approx(1.0)
            await action.arm()
            await action.takeoff()
            await wait_for(telemetry.subscribe_in_air(), bool, 5.0)
            await wait_for(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 8.0)
            pv = await wait_for(telemetry.subscribe_position_velocity_ned(), bool, 2.0)
            assert pv.position.down_m == pytest.approx(-1.0, abs=0.15)
            await action.land()
            await wait_for(telemetry.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 3.0)
            await wait_for(telemetry.subscribe_armed(), lambda a: not a, 10.0)
            await wait_for(telemetry.subscribe_in_air(), lambda a: not a, 3.0)

    asyncio.run(main())


def test_mavsdk_reads_and_sets_px4s_parameters(start_sitl: Any) -> None:
    """MAVSDK's Param plugin on the fake PX4: the whole list with PX4's names and types,
    a set that changes the behaviour (COM_RC_OVERRIDE, COM_OF_LOSS_T), a stored one
    (EKF2_HGT_REF), refusals of a value out of PX4's range and of a read-only one."""
    from sitl.px4 import params as px4_params

    sitl = start_sitl()
    core = sitl.service.cores[0]

    async def main() -> None:
        async with connected(sitl.base_port) as (_mavsdk, system, _handle):
            param = ParamAsync(system)
            every = await param.get_all_params()
            ints = {p.name: p.value for p in every.int_params}
            floats = {p.name: p.value for p in every.float_params}
            assert set(ints) | set(floats) == set(px4_params.BY_NAME)
            assert ints["EKF2_HGT_REF"] == 1 and ints["COM_RC_OVERRIDE"] == 1
            assert floats["COM_OF_LOSS_T"] == pytest.approx(1.0)
            await param.set_param_int("COM_RC_OVERRIDE", 3)
            assert sitl.call(lambda: core.config.rc_override_mask) == 3
            await param.set_param_float("COM_OF_LOSS_T", 0.5)
            assert sitl.call(lambda: core.config.offboard_loss_timeout_s) == pytest.approx(0.5)
            await param.set_param_int("EKF2_HGT_REF", 3)
            assert await param.get_param_int("EKF2_HGT_REF") == 3
            for name, value in (("EKF2_HGT_REF", 9), ("MAV_SYS_ID", 5)):
                with pytest.raises(ParamError):
                    await param.set_param_int(name, value)
            assert await param.get_param_int("EKF2_HGT_REF") == 3
            assert await param.get_param_int("MAV_SYS_ID") == 1

    asyncio.run(main())


def test_every_mavsdk_setpoint_kind_is_converted_to_enu(start_sitl: Any) -> None:
    sitl = start_sitl()
    vehicle = sitl.world.vehicles[0]
    target_ned = np.array([0.0, 0.0, -1.0])

    def setpoint() -> Any:
        return sitl.call(lambda: vehicle.setpoint)

    async def until(pred: Callable[[Any], bool]) -> Any:
        deadline = time.monotonic() + 3.0
        while True:
            sp = setpoint()
            if pred(sp):
                return sp
            assert time.monotonic() < deadline, f"setpoint never matched: {sp}"
            await asyncio.sleep(0.02)

    def close(a: Any, b: list[float]) -> bool:
        return a is not None and bool(np.allclose(a, b, atol=1e-6))

    async def main() -> None:
        async with connected(sitl.base_port) as (_mavsdk, system, _handle):
            await _arm_and_start_offboard(system, target_ned)
            offboard = OffboardAsync(system)
            await offboard.set_velocity_ned(VelocityNedYaw(0.5, -0.2, 0.1, 45.0))
            sp = await until(lambda s: close(s.velocity_mps, [-0.2, 0.5, -0.1]))
            assert sp.position_m is None and sp.acceleration_mps2 is None
            assert sp.yaw_rad == pytest.approx(math.pi / 4, abs=1e-6)

            pos, vel = PositionNedYaw(1.0, 2.0, -1.5, 0.0), VelocityNedYaw(0.1, 0.2, -0.3, 0.0)
            await offboard.set_position_velocity_ned(pos, vel)
            sp = await until(lambda s: close(s.position_m, [2.0, 1.0, 1.5]))
            assert close(sp.velocity_mps, [0.2, 0.1, 0.3]) and sp.acceleration_mps2 is None
            assert sp.yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)

            acc = AccelerationNed(0.3, -0.1, 0.2)
            await offboard.set_position_velocity_acceleration_ned(pos, vel, acc)
            sp = await until(lambda s: close(s.acceleration_mps2, [-0.1, 0.3, -0.2]))
            assert close(sp.position_m, [2.0, 1.0, 1.5]) and close(sp.velocity_mps, [0.2, 0.1, 0.3])

            await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.0, 0.0))
            await until(lambda s: s.velocity_mps is None and close(s.position_m, [0.0, 0.0, 1.0]))
            await asyncio.sleep(1.5)  # let the heading settle at north (pi/2 ENU)
            await offboard.set_acceleration_ned(AccelerationNed(0.1, 0.2, -0.3))
            sp = await until(lambda s: s.position_m is None and s.velocity_mps is None)
            assert close(sp.acceleration_mps2, [0.2, 0.1, 0.3])
            assert sp.yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)  # heading kept

            # body frame (MAV_FRAME_BODY_NED): forward at heading north = +y ENU;
            # a positive NED yaw rate turns clockwise, i.e. the ENU yaw decreases.
            await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.0, 0.0))
            await asyncio.sleep(1.0)
            await offboard.set_velocity_body(VelocityBodyYawspeed(0.4, 0.0, 0.0, 20.0))
            sp = await until(lambda s: s.position_m is None and s.velocity_mps is not None)
            assert np.allclose(sp.velocity_mps, [0.0, 0.4, 0.0], atol=0.03)
            yaw0 = sp.yaw_rad
            await asyncio.sleep(0.5)
            sp = setpoint()
            turned = math.remainder(sp.yaw_rad - yaw0, 2 * math.pi)
            assert -math.radians(14.0) < turned < -math.radians(6.0)
            await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.0, 0.0))

    asyncio.run(main())
    kinds = sitl.call(lambda: set(sitl.service.endpoints[0].stats.setpoint_kinds))
    # position, velocity, pos+vel, pos+vel+acc, acceleration (LOCAL_NED), body velocity
    assert {(1, 2552), (1, 2503), (1, 2496), (1, 2048), (1, 3135)} <= kinds
    assert any(frame == 8 for frame, _ in kinds)
