"""The :class:`~onboard.io.ports.Autopilot` adapter on the native ``mavsdk`` ≥ 4 asyncio API.

One :class:`MavsdkAutopilot` per drone: it owns a MAVSDK instance listening on
the MAVLink URL (``udpin://0.0.0.0:<14540+id>`` by default in the service),
discovers the vehicle, keeps one telemetry snapshot up to date from background
subscriptions, and turns the service's ENU/FLU commands into MAVSDK calls.
This module is the **only** place where NED/FRD exists on the onboard side
(docs/design.md §2); every conversion goes through :mod:`onboard.core.frames`.

Lifecycle: ``connect(timeout_s)`` → commands / setpoints / ``telemetry()`` →
``close()`` (always; it also runs when ``connect`` fails). Everything runs in
the event loop's thread; MAVSDK's own threads only hand items to asyncio queues
(inside ``mavsdk.asyncio``).

Threading and latency:

- Commands that wait for an acknowledgement (arm, disarm, kill, offboard start,
  hold, land) use MAVSDK's awaitables, which run the blocking native call on the
  loop's default executor; the loop stays free while the vehicle answers
  (MAVSDK retries three times at 0.5 s). A command whose caller gives up keeps
  running to its end; :meth:`MavsdkAutopilot.close` waits for it before
  destroying MAVSDK, so no native call outlives the instance.
- Setpoints (30 Hz) and external-vision poses (MoCap rate) never wait for an
  answer: the native call stores the value and queues one datagram (a mutex
  and a ``sendto``, ~4 µs; ~20 µs with validation and conversion). They call
  MAVSDK's native plugin directly in the loop thread, because the executor
  round trip of the awaitable costs ~0.3 ms per call, with millisecond tails
  under GIL contention. If a future ``mavsdk``
  hides the native plugin, the adapter falls back to the awaitable (and says so
  in the log).

Link loss: MAVSDK marks the vehicle disconnected after 3 s without heartbeats
and reconnects by itself when they resume (``udpin`` learns the new source
address); :attr:`MavsdkAutopilot.connected` follows its connection state. A
subscription that ends or raises is logged and restarted after
:data:`RESTART_DELAY_S`; a telemetry item that cannot be converted is counted
and dropped. Neither ever reaches the service.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from mavsdk.asyncio import Configuration, Mavsdk, MavsdkError
from mavsdk.asyncio import __version__ as mavsdk_version
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.mocap import (
    AngleBody,
    Covariance,
    MocapAsync,
    PositionBody,
    VisionPositionEstimate,
)
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    OffboardAsync,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from numpy.typing import ArrayLike

from onboard.core import frames
from onboard.io.ports import AutopilotError, AutopilotIdentity, FloatArray, VehicleTelemetry

logger = logging.getLogger(__name__)

T = TypeVar("T")

#: Pause before a subscription that ended or failed is started again [s].
RESTART_DELAY_S = 0.5
#: A vision pose this long after the previous one (or not after it) is a new estimate:
#: the reset counter of VISION_POSITION_ESTIMATE goes up [s].
VISION_RESET_GAP_S = 0.5
#: Where the diagonal of a 6 × 6 pose covariance sits in MAVLink's 21-element upper
#: triangle (row-major: x, y, z, roll, pitch, yaw).
_DIAGONAL = (0, 6, 11, 15, 18, 20)
#: How long :meth:`MavsdkAutopilot.close` waits for commands still in flight [s].
CLOSE_COMMAND_WAIT_S = 5.0
#: A failing telemetry conversion is logged on its 1st, then every Nth occurrence.
_BAD_ITEM_LOG_EVERY = 100
#: Result name used when there is no vehicle to talk to (before connect, after close).
NO_SYSTEM = "NO_SYSTEM"
#: The component id this adapter takes on its vehicle: MAVSDK's own for a companion
#: computer (195), the one id for which ``mavsdk`` 4.1's manual configuration sends
#: heartbeats of type MAV_TYPE_ONBOARD_CONTROLLER (checked: 191 gives MAV_TYPE_GENERIC).
COMPANION_COMPONENT_ID = 195


@dataclass
class StreamStats:
    """Counters of one supervised subscription (for status and tests)."""

    #: Items received.
    items: int = 0
    #: Items the handler could not use (e.g. a non-finite quaternion); dropped.
    bad_items: int = 0
    #: Times the subscription ended or failed and was started again.
    restarts: int = 0


@dataclass
class AutopilotStats:
    """Counters of a :class:`MavsdkAutopilot`, one :class:`StreamStats` per subscription."""

    streams: dict[str, StreamStats] = field(default_factory=dict)
    #: Times the link was reported lost (heartbeats stopped).
    link_losses: int = 0
    #: Setpoints handed to MAVSDK.
    setpoints: int = 0
    #: External-vision poses handed to MAVSDK.
    vision_poses: int = 0


async def supervise_stream(
    name: str,
    subscribe: Callable[[], AsyncIterator[T]],
    on_item: Callable[[T], None],
    stats: StreamStats,
    *,
    restart_delay_s: float = RESTART_DELAY_S,
) -> None:
    """Feed every item of ``subscribe()`` to ``on_item`` until cancelled.

    A stream that ends or raises is logged and subscribed again after
    ``restart_delay_s``; an item that ``on_item`` rejects (raises) is counted in
    ``stats.bad_items`` and dropped. Only cancellation ends this coroutine.
    """
    while True:
        stream = subscribe()
        try:
            async for item in stream:
                stats.items += 1
                try:
                    on_item(item)
                except Exception:
                    stats.bad_items += 1
                    if stats.bad_items % _BAD_ITEM_LOG_EVERY == 1:
                        logger.warning(
                            "%s: dropped an item it could not use (%d so far)",
                            name,
                            stats.bad_items,
                            exc_info=True,
                        )
            logger.warning("%s: subscription ended; restarting in %g s", name, restart_delay_s)
        except Exception:
            logger.warning(
                "%s: subscription failed; restarting in %g s",
                name,
                restart_delay_s,
                exc_info=True,
            )
        finally:
            aclose = getattr(stream, "aclose", None)
            if aclose is not None:
                with contextlib.suppress(Exception):
                    await aclose()
        stats.restarts += 1
        await asyncio.sleep(restart_delay_s)


async def connection_states(system: Any) -> AsyncIterator[bool]:
    """The link state of ``system`` now, then each change.

    MAVSDK's ``is_connected_state()`` reports changes only, so the current
    state is read *after* its callback is registered: no change can fall in
    between.
    """
    changes = system.is_connected_state()
    pending: asyncio.Future[bool] = asyncio.ensure_future(changes.__anext__())
    try:
        await asyncio.sleep(0)  # ``pending`` runs first and registers the callback
        yield bool(await system.is_connected())
        while True:
            state = bool(await pending)
            pending = asyncio.ensure_future(changes.__anext__())
            yield state
    finally:
        pending.cancel()
        await asyncio.wait([pending])
        if not pending.cancelled():
            pending.exception()  # retrieved: a failure here is already being handled
        await changes.aclose()


def _vector3(name: str, value: ArrayLike) -> FloatArray:
    """``value`` as a finite float vector of 3, or ValueError naming ``name``."""
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a numeric 3-vector: {value!r}") from exc
    if v.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: must be finite, got {v.tolist()}")
    return v


def _finite_float(name: str, value: float) -> float:
    """``value`` as a finite float, or ValueError naming ``name``."""
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not a number: {value!r}") from exc
    if not math.isfinite(x):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    return x


def _result_name(exc: BaseException) -> str:
    """The MAVSDK result code name of a plugin error (ActionError, OffboardError, ...)."""
    result = getattr(exc, "result", None)
    name = getattr(result, "name", None)
    return str(name) if name else type(exc).__name__


def _native(plugin: Any) -> Any | None:
    """The native (synchronous) plugin behind a ``mavsdk.asyncio`` plugin, if exposed."""
    return getattr(plugin, "_plugin", None)


def _read_only(v: FloatArray) -> FloatArray:
    out = np.array(v, dtype=float)
    out.flags.writeable = False
    return out


#: Highest pack voltage taken as real (a 24S high-voltage LiPo is ~105 V) [V].
_MAX_BATTERY_V = 150.0


def _in_range(value: Any, lo: float, hi: float) -> float | None:
    """``value`` as a float if it is a finite number in [lo, hi], else None."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) and lo <= x <= hi else None


