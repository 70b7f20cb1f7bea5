"""The MAVSDK autopilot adapter (real ``mavsdk`` ≥ 4) against the fake PX4.

The fake autopilot runs in-process on point-mass stand-in vehicles
(``conftest.start_sitl``: background loop, free UDP ports, loopback). The
adapter listens with ``udpin://127.0.0.1:<port>`` like the service does, and
everything it reports or sends is checked in ENU against the stand-in's ground
truth and the setpoint the fake actually applied.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager, suppress
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from onboard.core import frames
from onboard.core import quaternion as quat
from onboard.io.mavsdk_autopilot import MavsdkAutopilot, StreamStats, supervise_stream
from onboard.io.ports import AutopilotError, AutopilotIdentity, VehicleTelemetry
from tests.conftest import SitlHandle, free_udp_port

pytestmark = pytest.mark.timeout(30)

#: float32 on the wire, plus the conversion.
WIRE_ATOL = 1e-4


@asynccontextmanager
async def connected_adapter(
    port: int,
    clock: Callable[[], float] = time.time,
    vision_std: tuple[float, float] | None = None,
    system_id: int = 1,
) -> AsyncIterator[MavsdkAutopilot]:
    """A connected adapter on ``port`` (the vehicle's system id ``system_id``); closed on
    exit, also on failure."""
    autopilot = MavsdkAutopilot(
        f"udpin://127.0.0.1:{port}", clock=clock, vision_std=vision_std, system_id=system_id
    )
    try:
        await autopilot.connect(timeout_s=10.0)
        yield autopilot
    finally:
        await autopilot.close()


async def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll ``pred`` every 20 ms; the time it took [s]."""
    start = time.monotonic()
    while not pred():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)
    return time.monotonic() - start


def tel(autopilot: MavsdkAutopilot) -> VehicleTelemetry:
    snapshot = autopilot.telemetry()
    assert snapshot is not None
    return snapshot


async def ready(autopilot: MavsdkAutopilot) -> VehicleTelemetry:
    """Wait for the first snapshot with health reported ok."""
    await wait_until(
        lambda: (t := autopilot.telemetry()) is not None and t.healthy, 5.0, "healthy telemetry"
    )
    return tel(autopilot)


