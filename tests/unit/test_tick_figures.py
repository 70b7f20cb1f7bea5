"""The tick-log figures of the full-stack measurements (sitl.testbed.ticks)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from onboard.io.mcap.ticklog import TickLog
from sitl.testbed.mission import MissionResult, tick_figures
from sitl.testbed.ticks import TICK_KEYS
from sitl.testbed.ticks import tick_figures as figures

pytestmark = pytest.mark.unit


def _write(log_dir: Path, agent: int, rows: list[dict[str, object]]) -> None:
    log = TickLog(log_dir, prefix=f"agent{agent}")
    for i, row in enumerate(rows):
        log.log("tick", 100.0 + i, row)
        log.log("events", 100.0 + i, {"mode": "TRACKING"})  # other topics are ignored
    log.close()


def _row(latency_ms: float, cpu_ms: float | None, missed: int) -> dict[str, object]:
    return {
        "latency_s": latency_ms / 1e3,
        "timeline_s": [latency_ms / 4e3, latency_ms / 2e3],
        "cpu_ms": cpu_ms,
        "solve_ms": 6.0,
        "solve_cpu_ms": 4.5,
        "iterations": 3,
        "missed_iterations": missed,
        "loop_lag_max_s": latency_ms / 1e4,
        "block_max_s": 0.002,
    }


def test_figures_pool_every_agent_and_only_the_window(tmp_path: Path) -> None:
    _write(tmp_path, 0, [_row(10.0, None, 0), _row(20.0, 4.0, 1), _row(30.0, 6.0, 0)])
    _write(tmp_path, 1, [_row(40.0, 8.0, 3), _row(50.0, 10.0, 0), _row(99.0, 99.0, 3)])
    f = figures(tmp_path, window=(100.0, 101.0))  # ticks 0 and 1 of each agent
    assert set(f) == set(TICK_KEYS)
    assert f["dnmpc_ticks"] == 4
    assert f["tick_latency_ms_p50"] == pytest.approx(30.0)  # of 10, 20, 40, 50
    assert f["first_send_ms_p50"] == pytest.approx(7.5)
    assert f["cpu_ms_per_tick_p50"] == pytest.approx(8.0)  # None (first tick) left out
    assert f["solve_ms_per_iteration_p50"] == pytest.approx(2.0)
    assert f["solve_cpu_ms_per_iteration_p50"] == pytest.approx(1.5)
    assert f["deadline_miss_ratio"] == pytest.approx(4 / 12)
    assert f["loop_lag_max_ms"] == pytest.approx(5.0)
    assert f["block_max_ms"] == pytest.approx(2.0)
    everything = figures(tmp_path)
    assert everything["dnmpc_ticks"] == 6 and everything["loop_lag_max_ms"] == pytest.approx(9.9)


def test_no_logs_give_nan_and_the_mission_result_takes_them(tmp_path: Path) -> None:
    f = figures(tmp_path / "missing")
    assert f["dnmpc_ticks"] == 0 and all(math.isnan(v) for k, v in f.items() if k != "dnmpc_ticks")
    _write(tmp_path, 0, [_row(10.0, 3.0, 0), _row(12.0, 5.0, 0)])
    result = MissionResult()
    tick_figures(result, tmp_path)
    assert result.dnmpc_ticks == 2 and result.cpu_ms_per_tick_p99 == pytest.approx(4.98)
    assert result.tick_latency_ms_p50 == pytest.approx(11.0)
