"""N fake PX4 autopilots over UDP: one core, endpoint and socket per vehicle.

Vehicle i gets MAVLink system id i+1 (unless its boot MAV_SYS_ID says otherwise)
and sends to ``host:(base_port + i)`` (PX4 SITL convention). Call
:meth:`AutopilotService.tick` with the simulation time after every batch of
physics steps (see :mod:`sitl.px4.realtime`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from sitl.plants.vehicle import SimVehicle
from sitl.px4.autopilot import AutopilotConfig, AutopilotCore
from sitl.px4.frames import GeodeticOrigin
from sitl.px4.mavlink_link import MavlinkEndpoint, UdpLink

logger = logging.getLogger(__name__)

DEFAULT_BASE_PORT = 14540


@dataclass(frozen=True)
class VehicleEndpointInfo:
    """Where vehicle ``index`` talks MAVLink."""

    index: int
    system_id: int
    target: tuple[str, int]
    local: tuple[str, int]


class AutopilotService:
    """The autopilots of a whole team, on one asyncio loop."""

    def __init__(
        self,
        vehicles: Sequence[SimVehicle],
        clock: Callable[[], float],
        *,
        base_port: int = DEFAULT_BASE_PORT,
        host: str = "127.0.0.1",
        config: AutopilotConfig | None = None,
        origin: GeodeticOrigin | None = None,
        targets: Sequence[str] | None = None,
        params: Sequence[Mapping[str, float]] | None = None,
    ) -> None:
        """``params``: per vehicle, PX4 parameter values at boot (``--param``); a
        vehicle's MAV_SYS_ID defaults to its index + 1."""
        if not 1 <= base_port <= 65535 - len(vehicles):
            raise ValueError(
                f"base_port: must leave room for {len(vehicles)} ports, got {base_port}"
            )
        if params is not None and len(params) != len(vehicles):
            raise ValueError(
                f"params: need one mapping per vehicle ({len(vehicles)}), got {len(params)}"
            )
        if targets is not None and len(targets) != len(vehicles):
            raise ValueError(
                f"targets: need one host per vehicle ({len(vehicles)}), got {len(targets)}"
            )
        self._clock = clock
        self._host = host
        #: Per vehicle, the host its MAVLink goes to (default: ``host``, where the sockets bind).
        self._targets = list(targets) if targets is not None else [host] * len(vehicles)
        self._base_port = base_port
        now = clock()
        self.cores = [AutopilotCore(v, config, now_s=now) for v in vehicles]
        self.endpoints = [
            MavlinkEndpoint(
                core,
                system_id=i + 1,
                origin=origin,
                boot_s=now,
                params=None if params is None else params[i],
            )
            for i, core in enumerate(self.cores)
        ]
        self.links: list[UdpLink] = []

    async def start(self) -> list[VehicleEndpointInfo]:
        """Open the UDP sockets; returns where each vehicle talks."""
        infos = []
        try:
            for i, endpoint in enumerate(self.endpoints):
                target = (self._targets[i], self._base_port + i)
                link = await UdpLink.open(endpoint, target, self._clock, bind_host=self._host)
                self.links.append(link)
                infos.append(VehicleEndpointInfo(i, endpoint.system_id, target, link.local_address))
        except BaseException:
            self.close()
            raise
        return infos

    def tick(self, now_s: float) -> None:
        """Advance every autopilot and send the telemetry that is due."""
        for core in self.cores:
            core.tick(now_s)
        for link in self.links:
            link.poll()

    def close(self) -> None:
        for link in self.links:
            link.close()
        self.links.clear()
