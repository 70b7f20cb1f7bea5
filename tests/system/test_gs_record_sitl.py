"""``flycrane-gs record`` and ``report`` on a hovering SITL team (the full stack)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from groundstation.plots import FIGURES, plot_recording
from groundstation.recorder import Recorder, record
from groundstation.report import (
    metrics_from_samples,
    poses_from_truth,
    read_recording,
    report,
)
from onboard.config import TEAMS_DIR
from onboard.core.reference import TrajectorySpec
from onboard.protocol import messages

TEAM_FILE = TEAMS_DIR / "paper3.toml"

# --- SITL -------------------------------------------------------------------------------


@pytest.mark.timeout(240)
def test_record_report_on_a_hovering_sitl_team(tmp_path: Path) -> None:
    from groundstation import flight as gs_flight
    from groundstation.heartbeat import heartbeat
    from onboard.io.bus.zenoh import ZenohBus
    from onboard.io.zenoh_config import load_config
    from sitl.testbed.mission import Observer
    from sitl.testbed.stack import Stack

    path = tmp_path / "flight.mcap"

    async def fly(stack: Stack) -> tuple[Observer, list[messages.ReferenceAnnouncement]]:
        team = stack.team
        async with (
            ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus,
            heartbeat(bus, team, "test"),
        ):
            obs = Observer(bus, team)
            recorder = Recorder(path, team, team_toml=TEAM_FILE.read_text())
            stop = asyncio.Event()
            task = asyncio.create_task(record(bus, recorder, stop=stop))
            await obs.wait_modes({"IDLE"}, 120.0, "start-up")
            await gs_flight.launch(bus, obs.watch)
            hover = np.mean([b["load"].p for _, b in obs.truth[-30:]], axis=0)
            spec = TrajectorySpec("hover", {"position_m": hover.tolist()})
            announcement = await gs_flight.start(bus, obs.watch, spec, 0.5)
            await asyncio.sleep(6.0)
            stop.set()
            await task
            return obs, [announcement]

    with Stack(TEAM_FILE, tmp_path / "stack", onboard_args=("--no-compile",)) as stack:
        try:
            obs, refs = asyncio.run(fly(stack))
        except BaseException:
            print(stack.logs())
            raise
    team = stack.team
    rec = read_recording(path)
    assert rec.complete and rec.statuses and rec.references and rec.consensus_messages > 0
    got = report(rec)
    direct = metrics_from_samples(team, poses_from_truth(obs.truth, team.n_robots), refs)
    assert got.pose_source == "sim/truth"
    # the 6 s after the start were scored (how many samples depends on how fast the busy
    # machine let the simulator publish; the span they cover does not)
    assert got.tracking_span_s > 4.0 and direct.tracking_span_s > 4.0
    assert abs(got.tracking_samples - direct.tracking_samples) < 0.1 * direct.tracking_samples
    assert got.rms_pos_m == pytest.approx(direct.rms_pos_m, abs=5e-3)
    assert got.max_pos_m == pytest.approx(direct.max_pos_m, abs=5e-3)
    assert got.rms_ori_deg == pytest.approx(direct.rms_ori_deg, abs=0.5)
    assert got.alpha_violations == direct.alpha_violations
    assert got.solve_ms_p50 > 0 and got.solve_ms_p99 >= got.solve_ms_p50
    assert 0.0 <= got.deadline_miss_ratio <= 1.0

    # MoCap only (drop the truth): the same figures within MoCap noise
    rec.truth = []
    mocap = report(rec)
    assert mocap.pose_source == "mocap"
    assert mocap.rms_pos_m == pytest.approx(direct.rms_pos_m, abs=5e-3)
    assert mocap.max_pos_m == pytest.approx(direct.max_pos_m, abs=1e-2)
    assert mocap.rms_ori_deg == pytest.approx(direct.rms_ori_deg, abs=0.5)

    files = plot_recording(rec, tmp_path / "figs")
    assert len(files) == len(FIGURES)
    assert all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files)
