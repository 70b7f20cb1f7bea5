"""The onboard service's IO boundaries, as small protocols (docs/design.md §10).

The service logic talks only to these; the real adapters are
:mod:`onboard.io.mavsdk_autopilot` (MAVSDK ≥ 4, asyncio) and
:mod:`onboard.io.bus.zenoh` (eclipse-zenoh), and the in-process twins used in
lockstep tests live beside them. Everything crossing these protocols is ENU /
FLU and SI (docs/design.md §2); NED exists only inside the MAVSDK adapter.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VehicleTelemetry:
    """The newest vehicle state the autopilot reported (world ENU, body FLU)."""

    #: Wall-clock time (UNIX s) at which this snapshot was assembled.
    t_s: float
    position_m: FloatArray
    velocity_mps: FloatArray
    #: Attitude [w, x, y, z], body FLU → world ENU.
    attitude: FloatArray
    armed: bool
    in_air: bool
    #: The autopilot's flight mode as MAVSDK names it (e.g. "OFFBOARD", "HOLD").
    flight_mode: str
    #: Health as the autopilot reports it (local position ok, armable, ...).
    healthy: bool
    #: The autopilot's newest message (MAVLink STATUSTEXT): wall-clock time of its
    #: arrival (UNIX s) and "SEVERITY text"; None before the first.
    status_text: tuple[float, str] | None = None
    #: Battery charge as the autopilot estimates it, 0..100 %; None before the first
    #: report or when the autopilot does not know (MAVLink's -1).
    battery_pct: float | None = None
    #: Battery (pack) voltage [V]; None before the first report or when unknown.
    battery_v: float | None = None


@dataclass(frozen=True)
class AutopilotIdentity:
    """Who the autopilot is (pre-flight, docs/px4-setup.md)."""

    #: Its MAVLink system id (from its heartbeats).
    system_id: int
    #: Its flight software version (major, minor, patch), from AUTOPILOT_VERSION.
    version: tuple[int, int, int]


class AutopilotError(RuntimeError):
    """A command the autopilot refused or that failed; ``call`` names the command."""

    def __init__(self, call: str, result: str) -> None:
        super().__init__(f"{call}: {result}")
        self.call = call
        self.result = result


class Autopilot(Protocol):
    """One vehicle's autopilot (PX4 over MAVLink in flight and in SITL)."""

    async def connect(self, timeout_s: float) -> None:
        """Discover the vehicle and start the telemetry subscriptions."""

    @property
    def connected(self) -> bool:
        """True while heartbeats arrive."""

    def telemetry(self) -> VehicleTelemetry | None:
        """The newest telemetry snapshot (None before the first one)."""

    async def arm(self) -> None: ...

    async def disarm(self) -> None: ...

    async def kill(self) -> None:
        """Cut the motors now (ABORT on the ground, or an emergency)."""

    async def set_setpoint(
        self,
        position_m: FloatArray,
        velocity_mps: FloatArray,
        acceleration_mps2: FloatArray,
        yaw_rad: float,
    ) -> None:
        """Stream one position+velocity+acceleration setpoint (ENU, yaw ENU)."""

    async def start_offboard(self) -> None:
        """Switch to offboard; a setpoint must already stream."""

    async def hold(self) -> None:
        """The autopilot's own position hold (leaves offboard)."""

    async def land(self) -> None: ...

    async def forward_vision(
        self, t_s: float, position_m: FloatArray, attitude: FloatArray
    ) -> None:
        """The drone's own MoCap pose (ENU, [w,x,y,z] FLU→ENU) as external vision."""

    async def read_param(self, name: str, integer: bool) -> float:
        """One parameter's value (an INT32 one when ``integer``); AutopilotError
        ``("param NAME", result)`` when the autopilot does not answer or has none."""

    async def identity(self) -> AutopilotIdentity:
        """System id and version; AutopilotError ``("identity", result)`` if unknown."""

    async def close(self) -> None: ...


#: Called (in the event loop's thread) with the key and payload of a sample.
SampleHandler = Callable[[str, bytes], None]
#: Answers a query's payload with the reply payload.
QueryHandler = Callable[[bytes], Awaitable[bytes]]
#: Called with a liveliness token's key and whether it is alive.
LivelinessHandler = Callable[[str, bool], None]


class Subscription(Protocol):
    def close(self) -> None: ...


class Bus(Protocol):
    """Publish/subscribe and queries between team members (Zenoh, docs/design.md §6).

    Handlers always run in the event loop's thread; an adapter whose library
    calls back on other threads hands samples over without blocking.
    """

    def publish(self, key: str, payload: bytes) -> None:
        """Send without blocking the caller."""

    def subscribe(self, key_expr: str, handler: SampleHandler) -> Subscription: ...

    def serve(self, key: str, handler: QueryHandler) -> Subscription:
        """Answer queries on ``key`` (the command queryable)."""

    async def query(self, key_expr: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """Ask every queryable matching ``key_expr``; their replies."""

    async def wait_serving(self, key: str, timeout_s: float) -> bool:
        """Wait until a queryable for ``key`` is known to this member; False after
        ``timeout_s``."""

    def liveliness(self, key: str) -> Subscription:
        """Declare a liveliness token (presence) until closed."""

    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> Subscription:
        """Call ``handler(key, alive)`` as tokens matching ``key_expr`` appear and go."""

    async def close(self) -> None: ...


class Clock(Protocol):
    """Shared wall-clock time (docs/design.md §2: members' clocks are synced)."""

    def time(self) -> float:
        """UNIX seconds."""

    async def sleep_until(self, t_s: float) -> None:
        """Return at (or just after) wall time ``t_s``."""
