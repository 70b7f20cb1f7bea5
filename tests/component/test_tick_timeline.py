"""``flycrane-gs plot --ticks``: one agent's tick timeline from a real tick log."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation import timeline
from groundstation.plots import plot_main
from onboard.io.mcap import TickLog, read_records

PERIOD_S = 1.0 / 30.0


def _synchronous(k: int) -> dict[str, object]:
    # three iterations: solve 2 ms, wait 4 ms each; the setpoint 1 ms after the last
    return {
        "tick": k,
        "started_s": 0.0005,
        "prepared_s": 0.001,
        "timeline_s": [0.003, 0.007, 0.009, 0.013, 0.015, 0.019],
        "latency_s": 0.020,
    }


def _pipelined(k: int) -> dict[str, object]:
    return {
        "tick": k,
        "started_s": 0.0,
        "prepared_s": 0.001,
        "timeline_s": [0.003, 0.003],
        "latency_s": 0.004,
    }


def _write(directory: Path, records: list[dict[str, object]], agent: int = 1) -> None:
    log = TickLog(directory, prefix=f"agent{agent}", fsync=False)
    for r in records:
        log.log("tick", 1000.0 + int(r["tick"]) * PERIOD_S, r)
    log.log("events", 1000.0, {"mode": "HOVER"})
    log.close()


def test_spans_rebuild_where_the_tick_went(tmp_path: Path) -> None:
    _write(tmp_path, [_synchronous(5), _pipelined(6), {"tick": 7, "timeline_s": [0.1]}])
    ticks = timeline.tick_times(read_records(tmp_path, topics=["tick"]))
    assert [t.tick for t in ticks] == [5, 6]  # the malformed record is skipped
    sync, pipe = ticks
    assert timeline.tick_spans(sync) == [
        ("late", 0.0, 0.0005),
        ("prepare", 0.0005, 0.001),
        ("solve", 0.001, 0.003),
        ("wait", 0.003, 0.007),
        ("solve", 0.007, 0.009),
        ("wait", 0.009, 0.013),
        ("solve", 0.013, 0.015),
        ("wait", 0.015, 0.019),
        ("finish", 0.019, 0.020),
    ]
    # pipelined: nothing waits, the setpoint follows the one solve
    assert timeline.tick_spans(pipe) == [
        ("late", 0.0, 0.0),
        ("prepare", 0.0, 0.001),
        ("solve", 0.001, 0.003),
        ("finish", 0.003, 0.004),
    ]
    assert sync.first_send_s == 0.003
    assert timeline.period_s(ticks) == pytest.approx(PERIOD_S)


def test_plot_ticks_writes_the_agent_timeline(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs = tmp_path / "logs"
    _write(logs, [_synchronous(k) for k in range(100)])
    out = tmp_path / "figs"
    assert plot_main(["-o", str(out), "--ticks", str(logs), "--agent", "1"]) == 0
    png = out / "tick_timeline_agent1.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(png) in capsys.readouterr().out
    with pytest.raises(SystemExit):  # no tick log of agent 0 there: a clear error
        plot_main(["-o", str(out), "--ticks", str(logs)])
    assert "no tick log of agent 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot_main(["-o", str(out)])
