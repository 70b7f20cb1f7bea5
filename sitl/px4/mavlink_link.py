"""MAVLink 2 adapter of the fake PX4: what the real MAVSDK client talks to.

Two layers:

- :class:`MavlinkEndpoint` is sans-IO: datagrams in (``handle_datagram``),
  datagrams out (its return value and ``poll``), time passed in as ``now_s``
  (the simulation time of the vehicle). It maps MAVLink onto an
  :class:`~sitl.px4.autopilot.AutopilotCore`, and all NED/FRD ↔ ENU/FLU
  conversion goes through :mod:`sitl.px4.frames`.
- :class:`UdpLink` is the asyncio transport: one UDP socket bound on
  loopback (ephemeral port), telemetry sent to ``target`` (PX4 SITL
  convention: vehicle i → 127.0.0.1:14540+i, where MAVSDK listens with
  ``udpin://0.0.0.0:14540+i``), replies sent to whoever asked.

What is spoken (see ``MAVLINK_NOTES.md``): HEARTBEAT at 1 Hz with PX4 custom
modes; COMMAND_LONG and COMMAND_INT, each answered by one COMMAND_ACK
(ARM_DISARM, DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_LOITER_UNLIM,
DO_FLIGHTTERMINATION, REQUEST_MESSAGE, SET/GET_MESSAGE_INTERVAL,
REQUEST_AUTOPILOT_CAPABILITIES; anything else → UNSUPPORTED);
PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET (:mod:`sitl.px4.params`);
SET_POSITION_TARGET_LOCAL_NED in frames LOCAL_NED (1) and BODY_NED (8) with
any type_mask made of whole position / velocity / acceleration groups plus
yaw or yaw rate (MAVSDK's 2552, 2503, 2496, 2048, 3135, 1479); TIMESYNC; the
clients' HEARTBEATs (recorded per sender, :attr:`LinkStats.peers`).
Telemetry at PX4-SITL-like rates, adjustable by SET_MESSAGE_INTERVAL.
SYS_STATUS and BATTERY_STATUS carry the core's battery (charge, voltage, and
in BATTERY_STATUS the per-cell voltages and the charge state); PX4's battery
notices go out as STATUSTEXT (:mod:`sitl.px4.autopilot`).

Robustness: bytes that are not MAVLink (bad prefix, bad CRC, truncated
frames) and messages with ids outside the dialect are counted in
:class:`LinkStats` and dropped; each datagram is parsed on its own so
garbage never corrupts the next datagram; a handler error is logged, counted
and swallowed.

The dialect is pymavlink's ``common`` (MAVLink 2); the local NED origin is
the simulator's world origin, at geodetic :class:`~sitl.sim_frames.GeodeticOrigin`.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import os
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before any pymavlink import (mavutil reads it)
from pymavlink.dialects.v20 import common as mavlink

from onboard.core import frames
from sitl.plants.vehicle import VehicleState
from sitl.px4 import frames as sim_frames
from sitl.px4.autopilot import (
    BATTERY_CELLS,
    AutopilotCore,
    CommandResult,
    Decision,
    FlightMode,
    OffboardCommand,
)
from sitl.px4.params import ParamTable, decode_param_value, encode_param_value

logger = logging.getLogger(__name__)

# PX4 custom_mode = main << 16 | sub << 24
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_LAND = 6

_MODE_TO_PX4: dict[FlightMode, tuple[int, int]] = {
    FlightMode.HOLD: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    FlightMode.TAKEOFF: (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
    FlightMode.LAND: (PX4_MAIN_AUTO, PX4_AUTO_LAND),
    FlightMode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    FlightMode.POSCTL: (PX4_MAIN_POSCTL, 0),
}

#: ARM_DISARM param2 that forces arming / disarming (PX4, MAVSDK).
FORCE_MAGIC = 21196.0

# SET_POSITION_TARGET_*.type_mask bits: set = ignore that field.
_POS_BITS = 0b111
_VEL_BITS = 0b111 << 3
_ACC_BITS = 0b111 << 6
_FORCE_BIT = 1 << 9
_YAW_BIT = 1 << 10
_YAW_RATE_BIT = 1 << 11

#: PX4 v1.15.0, official release (FIRMWARE_VERSION_TYPE_OFFICIAL = 255).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)

_SENSORS_ALWAYS = (
    mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)
#: Local position comes from MoCap (vision); GLOBAL_POSITION_INT is derived from
#: it and a fixed origin, reported through the GPS bit (MAVSDK's global position ok).
_SENSORS_POSITION = (
    mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_GPS
)

#: Default telemetry rates [Hz] (PX4 SITL's onboard link).
DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
}
#: Fastest rate SET_MESSAGE_INTERVAL may ask for [Hz].
MAX_RATE_HZ = 250.0


@dataclass
class LinkStats:
    """What the endpoint has seen; malformed input only ever shows up here."""

    datagrams: int = 0
    messages: int = 0
    bad_data: int = 0
    unknown_messages: int = 0
    ignored_messages: int = 0
    not_for_us: int = 0
    rejected_setpoints: int = 0
    rejected_vision: int = 0
    handler_errors: int = 0
    commands: int = 0
    sent: int = 0
    #: (coordinate_frame, type_mask) of every accepted SET_POSITION_TARGET_LOCAL_NED kind.
    setpoint_kinds: set[tuple[int, int]] = field(default_factory=set)
    #: MAV_TYPE of the newest HEARTBEAT of every (system id, component id) heard. PX4
    #: counts a ground-station link (COM_DL_LOSS_T, NAV_DLL_ACT) only from MAV_TYPE_GCS
    #: heartbeats; an onboard controller's feed COM_OBC_LOSS_T's warning only.
    peers: dict[tuple[int, int], int] = field(default_factory=dict)
    #: TIMESYNC requests answered (a client that syncs its clock to ours).
    timesync_requests: int = 0
    #: Age of the newest external-vision pose on arrival by its time_usec, read in this
    #: autopilot's clock (time since boot) as PX4 reads it once timesync converged [s].
    vision_age_s: float | None = None


@dataclass
class _Stream:
    rate_hz: float
    next_s: float | None = None


class MavlinkEndpoint:
    """Sans-IO MAVLink endpoint for one :class:`AutopilotCore` (sysid, compid 1)."""

    def __init__(
        self,
        core: AutopilotCore,
        *,
        system_id: int,
        component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
        origin: sim_frames.GeodeticOrigin | None = None,
        boot_s: float = 0.0,
        params: Mapping[str, float] | None = None,
    ) -> None:
        """``params``: parameter values at boot (:class:`~sitl.px4.params.ParamTable`); a
        MAV_SYS_ID among them replaces ``system_id``, as on PX4."""
        if not 1 <= system_id <= 254:
            raise ValueError(f"system_id: must be in 1..254, got {system_id}")
        self.core = core
        self.params = ParamTable(core, system_id, params)
        self.system_id = system_id = self.params.system_id
        self.component_id = component_id
        self.origin = origin if origin is not None else sim_frames.GeodeticOrigin()
        self.stats = LinkStats()
        self._boot_s = boot_s
        self._tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self._streams = {mid: _Stream(hz) for mid, hz in DEFAULT_RATES_HZ.items()}
        self._ned_now: sim_frames.NedState | None = None
        #: (t, position, velocity) of the last ``position_lag_s`` (the lagged estimate).
        self._past: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._builders: dict[int, Callable[[float], Any]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self._handlers: dict[str, Callable[[Any, float], list[bytes]]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "HEARTBEAT": self._on_heartbeat,
            "VISION_POSITION_ESTIMATE": self._on_vision_position_estimate,
        }

    # --- public ------------------------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        """The PX4 custom_mode of the heartbeat."""
        main, sub = _MODE_TO_PX4[self.core.mode]
        return (main << 16) | (sub << 24)

    def message_rate_hz(self, message_id: int) -> float:
        """Current streaming rate of a telemetry message (0: off or not streamed)."""
        stream = self._streams.get(message_id)
        return stream.rate_hz if stream is not None else 0.0

    def handle_datagram(self, data: bytes, now_s: float) -> list[bytes]:
        """Parse one UDP datagram; return the replies (ACKs, requested messages…)."""
        self._ned_now = None
        self.stats.datagrams += 1
        try:
            messages = self._rx.parse_buffer(data) or []
        except Exception:  # robust_parsing should prevent this; never let it escape
            logger.debug("vehicle %d: unparsable datagram", self.core.vehicle.index, exc_info=True)
            messages = []
            self.stats.bad_data += 1
        if self._rx.buf_len() > 0:  # a truncated frame: drop it, it will not continue
            self.stats.bad_data += 1
        self._reset_parser()
        replies: list[bytes] = []
        for msg in messages:
            replies += self._dispatch(msg, now_s)
        return replies

    def poll(self, now_s: float) -> list[bytes]:
        """Telemetry that is due at ``now_s``, plus pending status texts."""
        self._ned_now = None  # the state changed since the last poll
        if self.core.config.position_lag_s > 0.0:
            self._estimate(self.core.vehicle.state())  # the lag's history, at every poll
        out: list[bytes] = []
        for message_id, stream in self._streams.items():
            if stream.rate_hz <= 0.0:
                continue
            period = 1.0 / stream.rate_hz
            if stream.next_s is None or now_s >= stream.next_s:
                out.append(self._pack(self._builders[message_id](now_s)))
                nxt = (stream.next_s if stream.next_s is not None else now_s) + period
                stream.next_s = nxt if nxt > now_s else now_s + period
        for status in self.core.drain_status_texts():
            text = status.text.encode("ascii", errors="replace")[:50]
            out.append(self._pack(self._tx.statustext_encode(int(status.severity), text)))
        return out

    # --- parsing and dispatch ----------------------------------------------------------

    def _reset_parser(self) -> None:
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False

    def _dispatch(self, msg: Any, now_s: float) -> list[bytes]:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.stats.bad_data += 1
            logger.debug("vehicle %d: bad data (%s)", self.core.vehicle.index, msg.reason)
            return []
        if isinstance(msg, mavlink.MAVLink_unknown):
            self.stats.unknown_messages += 1
            logger.debug("vehicle %d: unknown message %s", self.core.vehicle.index, kind)
            return []
        self.stats.messages += 1
        handler = self._handlers.get(kind)
        if handler is None:
            self.stats.ignored_messages += 1
            return []
        try:
            return handler(msg, now_s)
        except Exception:
            self.stats.handler_errors += 1
            logger.exception("vehicle %d: error handling %s", self.core.vehicle.index, kind)
            return []

    def _for_us(self, msg: Any) -> bool:
        ok = int(msg.target_system) in (0, self.system_id) and int(msg.target_component) in (
            0,
            self.component_id,
        )
        if not ok:
            self.stats.not_for_us += 1
        return ok

    def _pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self._tx))
        self._tx.seq = (self._tx.seq + 1) % 256
        self.stats.sent += 1
        return buf

    # --- commands ----------------------------------------------------------------------

    def _on_command_long(self, msg: Any, now_s: float) -> list[bytes]:
        if not self._for_us(msg):
            return []
        names = ("param1", "param2", "param3", "param4", "param5", "param6", "param7")
        return self._command(int(msg.command), [float(getattr(msg, n)) for n in names], msg, now_s)

    def _on_command_int(self, msg: Any, now_s: float) -> list[bytes]:
        if not self._for_us(msg):
            return []
        # COMMAND_INT carries params 5-7 as x, y, z (x, y are integers there)
        names = ("param1", "param2", "param3", "param4", "x", "y", "z")
        params = [float(getattr(msg, n)) for n in names]
        return self._command(int(msg.command), params, msg, now_s)

    def _command(self, command: int, p: list[float], msg: Any, now_s: float) -> list[bytes]:
        self.stats.commands += 1
        follow_up: list[Any] = []
        decision = self._execute(command, p, now_s, follow_up)
        logger.debug(
            "vehicle %d: command %d -> %s %s",
            self.core.vehicle.index,
            command,
            decision.result.name,
            decision.reason,
        )
        ack = self._tx.command_ack_encode(
            command,
            int(decision.result),
            0,
            0,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )
        return [self._pack(ack)] + [self._pack(m) for m in follow_up]

    def _execute(self, command: int, p: list[float], now_s: float, out: list[Any]) -> Decision:
        core = self.core
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == FORCE_MAGIC
            if p[0] >= 0.5:
                return core.arm(now_s, force=force)
            return core.disarm(now_s, force=force)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode(p, now_s)
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            altitude_m = None
            if math.isfinite(p[6]):  # AMSL → above home
                home_amsl = self.origin.altitude_amsl_m + float(core.home_position_m[2])
                altitude_m = p[6] - home_amsl
            return core.takeoff(now_s, altitude_m)
        if command == mavlink.MAV_CMD_NAV_LAND:
            return core.land(now_s)
        if command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return core.hold(now_s)
        if command == mavlink.MAV_CMD_DO_FLIGHTTERMINATION:
            if p[0] >= 0.5:
                return core.disarm(now_s, force=True)
            return Decision(CommandResult.ACCEPTED)
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(p[0], now_s, out)
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            out.append(self._autopilot_version(now_s))
            return Decision(CommandResult.ACCEPTED)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(p[0], p[1])
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not math.isfinite(p[0]) or int(p[0]) not in self._streams:
                return Decision(CommandResult.DENIED, "not a streamed message")
            message_id = int(p[0])
            rate = self._streams[message_id].rate_hz
            interval_us = round(1e6 / rate) if rate > 0 else -1
            out.append(self._tx.message_interval_encode(message_id, interval_us))
            return Decision(CommandResult.ACCEPTED)
        return Decision(CommandResult.UNSUPPORTED, f"command {command} not implemented")

    def _set_mode(self, p: list[float], now_s: float) -> Decision:
        base_mode = int(p[0]) if math.isfinite(p[0]) else 0
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Decision(CommandResult.DENIED, "only PX4 custom modes are supported")
        main = int(p[1]) if math.isfinite(p[1]) else -1
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        if main == PX4_MAIN_OFFBOARD:
            return self.core.set_mode(now_s, FlightMode.OFFBOARD)
        if main == PX4_MAIN_POSCTL:
            return self.core.set_mode(now_s, FlightMode.POSCTL)
        if main == PX4_MAIN_AUTO:
            mode = {
                PX4_AUTO_LOITER: FlightMode.HOLD,
                PX4_AUTO_TAKEOFF: FlightMode.TAKEOFF,
                PX4_AUTO_LAND: FlightMode.LAND,
            }.get(sub)
            if mode is not None:
                return self.core.set_mode(now_s, mode)
        return Decision(CommandResult.DENIED, f"mode main={main} sub={sub} not available")

    def _request_message(self, message_id: float, now_s: float, out: list[Any]) -> Decision:
        if not math.isfinite(message_id) or int(message_id) not in self._builders:
            return Decision(CommandResult.DENIED, f"cannot send message {message_id}")
        out.append(self._builders[int(message_id)](now_s))
        return Decision(CommandResult.ACCEPTED)

    def _set_message_interval(self, message_id: float, interval_us: float) -> Decision:
        if not (math.isfinite(message_id) and math.isfinite(interval_us)):
            return Decision(CommandResult.DENIED, "bad parameters")
        stream = self._streams.get(int(message_id))
        if stream is None:
            return Decision(CommandResult.UNSUPPORTED, f"message {int(message_id)} not streamed")
        if interval_us == 0:
            stream.rate_hz = DEFAULT_RATES_HZ[int(message_id)]
        elif interval_us < 0:
            stream.rate_hz = 0.0
        else:
            stream.rate_hz = min(MAX_RATE_HZ, 1e6 / interval_us)
        stream.next_s = None
        return Decision(CommandResult.ACCEPTED)

    # --- offboard ----------------------------------------------------------------------

    def _on_set_position_target(self, msg: Any, now_s: float) -> list[bytes]:
        if not self._for_us(msg):
            return []
        command = self._decode_position_target(msg)
        if command is None:
            self.stats.rejected_setpoints += 1
            return []
        self.stats.setpoint_kinds.add((int(msg.coordinate_frame), int(msg.type_mask)))
        self.core.offboard_setpoint(now_s, command)
        return []

    def _on_vision_position_estimate(self, msg: Any, now_s: float) -> list[bytes]:
        """External vision (MAVSDK's Mocap plugin): it feeds the local-position health."""
        values = (msg.x, msg.y, msg.z, msg.roll, msg.pitch, msg.yaw)
        if all(math.isfinite(float(v)) for v in values):
            self.core.vision_estimate(now_s)
            self.stats.vision_age_s = (now_s - self._boot_s) - int(msg.usec) * 1e-6
        else:
            self.stats.rejected_vision += 1
        return []

    def _decode_position_target(self, msg: Any) -> OffboardCommand | None:
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if mask & _FORCE_BIT:
            return None
        pos = _group(mask, _POS_BITS, (msg.x, msg.y, msg.z))
        vel = _group(mask, _VEL_BITS, (msg.vx, msg.vy, msg.vz))
        acc = _group(mask, _ACC_BITS, (msg.afx, msg.afy, msg.afz))
        if pos is False or vel is False or acc is False:
            return None  # a partly ignored group, or non-finite values
        if pos is None and vel is None and acc is None:
            return None
        yaw = None if mask & _YAW_BIT else float(msg.yaw)
        yaw_rate = None if mask & _YAW_RATE_BIT else float(msg.yaw_rate)
        if (yaw is not None and not math.isfinite(yaw)) or (
            yaw_rate is not None and not math.isfinite(yaw_rate)
        ):
            return None
        if frame == mavlink.MAV_FRAME_BODY_NED:
            if pos is not None:
                return None  # body-frame position offsets are not supported
            yaw_now = frames.yaw_enu_to_ned(
                frames.yaw_from_quat_enu(self.core.vehicle.state().attitude)
            )
            vel = None if vel is None else frames.body_velocity_frd_to_ned(vel, yaw_now)
            acc = None if acc is None else frames.body_velocity_frd_to_ned(acc, yaw_now)
        elif frame != mavlink.MAV_FRAME_LOCAL_NED:
            return None
        setpoint = sim_frames.setpoint_from_ned(pos, vel, acc, yaw)
        rate_enu = None
        if yaw is None and yaw_rate is not None:
            rate_enu = frames.yaw_rate_ned_to_enu(yaw_rate)
        return OffboardCommand(setpoint, rate_enu)

    # --- parameters --------------------------------------------------------------------

    def _param_value(self, index: int) -> Any:
        spec = self.params.spec(index)
        return self._tx.param_value_encode(
            spec.name.encode("ascii"),
            encode_param_value(spec.type, self.params.value(index)),
            int(spec.type),
            len(self.params),
            index,
        )

    def _on_param_request_read(self, msg: Any, now_s: float) -> list[bytes]:
        if not self._for_us(msg):
            return []
        index = int(msg.param_index)
        if index < 0:
            found = self.params.index_of(_param_name(msg.param_id))
            if found is None:
                return []  # PX4 stays silent for unknown names
            index = found
        if index >= len(self.params):
            return []
        return [self._pack(self._param_value(index))]

    def _on_param_request_list(self, msg: Any, now_s: float) -> list[bytes]:
        if not self._for_us(msg):
            return []
        return [self._pack(self._param_value(i)) for i in range(len(self.params))]

    def _on_param_set(self, msg: Any, now_s: float) -> list[bytes]:
        if not self._for_us(msg):
            return []
        index = self.params.index_of(_param_name(msg.param_id))
        if index is None:
            return []
        spec = self.params.spec(index)
        value = decode_param_value(spec.type, float(msg.param_value))
        if int(msg.param_type) != int(spec.type) or not self.params.set(index, value):
            logger.info(
                "vehicle %d: PARAM_SET %s=%r rejected", self.core.vehicle.index, spec.name, value
            )
        return [self._pack(self._param_value(index))]  # echo the (possibly unchanged) value

    def _on_heartbeat(self, msg: Any, now_s: float) -> list[bytes]:
        self.stats.peers[(int(msg.get_srcSystem()), int(msg.get_srcComponent()))] = int(msg.type)
        return []

    def _on_timesync(self, msg: Any, now_s: float) -> list[bytes]:
        if int(msg.tc1) != 0:
            return []
        self.stats.timesync_requests += 1
        now_ns = int(max(0.0, now_s - self._boot_s) * 1e9)
        return [self._pack(self._tx.timesync_encode(now_ns, int(msg.ts1)))]

    # --- telemetry builders --------------------------------------------------------------

    def _boot_ms(self, now_s: float) -> int:
        return int(max(0.0, now_s - self._boot_s) * 1e3) & 0xFFFFFFFF

    def _boot_us(self, now_s: float) -> int:
        return int(max(0.0, now_s - self._boot_s) * 1e6)

    def _ned(self) -> sim_frames.NedState:
        """The vehicle's state in NED, converted once per :meth:`poll` (several telemetry
        messages of one poll read it)."""
        if self._ned_now is None:
            self._ned_now = sim_frames.state_to_ned(self._estimate(self.core.vehicle.state()))
        return self._ned_now

    def _estimate(self, state: VehicleState) -> VehicleState:
        """``state`` as the autopilot's estimator reports it: position and velocity as they
        were ``position_lag_s`` ago (AutopilotConfig; recorded at every :meth:`poll`)."""
        lag = self.core.config.position_lag_s
        if lag <= 0.0:
            self._past.clear()
            return state
        past = self._past
        if not past or past[-1][0] < state.t_s:
            past.append((state.t_s, state.position_m, state.velocity_mps))
        while len(past) > 1 and past[1][0] <= state.t_s - lag:
            past.popleft()
        _, p, v = past[0]
        return dataclasses.replace(state, position_m=p, velocity_mps=v)

    def _heartbeat(self, now_s: float) -> Any:
        armed = self.core.armed
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return self._tx.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            base_mode,
            self.custom_mode,
            mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY,
        )

    def _sys_status(self, now_s: float) -> Any:
        health = self.core.health(now_s)
        imu = (
            mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
        )
        present = imu | _SENSORS_ALWAYS | _SENSORS_POSITION | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        healthy = _SENSORS_ALWAYS
        if health.gyro_ok:
            healthy |= mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
        if health.accel_ok:
            healthy |= mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        if health.mag_ok:
            healthy |= mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
        if health.local_position_ok:
            healthy |= _SENSORS_POSITION
        if health.armable:
            healthy |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
        return self._tx.sys_status_encode(
            present,
            present,
            healthy,
            100,
            round(self.core.battery_voltage_v * 1e3),
            -1,
            self._battery_remaining(),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _extended_sys_state(self, now_s: float) -> Any:
        return self._tx.extended_sys_state_encode(
            mavlink.MAV_VTOL_STATE_UNDEFINED, int(self.core.landed_state())
        )

    def _local_position_ned(self, now_s: float) -> Any:
        s = self._ned()
        p, v = s.position_ned_m, s.velocity_ned_mps
        return self._tx.local_position_ned_encode(
            self._boot_ms(now_s), p[0], p[1], p[2], v[0], v[1], v[2]
        )

    def _attitude_quaternion(self, now_s: float) -> Any:
        s = self._ned()
        q, w = s.attitude_ned_frd, s.rates_frd_radps
        return self._tx.attitude_quaternion_encode(
            self._boot_ms(now_s), q[0], q[1], q[2], q[3], w[0], w[1], w[2]
        )

    def _attitude(self, now_s: float) -> Any:
        s = self._ned()
        w = s.rates_frd_radps
        return self._tx.attitude_encode(
            self._boot_ms(now_s), s.roll_rad, s.pitch_rad, s.yaw_rad, w[0], w[1], w[2]
        )

    def _odometry(self, now_s: float) -> Any:
        s = self._ned()
        p, q, w = s.position_ned_m, s.attitude_ned_frd, s.rates_frd_radps
        v_body = frames.ned_to_body_frd(s.velocity_ned_mps, q)
        unknown_cov = [math.nan] + [0.0] * 20
        return self._tx.odometry_encode(
            self._boot_us(now_s),
            mavlink.MAV_FRAME_LOCAL_NED,
            mavlink.MAV_FRAME_BODY_FRD,
            p[0],
            p[1],
            p[2],
            list(q),
            v_body[0],
            v_body[1],
            v_body[2],
            w[0],
            w[1],
            w[2],
            unknown_cov,
            unknown_cov,
            0,
            mavlink.MAV_ESTIMATOR_TYPE_MOCAP,
            100,
        )

    def _global_position_int(self, now_s: float) -> Any:
        s = self._ned()
        lat, lon, alt = sim_frames.ned_to_geodetic(s.position_ned_m, self.origin)
        home_ned = frames.enu_to_ned(self.core.home_position_m)
        relative_alt = float(home_ned[2] - s.position_ned_m[2])
        v = s.velocity_ned_mps
        hdg = round(math.degrees(s.yaw_rad) * 100.0) % 36000
        return self._tx.global_position_int_encode(
            self._boot_ms(now_s),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1e3),
            round(relative_alt * 1e3),
            _clamp_i16(v[0] * 100.0),
            _clamp_i16(v[1] * 100.0),
            _clamp_i16(v[2] * 100.0),
            hdg,
        )

    def _home_position(self, now_s: float) -> Any:
        home_ned = frames.enu_to_ned(self.core.home_position_m)
        lat, lon, alt = sim_frames.ned_to_geodetic(home_ned, self.origin)
        return self._tx.home_position_encode(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1e3),
            home_ned[0],
            home_ned[1],
            home_ned[2],
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self._boot_us(now_s),
        )

    def _battery_remaining(self) -> int:
        """The charge as MAVLink's battery_remaining (int8, 0..100 %)."""
        return max(0, min(100, round(self.core.battery_remaining_pct)))

    def _battery_status(self, now_s: float) -> Any:
        cell_mv = round(self.core.battery_voltage_v * 1e3 / BATTERY_CELLS)
        voltages = [cell_mv] * BATTERY_CELLS + [0xFFFF] * (10 - BATTERY_CELLS)
        return self._tx.battery_status_encode(
            0,
            mavlink.MAV_BATTERY_FUNCTION_ALL,
            mavlink.MAV_BATTERY_TYPE_LIPO,
            0x7FFF,
            voltages,
            -1,
            -1,
            -1,
            self._battery_remaining(),
            0,
            # MAV_BATTERY_CHARGE_STATE = PX4's warning + 1 (OK, LOW, CRITICAL, EMERGENCY)
            int(self.core.battery_warning) + mavlink.MAV_BATTERY_CHARGE_STATE_OK,
        )

    def _autopilot_version(self, now_s: float) -> Any:
        return self._tx.autopilot_version_encode(
            CAPABILITIES,
            FLIGHT_SW_VERSION,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0,
            0,
            0x5F1C0000 + self.system_id,
        )


