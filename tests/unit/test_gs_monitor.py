"""Ground-station monitor, pure half: known statuses → rendered cells (no bus, no clock)."""

from __future__ import annotations

import asyncio
import io
import json
import re
import time

import numpy as np
import pytest

from groundstation.monitor import ALPHA_MARK, TeamView, render, run_monitor
from onboard.config import TEAMS_DIR, TeamConfig, load_team
from onboard.core.reference import TrajectorySpec
from onboard.io.bus.memory import MemoryNetwork
from onboard.protocol import keys, messages

NOW = 1_700_000_000.0


@pytest.fixture(scope="module")
def team() -> TeamConfig:
    return load_team(TEAMS_DIR / "paper3.toml")


def status(i: int, **kw: object) -> messages.AgentStatus:
    fields: dict[str, object] = {
        "agent_id": i,
        "mode": "HOVER",
        "t_s": NOW,
        "tick": 1234,
        "deadline_policy": "reuse_last",
        "health": {"autopilot": True, "mocap_fresh": True},
        "solve_ms": 12.3 + i,
        "admm_iterations": 10,
        "deadline_misses": i,
        "consensus_residual_m": 1.5e-3,
        "robot_p": np.array([float(i), 1.0, 1.5]),
        "alpha_rad": 1.2,
        "load_p": np.array([0.0, 0.0, 0.675]),
        "load_q": np.array([1.0, 0.0, 0.0, 0.0]),
    }
    fields.update(kw)
    return messages.AgentStatus(**fields)  # type: ignore[arg-type]


def feed(view: TeamView, s: messages.AgentStatus, now_s: float) -> None:
    view.on_status(keys.status_key(view.team.name, s.agent_id), s.to_json(), now_s)


def rows(text: str) -> dict[str, list[str]]:
    """First cell → cells, for every ``|``-separated line."""
    out = {}
    for line in text.splitlines():
        if "|" in line:
            cells = [c.strip() for c in line.split("|")]
            out[cells[0]] = cells
    return out


def test_known_team_state_renders_every_cell(team: TeamConfig) -> None:
    view = TeamView(team)
    feed(view, status(0), NOW - 0.12)
    feed(
        view,
        status(1, alerts=("peer_lost: agent 2 silent for 0.600 s (peer_lost_s = 0.5)",)),
        NOW - 0.12,
    )
    feed(view, status(2, alerts=("peer_late: agent 0 missed an iteration deadline",)), NOW)
    spec = TrajectorySpec("hover", {"position_m": [0.0, 0.0, 0.7]})
    ref = messages.ReferenceAnnouncement(trajectory=spec, start_time_s=NOW - 3.0)
    view.on_reference(ref.to_json(), NOW)
    text = render(view, NOW, width=200)
    r = rows(text)
    assert r["agent"][:4] == ["agent", "mode", "age", "links"]
    assert r["agent"][9] == "alpha [0.785,2.094]"
    assert r["0"] == [
        "0",
        "HOVER",
        "0.1s",
        "1:ok 2:ok",
        "12.3",
        "10",
        "1.5e-03",
        "0",
        "+0.00 +1.00 +1.50",
        "1.200",
    ]
    assert r["1"][3] == "0:ok 2:LOST"
    assert r["1"][4] == "13.3" and r["1"][7] == "1"
    assert r["2"][3] == "0:late 1:ok"
    team_row = r["team"]
    assert team_row[1] == "load +0.00 +0.00 +0.68 rpy +0.0 +0.0 +0.0 deg (agent 0)"
    assert team_row[2] == "ref hover t=3.0 s of inf"
    assert team_row[3] == "err 0.025 m 0.0 deg"
    assert "agent 1: peer_lost: agent 2 silent" in text
    assert "SILENT" not in text
    assert "malformed: 0" in text


def test_silent_agent_is_marked_not_dropped(team: TeamConfig) -> None:
    view = TeamView(team)
    feed(view, status(0), NOW)
    feed(view, status(1, mode="TRACKING"), NOW - 2.5)  # last heard 2.5 s ago
    # agent 2 never heard
    text = render(view, NOW)
    r = rows(text)
    assert r["0"][1] == "HOVER"
    assert r["1"][1] == "SILENT (TRACKING)" and r["1"][2] == "2.5s"
    assert r["1"][8] == "+1.00 +1.00 +1.50"  # last known values kept
    assert r["2"][1] == "SILENT" and r["2"][2] == "-"
    assert "agent 1: SILENT for 2.5 s" in text
    assert "agent 2: SILENT (never heard)" in text
    # the same agent heard again is no longer silent
    feed(view, status(1, mode="TRACKING"), NOW)
    assert rows(render(view, NOW))["1"][1] == "TRACKING"


