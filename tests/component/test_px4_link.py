"""The MAVLink adapter (sitl.px4.mavlink_link): protocol details and robustness.

Most tests drive the sans-IO :class:`MavlinkEndpoint` directly with bytes a
pymavlink "ground station" encodes; the UDP tests run the in-process SITL and
talk to it with a raw pymavlink ``udpin`` client on the vehicle's port.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl.px4.autopilot import AutopilotCore, FlightMode
from sitl.px4.mavlink_link import DEFAULT_RATES_HZ, MavlinkEndpoint
from tests.conftest import PointMassVehicle

pytestmark = pytest.mark.timeout(30)

OFFBOARD = 6 << 16
HOLD = (4 << 16) | (3 << 24)


class Gcs:
    """Encodes messages like a ground station and decodes the endpoint's replies."""

    def __init__(self) -> None:
        self.tx = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        self.rx = mavlink.MAVLink(None)

    def pack(self, msg: Any) -> bytes:
        data = bytes(msg.pack(self.tx))
        self.tx.seq = (self.tx.seq + 1) % 256
        return data

    def parse(self, datagrams: list[bytes]) -> list[Any]:
        out: list[Any] = []
        for d in datagrams:
            out += self.rx.parse_buffer(d) or []
        return out


@pytest.fixture
def link() -> tuple[MavlinkEndpoint, PointMassVehicle, Gcs]:
    vehicle = PointMassVehicle(0)
    endpoint = MavlinkEndpoint(AutopilotCore(vehicle), system_id=1)
    return endpoint, vehicle, Gcs()


def command(gcs: Gcs, cmd: int, *params: float, target: int = 1) -> bytes:
    p = list(params) + [0.0] * (7 - len(params))
    return gcs.pack(gcs.tx.command_long_encode(target, 1, cmd, 0, *p))


def acks(msgs: list[Any]) -> list[Any]:
    return [m for m in msgs if m.get_type() == "COMMAND_ACK"]


def position_target(gcs: Gcs, mask: int, frame: int = 1, **values: float) -> bytes:
    fields = dict(x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, afx=0.0, afy=0.0, afz=0.0)
    fields.update(values)
    yaw, yaw_rate = fields.pop("yaw", 0.0), fields.pop("yaw_rate", 0.0)
    return gcs.pack(
        gcs.tx.set_position_target_local_ned_encode(
            0, 1, 1, frame, mask, *fields.values(), yaw, yaw_rate
        )
    )


# --- sans-IO ---------------------------------------------------------------------------------


