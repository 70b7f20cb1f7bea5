"""``flycrane-sitl bench scaling``: tiny run, probe, markdown block."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from onboard.core import model
from onboard.core.reference import TrajectorySpec, make_trajectory, sample_horizon
from sitl import cli
from sitl.plants.kinematic import KinematicPlant, cableless
from sitl.testbed.bench import scaling as bs
from sitl.testbed.closed_loop import (
    ClosedLoopLog,
    DistributedTeam,
    initial_plant_state,
    measure,
    run_closed_loop,
)
from tests.helpers import team

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _finite(x: object) -> bool:
    return isinstance(x, float) and math.isfinite(x)


def test_tiny_scaling_bench_writes_json_plot_and_doc(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = tmp_path / "results.md"
    doc.write_text(
        f"# intro\n\n## Results\n\n{bs.BEGIN_MARKER}\nold, typed table\n{bs.END_MARKER}\n\ntail\n"
    )
    out_json, out_png = tmp_path / "scaling.json", tmp_path / "docs" / "scaling.png"
    out_png.parent.mkdir()
    rc = cli.main(
        ["bench", "scaling", "--agents", "3,4", "--graphs", "complete,ring", "--duration", "1.5",
         "--no-compile", "--json", str(out_json), "--plot", str(out_png), "--doc", str(doc)]
    )  # fmt: skip
    assert rc == 0
    rows = json.loads(out_json.read_text())["rows"]
    configs = [(r["agents"], r["graph"], r["controller"]) for r in rows]
    assert configs == [
        (3, "complete", "distributed"),
        (4, "complete", "distributed"),
        (3, "ring", "distributed"),
        (4, "ring", "distributed"),
        (3, None, "centralized"),
        (4, None, "centralized"),
    ]
    for r in rows:
        assert tuple(r) == bs.ROW_KEYS
        assert _finite(r["step_ms"]) and r["step_ms"] > 0
        # the load was flown along the line's start, not dropped
        assert _finite(r["rms_pos_m"]) and 0 < r["rms_pos_m"] < 0.05
        if r["controller"] == "distributed":
            assert _finite(r["consensus_residual_m"]) and 0 <= r["consensus_residual_m"] < 0.05
            its = r["iterations_for_1cm"]
            assert its is None or (type(its) is int and 1 <= its <= bs.ITERATION_CAP)
        else:
            assert r["consensus_residual_m"] is None and r["iterations_for_1cm"] is None
    # N = 3: the ring is the complete graph, so the closed loops are the same
    assert rows[0]["rms_pos_m"] == rows[2]["rms_pos_m"]

    png = out_png.read_bytes()
    assert png[:8] == PNG_SIGNATURE and png[12:16] == b"IHDR"
    width, height = struct.unpack(">II", png[16:24])
    assert (width, height) == (1000, 400) and len(png) > 10_000

    printed = capsys.readouterr().out
    assert "step_ms(N=4) / step_ms(N=3), distributed, complete" in printed
    assert "step_ms(N=4) / step_ms(N=3), distributed, ring" in printed

    text = doc.read_text()
    assert "old, typed table" not in text
    assert text.startswith("# intro\n\n## Results\n\n" + bs.BEGIN_MARKER)
    assert text.endswith(bs.END_MARKER + "\n\ntail\n")
    assert "](docs/scaling.png)" in text  # relative to the document
    table = [line for line in text.splitlines() if line.startswith("| ")]
    assert len(table) == 1 + len(rows)
    assert table[5].startswith("| 3 | — | centralized |")


def test_doc_block_replacement() -> None:
    text = f"a\n{bs.BEGIN_MARKER}\nold\n{bs.END_MARKER}\nb\n"
    once = bs.replace_block(text, "new 1\nnew 2", "R.md")
    assert once == f"a\n{bs.BEGIN_MARKER}\nnew 1\nnew 2\n{bs.END_MARKER}\nb\n"
    assert bs.replace_block(once, "new 1\nnew 2", "R.md") == once  # regenerating is stable


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("no markers at all\n", "found 0 and 0"),
        (f"{bs.BEGIN_MARKER}\nonly the start\n", "found 1 and 0"),
        (f"{bs.BEGIN_MARKER}\n{bs.END_MARKER}\n{bs.BEGIN_MARKER}\n", "found 2 and 1"),
        (f"{bs.END_MARKER}\nx\n{bs.BEGIN_MARKER}\n", "comes before"),
    ],
)
def test_doc_markers_missing_or_misplaced_is_a_clear_error(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message) as err:
        bs.replace_block(text, "new", "R.md")
    assert str(err.value).startswith("R.md: ")
    assert "scaling:begin" in str(err.value) or "comes before" in str(err.value)


def test_doc_without_markers_fails_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = tmp_path / "results.md"
    doc.write_text("# no markers\n")
    rc = cli.main(
        ["bench", "scaling", "--plot", str(tmp_path / "p.png"), "--doc", str(doc)]
    )  # the default (full) bench would take minutes: it must not start
    assert rc == 2
    assert "scaling:begin" in capsys.readouterr().err
    assert doc.read_text() == "# no markers\n"
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--agents", "2,3"], "--agents"),
        (["--agents", "3,x"], "--agents"),
        (["--graphs", "complete,star"], "--graphs"),
        (["--controllers", "central"], "--controllers"),
        (["--duration", "nan"], "--duration"),
        (["--doc", "R.md"], "--doc needs --plot"),
    ],
)
def test_bad_options_are_named(
    args: list[str], names: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "scaling", *args])
    assert exc.value.code == 2
    assert names in capsys.readouterr().err


def test_probe_replays_the_tick_and_leaves_the_closed_loop_alone() -> None:
    t = cableless(team(3, schedule="synchronous"))  # no cables: the kinematic plant
    traj = make_trajectory(TrajectorySpec("circle", {}))
    K = t.controller.admm_iterations

    def loop(ctl: DistributedTeam) -> ClosedLoopLog:
        plant = KinematicPlant(t, *initial_plant_state(t, traj))
        return run_closed_loop(t, traj, plant, ctl, 1.0)

    probed = bs.ProbedTeam(t, None, frozenset(range(30)), cap=8)  # every tick
    log = loop(probed)
    assert np.array_equal(np.array(log.p_robots), np.array(loop(DistributedTeam(t)).p_robots))
    assert len(probed.counts) == 30
    for count, residual in zip(probed.counts, log.consensus_residual_m, strict=True):
        # the closed loop's residual after K iterations is the probe's K-th
        if residual <= bs.TOLERANCE_M:
            assert count is not None and 1 <= count <= K
        else:
            assert count is None or K < count <= 8
    assert any(c is not None for c in probed.counts)

    # The probe's first K iterations are this tick's: the same residual, exactly.
    ctl = DistributedTeam(t)
    plant = KinematicPlant(t, *initial_plant_state(t, traj))
    run_closed_loop(t, traj, plant, ctl, 0.5)
    load, robots = measure(t, plant, model.team_circles(t))
    c = t.controller
    ref = sample_horizon(traj, 0.5, c.dt_s, c.horizon_steps + 1)
    trace = bs.agreement_trace(ctl, load, robots, ref, tol_m=0.0, cap=K + 2)
    assert len(trace) == K + 2 and all(x > 0 for x in trace)
    assert trace[K - 1] == ctl.tick(load, robots, ref).consensus_residual_m


def test_probe_stops_at_the_tolerance_and_counts_are_aggregated_worst_first() -> None:
    t = cableless(team(3))  # the kinematic plant has no cables
    traj = make_trajectory(TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]}))
    ctl = DistributedTeam(t)
    plant = KinematicPlant(t, *initial_plant_state(t, traj))
    load, robots = measure(t, plant, model.team_circles(t))
    c = t.controller
    ref = sample_horizon(traj, 0.0, c.dt_s, c.horizon_steps + 1)
    full = bs.agreement_trace(ctl, load, robots, ref, tol_m=0.0, cap=6)
    tol = sorted(full)[len(full) // 2]  # reached somewhere inside the trace
    cut = bs.agreement_trace(ctl, load, robots, ref, tol_m=tol, cap=6)
    first = next(k for k, x in enumerate(full) if x <= tol)
    assert cut == full[: first + 1]
    assert bs.worst_count([1, 3, 2]) == 3
    assert bs.worst_count([1, None, 2]) is None
    with pytest.raises(ValueError, match="iterations_for_1cm"):
        bs.worst_count([])
