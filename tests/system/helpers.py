"""Shared waits of the system tests (a running :class:`~sitl.testbed.stack.Stack`)."""

from __future__ import annotations

import time

from groundstation import commands
from onboard.io.bus.zenoh import ZenohBus
from onboard.io.zenoh_config import load_config
from sitl.testbed.stack import Stack


async def wait_all_idle(stack: Stack, timeout_s: float, *, watched: bool = True) -> None:
    """Until every agent is IDLE (its autopilot connected) and, with ``watched``, hears
    a ground station; TimeoutError naming the modes otherwise."""
    team = stack.team
    deadline = time.monotonic() + timeout_s
    async with ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus:
        while True:
            statuses = await commands.collect_statuses(bus, team, 0.3)
            modes = {i: s.mode for i, s in statuses.items()}
            heard = all(s.health.get("ground_station") for s in statuses.values())
            idle = len(modes) == team.n_robots and set(modes.values()) == {"IDLE"}
            if idle and (heard or not watched):
                return
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"agents not IDLE{' hearing a ground station' if watched else ''} "
                    f"after {timeout_s} s: {modes}"
                )