def test_first_poll_streams_everything_with_px4_identity(link: Any) -> None:
    endpoint, _, gcs = link
    msgs = gcs.parse(endpoint.poll(0.0))
    kinds = {m.get_type() for m in msgs}
    assert {
        "HEARTBEAT",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
        "LOCAL_POSITION_NED",
        "ATTITUDE_QUATERNION",
        "ATTITUDE",
        "ODOMETRY",
        "GLOBAL_POSITION_INT",
        "HOME_POSITION",
        "BATTERY_STATUS",
    } <= kinds
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.custom_mode == HOLD and hb.base_mode == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    sys_status = next(m for m in msgs if m.get_type() == "SYS_STATUS")
    for bit in (
        mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO,
        mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
        mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG,
        mavlink.MAV_SYS_STATUS_SENSOR_GPS,
        mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION,
        mavlink.MAV_SYS_STATUS_PREARM_CHECK,
    ):
        assert sys_status.onboard_control_sensors_present & bit
        assert sys_status.onboard_control_sensors_health & bit
    ext = next(m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE")
    assert ext.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_battery_telemetry_follows_the_autopilots_battery(link: Any) -> None:
    endpoint, _, gcs = link

    def battery_msgs(now_s: float) -> tuple[Any, Any]:
        req = [command(gcs, mavlink.MAV_CMD_REQUEST_MESSAGE, mid) for mid in (1, 147)]
        msgs = gcs.parse([r for d in req for r in endpoint.handle_datagram(d, now_s)])
        sys_status = next(m for m in msgs if m.get_type() == "SYS_STATUS")
        return sys_status, next(m for m in msgs if m.get_type() == "BATTERY_STATUS")

    sys_status, bat = battery_msgs(0.0)
    assert sys_status.battery_remaining == bat.battery_remaining == 100
    assert sys_status.voltage_battery == 16800 and bat.voltages[:5] == [4200] * 4 + [0xFFFF]
    assert bat.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_OK
    endpoint.core.set_battery(1.0, remaining_pct=4.0)
    sys_status, bat = battery_msgs(1.0)
    assert sys_status.battery_remaining == bat.battery_remaining == 4
    cell_mv = round(1e3 * (3.5 + 0.7 * 0.04))
    assert bat.voltages[:4] == [cell_mv] * 4 and sys_status.voltage_battery == 4 * cell_mv
    assert bat.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_EMERGENCY
    texts = [m for m in gcs.parse(endpoint.poll(1.0)) if m.get_type() == "STATUSTEXT"]
    assert [(m.severity, m.text) for m in texts] == [
        (mavlink.MAV_SEVERITY_EMERGENCY, "Emergency battery level, land immediately")
    ]
    # PX4's battery parameters over the parameter protocol
    read = gcs.tx.param_request_read_encode(1, 1, b"BAT_CRIT_THR", -1)
    (value,) = gcs.parse(endpoint.handle_datagram(gcs.pack(read), 1.0))
    assert value.param_value == pytest.approx(0.07)
    drain = gcs.tx.param_set_encode(1, 1, b"SIM_BAT_DRAIN", 120.0, mavlink.MAV_PARAM_TYPE_REAL32)
    (echo,) = gcs.parse(endpoint.handle_datagram(gcs.pack(drain), 1.0))
    assert echo.param_value == pytest.approx(120.0)
    assert endpoint.core.config.battery_drain_pct_per_min == pytest.approx(50.0)


def test_telemetry_rates_are_px4_like(link: Any) -> None:
    endpoint, _, gcs = link
    counts: dict[str, int] = {}
    for k in range(1000):  # 2 s at 500 Hz polling
        for m in gcs.parse(endpoint.poll(k * 0.002)):
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts["HEARTBEAT"] == 2
    assert counts["LOCAL_POSITION_NED"] == pytest.approx(100, abs=1)
    assert counts["ATTITUDE"] == pytest.approx(100, abs=1)
    assert counts["ATTITUDE_QUATERNION"] == pytest.approx(100, abs=1)


def test_telemetry_is_ned(link: Any) -> None:
    endpoint, vehicle, gcs = link
    vehicle.p = np.array([1.0, 2.0, 3.0])  # ENU
    vehicle.v = np.array([0.1, 0.2, 0.3])
    msgs = gcs.parse(endpoint.poll(0.0))
    lp = next(m for m in msgs if m.get_type() == "LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx((2.0, 1.0, -3.0))
    assert (lp.vx, lp.vy, lp.vz) == pytest.approx((0.2, 0.1, -0.3))
    att = next(m for m in msgs if m.get_type() == "ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2)  # ENU yaw 0 faces east
    gp = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert gp.relative_alt == 3000 and gp.hdg == 9000


def test_every_command_gets_exactly_one_ack(link: Any) -> None:
    endpoint, _, gcs = link
    cases = [
        (mavlink.MAV_CMD_NAV_TAKEOFF, (math.nan,) * 7, mavlink.MAV_RESULT_DENIED),  # disarmed
        (mavlink.MAV_CMD_NAV_LAND, (), mavlink.MAV_RESULT_DENIED),
        (mavlink.MAV_CMD_DO_SET_MODE, (1, 6, 0), mavlink.MAV_RESULT_DENIED),  # no setpoints
        (mavlink.MAV_CMD_DO_SET_MODE, (1, 2, 0), mavlink.MAV_RESULT_DENIED),  # ALTCTL
        (mavlink.MAV_CMD_DO_SET_MODE, (1, 4, 3), mavlink.MAV_RESULT_ACCEPTED),  # hold
        (mavlink.MAV_CMD_REQUEST_MESSAGE, (12345,), mavlink.MAV_RESULT_DENIED),
        (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (12345, 1000), mavlink.MAV_RESULT_UNSUPPORTED),
        (mavlink.MAV_CMD_DO_REPOSITION, (), mavlink.MAV_RESULT_UNSUPPORTED),
        (31999, (), mavlink.MAV_RESULT_UNSUPPORTED),
        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,), mavlink.MAV_RESULT_ACCEPTED),
        (mavlink.MAV_CMD_NAV_TAKEOFF, (math.nan,) * 7, mavlink.MAV_RESULT_ACCEPTED),
        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0,), mavlink.MAV_RESULT_ACCEPTED),  # on ground
    ]
    for cmd, params, expected in cases:
        replies = acks(gcs.parse(endpoint.handle_datagram(command(gcs, cmd, *params), 0.0)))
        assert len(replies) == 1, cmd
        ack = replies[0]
        assert (ack.command, ack.result) == (cmd, expected), cmd
        assert (ack.target_system, ack.target_component) == (245, 190)
    # a command for another system is not ours: no ACK
    other = command(gcs, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7)
    assert endpoint.handle_datagram(other, 0.0) == []
    assert endpoint.stats.not_for_us == 1


