"""Shared test fixtures: free loopback ports, a point-mass stand-in vehicle, and
an in-process fake-PX4 SITL running on a background event loop.

The point mass is a **test double** of :class:`sitl.plants.vehicle.SimVehicle`, used
only to exercise the autopilot protocol before (and independently of) the
MuJoCo world: a double integrator that tracks setpoints with a PD law, on the
ground when z ≤ 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import pytest

from onboard.core.quaternion import from_rotation_matrix
from sitl.plants.vehicle import Setpoint, VehicleState
from sitl.testbed.stack import free_port

T = TypeVar("T")
GRAVITY_MPS2 = 9.81

#: The test tiers, one folder each: pure logic; in-process buses and plants; processes.
TIERS = ("unit", "component", "system")


# --- ports ------------------------------------------------------------------------------


def free_udp_port(count: int = 1) -> int:
    """First of ``count`` consecutive free UDP ports on loopback."""
    return free_port(socket.SOCK_DGRAM, count)


def free_tcp_port() -> int:
    """A free TCP port on loopback."""
    return free_port(socket.SOCK_STREAM)


@pytest.fixture
def udp_port() -> int:
    return free_udp_port()


@pytest.fixture
def tcp_port() -> int:
    return free_tcp_port()


# --- point-mass stand-in vehicle --------------------------------------------------------


class PointMassVehicle:
    """Test double of a drone: a point mass tracking :class:`Setpoint` with a PD law.

    Armed, the commanded acceleration is ``kp (p_sp - p) + kd (v_sp - v) + a_ff``
    (missing parts drop out), clipped to ``a_max``. The attitude is synthetic:
    body z along the thrust direction (a + g), heading following the yaw
    setpoint at a limited rate — enough to exercise the attitude conversions.
    """

    def __init__(
        self,
        index: int,
        position_m: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        kp: float = 9.0,
        kd: float = 6.0,
        a_max_mps2: float = 8.0,
        yaw_rate_max_radps: float = 2.0,
    ) -> None:
        self._index = index
        self.p = np.array(position_m, dtype=float)
        self.v = np.zeros(3)
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.a_cmd = np.zeros(3)
        self.t = 0.0
        self.armed = False
        self.setpoint = Setpoint()
        self.setpoints_received = 0
        self.kp, self.kd, self.a_max = kp, kd, a_max_mps2
        self.yaw_rate_max = yaw_rate_max_radps

    @property
    def index(self) -> int:
        return self._index

    def set_armed(self, armed: bool) -> None:
        self.armed = armed

    def set_setpoint(self, setpoint: Setpoint) -> None:
        self.setpoint = setpoint
        self.setpoints_received += 1

    @property
    def on_ground(self) -> bool:
        return bool(self.p[2] <= 1e-6)

    def state(self) -> VehicleState:
        return VehicleState(
            t_s=self.t,
            position_m=self.p.copy(),
            velocity_mps=self.v.copy(),
            attitude=self._attitude(),
            body_rates_radps=np.array([0.0, 0.0, self.yaw_rate]),
            on_ground=self.on_ground,
        )

    def step(self, dt_s: float) -> None:
        a = np.array([0.0, 0.0, -GRAVITY_MPS2])
        self.yaw_rate = 0.0
        if self.armed:
            sp = self.setpoint
            cmd = np.zeros(3)
            if sp.position_m is not None:
                cmd += self.kp * (np.asarray(sp.position_m) - self.p)
            if sp.velocity_mps is not None:
                cmd += self.kd * (np.asarray(sp.velocity_mps) - self.v)
            elif sp.position_m is not None:
                cmd -= self.kd * self.v
            if sp.acceleration_mps2 is not None:
                cmd += np.asarray(sp.acceleration_mps2)
            norm = float(np.linalg.norm(cmd))
            if norm > self.a_max:
                cmd *= self.a_max / norm
            self.a_cmd = cmd
            a = cmd
            if sp.yaw_rad is not None:
                err = math.atan2(math.sin(sp.yaw_rad - self.yaw), math.cos(sp.yaw_rad - self.yaw))
                self.yaw_rate = max(-self.yaw_rate_max, min(self.yaw_rate_max, 5.0 * err))
                self.yaw += self.yaw_rate * dt_s
        else:
            self.a_cmd = np.zeros(3)
        self.v = self.v + a * dt_s
        self.p = self.p + self.v * dt_s
        if self.p[2] <= 0.0:  # ground contact: no penetration, no sliding
            self.p[2] = 0.0
            if self.v[2] < 0.0:
                self.v = np.zeros(3)
        self.t += dt_s

    def _attitude(self) -> np.ndarray:
        thrust = self.a_cmd + np.array([0.0, 0.0, GRAVITY_MPS2])
        if not self.armed or np.linalg.norm(thrust) < 1e-6 or self.on_ground:
            thrust = np.array([0.0, 0.0, 1.0])
        zb = thrust / np.linalg.norm(thrust)
        xc = np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])
        yb = np.cross(zb, xc)
        yb /= np.linalg.norm(yb)
        xb = np.cross(yb, zb)
        return from_rotation_matrix(np.column_stack([xb, yb, zb]))


class PointMassWorld:
    """A :class:`sitl.px4.realtime.Plant` of point-mass vehicles (test double of the world)."""

    def __init__(self, n_vehicles: int = 1, dt_s: float = 0.002, spacing_m: float = 2.0) -> None:
        self.vehicles = tuple(
            PointMassVehicle(i, (spacing_m * i, 0.0, 0.0)) for i in range(n_vehicles)
        )
        self._dt = dt_s
        self._t = 0.0

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def timestep_s(self) -> float:
        return self._dt

    def step(self, n_steps: int) -> None:
        for _ in range(n_steps):
            for v in self.vehicles:
                v.step(self._dt)
            self._t += self._dt


# --- in-process SITL on a background loop -----------------------------------------------


@dataclass
class SitlHandle:
    """A running fake-PX4 SITL: world, service, and a way to run code on its loop."""

    world: PointMassWorld
    service: Any  # sitl.px4.service.AutopilotService
    base_port: int
    loop: asyncio.AbstractEventLoop

    def call(self, fn: Callable[[], T], timeout_s: float = 5.0) -> T:
        """Run ``fn`` on the SITL loop thread and return its result."""
        fut: Future[T] = Future()

        def run() -> None:
            try:
                fut.set_result(fn())
            except BaseException as exc:
                fut.set_exception(exc)

        self.loop.call_soon_threadsafe(run)
        return fut.result(timeout=timeout_s)


@pytest.fixture
def start_sitl() -> Iterator[Callable[..., SitlHandle]]:
    """Factory: ``start_sitl(n_vehicles=1, config=None, realtime_factor=1.0, params=None)``
    (``params``: PX4 parameters every vehicle boots with).

    Runs the point-mass world and an AutopilotService on a background event
    loop, with a free UDP base port. Everything is stopped at teardown, even
    when the test fails.
    """
    from sitl.px4.realtime import run_realtime
    from sitl.px4.service import AutopilotService

    started: list[tuple[threading.Thread, asyncio.AbstractEventLoop, asyncio.Event]] = []

    def start(
        n_vehicles: int = 1,
        config: Any = None,
        realtime_factor: float = 1.0,
        params: Mapping[str, float] | None = None,
    ) -> SitlHandle:
        world = PointMassWorld(n_vehicles)
        base_port = free_udp_port(n_vehicles)
        loop = asyncio.new_event_loop()
        ready: Future[SitlHandle] = Future()
        stop_holder: list[asyncio.Event] = []

        async def main() -> None:
            stop = asyncio.Event()
            stop_holder.append(stop)
            service = AutopilotService(
                world.vehicles,
                lambda: world.time_s,
                base_port=base_port,
                config=config,
                params=None if params is None else [params] * n_vehicles,
            )
            try:
                await service.start()
                ready.set_result(SitlHandle(world, service, base_port, loop))
                await run_realtime(world, service.tick, stop, realtime_factor=realtime_factor)
            except BaseException as exc:
                if not ready.done():
                    ready.set_exception(exc)
                raise
            finally:
                service.close()

        def thread_main() -> None:
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(main())
            finally:
                loop.close()

        thread = threading.Thread(target=thread_main, name="sitl", daemon=True)
        thread.start()
        handle = ready.result(timeout=10.0)
        started.append((thread, loop, stop_holder[0]))
        return handle

    try:
        yield start
    finally:
        for thread, loop, stop in started:
            if not loop.is_closed():
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(stop.set)
            thread.join(timeout=10.0)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Every test is marked with its tier, the folder it lives in (``pytest -m unit``)."""
    for item in items:
        tier = item.path.parent.name
        if tier in TIERS:
            item.add_marker(getattr(pytest.mark, tier))
