"""The real-time stepper of the SITL (sitl.px4.realtime): a stall is dropped, not repaid."""

from __future__ import annotations

import asyncio

from sitl.px4.realtime import run_realtime


class _Clock:
    """A fake monotonic clock that the stalling plant advances."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class _StallingPlant:
    """A plant whose steps take no time, except one that stalls the clock for 0.6 s."""

    timestep_s = 0.001

    def __init__(self, clock: _Clock) -> None:
        self.time_s = 0.0
        self.clock = clock
        self.stalled = False

    def step(self, n_steps: int) -> None:
        self.time_s += n_steps * self.timestep_s
        if not self.stalled and self.time_s > 0.2:
            self.stalled = True
            self.clock.now += 0.6  # a starved machine


def test_a_stall_is_dropped_and_the_stamps_move_on_with_it() -> None:
    clock = _Clock()
    plant = _StallingPlant(clock)
    stop = asyncio.Event()
    skipped: list[float] = []
    sim_vs_wall: list[float] = []
    wall0 = clock.now

    def on_tick(sim_s: float) -> None:
        # sim time, shifted by what was dropped, against elapsed wall time
        sim_vs_wall.append(sim_s + sum(skipped) - (clock.now - wall0))
        clock.now += 0.004
        if clock.now - wall0 > 1.5:
            stop.set()

    asyncio.run(
        run_realtime(plant, on_tick, stop, clock=clock, max_lag_s=0.25, on_skip=skipped.append)
    )
    assert plant.stalled
    assert len(skipped) == 1 and 0.5 < skipped[0] < 0.7
    # the simulation never runs ahead of real time, and stays within a few steps of it
    # once the stall is dropped (sim + dropped = wall)
    assert max(sim_vs_wall) < 0.01
    assert abs(sim_vs_wall[-1]) < 0.01
    assert plant.time_s < clock.now - wall0