def test_command_int_request_message_and_intervals(link: Any) -> None:
    endpoint, _, gcs = link
    msg = gcs.tx.command_int_encode(
        1, 1, 0, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 0, 242, 0, 0, 0, 0, 0, 0
    )
    replies = gcs.parse(endpoint.handle_datagram(gcs.pack(msg), 0.0))
    assert [m.get_type() for m in replies] == ["COMMAND_ACK", "HOME_POSITION"]
    replies = gcs.parse(
        endpoint.handle_datagram(command(gcs, mavlink.MAV_CMD_REQUEST_MESSAGE, 148), 0.0)
    )
    version = replies[1]
    assert version.get_type() == "AUTOPILOT_VERSION"
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    att = mavlink.MAVLINK_MSG_ID_ATTITUDE
    endpoint.handle_datagram(command(gcs, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000), 0.0)
    assert endpoint.message_rate_hz(att) == pytest.approx(10.0)
    replies = gcs.parse(
        endpoint.handle_datagram(command(gcs, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, att), 0.0)
    )
    assert replies[1].get_type() == "MESSAGE_INTERVAL" and replies[1].interval_us == 100_000
    endpoint.handle_datagram(command(gcs, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1), 0.0)
    assert endpoint.message_rate_hz(att) == 0.0
    endpoint.handle_datagram(command(gcs, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0), 0.0)
    assert endpoint.message_rate_hz(att) == DEFAULT_RATES_HZ[att]


def test_parameter_protocol(link: Any) -> None:
    endpoint, _, gcs = link
    read = gcs.tx.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1)
    (value,) = gcs.parse(endpoint.handle_datagram(gcs.pack(read), 0.0))
    assert value.param_id == "COM_OF_LOSS_T" and value.param_value == pytest.approx(1.0)
    assert value.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    listing = gcs.parse(
        endpoint.handle_datagram(gcs.pack(gcs.tx.param_request_list_encode(1, 1)), 0.0)
    )
    assert len(listing) == listing[0].param_count == len(endpoint.params)
    assert {m.param_index for m in listing} == set(range(len(listing)))
    # INT32, byte-wise: COM_OBL_RC_ACT = 4 (land)
    raw = struct.unpack("<f", struct.pack("<i", 4))[0]
    set_msg = gcs.tx.param_set_encode(1, 1, b"COM_OBL_RC_ACT", raw, mavlink.MAV_PARAM_TYPE_INT32)
    (echo,) = gcs.parse(endpoint.handle_datagram(gcs.pack(set_msg), 0.0))
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 4
    assert endpoint.core.config.offboard_loss_action == "land"
    # out of range: rejected, the old value is echoed
    bad = gcs.tx.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", -5.0, mavlink.MAV_PARAM_TYPE_REAL32)
    (echo,) = gcs.parse(endpoint.handle_datagram(gcs.pack(bad), 0.0))
    assert echo.param_value == pytest.approx(2.5)
    unknown = gcs.tx.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1)
    assert endpoint.handle_datagram(gcs.pack(unknown), 0.0) == []


