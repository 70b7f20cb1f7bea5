"""Run a stepped plant in (scaled) real time from one monotonic clock.

The plant (:class:`sitl.plants.world.World`, or a test double) advances in whole physics
steps; after each batch of steps ``on_tick(sim_time_s)`` runs (autopilots,
telemetry, MoCap). Everything lives on one asyncio loop, so the plant, the
autopilots and the UDP links never need locks.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from typing import Protocol

logger = logging.getLogger(__name__)


class Plant(Protocol):
    """A simulation that advances in fixed physics steps."""

    @property
    def time_s(self) -> float:
        """Simulation time [s]."""

    @property
    def timestep_s(self) -> float:
        """Physics step [s]."""

    def step(self, n_steps: int) -> None:
        """Advance ``n_steps`` physics steps."""


#: The simulation drops time once it is this far behind real time [sim s]: its
#: MoCap stamps follow it, and an agent counts a sample fresh only if it handles it
#: within 0.1 s of its capture, so a world lagging by more is one the agents cannot
#: fly on. Dropping sooner is worse: every drop makes the world run slower than the
#: clock the agents plan in, and at 0.02 s a starved machine dropped 3-9 % of each
#: flight and the circle broke up (docs/results.md, 2026-12-22).
MAX_LAG_S = 0.05


async def run_realtime(
    plant: Plant,
    on_tick: Callable[[float], None],
    stop: asyncio.Event,
    *,
    realtime_factor: float = 1.0,
    tick_hz: float = 250.0,
    max_lag_s: float = MAX_LAG_S,
    clock: Callable[[], float] = time.monotonic,
    on_skip: Callable[[float], None] | None = None,
) -> None:
    """Step ``plant`` so that sim time follows ``realtime_factor`` × wall time, until ``stop``.

    If the plant cannot keep up by more than ``max_lag_s`` (sim seconds), the
    missing time is dropped (with a warning) rather than caught up in a burst:
    the simulation resumes one step later, and ``on_skip(dropped_sim_s)`` lets
    whoever maps sim time to wall time (the MoCap stamps) move on with it.
    """
    if not (math.isfinite(realtime_factor) and realtime_factor > 0.0):
        raise ValueError(f"realtime_factor: must be > 0, got {realtime_factor!r}")
    if not tick_hz > 0.0:
        raise ValueError(f"tick_hz: must be > 0, got {tick_hz!r}")
    dt = plant.timestep_s
    period = 1.0 / tick_hz
    wall0, sim0 = clock(), plant.time_s
    sim0_start = sim0
    last_warning = -math.inf
    on_tick(plant.time_s)
    next_tick = wall0 + period
    while not stop.is_set():
        now = clock()
        target = sim0 + realtime_factor * (now - wall0)
        lag = target - plant.time_s
        if lag > max_lag_s:
            if now - last_warning > 5.0:
                logger.warning("simulation %.3f s behind real time; dropping it", lag)
                last_warning = now
            dropped = lag - dt
            sim0 -= dropped
            target = sim0 + realtime_factor * (now - wall0)
            lag = target - plant.time_s
            if on_skip is not None:
                on_skip(dropped)
        n_steps = math.floor(lag / dt + 1e-9)
        if n_steps > 0:
            plant.step(n_steps)
        on_tick(plant.time_s)
        next_tick += period
        delay = next_tick - clock()
        if delay < -period:  # late by more than a tick: do not try to catch up ticks
            next_tick = clock() + period
            delay = period
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=max(0.0, delay))
    logger.info(
        "ran %.2f sim s in %.2f wall s (%.2f sim s dropped)",
        plant.time_s - sim0_start,
        clock() - wall0,
        sim0_start - sim0,
    )
