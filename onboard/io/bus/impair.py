"""Impairments of the in-process bus's links: loss, delay, jitter, reordering (tests).

:class:`Impairment` (loss, delay, jitter, reordering, seed) applies per directed
link ``sender → receiver`` between two different members of a
:class:`onboard.io.bus.memory.MemoryNetwork` (a member's traffic to itself is
never impaired). On an impaired link, each message — a published sample, a
query request, a query reply — is lost with probability ``loss``; otherwise it
is delivered after ``delay_s`` plus a uniform ``[0, jitter_s]`` extra. Without
``reorder`` a link stays FIFO (a message never overtakes the one sent before
it, so jitter only bunches messages up); with ``reorder`` each message's delay
is independent and later messages may overtake earlier ones. Each link draws
from its own :class:`random.Random` seeded from ``seed`` and the link's names,
so a run is reproducible. :class:`LinkStats` counts sent, lost, delivered and
reordered messages per link. The same impairments on real links are the
relay's and the network namespaces' (:mod:`sitl.testbed.relay`,
:mod:`sitl.testbed.netns`).
"""

from __future__ import annotations

import asyncio
import math
import random
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Impairment:
    """Impairments of one directed link (see the module docstring)."""

    #: Probability that a message is lost, in [0, 1].
    loss: float = 0.0
    #: Fixed delay [s].
    delay_s: float = 0.0
    #: Extra delay, uniform in [0, jitter_s] per message [s].
    jitter_s: float = 0.0
    #: Let messages overtake each other (needs jitter_s > 0); False keeps the link FIFO.
    reorder: bool = False
    #: Seed of the link's random draws (combined with the link's names).
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.loss) and 0.0 <= self.loss <= 1.0):
            raise ValueError(f"loss: must be in [0, 1], got {self.loss!r}")
        for name in ("delay_s", "jitter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name}: must be >= 0, got {value!r}")
        if self.reorder and self.jitter_s <= 0.0:
            raise ValueError("reorder: needs jitter_s > 0 (without jitter nothing can overtake)")

    @property
    def impaired(self) -> bool:
        return self.loss > 0.0 or self.delay_s > 0.0 or self.jitter_s > 0.0


@dataclass
class LinkStats:
    """Messages on one directed link (samples, query requests and replies, liveliness)."""

    sent: int = 0
    lost: int = 0
    delivered: int = 0
    #: Messages delivered after a message sent later on the same link.
    reordered: int = 0

    @property
    def loss_rate(self) -> float:
        return self.lost / self.sent if self.sent else 0.0


@dataclass
class _Link:
    sender: str
    receiver: str
    faults: Impairment | None = None
    rng: random.Random = field(default_factory=random.Random)
    stats: LinkStats = field(default_factory=LinkStats)
    seq: int = 0
    max_delivered_seq: int = -1
    #: FIFO links: messages in flight, in sending order, with their due times.
    fifo: deque[tuple[float, int, Callable[[], None]]] = field(default_factory=deque)
    fifo_timer: asyncio.TimerHandle | None = None
    last_due: float = -math.inf