def test_setpoints_of_every_type_mask_reach_the_vehicle_in_enu(link: Any) -> None:
    endpoint, vehicle, gcs = link
    core = endpoint.core
    core.arm(0.0)
    endpoint.handle_datagram(position_target(gcs, 2552, x=1.0, y=2.0, z=-3.0, yaw=0.0), 0.0)
    assert core.set_mode(0.01, FlightMode.OFFBOARD).accepted
    sp = vehicle.setpoint
    assert np.allclose(sp.position_m, [2.0, 1.0, 3.0]) and sp.yaw_rad == pytest.approx(math.pi / 2)
    endpoint.handle_datagram(position_target(gcs, 2503, vx=1.0, vy=0.0, vz=0.5), 0.02)
    assert vehicle.setpoint.position_m is None
    assert np.allclose(vehicle.setpoint.velocity_mps, [0.0, 1.0, -0.5])
    endpoint.handle_datagram(position_target(gcs, 2048, x=1, vx=2, afx=3, afz=-1), 0.03)
    sp = vehicle.setpoint
    assert np.allclose(sp.position_m, [0, 1, 0]) and np.allclose(sp.velocity_mps, [0, 2, 0])
    assert np.allclose(sp.acceleration_mps2, [0, 3, 1])
    endpoint.handle_datagram(position_target(gcs, 3135, afy=0.5), 0.04)
    assert vehicle.setpoint.position_m is None and vehicle.setpoint.velocity_mps is None
    assert np.allclose(vehicle.setpoint.acceleration_mps2, [0.5, 0, 0])
    # body frame, heading east (ENU yaw 0 = NED 90 deg): forward is +x ENU
    endpoint.handle_datagram(position_target(gcs, 1479, frame=8, vx=1.0, yaw_rate=0.0), 0.05)
    body_sp = vehicle.setpoint
    assert body_sp.velocity_mps is not None
    assert np.allclose(body_sp.velocity_mps, [1.0, 0.0, 0.0], atol=1e-9)
    assert endpoint.stats.rejected_setpoints == 0


@pytest.mark.parametrize(
    "mask, frame, values",
    [
        (2552 | 1, 1, {}),  # x ignored but y, z used: partial group
        (2552 & ~(1 << 9) | (1 << 9), 1, {}),  # force
        (2552, 1, {"x": math.nan}),
        (2552, 7, {}),  # LOCAL_OFFSET_NED
        (2552, 8, {}),  # body-frame position
        (0b111111111 | 1024 | 2048, 1, {}),  # nothing to track
        (2503, 1, {"yaw": math.inf}),
    ],
)
def test_bad_setpoints_are_counted_and_ignored(
    link: Any, mask: int, frame: int, values: dict[str, float]
) -> None:
    endpoint, vehicle, gcs = link
    before = vehicle.setpoints_received
    assert endpoint.handle_datagram(position_target(gcs, mask, frame, **values), 0.0) == []
    assert endpoint.stats.rejected_setpoints == 1
    assert endpoint.core.stats.setpoints_received == 0
    assert vehicle.setpoints_received == before


def _unknown_frame(msg_id: int = 0x5A5A5) -> bytes:
    payload = bytes(range(12))
    header = struct.pack(
        "<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 245, 190, msg_id & 0xFFFF, msg_id >> 16
    )
    return header + payload + b"\x12\x34"


def test_malformed_and_unknown_input_is_counted_and_dropped(link: Any) -> None:
    endpoint, _, gcs = link
    valid = command(gcs, mavlink.MAV_CMD_REQUEST_MESSAGE, 148)
    corrupt = bytearray(valid)
    corrupt[12] ^= 0xFF  # payload byte: CRC mismatch
    junk = [
        b"",
        b"\x00\x01\x02 hello, not mavlink",
        bytes(np.random.default_rng(5).integers(0, 256, 300, dtype=np.uint8)),
        valid[:7],  # truncated header
        valid[:-3],  # truncated frame
        bytes(corrupt),
        _unknown_frame(),
        b"\xfd\xff" + b"\x00" * 8,  # claims 255 bytes of payload, has none
    ]
    for data in junk:
        assert acks(gcs.parse(endpoint.handle_datagram(data, 0.0))) == []
    assert endpoint.stats.unknown_messages == 1
    assert endpoint.stats.bad_data >= 5
    assert endpoint.stats.handler_errors == 0
    # garbage in front of a valid frame in the same datagram: the frame still counts
    replies = gcs.parse(endpoint.handle_datagram(b"\x01\x02\x03" + valid, 0.0))
    assert [m.get_type() for m in replies] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    # and the next clean datagram is unaffected by the truncated ones before it
    replies = gcs.parse(endpoint.handle_datagram(valid, 0.0))
    assert [m.get_type() for m in replies] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert not endpoint.core.armed and endpoint.core.mode is FlightMode.HOLD


