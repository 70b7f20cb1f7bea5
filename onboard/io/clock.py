"""Shared wall-clock time for the onboard service (docs/design.md §2, §6).

Team members' wall clocks are synchronised (chrony/PTP), and control ticks are
aligned to it: tick k starts at ``t0 + k·T_ctrl``. :class:`SystemClock` is that
clock; :class:`OffsetClock` shifts another clock by a constant to emulate a
member whose clock is skewed (the fault matrix's clock-skew rows).

**Why sleeping does not drift.** :meth:`SystemClock.sleep_until` takes an
*absolute* wall time. It samples the offset between the wall clock and the
event loop's monotonic clock once per wait, turns the target into a monotonic
deadline and sleeps on the loop's timer for exactly the remaining interval; it
then re-reads the wall clock and waits again if the target is still ahead
(a timer that fired a hair early, or the wall clock slewed or stepped back
while sleeping). A periodic loop that sleeps until ``t0 + k·T`` therefore has
no accumulated error — unlike ``asyncio.sleep(T)`` after each tick, which adds
every tick's processing time and timer latency. Wall-clock steps are honoured
at the next check: a step forward makes the current wait end at the next
re-check, a step back lengthens it.

**Why the last millisecond is slept apart.** On Linux asyncio waits in
``epoll_wait``, whose timeout is whole milliseconds rounded up: a loop timer
fires 0–1 ms late (a tick started 0.7 ms after k·T at the median, measured
2026-12-24, docs/results.md). So the loop's timer is armed
:data:`TIMER_GRAIN_S` early and the rest is slept with ``time.sleep``
(``clock_nanosleep``: tens of microseconds late). That blocks the loop for less
than a millisecond; messages that arrived meanwhile (queued by the bus threads)
are handed to their callbacks by one more pass of the loop before returning, so
the tick still starts on the newest MoCap sample.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from onboard.io.ports import Clock

logger = logging.getLogger(__name__)

__all__ = ["OffsetClock", "SystemClock"]

#: Longest single timer sleep [s]; the wall clock is re-checked at least this often.
MAX_SLEEP_SLICE_S = 1.0
#: The last part of a wait slept outside the loop (epoll's millisecond; module docstring).
TIMER_GRAIN_S = 1e-3


class SystemClock:
    """This machine's wall clock (``time.time``, UNIX seconds); see the module docstring."""

    def time(self) -> float:
        """UNIX seconds."""
        return time.time()

    async def sleep_until(self, t_s: float) -> None:
        """Return at, or just after, wall time ``t_s`` (never before; module docstring)."""
        if not math.isfinite(t_s):
            raise ValueError(f"sleep_until: target must be finite, got {t_s!r}")
        while (remaining := t_s - time.time()) > 0.0:
            if remaining > TIMER_GRAIN_S:
                # asyncio.sleep(d) arms the loop's timer at loop.time() + d: the wall target
                # becomes a deadline on the monotonic clock, with the offset sampled now.
                await asyncio.sleep(min(remaining - TIMER_GRAIN_S, MAX_SLEEP_SLICE_S))
            else:  # never more than one grain outside the loop, whatever the clock does
                time.sleep(remaining)
        # what arrived during the last grain is handled first; a target in the past
        # returns at once, after yielding to the loop once (a late control loop still
        # lets other tasks run)
        await asyncio.sleep(0)


class OffsetClock:
    """Another clock shifted by ``offset_s`` (a member whose clock runs ahead if > 0).

    ``time()`` is ``base.time() + offset_s``; ``sleep_until(t)`` returns when
    this clock reads ``t``, i.e. at base time ``t - offset_s``.
    """

    def __init__(self, offset_s: float, base: Clock | None = None) -> None:
        if not math.isfinite(offset_s):
            raise ValueError(f"offset_s must be finite, got {offset_s!r}")
        self.offset_s = float(offset_s)
        self._base: Clock = base if base is not None else SystemClock()

    def time(self) -> float:
        """The base clock's UNIX seconds plus the offset."""
        return self._base.time() + self.offset_s

    async def sleep_until(self, t_s: float) -> None:
        """Return at, or just after, this clock's time ``t_s``."""
        await self._base.sleep_until(t_s - self.offset_s)


if TYPE_CHECKING:

    def _are_clocks(a: SystemClock, b: OffsetClock) -> tuple[Clock, Clock]:  # static check
        return a, b
