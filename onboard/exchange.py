"""Consensus traffic of one agent: inbox per (tick, iteration), deadlines, policy.

DESIGN §6: tick k starts at k·T_ctrl on the shared clock, so every agent
knows which tick a message belongs to. A neighbour's z_j for the current tick
and iteration is *fresh*; one for an older slot is stale and dropped (the
decoder counts it); one for a later slot (a faster neighbour) is kept until we
get there. When a neighbour's fresh message has not arrived by the iteration's
deadline, the configured policy decides (and the miss is counted):

* ``reuse_last`` — use the newest z_j we have (shifted with the plan);
* ``drop``       — leave the neighbour out of this iteration (it counts as
  agreeing, so neither the penalty nor the dual update sees it);
* ``wait``       — keep waiting until the tick's budget ends, then as
  ``reuse_last``.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from onboard.codec import ConsensusDecoder, ConsensusMessage
from onboard.config import DeadlinePolicy

FloatArray = NDArray[np.float64]


@dataclass
class ExchangeStats:
    received: int = 0
    deadline_misses: int = 0
    #: Neighbours that missed the last iteration's deadline.
    last_missing: tuple[int, ...] = ()
    by_peer_misses: dict[int, int] = field(default_factory=dict)


class ConsensusExchange:
    """Inbox of neighbour consensus vectors, keyed by (tick, iteration)."""

    def __init__(self, decoder: ConsensusDecoder, neighbours: Iterable[int]) -> None:
        self.decoder = decoder
        self.neighbours = tuple(neighbours)
        self.stats = ExchangeStats()
        self._inbox: dict[tuple[int, int], dict[int, ConsensusMessage]] = {}
        self._slot = (-1, -1)
        self._arrived = asyncio.Event()

    def on_payload(self, payload: bytes) -> ConsensusMessage | None:
        """A consensus payload from the bus (validated; bad ones counted by the decoder)."""
        msg = self.decoder.decode(payload)
        if msg is None or msg.agent_id not in self.neighbours:
            return None
        slot = (msg.tick, msg.iteration)
        if slot < self._slot:
            return msg  # for an older slot: the sender was heard, the data is useless
        self._inbox.setdefault(slot, {})[msg.agent_id] = msg
        self.stats.received += 1
        if slot == self._slot:
            self._arrived.set()
        return msg

    def begin(self, tick: int, iteration: int) -> None:
        """Start waiting for (tick, iteration); forget every older slot."""
        self._slot = (tick, iteration)
        for old in [s for s in self._inbox if s < self._slot]:
            del self._inbox[old]
        self._arrived.clear()
        if self._inbox.get(self._slot):
            self._arrived.set()

    def fresh(self) -> dict[int, FloatArray]:
        """The neighbours' vectors for the current slot received so far."""
        return {j: m.z for j, m in self._inbox.get(self._slot, {}).items()}

    def missing(self) -> tuple[int, ...]:
        have = self._inbox.get(self._slot, {})
        return tuple(j for j in self.neighbours if j not in have)

    async def gather(self, deadline: float, loop_time: asyncio.AbstractEventLoop) -> None:
        """Wait until every neighbour's fresh vector is here or ``deadline`` (loop time)."""
        while self.missing():
            remaining = deadline - loop_time.time()
            if remaining <= 0:
                return
            self._arrived.clear()
            try:
                await asyncio.wait_for(self._arrived.wait(), remaining)
            except TimeoutError:
                return

    def record_misses(self) -> tuple[int, ...]:
        missing = self.missing()
        self.stats.last_missing = missing
        if missing:
            self.stats.deadline_misses += 1
            for j in missing:
                self.stats.by_peer_misses[j] = self.stats.by_peer_misses.get(j, 0) + 1
        return missing


def apply_policy(
    policy: DeadlinePolicy,
    fresh: dict[int, FloatArray],
    missing: Iterable[int],
    known: dict[int, FloatArray],
) -> dict[int, FloatArray]:
    """Neighbour vectors the dual update and next primal step should use.

    ``known`` is what the agent already holds (its shifted copies); the result
    replaces it. ``drop`` removes the missing neighbours, the other policies
    keep their last vectors.
    """
    out = dict(known)
    out.update(fresh)
    if policy == "drop":
        for j in missing:
            out.pop(j, None)
    return out