# --- over UDP --------------------------------------------------------------------------------


def _udp_client(port: int) -> Any:
    return mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=245, source_component=190
    )


def _drain(client: Any) -> None:
    """Drop queued telemetry (a full socket buffer would drop the ACK we wait for)."""
    while client.recv_msg() is not None:
        pass


def _ack(client: Any, cmd: int, timeout_s: float = 3.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = client.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if msg is not None and msg.command == cmd:
            return msg
    raise AssertionError(f"no COMMAND_ACK for {cmd}")


def test_set_mode_offboard_over_udp_needs_setpoints_above_2_hz(start_sitl: Any) -> None:
    sitl = start_sitl()
    client = _udp_client(sitl.base_port)
    set_mode = mavutil.mavlink.MAV_CMD_DO_SET_MODE
    try:
        assert client.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0) is not None

        def request_offboard() -> int:
            _drain(client)
            client.mav.command_long_send(1, 1, set_mode, 0, 1, 6, 0, 0, 0, 0, 0)
            return int(_ack(client, set_mode).result)

        def setpoint() -> None:
            client.mav.set_position_target_local_ned_send(
                0, 1, 1, 1, 2552, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0
            )

        assert request_offboard() == mavutil.mavlink.MAV_RESULT_DENIED  # nothing streamed
        for _ in range(3):  # 1 Hz stream
            setpoint()
            time.sleep(1.0)
        setpoint()
        time.sleep(0.05)
        assert request_offboard() == mavutil.mavlink.MAV_RESULT_DENIED
        for _ in range(6):  # 10 Hz stream
            time.sleep(0.1)
            setpoint()
        assert request_offboard() == mavutil.mavlink.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 2.0
        while True:  # the next heartbeat reports OFFBOARD
            hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if hb is not None and hb.custom_mode == OFFBOARD:
                break
            assert time.monotonic() < deadline, "heartbeat never showed OFFBOARD"
    finally:
        client.close()


def test_autopilot_keeps_answering_after_garbage_over_udp(start_sitl: Any) -> None:
    sitl = start_sitl()
    client = _udp_client(sitl.base_port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
        assert hb is not None
        vehicle_addr = sitl.service.links[0].local_address  # where the autopilot listens
        rng = np.random.default_rng(11)
        for _ in range(50):
            raw.sendto(
                bytes(rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8)), vehicle_addr
            )
        raw.sendto(_unknown_frame(), vehicle_addr)
        raw.sendto(b"\xfd\x09\x00\x00", vehicle_addr)
        _drain(client)
        client.mav.command_long_send(
            1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0
        )
        ack = _ack(client, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE)
        assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert client.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=2.0) is not None
        t0 = time.monotonic()
        beats = 0
        while time.monotonic() - t0 < 2.2:
            if client.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5) is not None:
                beats += 1
        assert beats >= 2
        stats = sitl.call(lambda: sitl.service.endpoints[0].stats)
        assert stats.unknown_messages >= 1 and stats.bad_data >= 10
        assert stats.handler_errors == 0
        assert sitl.call(lambda: sitl.service.cores[0].mode) is FlightMode.HOLD
    finally:
        raw.close()
        client.close()


def test_the_reported_local_position_lags_like_an_ekf() -> None:
    """AutopilotConfig.position_lag_s: LOCAL_POSITION_NED shows where the vehicle was that
    long ago (recorded at every poll); the attitude is current."""
    from sitl.px4.autopilot import AutopilotConfig

    vehicle = PointMassVehicle(0)
    endpoint = MavlinkEndpoint(
        AutopilotCore(vehicle, AutopilotConfig(position_lag_s=0.05)), system_id=1
    )
    gcs = Gcs()
    last = None
    for k in range(101):  # 1 kHz polls while the vehicle moves east at 1 m/s
        vehicle.t = k * 0.001
        vehicle.p = np.array([vehicle.t, 0.0, 1.0])
        vehicle.v = np.array([1.0, 0.0, 0.0])
        msgs = gcs.parse(endpoint.poll(vehicle.t))
        last = next((m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"), last)
    assert last is not None
    # the newest LOCAL_POSITION_NED went out at t = 0.1 s (100 Hz) showing east = 0.05 m
    assert last.y == pytest.approx(0.05, abs=1.5e-3) and last.vy == pytest.approx(1.0)
