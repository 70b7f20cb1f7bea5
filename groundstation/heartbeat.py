"""The ground station's heartbeat (docs/design.md §8, watchdogs).

Every running ground-station process that an operator watches the team with
(``flycrane-gs monitor``, ``flycrane-gs live``, the SITL mission driver) publishes
a :class:`~onboard.protocol.messages.GsHeartbeat` on ``flycrane/<team>/gs/heartbeat``
every :data:`PERIOD_S`. With ``safety.gs_timeout_s`` set, an agent refuses ``arm``
and ``start`` while it hears none, and TRACKING holds when they stop: the team
never flies a trajectory with nobody watching. One-shot commands (``arm``,
``abort``, ``kill`` …) do not beat.

::

    async with heartbeat(bus, team, "monitor"):
        ...  # the heartbeat goes out while the block runs
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import time
from collections.abc import AsyncIterator
from typing import Final

from onboard.config import TeamConfig
from onboard.io.ports import Bus
from onboard.protocol import keys, messages

log = logging.getLogger(__name__)

#: Heartbeat period [s]: six beats in the default safety.gs_timeout_s (3 s).
PERIOD_S: Final = 0.5


def source_name(role: str) -> str:
    """``<role>@<host>:<pid>``: which ground station beats, for the agents' logs."""
    return f"{role}@{socket.gethostname()}:{os.getpid()}"[: messages.MAX_ID_CHARS]


async def beat(bus: Bus, team: TeamConfig, source: str, period_s: float = PERIOD_S) -> None:
    """Publish the heartbeat every ``period_s`` until cancelled (a failed publish is
    logged and the next one tried: the agents judge the silence)."""
    key = keys.gs_heartbeat_key(team.name)
    while True:
        try:
            bus.publish(key, messages.GsHeartbeat(t_s=time.time(), source=source).to_json())
        except Exception as exc:  # the session may be closing; never kill the caller
            log.warning("ground-station heartbeat not sent: %s", exc)
        await asyncio.sleep(period_s)


class Beating:
    """The heartbeat of one :func:`heartbeat` block; :meth:`stop` ends it early (the
    fault matrix's silent ground station)."""

    def __init__(self, task: asyncio.Task[None]) -> None:
        self.task = task

    def stop(self) -> None:
        self.task.cancel()


@contextlib.asynccontextmanager
async def heartbeat(
    bus: Bus, team: TeamConfig, role: str, period_s: float = PERIOD_S
) -> AsyncIterator[Beating]:
    """Beat (:func:`beat`, source ``role@host:pid``) while the block runs."""
    task = asyncio.create_task(beat(bus, team, source_name(role), period_s))
    try:
        yield Beating(task)
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