def test_alpha_near_a_bound_is_marked(team: TeamConfig) -> None:
    c, margin = team.controller, team.safety.alpha_margin_rad
    view = TeamView(team)
    feed(view, status(0, alpha_rad=c.alpha_min_rad + 0.5 * margin), NOW)
    feed(view, status(1, alpha_rad=c.alpha_max_rad - 0.5 * margin), NOW)
    feed(view, status(2, alpha_rad=c.alpha_max_rad - 2.0 * margin), NOW)
    text = render(view, NOW, width=200)
    r = rows(text)
    assert r["0"][9].endswith(f" {ALPHA_MARK}")
    assert r["1"][9].endswith(f" {ALPHA_MARK}")
    assert not r["2"][9].endswith(ALPHA_MARK)
    assert "agent 0: alpha 0.810 rad near a bound" in text
    assert "agent 2: alpha" not in text


def test_alpha_is_not_judged_where_the_cables_hang_slack(team: TeamConfig) -> None:
    """On the ground, in TAKEOFF, in PX4's Land: α near a bound is no alarm."""
    view = TeamView(team)
    low = team.controller.alpha_min_rad - 0.5
    for i, mode in enumerate(("IDLE", "TAKEOFF", "LANDING")):
        feed(view, status(i, mode=mode, alpha_rad=low), NOW)
    text = render(view, NOW, width=200)
    r = rows(text)
    assert not any(r[str(i)][9].endswith(ALPHA_MARK) for i in range(3)), text
    assert "near a bound" not in text


def test_hold_and_mocap_stale_alerts(team: TeamConfig) -> None:
    view = TeamView(team)
    why = "the autopilot switched to POSCTL (autopilot: INFO Pilot took over using sticks)"
    feed(view, status(0, mode="HOLD"), NOW - 0.8)
    feed(view, status(0, mode="HOLD", reason=why), NOW)
    feed(view, status(1, health={"autopilot": True, "mocap_fresh": False}), NOW)
    feed(view, status(2), NOW)
    text = render(view, NOW, width=200)
    assert f"agent 0: HOLD entered 0.8 s ago: {why}" in text
    narrow = render(view, NOW, width=60).splitlines()  # the reason wraps, whole
    start = next(k for k, line in enumerate(narrow) if "agent 0: HOLD" in line)
    assert all(len(line) <= 60 for line in narrow)
    wrapped = " ".join(line.strip() for line in narrow[start : start + 4])
    assert f"agent 0: HOLD entered 0.8 s ago: {why}" in wrapped
    assert "agent 1: MoCap stale" in text


def test_hold_age_is_the_agents_own_when_it_says(team: TeamConfig) -> None:
    """A monitor started while the team already held: the agent's ``mode_since_s`` (on
    its clock, 40 s before its status; the monitor's clock 5 s off) gives the age."""
    view = TeamView(team)
    feed(view, status(0, mode="HOLD", t_s=NOW + 5.0, mode_since_s=NOW - 35.0), NOW - 0.5)
    text = render(view, NOW, width=200)
    assert "agent 0: HOLD entered 40.5 s ago" in text


def test_a_landing_says_whether_the_team_lowers_the_load_together(team: TeamConfig) -> None:
    from onboard.core.reference import TrajectorySpec

    view = TeamView(team)
    down = TrajectorySpec("line", {"start_m": [0.0, 0.0, 1.2], "end_m": [0.0, 0.0, 0.6]})
    why = "abort command: lowering the load together"
    feed(view, status(0, mode="ABORT", reason=why, descent=down, descent_start_s=NOW), NOW)
    feed(view, status(1, mode="LANDING", reason="land command"), NOW)
    text = render(view, NOW, width=200)
    assert f"agent 0: ABORT, in the team's descent: {why}" in text
    assert "agent 1: LANDING, the autopilot's Land: land command" in text


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"not json",
        b"[1, 2, 3]",
        b'{"agent_id": 0}',
        b"\xff\xfe\x00",
        b"{" * 100_000,
        json.dumps({**json.loads(status(0).to_json()), "tick": -1}).encode(),
        json.dumps({**json.loads(status(0).to_json()), "robot_p": [1e400, 0, 0]}).encode(),
        json.dumps({**json.loads(status(0).to_json()), "mode": "FLYING"}).encode(),
        json.dumps({**json.loads(status(0).to_json()), "extra": 1}).encode(),
        b'{"agent_id": 0, "agent_id": 0}',
    ],
)
def test_malformed_status_is_counted_never_raised(team: TeamConfig, payload: bytes) -> None:
    view = TeamView(team)
    feed(view, status(0), NOW)
    view.on_status(keys.status_key(team.name, 0), payload, NOW)
    assert view.malformed["status"].count == 1
    text = render(view, NOW)
    assert "malformed: status 1 (last: " in text
    assert rows(text)["0"][1] == "HOVER"  # the good status is kept


def test_status_on_the_wrong_key_or_outside_the_team_is_dropped(team: TeamConfig) -> None:
    view = TeamView(team)
    view.on_status(keys.status_key(team.name, 1), status(0).to_json(), NOW)
    view.on_status(keys.status_key(team.name, 7), status(7).to_json(), NOW)
    view.on_load_pose(b"{}", NOW)
    view.on_reference(b'{"trajectory": {"kind": "nope"}, "start_time_s": 0}', NOW)
    assert view.malformed["status"].count == 2
    assert view.malformed["mocap"].count == 1
    assert view.malformed["reference"].count == 1
    assert view.agents[0].status is None and 7 not in view.agents
    render(view, NOW)