class SetpointStream:
    """Streams one ENU setpoint at 30 Hz (the control rate)."""

    def __init__(self, autopilot: MavsdkAutopilot, position_m: tuple[float, float, float]) -> None:
        self.autopilot = autopilot
        self.position_m = np.array(position_m, dtype=float)
        self.velocity_mps = np.zeros(3)
        self.acceleration_mps2 = np.zeros(3)
        self.yaw_rad = 0.0
        self._task: asyncio.Task[None] | None = None

    async def send(self) -> None:
        await self.autopilot.set_setpoint(
            self.position_m, self.velocity_mps, self.acceleration_mps2, self.yaw_rad
        )

    async def _run(self) -> None:
        while True:
            await self.send()
            await asyncio.sleep(1.0 / 30.0)

    async def __aenter__(self) -> SetpointStream:
        await self.send()  # one setpoint is streaming before anything else happens
        self._task = asyncio.create_task(self._run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with suppress(asyncio.CancelledError):
            await self._task


def assert_matches_truth(snapshot: VehicleTelemetry, truth: Any, pos_atol: float) -> None:
    assert np.allclose(snapshot.position_m, truth.position_m, atol=pos_atol)
    assert np.allclose(snapshot.velocity_mps, truth.velocity_mps, atol=max(pos_atol, 0.01))
    assert abs(abs(float(np.dot(snapshot.attitude, truth.attitude))) - 1.0) < 1e-5


# --- telemetry and external vision --------------------------------------------------------


def test_connect_telemetry_in_enu_and_vision_forwarding(start_sitl: Any) -> None:
    # Two vehicles; talk to vehicle 1, standing at (2, 0, 0) ENU (NED east = 2).
    sitl: SitlHandle = start_sitl(n_vehicles=2)
    vehicle = sitl.world.vehicles[1]
    endpoint = sitl.service.endpoints[1]
    received: list[Any] = []

    def install_spy() -> None:  # records what reaches the fake, keeps any real handler
        original = endpoint._handlers.get("VISION_POSITION_ESTIMATE")

        def spy(msg: Any, now_s: float) -> list[bytes]:
            received.append(msg)
            return original(msg, now_s) if original is not None else []

        endpoint._handlers["VISION_POSITION_ESTIMATE"] = spy

    sitl.call(install_spy)

    def clock() -> float:
        return 1.7e9 + time.monotonic()

    async def main() -> None:
        async with connected_adapter(sitl.base_port + 1, clock, (0.005, 0.02), 2) as autopilot:
            assert autopilot.connected
            snapshot = await ready(autopilot)
            truth = sitl.call(vehicle.state)
            assert_matches_truth(snapshot, truth, WIRE_ATOL)
            assert np.allclose(snapshot.position_m, [2.0, 0.0, 0.0], atol=WIRE_ATOL)
            assert (snapshot.armed, snapshot.in_air, snapshot.flight_mode) == (False, False, "HOLD")
            assert abs(snapshot.t_s - clock()) < 1.0  # stamped by the injected clock
            assert not snapshot.position_m.flags.writeable
            with pytest.raises(AttributeError):
                snapshot.armed = True  # type: ignore[misc]
            for name in ("position_velocity_ned", "attitude_quaternion", "health", "connection"):
                assert autopilot.stats.streams[name].items > 0
                assert autopilot.stats.streams[name].bad_items == 0

            # External vision: roll 0.1, pitch 0.2, yaw 0.3 (ENU/FLU) must arrive as
            # NED position and FRD/NED angles (roll, −pitch, π/2 − yaw).
            t_s = clock()
            q = quat.from_euler(0.1, 0.2, 0.3)
            await autopilot.forward_vision(t_s, (1.0, 2.0, 3.0), q)
            await wait_until(lambda: len(received) >= 1, 2.0, "VISION_POSITION_ESTIMATE")
            msg = received[0]
            assert [msg.x, msg.y, msg.z] == pytest.approx([2.0, 1.0, -3.0], abs=WIRE_ATOL)
            assert [msg.roll, msg.pitch, msg.yaw] == pytest.approx(
                [0.1, -0.2, math.pi / 2 - 0.3], abs=WIRE_ATOL
            )
            # the team file's noise on the diagonal (x, y, z, roll, pitch, yaw), 0 elsewhere
            diagonal = [msg.covariance[k] for k in (0, 6, 11, 15, 18, 20)]
            assert diagonal == pytest.approx([0.005**2] * 3 + [0.02**2] * 3, rel=1e-6)
            assert sum(msg.covariance) == pytest.approx(sum(diagonal), rel=1e-6)
            assert msg.reset_counter == 0
            assert autopilot.stats.vision_poses == 1
            # the next pose 8 ms later is the same estimate; one after a 0.6 s gap (the
            # MoCap source restarted) or stamped before the last is a new one
            resets = []
            for k, dt in enumerate((0.008, 0.6, -0.1)):
                t_s += dt
                await autopilot.forward_vision(t_s, (1.0, 2.0, 3.0), q)
                count = k + 2
                await wait_until(lambda: len(received) >= count, 2.0, "vision")  # noqa: B023
                resets.append(received[-1].reset_counter)
            assert resets == [0, 1, 2]
            with pytest.raises(ValueError, match="attitude"):
                await autopilot.forward_vision(t_s, (0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 0.0))
            with pytest.raises(ValueError, match="t_s"):
                await autopilot.forward_vision(math.inf, (0.0, 0.0, 0.0), quat.IDENTITY)
            # stamped in the autopilot's clock (timesync): the fake reads the pose's age.
            # MAVSDK shifts the stamp once its first TIMESYNC answer is back, which on a
            # busy machine takes longer than any fixed wait (0.1 s was not always): poses
            # go out until one arrives in the fake's time base (a wrong base is off by
            # hours to decades), for 5 s at most
            await wait_until(
                lambda: sitl.call(lambda: endpoint.stats.timesync_requests) > 0, 5.0, "TIMESYNC"
            )
            deadline, age = time.monotonic() + 5.0, math.inf
            while abs(age) > 3600.0:
                assert time.monotonic() < deadline, f"no pose in the autopilot's time: {age}"
                before = sitl.call(lambda: endpoint.stats.vision_age_s)
                await autopilot.forward_vision(clock() - 0.05, (1.0, 2.0, 3.0), q)
                await wait_until(
                    lambda: sitl.call(lambda: endpoint.stats.vision_age_s) != before,  # noqa: B023
                    2.0,
                    "a stamped pose",
                )
                age = sitl.call(lambda: endpoint.stats.vision_age_s)
            # the capture time, not the arrival (>= 0.05 s less the clock sync's error);
            # the transit on top is the machine's, not checked here (benchmarks time things)
            assert 0.03 <= age <= 0.05 + 1.0, age

            # The fake PX4's battery, through MAVSDK: 0..100 % and the pack voltage
            await wait_until(lambda: tel(autopilot).battery_pct == 100.0, 3.0, "battery 100 %")
            assert tel(autopilot).battery_v == pytest.approx(4 * 4.2, abs=1e-3)
            core = endpoint.core
            sitl.call(lambda: core.set_battery(sitl.world.time_s, remaining_pct=4.0))
            await wait_until(lambda: tel(autopilot).battery_pct == 4.0, 3.0, "battery 4 %")
            assert tel(autopilot).battery_v == pytest.approx(4 * (3.5 + 0.7 * 0.04), abs=1e-3)
            await wait_until(
                lambda: (
                    (tel(autopilot).status_text or (0, ""))[1]
                    == "EMERGENCY Emergency battery level, land immediately"
                ),
                3.0,
                "the emergency battery notice",
            )
            assert autopilot.stats.streams["battery"].bad_items == 0

    asyncio.run(main())


def test_battery_reports_become_percent_and_volts_or_none() -> None:
    """``_on_battery`` on MAVSDK-like items (``mavsdk`` 4.1 passes MAVLink's 0..100 and
    its -1 "unknown" through): out of range or NaN is None; ``t_s`` is left alone."""
    from types import SimpleNamespace as Item

    times = iter([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0])
    autopilot = MavsdkAutopilot("udpin://127.0.0.1:1", clock=lambda: next(times))
    autopilot._on_pv(
        Item(
            position=Item(north_m=0, east_m=0, down_m=0),
            velocity=Item(north_m_s=0, east_m_s=0, down_m_s=0),
        )
    )
    autopilot._on_attitude(Item(w=1.0, x=0.0, y=0.0, z=0.0))
    autopilot._on_armed(False)
    autopilot._on_in_air(False)
    before = tel(autopilot)
    assert (before.battery_pct, before.battery_v) == (None, None)
    cases = [
        ((42.0, 15.2), (42.0, 15.2)),
        ((0.0, 14.0), (0.0, 14.0)),
        ((100.0, 16.8), (100.0, 16.8)),
        ((-1.0, 15.2), (None, 15.2)),  # MAVLink's "unknown"
        ((math.nan, math.nan), (None, None)),  # MAVSDK's defaults
        ((100.5, 0.0), (None, None)),  # 0 V: no voltage reported
        ((50.0, 1e4), (50.0, None)),
    ]
    for (pct, volts), expected in cases:
        autopilot._on_battery(Item(remaining_percent=pct, voltage_v=volts))
        snapshot = tel(autopilot)
        assert (snapshot.battery_pct, snapshot.battery_v) == expected, (pct, volts)
        assert snapshot.t_s == before.t_s
    autopilot._on_battery(Item())  # fields missing altogether
    assert (tel(autopilot).battery_pct, tel(autopilot).battery_v) == (None, None)


# --- flying: offboard to an ENU target, hold, land ---------------------------------------


def test_offboard_reaches_enu_target_then_hold_and_land(start_sitl: Any) -> None:
    sitl: SitlHandle = start_sitl()
    vehicle = sitl.world.vehicles[0]
    target = (1.0, 0.4, 0.8)  # ENU: 1 m east, 0.4 m north, 0.8 m up
    yaw = math.pi / 4  # ENU heading north-east

    async def main() -> None:
        async with connected_adapter(sitl.base_port) as autopilot:
            await ready(autopilot)
            await autopilot.arm()
            await wait_until(lambda: tel(autopilot).armed, 2.0, "armed")
            async with SetpointStream(autopilot, target) as stream:
                stream.yaw_rad = yaw
                await autopilot.start_offboard()
                await wait_until(lambda: tel(autopilot).flight_mode == "OFFBOARD", 2.0, "OFFBOARD")

                def arrived() -> bool:
                    s = sitl.call(vehicle.state)
                    return bool(
                        np.linalg.norm(s.position_m - target) < 0.01
                        and np.linalg.norm(s.velocity_mps) < 0.02
                        and abs(frames.yaw_from_quat_enu(s.attitude) - yaw) < 0.01
                    )

                await wait_until(arrived, 8.0, "the ENU target")
                await asyncio.sleep(0.1)  # the next telemetry samples
                truth = sitl.call(vehicle.state)
                snapshot = tel(autopilot)
                assert_matches_truth(snapshot, truth, 0.005)
                assert snapshot.in_air and snapshot.armed and snapshot.healthy
                assert frames.yaw_from_quat_enu(snapshot.attitude) == pytest.approx(yaw, abs=0.02)

                # What the fake applied is the ENU input, for every field.
                stream.velocity_mps = np.array([0.1, -0.2, 0.3])
                stream.acceleration_mps2 = np.array([0.3, 0.2, -0.1])
                await stream.send()

                def applied() -> Any:
                    return sitl.call(lambda: vehicle.setpoint)

                await wait_until(
                    lambda: (
                        applied().acceleration_mps2 is not None
                        and np.allclose(applied().acceleration_mps2, [0.3, 0.2, -0.1], atol=1e-6)
                    ),
                    1.0,
                    "the feed-forward setpoint",
                )
                sp = applied()
                assert np.allclose(sp.position_m, target, atol=1e-6)
                assert np.allclose(sp.velocity_mps, [0.1, -0.2, 0.3], atol=1e-6)
                assert sp.yaw_rad == pytest.approx(yaw, abs=1e-6)
                stream.velocity_mps = np.zeros(3)
                stream.acceleration_mps2 = np.zeros(3)
                await stream.send()
                kinds = sitl.call(lambda: set(sitl.service.endpoints[0].stats.setpoint_kinds))
                assert kinds == {(1, 2048)}  # LOCAL_NED, position + velocity + acceleration

                # Never blocks the loop: the call completes without suspending once
                # (the native plugin queues the datagram synchronously).
                call = autopilot.set_setpoint(np.array(target), np.zeros(3), np.zeros(3), yaw)
                with pytest.raises(StopIteration):
                    call.send(None)

            # Our stream has stopped, MAVSDK still resends the last setpoint until hold
            # stops it: the autopilot holds where it was, and no failsafe fires.
            await autopilot.hold()
            await wait_until(lambda: tel(autopilot).flight_mode == "HOLD", 2.0, "HOLD")
            held = sitl.call(vehicle.state).position_m
            received = sitl.call(lambda: sitl.service.cores[0].stats.setpoints_received)
            await asyncio.sleep(1.2)  # past the offboard-loss timeout
            assert np.linalg.norm(sitl.call(vehicle.state).position_m - held) < 0.03
            assert sitl.call(lambda: sitl.service.cores[0].stats.setpoints_received) == received
            assert sitl.call(lambda: sitl.service.cores[0].stats.failsafes) == 0

            await autopilot.land()
            await wait_until(lambda: tel(autopilot).flight_mode == "LAND", 2.0, "LAND")
            await wait_until(lambda: not tel(autopilot).armed, 8.0, "disarmed after touchdown")
            await wait_until(lambda: not tel(autopilot).in_air, 2.0, "on the ground")
            assert sitl.call(vehicle.state).on_ground

    asyncio.run(main())


# --- refusals, disarm, kill, bad setpoints -----------------------------------------------


def test_refused_commands_disarm_kill_and_bad_setpoints(start_sitl: Any) -> None:
    sitl: SitlHandle = start_sitl()
    vehicle = sitl.world.vehicles[0]
    core = sitl.service.cores[0]

    async def main() -> None:
        async with connected_adapter(sitl.base_port) as autopilot:
            await ready(autopilot)

            # Non-finite or malformed setpoints: ValueError, nothing reaches the vehicle.
            ok = np.zeros(3)
            bad: list[tuple[Any, Any, Any, Any, str]] = [
                ((math.nan, 0.0, 0.0), ok, ok, 0.0, "position_m"),
                (ok, (0.0, math.inf, 0.0), ok, 0.0, "velocity_mps"),
                (ok, ok, (0.0, 0.0, -math.inf), 0.0, "acceleration_mps2"),
                (ok, ok, ok, math.nan, "yaw_rad"),
                ((0.0, 0.0), ok, ok, 0.0, "position_m"),
                (ok, ok, ok, None, "yaw_rad"),
            ]
            for p, v, a, yaw, name in bad:
                with pytest.raises(ValueError, match=name):
                    await autopilot.set_setpoint(p, v, a, yaw)
            assert autopilot.stats.setpoints == 0

            # Offboard without a streaming setpoint: refused (by MAVSDK, before the wire).
            with pytest.raises(AutopilotError) as err:
                await autopilot.start_offboard()
            assert (err.value.call, err.value.result) == ("start_offboard", "NO_SETPOINT_SET")
            await asyncio.sleep(0.2)
            assert sitl.call(lambda: core.stats.setpoints_received) == 0
            assert sitl.call(lambda: set(sitl.service.endpoints[0].stats.setpoint_kinds)) == set()

            # The autopilot refuses to arm with a sensor fault (health reports it) ...
            sitl.call(lambda: core.inject_fault("gyro"))
            await wait_until(lambda: not tel(autopilot).healthy, 2.0, "unhealthy")
            with pytest.raises(AutopilotError) as err:
                await autopilot.arm()
            assert (err.value.call, err.value.result) == ("arm", "COMMAND_DENIED")
            assert not sitl.call(lambda: core.armed)
            await wait_until(  # PX4 says why (STATUSTEXT), as the operator must see it
                lambda: (
                    (tel(autopilot).status_text or (0, ""))[1]
                    == "WARNING Arming denied: sensor fault (gyro)"
                ),
                2.0,
                "the refusal's message",
            )
            sitl.call(lambda: core.inject_fault("gyro", False))
            await wait_until(lambda: tel(autopilot).healthy, 2.0, "healthy again")
            # ... and to land while disarmed.
            with pytest.raises(AutopilotError) as err:
                await autopilot.land()
            assert (err.value.call, err.value.result) == ("land", "COMMAND_DENIED")

            # Arm and disarm on the ground.
            await autopilot.arm()
            await wait_until(lambda: tel(autopilot).armed, 2.0, "armed")
            await autopilot.disarm()
            await wait_until(lambda: not tel(autopilot).armed, 2.0, "disarmed")

            # In the air, disarm is refused and kill cuts the motors.
            await autopilot.arm()
            async with SetpointStream(autopilot, (0.0, 0.0, 0.6)):
                await autopilot.start_offboard()
                await wait_until(lambda: sitl.call(vehicle.state).position_m[2] > 0.4, 4.0, "up")
                await wait_until(lambda: tel(autopilot).in_air, 2.0, "in air")
                with pytest.raises(AutopilotError) as err:
                    await autopilot.disarm()
                assert (err.value.call, err.value.result) == ("disarm", "COMMAND_DENIED")
                await autopilot.kill()
                assert not sitl.call(lambda: core.armed)
            await wait_until(lambda: sitl.call(vehicle.state).on_ground, 2.0, "fallen")
            await wait_until(lambda: not tel(autopilot).armed, 2.0, "telemetry: disarmed")

    asyncio.run(main())


# --- the pilot ---------------------------------------------------------------------------


def _set_mode_posctl(system_id: int) -> bytes:
    """COMMAND_LONG DO_SET_MODE to Position, as a second ground station sends it."""
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
    msg = mavlink.MAVLink_command_long_message(
        system_id, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0, 0, 0, 0, 0,
    )  # fmt: skip
    return bytes(msg.pack(mav))


def test_the_pilot_takes_offboard_over_with_the_sticks_or_a_second_client(
    start_sitl: Any,
) -> None:
    sitl: SitlHandle = start_sitl(params={"COM_RC_OVERRIDE": 3})  # docs/px4-setup.md
    core = sitl.service.cores[0]

    async def main() -> None:
        async with connected_adapter(sitl.base_port) as autopilot:
            await ready(autopilot)
            await autopilot.arm()
            async with SetpointStream(autopilot, (0.0, 0.0, 0.8)) as stream:
                await autopilot.start_offboard()
                await wait_until(lambda: tel(autopilot).flight_mode == "OFFBOARD", 2.0, "OFFBOARD")
                sitl.call(lambda: core.rc_override(core.vehicle.state().t_s))
                await wait_until(lambda: tel(autopilot).flight_mode == "POSCTL", 2.0, "POSCTL")
                text = tel(autopilot).status_text
                assert text is not None and text[1] == "INFO Pilot took over using sticks"
                assert time.time() - text[0] < 2.0
                await asyncio.sleep(1.0)  # the setpoints stream on: the pilot keeps it
                assert sitl.call(lambda: core.mode.value) == "posctl"

                # (what the service must never do) MAVSDK itself stops resending once the
                # heartbeat has shown another mode for 3 s: a setpoint first, then the mode
                await stream.send()
                await autopilot.start_offboard()
                await wait_until(lambda: tel(autopilot).flight_mode == "OFFBOARD", 2.0, "back")
                endpoint = sitl.service.links[0].local_address
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as pilot:
                    pilot.sendto(_set_mode_posctl(1), endpoint)
                    pilot.settimeout(2.0)
                    ack = pilot.recv(512)  # the answer goes to the client that asked
                assert ack and sitl.call(lambda: core.mode.value) == "posctl"
                await wait_until(lambda: tel(autopilot).flight_mode == "POSCTL", 2.0, "POSCTL")

    asyncio.run(main())


# --- parameters, identity, registration ---------------------------------------------------


def test_parameters_identity_and_the_companion_computer_registration(start_sitl: Any) -> None:
    """The real MAVSDK Param and Info plugins read what the fake PX4 holds, with PX4's
    names, types and defaults; the adapter shows itself to PX4 as its vehicle's companion
    computer (same system id, MAV_TYPE_ONBOARD_CONTROLLER), never as a ground station,
    and syncs its clock (TIMESYNC)."""
    sitl: SitlHandle = start_sitl(n_vehicles=2, params={"EKF2_HGT_REF": 3, "COM_OF_LOSS_T": 0.5})
    endpoint = sitl.service.endpoints[1]

    async def main() -> None:
        async with connected_adapter(sitl.base_port + 1, system_id=2) as autopilot:
            assert await autopilot.read_param("EKF2_HGT_REF", True) == 3  # set at boot
            assert await autopilot.read_param("EKF2_GPS_CTRL", True) == 7  # PX4's default
            assert await autopilot.read_param("COM_RC_OVERRIDE", True) == 1
            assert await autopilot.read_param("COM_OF_LOSS_T", False) == pytest.approx(0.5)
            assert await autopilot.read_param("MPC_XY_VEL_MAX", False) == pytest.approx(12.0)
            with pytest.raises(AutopilotError) as wrong:
                await autopilot.read_param("EKF2_HGT_REF", False)
            assert wrong.value.call == "param EKF2_HGT_REF" and wrong.value.result == "WRONG_TYPE"
            with pytest.raises(AutopilotError) as missing:
                await autopilot.read_param("NO_SUCH_PARAM", True)
            assert missing.value.result in ("DOES_NOT_EXIST", "TIMEOUT"), missing.value.result
            assert await autopilot.identity() == AutopilotIdentity(2, (1, 15, 0))
            await wait_until(
                lambda: sitl.call(lambda: endpoint.stats.timesync_requests) > 0, 5.0, "TIMESYNC"
            )
            peers = sitl.call(lambda: dict(endpoint.stats.peers))
            assert peers == {(2, 195): 18}, peers  # MAV_TYPE_ONBOARD_CONTROLLER, no GCS

    asyncio.run(main())


# --- link loss and recovery --------------------------------------------------------------


def test_link_loss_is_detected_and_recovers_on_the_same_port(start_sitl: Any) -> None:
    sitl: SitlHandle = start_sitl()

    def stop_autopilot() -> None:  # its sockets close: no heartbeats, no telemetry
        sitl.service.close()

    def restart_autopilot() -> None:  # new sockets, still sending to base_port
        asyncio.run_coroutine_threadsafe(sitl.service.start(), sitl.loop).result(5.0)

    async def main() -> None:
        async with connected_adapter(sitl.base_port) as autopilot:
            await ready(autopilot)
            sitl.call(stop_autopilot)
            lost_after = await wait_until(lambda: not autopilot.connected, 15.0, "link lost")
            assert lost_after > 2.0  # MAVSDK's 3 s heartbeat timeout (1 Hz beats), not at once
            assert autopilot.stats.link_losses == 1
            frozen = tel(autopilot)  # the last snapshot stays available, and ages
            await asyncio.sleep(0.2)
            assert tel(autopilot) is frozen

            restart_autopilot()
            await wait_until(lambda: autopilot.connected, 3.0, "link restored")
            await wait_until(lambda: tel(autopilot).t_s > frozen.t_s, 2.0, "fresh telemetry")
            # The same adapter keeps working: subscriptions survived, commands go through.
            await autopilot.arm()
            await wait_until(lambda: tel(autopilot).armed, 2.0, "armed after reconnection")
            await autopilot.disarm()
            assert all(s.restarts == 0 for s in autopilot.stats.streams.values())

    asyncio.run(main())


# --- connect failures and lifecycle ------------------------------------------------------


def test_connect_timeout_cleans_up_and_closed_adapter_refuses() -> None:
    port = free_udp_port()

    async def main() -> None:
        autopilot = MavsdkAutopilot(f"udpin://127.0.0.1:{port}")
        try:
            for _ in range(2):  # a failed connect may be retried
                with pytest.raises(AutopilotError) as err:
                    await autopilot.connect(timeout_s=0.3)
                assert (err.value.call, err.value.result) == ("connect", "TIMEOUT")
                assert not autopilot.connected and autopilot.telemetry() is None
            # MAVSDK was destroyed: its UDP port is free again.
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", port))
            with pytest.raises(AutopilotError) as err:
                await autopilot.arm()
            assert (err.value.call, err.value.result) == ("arm", "NO_SYSTEM")
            with pytest.raises(AutopilotError):
                await autopilot.set_setpoint(np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
        finally:
            await autopilot.close()
        await autopilot.close()  # idempotent
        with pytest.raises(RuntimeError, match="closed"):
            await autopilot.connect(timeout_s=0.1)
        with pytest.raises(ValueError, match="timeout_s"):
            await MavsdkAutopilot("udpin://127.0.0.1:1").connect(timeout_s=0.0)

        # close() while connect() still waits for a vehicle ends the wait at once.
        waiting = MavsdkAutopilot(f"udpin://127.0.0.1:{port}")
        connecting = asyncio.create_task(waiting.connect(timeout_s=10.0))
        await asyncio.sleep(0.2)
        t0 = time.monotonic()
        await waiting.close()
        with pytest.raises(AutopilotError) as err:
            await connecting
        assert (err.value.call, err.value.result) == ("connect", "CLOSED")
        assert time.monotonic() - t0 < 5.0  # at once, not at connect's 10 s timeout

    asyncio.run(main())


def test_a_failing_or_ending_subscription_is_restarted() -> None:
    runs: list[int] = []
    handled: list[int] = []

    async def stream() -> AsyncIterator[int]:
        runs.append(len(runs))
        if len(runs) == 1:
            yield 1
            yield 2  # the handler rejects this one
            raise RuntimeError("native subscription broke")
        if len(runs) == 2:
            yield 3
            return  # ended
        yield 4
        await asyncio.Event().wait()  # then quiet until cancelled

    def on_item(item: int) -> None:
        if item == 2:
            raise ValueError("bad item")
        handled.append(item)

    async def main() -> StreamStats:
        stats = StreamStats()
        task = asyncio.create_task(
            supervise_stream("test", stream, on_item, stats, restart_delay_s=0.01)
        )
        await wait_until(lambda: handled == [1, 3, 4], 2.0, "three runs")
        assert not task.done()
        task.cancel()
        with suppress(asyncio.CancelledError):
            await task
        return stats

    stats = asyncio.run(main())
    assert (stats.items, stats.bad_items, stats.restarts) == (4, 1, 2)
