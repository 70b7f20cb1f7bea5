"""``flycrane-sitl faults`` through its command line: rows listed, refused, run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from onboard.config import SafetyConfig
from sitl.testbed import netns

T0 = 1000.0
SAFETY = SafetyConfig()

# --- 3. the matrix through the command line ---------------------------------------------


def _faults(*args: str, timeout_s: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl.cli", "faults", *args],
        capture_output=True, text=True, timeout=timeout_s, check=False,
    )  # fmt: skip


def test_cli_lists_rows_and_refuses_unknown_ones() -> None:
    out = _faults("--list")
    assert out.returncode == 0
    for name in ("loss-5", "loss-20", "delay-20", "delay-50", "reorder", "kill", "mocap-0.3",
                 "mocap-2", "mocap-clock", "mavlink-cut", "skew-5", "skew-50", "solver-nan",
                 "rc-track", "rc-takeoff"):  # fmt: skip
        assert name in out.stdout
    bad = _faults("--rows", "loss-5,nope")
    assert bad.returncode == 2 and "'nope'" in bad.stderr


NETNS = netns.unavailable_reason()


@pytest.mark.timeout(600)
def test_cli_runs_a_loopback_row_and_a_netns_row(tmp_path: Path) -> None:
    rows = "solver-nan" if NETNS else "solver-nan,loss-5"
    out_json = tmp_path / "faults.json"
    run_ = _faults("--scenario", "line", "--rows", rows, "--workdir", str(tmp_path / "w"),
                   "--json", str(out_json))  # fmt: skip
    assert out_json.exists(), run_.stdout + run_.stderr
    doc = json.loads(out_json.read_text())
    by_name = {r["name"]: r for r in doc["rows"]}
    for r in doc["rows"]:
        assert {"fault", "expected", "observed", "pass", "rms_pos_m"} <= set(r)
        assert "did not complete" not in r["observed"], r
    assert doc["tried"] == len(rows.split(","))
    assert "faults survived / tried" in run_.stdout

    nan = by_name["solver-nan"]["figures"]
    reuse = SafetyConfig().plan_reuse_s
    # the injector fired: the victim flew its shifted plan, then held; nothing
    # non-finite reached a peer; the others held with it (team hold)
    assert nan["victim_hold_after_s"] is not None
    assert reuse - 0.1 <= nan["victim_hold_after_s"] <= reuse + 0.4, nan
    assert nan["non_finite_rejected"] == 0
    assert set(nan["hold_after_start_s"]) == {"0", "1", "2"}
    assert "solver_failed" in nan["alerts"] and "peer_stopped" in nan["alerts"]
    assert math.isfinite(by_name["solver-nan"]["rms_pos_m"])

    if NETNS:
        pytest.skip(f"netns row not run: {NETNS}")
    loss = by_name["loss-5"]
    seen = sum(c[0] for c in loss["loss_counters"].values())
    dropped = sum(c[1] for c in loss["loss_counters"].values())
    assert seen > 1000 and 0.02 < dropped / seen < 0.09, loss["loss_counters"]
    assert loss["figures"]["tracking_samples"] > 100
    assert math.isfinite(loss["rms_pos_m"])