#: STATUSTEXT severities logged as warnings (MAVSDK's StatusTextType names).
_WARNING_SEVERITIES = frozenset({"WARNING", "ERROR", "CRITICAL", "ALERT", "EMERGENCY"})


class MavsdkAutopilot:
    """One vehicle's PX4 over MAVSDK (:class:`~onboard.io.ports.Autopilot`), ENU/FLU outside.

    Args:
        url: MAVSDK connection URL, e.g. ``udpin://0.0.0.0:14540``.
        clock: wall clock (UNIX s) used to stamp telemetry snapshots.
    """

    def __init__(
        self,
        url: str,
        *,
        clock: Callable[[], float] = time.time,
        vision_std: tuple[float, float] | None = None,
        system_id: int = 1,
    ) -> None:
        """``vision_std``: the 1-σ (position [m], attitude [rad]) noise of the external
        vision sent by :meth:`forward_vision` (the team file's ``[vision]``); None:
        unknown (MAVLink's NaN covariance). ``system_id``: the vehicle's MAVLink system
        id, which this companion computer shares (component :data:`COMPANION_COMPONENT_ID`)."""
        if not url:
            raise ValueError("url: must not be empty")
        if not 1 <= system_id <= 254:
            raise ValueError(f"system_id: must be in 1..254, got {system_id!r}")
        self.system_id = system_id
        self._vision_covariance = _vision_covariance(vision_std)
        #: VISION_POSITION_ESTIMATE.reset_counter, the newest pose's time (forward_vision).
        self._vision_resets = 0
        self._vision_t_s: float | None = None
        self.url = url
        self._clock = clock
        self.stats = AutopilotStats()
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self._telemetry: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._mocap: Any = None
        self._param: Any = None
        self._info: Any = None
        self._offboard_native: Any = None
        self._mocap_native: Any = None
        self._tasks: list[asyncio.Task[None]] = []
        self._inflight: set[asyncio.Future[Any]] = set()
        self._closed = False
        self._connected = False
        # The snapshot's fields, each written by one subscription (loop thread only).
        self._position_m: FloatArray | None = None
        self._velocity_mps: FloatArray | None = None
        self._attitude: FloatArray | None = None
        # None until the autopilot has said: a service restarted in the air must
        # not take MAVSDK's initial "not in air" for a fact (it would rejoin IDLE).
        self._armed: bool | None = None
        self._in_air: bool | None = None
        self._flight_mode = "UNKNOWN"
        self._health: Any = None
        self._status_text: tuple[float, str] | None = None
        self._battery_pct: float | None = None
        self._battery_v: float | None = None
        self._updated_s = 0.0
        self._snapshot: VehicleTelemetry | None = None

    # --- lifecycle ----------------------------------------------------------------------

    async def connect(self, timeout_s: float) -> None:
        """Listen on :attr:`url`, discover the autopilot and start the subscriptions.

        Raises:
            AutopilotError: ``("connect", "TIMEOUT")`` when no autopilot shows
                up within ``timeout_s``, ``("connect", "CONNECTION_ERROR")`` when
                MAVSDK cannot open the URL. MAVSDK is destroyed again before
                any error leaves this method, and ``connect`` may be retried.
        """
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f"timeout_s: must be a finite number > 0, got {timeout_s!r}")
        if self._closed:
            raise RuntimeError("MavsdkAutopilot: closed; create a new one")
        if self._mavsdk is not None:
            raise RuntimeError("MavsdkAutopilot: connect() called twice")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        # a companion computer on its vehicle, not a ground station: PX4 judges its
        # data link to a ground station (NAV_DLL_ACT) by GCS heartbeats only
        config = Configuration.create_manual(self.system_id, COMPANION_COMPONENT_ID, True)
        mavsdk = self._mavsdk = Mavsdk(config)
        try:
            try:
                await mavsdk.add_any_connection(self.url)
            except MavsdkError as exc:
                raise AutopilotError("connect", "CONNECTION_ERROR") from exc
            self._check_not_closed()
            remaining = max(0.0, deadline - loop.time())
            system = await mavsdk.first_autopilot(timeout_s=remaining)
            self._check_not_closed()  # close() meanwhile also ends the wait with None
            if system is None:
                raise AutopilotError("connect", "TIMEOUT")
            self._system = system
            self._telemetry = TelemetryAsync(system)
            self._action = ActionAsync(system)
            self._offboard = OffboardAsync(system)
            self._mocap = MocapAsync(system)
            self._param = ParamAsync(system)
            self._info = InfoAsync(system)
            # vision timestamps (UNIX µs) reach PX4 in its own clock (TIMESYNC)
            await system.enable_timesync()
            self._offboard_native = _native(self._offboard)
            self._mocap_native = _native(self._mocap)
            if self._offboard_native is None or self._mocap_native is None:
                logger.warning(
                    "mavsdk %s hides its native plugins: setpoints go through the executor",
                    mavsdk_version,
                )
            self._connected = True
            self._start_subscriptions()
            system_id = await system.get_system_id()
        except BaseException:
            await self._teardown()
            raise
        logger.info("autopilot on %s: system %d discovered", self.url, system_id)

    def _check_not_closed(self) -> None:
        if self._closed:
            raise AutopilotError("connect", "CLOSED")

    def _start_subscriptions(self) -> None:
        tel = self._telemetry
        streams: list[tuple[str, Callable[[], AsyncIterator[Any]], Callable[[Any], None]]] = [
            ("connection", lambda: connection_states(self._system), self._on_connection),
            ("position_velocity_ned", tel.subscribe_position_velocity_ned, self._on_pv),
            ("attitude_quaternion", tel.subscribe_attitude_quaternion, self._on_attitude),
            ("armed", tel.subscribe_armed, self._on_armed),
            ("in_air", tel.subscribe_in_air, self._on_in_air),
            ("flight_mode", tel.subscribe_flight_mode, self._on_flight_mode),
            ("health", tel.subscribe_health, self._on_health),
            ("status_text", tel.subscribe_status_text, self._on_status_text),
            ("battery", tel.subscribe_battery, self._on_battery),
        ]
        for name, subscribe, on_item in streams:
            stats = self.stats.streams.setdefault(name, StreamStats())
            task = asyncio.create_task(
                supervise_stream(name, subscribe, on_item, stats), name=f"mavsdk:{name}"
            )
            self._tasks.append(task)

    async def close(self) -> None:
        """Stop the subscriptions and destroy MAVSDK. Idempotent; never raises."""
        self._closed = True
        await self._teardown()

    async def _teardown(self) -> None:
        """Cancel the subscriptions, let commands in flight end, destroy MAVSDK (always)."""
        self._connected = False
        tasks, self._tasks = self._tasks, []
        try:
            for task in tasks:
                task.cancel()
            if tasks:
                await asyncio.gather(*tasks, return_exceptions=True)
            inflight = [f for f in self._inflight if not f.done()]
            if inflight:
                logger.info("close: waiting for %d command(s) still in flight", len(inflight))
                await asyncio.wait(inflight, timeout=CLOSE_COMMAND_WAIT_S)
        finally:
            mavsdk, self._mavsdk = self._mavsdk, None
            self._system = self._telemetry = self._action = None
            self._offboard = self._mocap = self._offboard_native = self._mocap_native = None
            self._param = self._info = None
            if mavsdk is not None:
                try:
                    mavsdk.destroy()
                except Exception:
                    logger.exception("close: destroying MAVSDK failed")
                else:
                    logger.info("autopilot on %s: closed", self.url)

    # --- state --------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """True while MAVSDK sees heartbeats (it gives up after 3 s without)."""
        return self._connected

    def telemetry(self) -> VehicleTelemetry | None:
        """The newest snapshot (ENU/FLU), or None before position, attitude, the armed
        state and the landed state have all been reported.

        ``t_s`` is the wall time of the newest update of any field; the arrays
        are read-only. ``healthy`` means gyro, accelerometer and magnetometer
        ok and local position ok, and — while disarmed — the pre-arm checks
        pass (``is_armable``). ``battery_pct`` / ``battery_v`` are the newest battery
        report (None until one arrives, or when the autopilot does not know).
        """
        if self._snapshot is None:
            missing = (self._position_m, self._velocity_mps, self._attitude, self._armed)
            if any(x is None for x in missing) or self._in_air is None:
                return None
            assert self._position_m is not None and self._velocity_mps is not None
            assert self._attitude is not None and self._armed is not None
            self._snapshot = VehicleTelemetry(
                t_s=self._updated_s,
                position_m=_read_only(self._position_m),
                velocity_mps=_read_only(self._velocity_mps),
                attitude=_read_only(self._attitude),
                armed=self._armed,
                in_air=self._in_air,
                flight_mode=self._flight_mode,
                healthy=self._healthy(),
                status_text=self._status_text,
                battery_pct=self._battery_pct,
                battery_v=self._battery_v,
            )
        return self._snapshot

    def _healthy(self) -> bool:
        h = self._health
        if h is None:
            return False
        sensors = bool(
            h.is_gyrometer_calibration_ok
            and h.is_accelerometer_calibration_ok
            and h.is_magnetometer_calibration_ok
            and h.is_local_position_ok
        )
        return sensors and (self._armed or bool(h.is_armable))

    def _touch(self) -> None:
        self._updated_s = self._clock()
        self._snapshot = None

    def _on_connection(self, connected: bool) -> None:
        if connected == self._connected:
            return
        self._connected = connected
        if connected:
            logger.info("autopilot on %s: link restored", self.url)
        else:
            self.stats.link_losses += 1
            logger.warning("autopilot on %s: link lost (no heartbeats)", self.url)

    def _on_pv(self, pv: Any) -> None:
        p, v = pv.position, pv.velocity
        position = frames.ned_to_enu((p.north_m, p.east_m, p.down_m))
        velocity = frames.ned_to_enu((v.north_m_s, v.east_m_s, v.down_m_s))
        self._position_m, self._velocity_mps = position, velocity
        self._touch()

    def _on_attitude(self, q: Any) -> None:
        self._attitude = frames.quat_ned_frd_to_enu_flu((q.w, q.x, q.y, q.z))
        self._touch()

    def _on_armed(self, armed: bool) -> None:
        armed = bool(armed)
        if armed != self._armed:
            logger.info("autopilot on %s: %s", self.url, "armed" if armed else "disarmed")
        self._armed = armed
        self._touch()

    def _on_in_air(self, in_air: bool) -> None:
        self._in_air = bool(in_air)
        self._touch()

    def _on_flight_mode(self, mode: Any) -> None:
        name = str(getattr(mode, "name", mode))
        if name != self._flight_mode:
            logger.info("autopilot on %s: flight mode %s", self.url, name)
        self._flight_mode = name
        self._touch()

    def _on_status_text(self, status: Any) -> None:
        """PX4's messages (why it refused a command, changed mode, failsafe): logged, and
        the newest kept for the snapshot. Not telemetry: ``t_s`` is left alone."""
        severity = str(getattr(getattr(status, "type", None), "name", "INFO"))
        text = " ".join(str(getattr(status, "text", "")).split())[:200]
        level = logging.WARNING if severity in _WARNING_SEVERITIES else logging.INFO
        logger.log(level, "autopilot on %s says: %s %s", self.url, severity, text)
        self._status_text = (self._clock(), f"{severity} {text}")
        self._snapshot = None

    def _on_battery(self, battery: Any) -> None:
        """MAVSDK's battery (BATTERY_STATUS, else SYS_STATUS). In ``mavsdk`` 4.1 (checked
        against a raw BATTERY_STATUS) ``remaining_percent`` is the MAVLink value as is,
        0..100, and -1 ("unknown") passes through; NaN or out of range → None. Like the
        status text it leaves ``t_s`` alone: a 1 Hz housekeeping stream must not make
        stale kinematics look fresh."""
        self._battery_pct = _in_range(getattr(battery, "remaining_percent", None), 0.0, 100.0)
        volts = _in_range(getattr(battery, "voltage_v", None), 0.0, _MAX_BATTERY_V)
        self._battery_v = volts if volts else None  # 0 V: MAVLink's "no voltage"
        self._snapshot = None

    def _on_health(self, health: Any) -> None:
        self._health = health
        self._touch()

    # --- commands -----------------------------------------------------------------------

    async def _command(self, call: str, make: Callable[[], Awaitable[Any]]) -> None:
        """Run one acknowledged MAVSDK command (:meth:`_query`), logged."""
        if self._system is None:
            raise AutopilotError(call, NO_SYSTEM)
        try:
            await self._query(call, make)
        except AutopilotError as exc:
            logger.warning("autopilot on %s: %s refused: %s", self.url, call, exc.result)
            raise
        logger.info("autopilot on %s: %s accepted", self.url, call)

    def _command_done(self, task: asyncio.Future[Any]) -> None:
        self._inflight.discard(task)
        if not task.cancelled():
            task.exception()  # retrieved here too, for callers that were cancelled

    async def arm(self) -> None:
        """Arm the motors (the autopilot's pre-arm checks apply)."""
        await self._command("arm", lambda: self._action.arm())

    async def disarm(self) -> None:
        """Disarm; the autopilot refuses in the air (use :meth:`kill`)."""
        await self._command("disarm", lambda: self._action.disarm())

    async def kill(self) -> None:
        """Cut the motors now, on the ground or in the air (MAVSDK ``kill``)."""
        await self._command("kill", lambda: self._action.kill())

    async def start_offboard(self) -> None:
        """Switch to offboard; :meth:`set_setpoint` must have been called before."""
        await self._command("start_offboard", lambda: self._offboard.start())

    async def hold(self) -> None:
        """Stop streaming setpoints and switch to the autopilot's position hold.

        MAVSDK's ``offboard.stop()`` does both (it is a plain HOLD request when
        offboard was not active); streaming restarts with the next setpoint.
        """
        await self._command("hold", lambda: self._offboard.stop())

    async def land(self) -> None:
        """Land where the vehicle is; the autopilot disarms after touchdown."""
        await self._command("land", lambda: self._action.land())

    async def read_param(self, name: str, integer: bool) -> float:
        """One parameter through MAVSDK's Param plugin (PARAM_REQUEST_READ).

        Raises:
            AutopilotError: ``("param NAME", result)``: not connected (NO_SYSTEM),
                the autopilot has no such parameter (DOES_NOT_EXIST), another type
                (WRONG_TYPE), no answer (TIMEOUT).
        """
        call = f"param {name}"
        if self._param is None:
            raise AutopilotError(call, NO_SYSTEM)
        read = self._param.get_param_int if integer else self._param.get_param_float
        value = await self._query(call, lambda: read(name))
        return float(value)

    async def identity(self) -> AutopilotIdentity:
        """The autopilot's system id (heartbeats) and flight software version
        (AUTOPILOT_VERSION, MAVSDK's Info plugin).

        Raises:
            AutopilotError: ``("identity", result)`` when not connected or the
                autopilot has not sent its version.
        """
        if self._system is None or self._info is None:
            raise AutopilotError("identity", NO_SYSTEM)
        version = await self._query("identity", lambda: self._info.get_version())
        system_id = int(await self._system.get_system_id())
        return AutopilotIdentity(
            system_id,
            (
                int(version.flight_sw_major),
                int(version.flight_sw_minor),
                int(version.flight_sw_patch),
            ),
        )

    async def _query(self, call: str, make: Callable[[], Awaitable[T]]) -> T:
        """Run one MAVSDK call that waits for an answer; its errors become
        :class:`AutopilotError`.

        The call runs in its own task so that a caller giving up (cancelled)
        does not leave a native call behind that :meth:`close` cannot see.
        """
        task = asyncio.ensure_future(make())
        self._inflight.add(task)
        task.add_done_callback(self._command_done)
        try:
            return await asyncio.shield(task)
        except MavsdkError as exc:
            raise AutopilotError(call, _result_name(exc)) from exc

    async def set_setpoint(
        self,
        position_m: FloatArray,
        velocity_mps: FloatArray,
        acceleration_mps2: FloatArray,
        yaw_rad: float,
    ) -> None:
        """Stream one position + velocity + acceleration setpoint (world ENU, ENU yaw).

        MAVSDK resends the newest setpoint every 50 ms until the next one. The
        call returns as soon as the datagram is queued (no acknowledgement).

        Raises:
            ValueError: a non-finite or malformed input (nothing is sent).
            AutopilotError: not connected yet / closed, or MAVSDK refused.
        """
        p = _vector3("position_m", position_m)
        v = _vector3("velocity_mps", velocity_mps)
        a = _vector3("acceleration_mps2", acceleration_mps2)
        yaw = _finite_float("yaw_rad", yaw_rad)
        if self._offboard is None:
            raise AutopilotError("set_setpoint", NO_SYSTEM)
        n, e, d = (float(x) for x in frames.enu_to_ned(p))
        vn, ve, vd = (float(x) for x in frames.enu_to_ned(v))
        an, ae, ad = (float(x) for x in frames.enu_to_ned(a))
        yaw_deg = math.degrees(frames.yaw_enu_to_ned(yaw))
        args = (
            PositionNedYaw(n, e, d, yaw_deg),
            VelocityNedYaw(vn, ve, vd, yaw_deg),
            AccelerationNed(an, ae, ad),
        )
        try:
            if self._offboard_native is not None:
                self._offboard_native.set_position_velocity_acceleration_ned(*args)
            else:
                await self._offboard.set_position_velocity_acceleration_ned(*args)
        except MavsdkError as exc:
            raise AutopilotError("set_setpoint", _result_name(exc)) from exc
        self.stats.setpoints += 1

    async def forward_vision(self, t_s: float, position_m: ArrayLike, attitude: ArrayLike) -> None:
        """Send the drone's own MoCap pose to the autopilot as external vision.

        MAVSDK's Mocap plugin sends VISION_POSITION_ESTIMATE: NED position,
        roll/pitch/yaw of the FRD body in NED, the sample time in PX4's clock (the
        capture time goes to MAVSDK on the system clock, UNIX µs, and its timesync,
        enabled at :meth:`connect`, maps that into PX4's boot time: PX4 fuses the pose
        at its capture instant, EKF2_EV_DELAY aside), the diagonal
        covariance of ``vision_std`` (else unknown: NaN first element) and a reset
        counter that goes up by one (mod 256) when a pose comes more than
        :data:`VISION_RESET_GAP_S` after the previous one or not after it at all:
        the MoCap source restarted or lost the body, and PX4 should reset its
        vision fusion rather than take the jump as an innovation. Real indoor PX4
        set-ups fuse it (EKF2_EV_CTRL); the service calls this at the MoCap rate
        when forwarding is enabled. Not part of :class:`~onboard.io.ports.Autopilot`.

        Args:
            t_s: sample time (UNIX s, the shared clock), > 0.
            position_m: position, world ENU.
            attitude: quaternion ``[w, x, y, z]``, body FLU → world ENU.

        Raises:
            ValueError: a non-finite or malformed input (nothing is sent).
            AutopilotError: not connected (``NO_SYSTEM``) or MAVSDK refused.
        """
        t = _finite_float("t_s", t_s)
        if t <= 0.0:
            raise ValueError(f"t_s: must be a finite time > 0, got {t_s!r}")
        p_ned = frames.enu_to_ned(_vector3("position_m", position_m))
        q = np.asarray(attitude, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise ValueError(f"attitude: expected a finite [w, x, y, z], got {q.tolist()}")
        roll, pitch, yaw = frames.euler_from_quat(frames.quat_enu_flu_to_ned_frd(q))
        if self._mocap is None:
            raise AutopilotError("forward_vision", NO_SYSTEM)
        last = self._vision_t_s
        if last is not None and not 0.0 < t - last <= VISION_RESET_GAP_S:
            self._vision_resets = (self._vision_resets + 1) % 256
        self._vision_t_s = t
        # MAVSDK takes the sample time on this computer's system clock (UNIX µs; measured:
        # its timesync offset is PX4's clock minus the system clock) and shifts it into
        # PX4's; ``t`` is on the service's clock, which may be shifted (tests)
        system_s = time.time() - (self._clock() - t)
        estimate = VisionPositionEstimate(
            time_usec=max(1, round(system_s * 1e6)),
            position_body=PositionBody(float(p_ned[0]), float(p_ned[1]), float(p_ned[2])),
            angle_body=AngleBody(roll, pitch, yaw),
            pose_covariance=Covariance(list(self._vision_covariance)),
            reset_counter=self._vision_resets,
        )
        try:
            if self._mocap_native is not None:
                self._mocap_native.set_vision_position_estimate(estimate)
            else:
                await self._mocap.set_vision_position_estimate(estimate)
        except MavsdkError as exc:
            raise AutopilotError("forward_vision", _result_name(exc)) from exc
        self.stats.vision_poses += 1


def _vision_covariance(std: tuple[float, float] | None) -> tuple[float, ...]:
    """MAVLink's 21-element pose covariance for 1-σ (position, attitude) noise; NaN first
    when unknown."""
    if std is None:
        return (math.nan,)
    p, a = std
    if not (math.isfinite(p) and p > 0 and math.isfinite(a) and a > 0):
        raise ValueError(f"vision_std: must be two finite values > 0, got {std!r}")
    out = [0.0] * 21
    for k, index in enumerate(_DIAGONAL):
        out[index] = (p if k < 3 else a) ** 2
    return tuple(out)
