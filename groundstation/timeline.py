"""One agent's tick timeline from its tick log (``flycrane-gs plot --ticks LOGS``).

Each DNMPC ``tick`` record (:mod:`onboard.io.mcap.ticklog`) holds, in seconds
after the tick's start k·T: ``started_s`` (the event loop ran the tick),
``prepared_s`` (inputs ready for the first solve),
``timeline_s`` (per ADMM iteration: own vector sent, every neighbour heard or
the deadline passed) and ``latency_s`` (setpoint handed to MAVSDK). From them
:func:`tick_spans` rebuilds where the tick went:

``late``     tick start → the event loop runs the tick (timer lag, other work)
``prepare``  → inputs ready (telemetry, MoCap estimate, guards, mission,
             reference, warm start)
``solve``    iteration k's dual and primal steps and the send
             (from the previous iteration's end, or ``prepare``'s)
``wait``     vector sent → neighbours heard (none in the pipelined schedule)
``finish``   last iteration over → setpoint handed to MAVSDK

:func:`plot_tick_timeline` draws a stretch of consecutive ticks as bars, one
row per tick, and below it every tick's latency and first send over the
flight against the period.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.io.mcap import log_files, read_records

#: Colours of the spans, and their order in the legend.
SPAN_COLOURS = {
    "late": "lightgray",
    "prepare": "tab:gray",
    "solve": "tab:blue",
    "wait": "tab:orange",
    "finish": "tab:green",
}
#: Consecutive ticks drawn as bars.
TICKS_SHOWN = 40


@dataclass(frozen=True)
class TickTimes:
    """One tick's timings, seconds after its start (module docstring)."""

    tick: int
    t_s: float
    started_s: float
    prepared_s: float
    timeline_s: tuple[float, ...]
    latency_s: float

    @property
    def first_send_s(self) -> float:
        return self.timeline_s[0] if self.timeline_s else float("nan")


def tick_times(records: Iterable[Any]) -> list[TickTimes]:
    """The timings of every ``tick`` record that has them, in tick order (older logs
    without ``started_s`` / ``prepared_s`` or with a malformed timeline are skipped)."""
    out = []
    for rec in records:
        r = rec.record
        numbers = [r.get(k) for k in ("started_s", "prepared_s", "latency_s")]
        timeline = r.get("timeline_s")
        if not isinstance(timeline, list) or len(timeline) % 2:
            continue
        if not all(isinstance(x, int | float) for x in (*numbers, *timeline)):
            continue
        started, prepared, latency = (float(x) for x in numbers)
        timeline_s = tuple(float(x) for x in timeline)
        tick = int(r.get("tick", 0))
        out.append(TickTimes(tick, rec.t_s, started, prepared, timeline_s, latency))
    return sorted(out, key=lambda t: t.tick)


def tick_spans(t: TickTimes) -> list[tuple[str, float, float]]:
    """(kind, start, end) of the tick's spans, seconds after its start, in order."""
    spans = [("late", 0.0, t.started_s), ("prepare", t.started_s, t.prepared_s)]
    at = t.prepared_s
    for sent, heard in zip(t.timeline_s[::2], t.timeline_s[1::2], strict=True):
        spans.append(("solve", at, sent))
        if heard > sent:
            spans.append(("wait", sent, heard))
        at = max(sent, heard)
    spans.append(("finish", at, t.latency_s))
    return [(k, a, b) for k, a, b in spans if b >= a]


def period_s(ticks: Sequence[TickTimes]) -> float:
    """The control period, from the ticks' start times and indices (median)."""
    steps = [
        (b.t_s - a.t_s) / (b.tick - a.tick) for a, b in itertools.pairwise(ticks) if b.tick > a.tick
    ]
    return float(np.median(steps)) if steps else float("nan")


def agent_records(path: str | os.PathLike[str], agent: int) -> Iterable[Any]:
    """``tick`` records of agent ``agent``: from one tick-log file, or from the
    ``agent<i>-*.mcap`` files of a log directory."""
    p = Path(path)
    if not p.is_dir():
        return read_records(p, topics=["tick"])
    files = log_files(p, prefix=f"agent{agent}")
    if not files:
        raise FileNotFoundError(f"no tick log of agent {agent} (agent{agent}-*.mcap) in {p}")
    return (r for f in files for r in read_records(f, topics=["tick"]))


def plot_tick_timeline(
    plt: Any, ticks: Sequence[TickTimes], out_dir: str | os.PathLike[str], agent: int
) -> Path:
    """Write ``tick_timeline_agent<i>.png`` with pyplot ``plt``: :data:`TICKS_SHOWN`
    consecutive ticks from the middle of the flight as bars, and every tick's latency
    and first send."""
    if not ticks:
        raise ValueError("no DNMPC tick with timings in the tick log")
    period_ms = 1e3 * period_s(ticks)
    mid = max(0, len(ticks) // 2 - TICKS_SHOWN // 2)
    shown = ticks[mid : mid + TICKS_SHOWN]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 8), gridspec_kw={"height_ratios": [3, 2]})
    labelled: set[str] = set()
    k0 = shown[0].tick
    for row, t in enumerate(shown):
        for kind, a, b in tick_spans(t):
            top.barh(
                t.tick - k0, 1e3 * (b - a), left=1e3 * a, height=0.8, color=SPAN_COLOURS[kind],
                label=None if kind in labelled else kind,
            )  # fmt: skip
            labelled.add(kind)
        sends = [1e3 * s for s in t.timeline_s[::2]]
        top.plot(
            sends, [t.tick - k0] * len(sends), "k|", markersize=8, label=None if row else "sent"
        )
    if np.isfinite(period_ms):
        top.axvline(period_ms, color="r", linestyle="--", label=f"period {period_ms:.1f} ms")
    top.set_xlabel("ms after the tick start")
    top.set_ylabel(f"tick − {k0}")
    top.invert_yaxis()
    top.set_title(f"agent {agent}: ticks {shown[0].tick}–{shown[-1].tick}")
    top.legend(loc="lower right", fontsize="small")
    top.grid(True, axis="x")
    t0 = ticks[0].t_s
    ts = [t.t_s - t0 for t in ticks]
    bottom.plot(ts, [1e3 * t.latency_s for t in ticks], ".", markersize=2, label="setpoint sent")
    bottom.plot(ts, [1e3 * t.first_send_s for t in ticks], ".", markersize=2, label="first send")
    if np.isfinite(period_ms):
        bottom.axhline(period_ms, color="r", linestyle="--", label="period")
    bottom.set_xlabel("t [s] (first DNMPC tick = 0)")
    bottom.set_ylabel("ms after the tick start")
    bottom.legend(loc="upper right", fontsize="small")
    bottom.grid(True)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"tick_timeline_agent{agent}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
