"""Consensus traffic of one agent: inbox per (tick, iteration), deadlines, policy.

docs/design.md §6: tick k starts at k·T_ctrl on the shared clock, so every agent
knows which tick a message belongs to. A neighbour's z_j for the current tick
and iteration is *fresh*; one for a later slot (a faster neighbour) is kept
until we get there; one for an older slot is *late* and dropped, except a
slow link's last iteration of the previous tick (see below). When a
neighbour's fresh message has not arrived by the iteration's deadline, the
miss is counted and the configured policy decides:

* ``reuse_last`` — use the newest z_j we have: on a slow link, the neighbour's
  late vector of the previous tick's last iteration if it came since (the
  caller shifts it by a tick), else the copy we hold (shifted with the plan);
* ``drop``       — leave the neighbour out of this iteration (it counts as
  agreeing, so neither the penalty nor the dual update sees it);
* ``wait``       — keep waiting until the tick's budget ends, then as
  ``reuse_last``.

**Pipelining.** When the wire is slower than an iteration (20 ms delay,
iterations ~8 ms apart) nearly every iteration misses, and copies kept only
from vectors that made their deadlines grow seconds old. So once a
neighbour's link is *slow* — none of its vectors made its deadline for
:data:`SLOW_LINK_TICKS` ticks — its final vector of tick k (last iteration,
the one its plan ends the tick on) is used in tick k + 1 when it arrives there
(:meth:`take_late`); the first fresh vector ends that. A neighbour heard from
tick k's last iteration on is *in time* at k + 1 (:meth:`in_time`, the
supervisor's late-consensus rule). Nothing older is used.

**The pipelined schedule** (``controller.schedule = "pipelined"``, one iteration
per tick, nothing waits) uses in tick k each neighbour's vector of tick k − 1
(:meth:`take_previous`), slow link or not; a neighbour without one is a miss.

Why so narrow (each measured on the full stack, ``flycrane-sitl faults``, circle):

* using any late vector up to a tick old: at 50 ms delay (vectors 1.5–2 ticks
  old) the load flipped over;
* using a neighbour's late final vector whenever it had no fresh one (in the
  iteration, or in the whole tick): under 20 % loss with the machine loaded,
  one agent's cable angle drifted to its bound over ~5 s and the load flipped
  (2 of 9 runs, against 0 of 5 without pipelining). A neighbour that still
  makes some deadlines keeps the copy of its last fresh vector, as before;
  with the slow-link rule 8 of 8 such runs tracked at 1.1–1.3 cm RMS.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from onboard.config import DeadlinePolicy
from onboard.protocol.codec import ConsensusDecoder, ConsensusMessage

FloatArray = NDArray[np.float64]

#: A neighbour's link is *slow* (its final vectors are pipelined into the next
#: tick) once none of its vectors made its deadline for this many ticks.
SLOW_LINK_TICKS = 3


@dataclass
class ExchangeStats:
    received: int = 0
    deadline_misses: int = 0
    #: Neighbours that missed the last iteration's deadline.
    last_missing: tuple[int, ...] = ()
    by_peer_misses: dict[int, int] = field(default_factory=dict)


class ConsensusExchange:
    """Inbox of neighbour consensus vectors, keyed by (tick, iteration)."""

    def __init__(
        self, decoder: ConsensusDecoder, neighbours: Iterable[int], iterations: int
    ) -> None:
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.decoder = decoder
        self.iterations = iterations
        self.neighbours = tuple(neighbours)
        self.stats = ExchangeStats()
        self._inbox: dict[tuple[int, int], dict[int, ConsensusMessage]] = {}
        #: Per neighbour: its newest late message not handed out yet.
        self._late: dict[int, ConsensusMessage] = {}
        #: Per neighbour: the slot of the newest message handed out (fresh or late).
        self._used: dict[int, tuple[int, int]] = {}
        #: Per neighbour: the newest slot heard (any valid message), and the last
        #: tick in which one of its vectors was fresh.
        self._heard: dict[int, tuple[int, int]] = {}
        self._fresh_tick: dict[int, int] = {}
        self._slot = (-1, -1)

    def on_payload(self, payload: bytes) -> ConsensusMessage | None:
        """A consensus payload from the bus (validated; bad ones counted by the decoder)."""
        msg = self.decoder.decode(payload)
        if msg is None or msg.agent_id not in self.neighbours:
            return None
        slot = (msg.tick, msg.iteration)
        self._heard[msg.agent_id] = max(slot, self._heard.get(msg.agent_id, (-1, -1)))
        if slot < self._slot:
            self._keep_late(msg)
            return msg
        self._inbox.setdefault(slot, {})[msg.agent_id] = msg
        self.stats.received += 1
        return msg

    def begin(self, tick: int, iteration: int) -> None:
        """Start waiting for (tick, iteration); older slots' vectors become late ones."""
        self._slot = (tick, iteration)
        for old in sorted(s for s in self._inbox if s < self._slot):
            for msg in self._inbox.pop(old).values():
                self._keep_late(msg)

    @property
    def _window(self) -> tuple[int, int]:
        """The oldest slot still usable now: the previous tick's last iteration."""
        return (self._slot[0] - 1, self.iterations - 1)

    def _keep_late(self, msg: ConsensusMessage) -> None:
        if msg.iteration != self.iterations - 1:
            return  # only a tick's final vector is pipelined into the next tick
        slot = (msg.tick, msg.iteration)
        j = msg.agent_id
        held = self._late.get(j)
        newest = self._used.get(j, (-1, -1))
        if held is not None:
            newest = max(newest, (held.tick, held.iteration))
        if slot > newest:
            self._late[j] = msg

    def fresh(self) -> dict[int, FloatArray]:
        """The neighbours' vectors for the current slot received so far."""
        return {j: m.z for j, m in self._inbox.get(self._slot, {}).items()}

    def take_late(self) -> dict[int, ConsensusMessage]:
        """The late vector of each neighbour with no fresh one: its previous tick's last
        iteration, if not handed out before and if none of the neighbour's vectors
        of that tick and the :data:`SLOW_LINK_TICKS` − 1 before was fresh.

        Call once the wait for the slot is over; every neighbour heard in this slot (fresh or
        late) is marked used, so an older vector arriving later is ignored.
        """
        for j in self._inbox.get(self._slot, {}):
            self._used[j] = self._slot
            self._fresh_tick[j] = self._slot[0]
            self._late.pop(j, None)
        window = self._window
        out = {
            j: m
            for j, m in self._late.items()
            if (m.tick, m.iteration) >= window
            and m.tick - self._fresh_tick.get(j, -SLOW_LINK_TICKS) >= SLOW_LINK_TICKS
        }
        self._late = {}
        for j, m in out.items():
            self._used[j] = (m.tick, m.iteration)
        return out

    def take_previous(self) -> dict[int, ConsensusMessage]:
        """Pipelined schedule: each neighbour's vector of the previous tick (after
        :meth:`begin` of this tick's slot), slow link or not, if not handed out before.

        Only that tick's: its dual step pairs it with our own vector of the same
        tick, the pair the neighbour's dual step uses too. A vector of this tick
        (a faster neighbour) stays for the next one; older ones are not used.
        """
        previous = self._slot[0] - 1
        out = {j: m for j, m in self._late.items() if m.tick == previous}
        self._late = {}
        for j, m in out.items():
            self._used[j] = (m.tick, m.iteration)
        return out

    def in_time(self) -> tuple[int, ...]:
        """Neighbours heard from the previous tick's last iteration on (or newer)."""
        window = self._window
        return tuple(j for j in self.neighbours if self._heard.get(j, (-1, -1)) >= window)

    def missing(self) -> tuple[int, ...]:
        have = self._inbox.get(self._slot, {})
        return tuple(j for j in self.neighbours if j not in have)

    def record_misses(self, missing: tuple[int, ...] | None = None) -> tuple[int, ...]:
        """Count a miss of the neighbours ``missing`` (default: those without a fresh vector
        for the current slot)."""
        missing = self.missing() if missing is None else missing
        self.stats.last_missing = missing
        if missing:
            self.stats.deadline_misses += 1
            for j in missing:
                self.stats.by_peer_misses[j] = self.stats.by_peer_misses.get(j, 0) + 1
        return missing


def apply_policy(
    policy: DeadlinePolicy,
    fresh: dict[int, FloatArray],
    late: dict[int, FloatArray],
    missing: Iterable[int],
    known: dict[int, FloatArray],
) -> dict[int, FloatArray]:
    """Neighbour vectors the dual update and next primal step should use.

    ``known`` is what the agent already holds (its shifted copies), ``late``
    the late vectors already shifted to this tick; the result replaces
    ``known``. ``drop`` removes the missing neighbours, the other policies
    keep the newest vector of each.
    """
    out = dict(known)
    if policy == "drop":
        for j in missing:
            out.pop(j, None)
    else:
        out.update(late)
    out.update(fresh)
    return out