def _group(mask: int, bits: int, values: Sequence[float]) -> np.ndarray | bool | None:
    """Decode a type_mask group: None = ignored, an array = used, False = invalid."""
    ignored = mask & bits
    if ignored == bits:
        return None
    if ignored != 0:
        return False
    arr = np.array([float(v) for v in values])
    if not np.all(np.isfinite(arr)):
        return False
    return arr


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


def _clamp_i16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


class UdpLink(asyncio.DatagramProtocol):
    """asyncio UDP transport of one :class:`MavlinkEndpoint`.

    Binds ``bind_host`` on an ephemeral port, sends telemetry to ``target`` and
    replies to the sender of each request. ``clock`` gives the endpoint's
    ``now_s`` (the simulation time).
    """

    def __init__(
        self, endpoint: MavlinkEndpoint, target: tuple[str, int], clock: Callable[[], float]
    ) -> None:
        self.endpoint = endpoint
        self.target = target
        self._clock = clock
        self._transport: asyncio.DatagramTransport | None = None

    @classmethod
    async def open(
        cls,
        endpoint: MavlinkEndpoint,
        target: tuple[str, int],
        clock: Callable[[], float],
        *,
        bind_host: str = "127.0.0.1",
    ) -> UdpLink:
        loop = asyncio.get_running_loop()
        _, link = await loop.create_datagram_endpoint(
            lambda: cls(endpoint, target, clock), local_addr=(bind_host, 0)
        )
        return link

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._transport is not None
        host, port = self._transport.get_extra_info("sockname")[:2]
        return str(host), int(port)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        for reply in self.endpoint.handle_datagram(data, self._clock()):
            self._send(reply, addr)

    def error_received(self, exc: Exception) -> None:
        logger.debug("vehicle %d: UDP error %s", self.endpoint.core.vehicle.index, exc)

    def poll(self) -> None:
        """Send whatever telemetry is due now."""
        for datagram in self.endpoint.poll(self._clock()):
            self._send(datagram, self.target)

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _send(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        if self._transport is None or self._transport.is_closing():
            return
        try:
            self._transport.sendto(data, addr)
        except OSError as exc:  # e.g. no route; UDP is best effort
            logger.debug("vehicle %d: send failed: %s", self.endpoint.core.vehicle.index, exc)
