"""Where the agents' DNMPC ticks went, read from their tick logs (``logs/agent<i>-*.mcap``).

One set of figures for every full-stack measurement (``bench mission``, the demo's
JSON), over all agents' ``tick`` records, optionally only those of a time window
(the scenario's):

``tick_latency_ms_p50`` / ``_p99``
    Tick start → setpoint handed to MAVSDK (``latency_s``).
``first_send_ms_p50``
    Tick start → iteration 0's consensus vector on the wire (``timeline_s[0]``).
``cpu_ms_per_tick_p50`` / ``_p99``
    The agent process's CPU time per tick period, every thread and all work
    included (``cpu_ms``).
``solve_ms_p50``
    Wall time of a tick's primal solves.
``solve_ms_per_iteration_p50``
    Wall time of the tick's primal solves divided by their number.
``solve_cpu_ms_per_iteration_p50``
    The same solves' CPU time (the agent's main thread) divided by their number:
    below the wall time by what the operating system gave other processes and
    threads meanwhile, so the two side by side tell a solve that ran slower from one
    that waited for a core.
``deadline_miss_ratio``
    ADMM iterations in which a neighbour's vector missed its deadline, over all.
``loop_lag_max_ms``, ``block_max_ms``
    Longest event-loop stall (wall) and longest section that held the loop
    (CPU) of any agent.
``dnmpc_ticks``
    Tick records read.

A figure without data is NaN.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from onboard.io.mcap import read_records

TICK_KEYS = (
    "tick_latency_ms_p50",
    "tick_latency_ms_p99",
    "first_send_ms_p50",
    "cpu_ms_per_tick_p50",
    "cpu_ms_per_tick_p99",
    "solve_ms_p50",
    "solve_ms_per_iteration_p50",
    "solve_cpu_ms_per_iteration_p50",
    "deadline_miss_ratio",
    "loop_lag_max_ms",
    "block_max_ms",
    "dnmpc_ticks",
)


def _number(value: object) -> float:
    return float(value) if isinstance(value, int | float) else math.nan


def _pct(values: list[float], q: float) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.percentile(finite, q)) if finite else math.nan


def tick_figures(log_dir: Path, window: tuple[float, float] | None = None) -> dict[str, float]:
    """The module's figures from every tick log in ``log_dir`` (only ticks whose start
    lies in ``window``, wall-clock seconds, when given)."""
    latency, first_send, cpu, solve, per_iteration, lag, block = [], [], [], [], [], [], []
    cpu_per_iteration: list[float] = []
    missed = iterations = ticks = 0
    records = read_records(log_dir, topics=["tick"]) if log_dir.exists() else iter(())
    for rec in records:
        if window is not None and not window[0] <= rec.t_s <= window[1]:
            continue
        r = rec.record
        ticks += 1
        n = int(r.get("iterations", 0) or 0)
        missed += int(r.get("missed_iterations", 0) or 0)
        iterations += n
        latency.append(1e3 * _number(r.get("latency_s")))
        timeline = r.get("timeline_s") or []
        first_send.append(1e3 * _number(timeline[0]) if timeline else math.nan)
        cpu.append(_number(r.get("cpu_ms")))
        solve.append(_number(r.get("solve_ms")))
        per_iteration.append(solve[-1] / n if n else math.nan)
        cpu_per_iteration.append(_number(r.get("solve_cpu_ms")) / n if n else math.nan)
        lag.append(1e3 * _number(r.get("loop_lag_max_s")))
        block.append(1e3 * _number(r.get("block_max_s")))
    return {
        "tick_latency_ms_p50": _pct(latency, 50),
        "tick_latency_ms_p99": _pct(latency, 99),
        "first_send_ms_p50": _pct(first_send, 50),
        "cpu_ms_per_tick_p50": _pct(cpu, 50),
        "cpu_ms_per_tick_p99": _pct(cpu, 99),
        "solve_ms_p50": _pct(solve, 50),
        "solve_ms_per_iteration_p50": _pct(per_iteration, 50),
        "solve_cpu_ms_per_iteration_p50": _pct(cpu_per_iteration, 50),
        "deadline_miss_ratio": missed / iterations if iterations else math.nan,
        "loop_lag_max_ms": _pct(lag, 100),
        "block_max_ms": _pct(block, 100),
        "dnmpc_ticks": float(ticks),
    }