def test_mocap_load_pose_is_preferred_and_lines_fit_the_width(team: TeamConfig) -> None:
    view = TeamView(team)
    for i in range(3):
        feed(view, status(i), NOW)
    pose = messages.PoseSample(
        t_s=NOW, p=np.array([0.1, 0.2, 0.7]), q=np.array([1.0, 0.0, 0.0, 0.0])
    )
    view.on_load_pose(pose.to_json(), NOW)
    text = render(view, NOW, width=60)
    assert all(len(line) <= 60 for line in text.splitlines())
    full = render(view, NOW, width=300)
    assert "load +0.10 +0.20 +0.70" in full and "(mocap)" in full
    assert "ref -" in full and "err -" in full


def test_live_loop_redraws_and_survives_malformed_peers(team: TeamConfig) -> None:
    """The IO half on an in-memory bus: ≥ 5 frames/s, garbage from a peer counted."""

    async def scenario() -> tuple[str, TeamView]:
        net = MemoryNetwork()
        gs, peer = net.bus("gs"), net.bus("peer")
        out = io.StringIO()
        task = asyncio.create_task(run_monitor(gs, team, out=out, duration_s=1.0))
        await asyncio.sleep(0.2)
        for _ in range(3):
            peer.publish(keys.status_key(team.name, 0), status(0, t_s=time.time()).to_json())
            peer.publish(keys.status_key(team.name, 1), b'{"agent_id": "x"')
            peer.publish(keys.status_key(team.name, 2), b"\x00" * 100)
            await asyncio.sleep(0.1)
        view = await task
        await gs.close()
        await peer.close()
        return out.getvalue(), view

    text, view = asyncio.run(scenario())
    frames = text.split("\x1b[H\x1b[2J")[1:]
    assert len(frames) >= 5
    assert view.malformed["status"].count == 6
    last = frames[-1]
    assert "malformed: status 6" in last
    assert re.search(r"^0 +\| HOVER ", last.replace("\r\n", "\n"), re.MULTILINE), last


def test_the_formation_row_shows_the_closest_robots_and_the_alpha_range(team: TeamConfig) -> None:
    view = TeamView(team)
    feed(view, status(0, robot_p=np.array([0.0, 0.0, 2.0]), alpha_rad=1.30), NOW)
    feed(view, status(1, robot_p=np.array([0.3, 0.0, 2.0]), alpha_rad=1.45), NOW)
    feed(view, status(2, robot_p=np.array([2.0, 0.0, 2.0]), alpha_rad=1.31), NOW)
    cells = rows(render(view, NOW))["formation"]
    assert cells[1] == "separation min 0.30 m (0-1) LOW"  # below safety.min_separation_m
    assert cells[2] == "alpha 1.300..1.450 rad"
    far = TeamView(team)
    for i in range(3):
        feed(far, status(i, robot_p=np.array([float(i), 0.0, 2.0])), NOW)
    assert rows(render(far, NOW))["formation"][1] == "separation min 1.00 m (0-1)"
    assert rows(render(TeamView(team), NOW))["formation"][1:] == ["separation -", "alpha -"]


def test_the_mocap_row_and_its_alerts_come_from_the_bridges_status(team: TeamConfig) -> None:
    view = TeamView(team)
    assert rows(render(view, NOW, width=200))["mocap"] == ["mocap", "no bridge status"]
    figures = {"rate_hz": 120.0, "published": 1200.0, "occluded": 0.0, "invalid": 0.0}
    st = messages.MocapStatus(
        t_s=NOW,
        system="vicon",
        latency_ms=5.0,
        frames=1200,
        dropped_frames=0,
        bridge_ms_p99=0.8,
        bodies={
            "load": {**figures, "rejected": 2.0, "age_s": 0.008},
            "uav0": {**figures, "rejected": 0.0, "age_s": 1.5},
            "uav1": {**figures, "rejected": 0.0},
        },
    )
    view.on_mocap_status(st.to_json(), NOW)
    text = render(view, NOW, width=200)
    assert rows(text)["mocap vicon, bridge p99 0.8 ms"][1] == "load 120 Hz 2 drop 2 jump"
    assert "mocap bridge: uav0 not seen for 1.5 s" in text
    assert "mocap bridge: uav1 never seen" in text
    assert "load not seen" not in text
    later = render(view, NOW + 4.0, width=200)
    assert "mocap bridge: status silent for 4.0 s" in later
    view.on_mocap_status(b'{"t": 1}', NOW)
    assert view.malformed["mocap_status"].count == 1


def test_the_autopilots_recent_messages_are_shown_with_the_alerts(team: TeamConfig) -> None:
    view = TeamView(team)
    texts = ((NOW - 30.0, "INFO Takeoff detected"), (NOW - 2.0, "CRITICAL Preflight Fail: ekf2"))
    feed(view, status(0, autopilot_texts=texts), NOW)
    text = render(view, NOW + 1.0, width=200)
    assert "agent 0: autopilot said 3.0 s ago: CRITICAL Preflight Fail: ekf2" in text
    assert "Takeoff detected" not in text  # older than AUTOPILOT_TEXT_SHOWN_S
