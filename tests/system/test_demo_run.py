"""``flycrane-sitl demo`` end to end on the full stack, and a mission that fails."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from groundstation import report as gs_report
from groundstation.plots import FIGURES
from onboard.config import load_team
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.protocol import messages
from sitl.testbed import demo

T0 = 1_700_000_000.0

# --- the demo, end to end ---------------------------------------------------------------


@pytest.mark.timeout(420)
def test_demo_line_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib.image

    from sitl.cli import main

    out = tmp_path / "line"
    json_path = tmp_path / "demo.json"
    rc = main(["demo", "--scenario", "line", "--out", str(out), "--json", str(json_path)])
    captured = capsys.readouterr()
    doc = json.loads(json_path.read_text())
    assert doc["completed"], (doc.get("error"), captured.err[-6000:])
    assert rc == (0 if doc["passed"] else 1), (rc, doc["acceptance"])
    assert doc["passed"] == all(c["ok"] for c in doc["acceptance"])
    assert [c["figure"] for c in doc["acceptance"]] == [c.key for c in demo.TRACKING]
    # the JSON: the report's keys, the run's description, the demo's own figures
    keys = set(gs_report.Metrics().as_json()) | {"scenario", "agents", "graph", "controller"}
    keys |= {"completed", "peak_pitch_deviation_deg", "goal_error_m", "reference", "files"}
    assert keys <= set(doc), keys - set(doc)
    assert (doc["scenario"], doc["agents"], doc["graph"], doc["controller"]) == (
        "line",
        3,
        "complete",
        "distributed",
    )
    # ground truth over the whole 10 s line (~100 Hz; fewer when the machine is busy)
    assert doc["duration_s"] == 10.0 and doc["pose_source"] == "sim/truth"
    assert doc["tracking_samples"] > 0 and doc["tracking_span_s"] > 9.5
    assert json.loads((out / "report.json").read_text()) == doc
    # the report table was printed, with the acceptance lines
    assert "rms_pos_m" in captured.out and "line / distributed / N = 3: completed" in captured.out
    assert "load error" in captured.err  # the progress display
    # every output file exists
    expected = {"team.toml", "flight.mcap", "report.json", "sitl.log"}
    expected |= {f"agent{i}.log" for i in range(3)} | {f"{name}.png" for name in FIGURES}
    assert expected <= set(doc["files"]), expected - set(doc["files"])
    for name in expected:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert any((out / "logs").iterdir())  # the agents' tick logs
    assert load_team(out / "team.toml") == demo.build_team(
        3, "complete", "distributed", demo.SCENARIOS["line"]
    )
    for name in FIGURES:
        image = matplotlib.image.imread(out / f"{name}.png")
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100, name
    # the recording is readable and gives the same figures for the same window
    rec = gs_report.read_recording(out / "flight.mcap")
    assert rec.complete and rec.team is not None and rec.team.name == "paper3"
    announced = [json.loads(a.to_json()) for a in rec.references]
    assert doc["reference"] in announced and len(announced) == 2  # transfer, then the line
    reference = messages.ReferenceAnnouncement.from_json(json.dumps(doc["reference"]))
    poses, source = rec.poses()
    again = gs_report.metrics_from_samples(rec.team, poses, [reference], pose_source=source)
    assert again.tracking_samples == doc["tracking_samples"]
    assert again.rms_pos_m == pytest.approx(doc["rms_pos_m"])
    assert again.max_ori_deg == pytest.approx(doc["max_ori_deg"])
    # the scored window is the line: [0, 0, 0.675] → [0, 5, 1], after the transfer
    assert reference.trajectory == make_trajectory(TrajectorySpec("line", {})).spec
    assert announced[0]["trajectory"]["params"]["end_m"] == pytest.approx([0.0, 0.0, 0.675])


def test_a_mission_that_fails_exits_2_with_a_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sitl.cli import main

    def failing_flight(
        run: demo.Run, compile_ocp: bool, stream: Any, sitl_args: Sequence[str] = ()
    ) -> None:
        assert list(sitl_args) == ["--profile", "nominal", "--seed", "0"]
        run.out_dir.mkdir(parents=True)
        run.error = "MissionError: take-off: agents in {0: 'TAKEOFF'} after 60.0 s"

    monkeypatch.setattr(demo, "fly_run", failing_flight)
    out = tmp_path / "out"
    assert main(["demo", "--scenario", "circle", "--out", str(out)]) == 2
    doc = json.loads((out / "report.json").read_text())
    assert not doc["completed"] and not doc["passed"] and "take-off" in doc["error"]
    assert doc["rms_pos_m"] is None and doc["files"] == ["report.json"]
    assert "NOT completed: MissionError: take-off" in capsys.readouterr().out
