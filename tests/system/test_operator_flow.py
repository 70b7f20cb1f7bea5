"""The README's flight typed by hand: exactly its commands, separate processes, default options.

``flycrane-sitl run`` (its PX4s set up: ``--params``), three ``flycrane-onboard
run``, ``flycrane-gs monitor`` (the operator's terminal: its heartbeat is what the
agents' ground-station watchdog hears), then ``flycrane-gs launch``, ``run
circle``, ``land`` — each with nothing but ``--team`` (and ``--id``, and the
simulator's ``--params``), as the README tells an operator, while
``flycrane-gs record --topics`` keeps what the judge reads: the simulator's ground
truth, the reference and the statuses. Judged from that truth with ``flycrane-gs
report``: robots never closer than 0.5 m, α inside its bounds, the circle within
the demo's acceptance, every drone landed and disarmed.

The recorder is the test's instrument, not part of the README's flight, and on a
real team it runs on the ground station's computer. Here it shares two cores
with the simulated companion computers: recording every topic (the 120 Hz MoCap
of four bodies, the consensus vectors) costs a sixth of a core, and on a slow
day about half of such flights failed (docs/results.md, 2026-12-22).

Default options means fixed default ports (Zenoh 7447, MAVLink 14540+i): the
whole flight runs in a network namespace of its own (:class:`sitl.testbed.netns.IsolatedHost`),
so it can neither collide with another run nor reach anything outside. Needs
root and iproute2 (``.ci/bootstrap`` installs it); skipped with the reason
otherwise. Every process is killed when the test ends, failed or not.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from onboard.config import load_team
from sitl.testbed import netns

pytestmark = pytest.mark.timeout(900)

ROOT = Path(__file__).resolve().parents[2]
TEAM = "onboard/config/teams/paper3.toml"
#: The PX4 parameters the README gives the simulator (docs/px4-setup.md).
PX4_PARAMS = "onboard/config/px4/indoor.params"
BIN = Path(sys.executable).parent
#: What ``flycrane-gs report`` judges the flight from (module docstring).
JUDGED = "sim/truth,reference,agent/*/status"
#: The demo's acceptance for the circle (sitl.testbed.demo.TRACKING).
ACCEPTANCE = {"rms_pos_m": 0.03, "max_pos_m": 0.06, "max_ori_deg": 5.0}


class Flight:
    """The processes of one hand-typed flight inside an isolated host, with their logs."""

    def __init__(self, host: netns.IsolatedHost, workdir: Path) -> None:
        self.host = host
        self.workdir = workdir
        self.background: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, *command: str) -> subprocess.Popen[bytes]:
        log = (self.workdir / f"{name}.log").open("wb")
        proc = subprocess.Popen(
            self.host.argv(str(BIN / command[0]), *command[1:]),
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        self.background.append((name, proc))
        return proc

    def run(self, *command: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            self.host.argv(str(BIN / command[0]), *command[1:]),
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )

    def logs(self) -> str:
        parts = []
        for name, _ in self.background:
            text = (self.workdir / f"{name}.log").read_text(errors="replace")
            parts.append(f"--- {name} ---\n{text[-3000:]}")
        return "\n".join(parts)

    def stop(self) -> None:
        for _, proc in self.background:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for _, proc in self.background:
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.fixture
def flight(tmp_path: Path) -> Iterator[Flight]:
    reason = netns.unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    with netns.IsolatedHost() as host:
        f = Flight(host, tmp_path)
        try:
            yield f
        except BaseException:
            print(f.logs())
            raise
        finally:
            f.stop()


def _watch_until(f: Flight, mode: str, timeout_s: float, every_s: float = 2.0) -> str:
    """What the operator does: watch the monitor until every agent is in ``mode``; the
    last frame seen."""
    deadline = time.monotonic() + timeout_s
    frame = ""
    while time.monotonic() < deadline:
        frame = f.run("flycrane-gs", "monitor", "--team", TEAM, "--once", timeout_s=30).stdout
        rows = [line for line in frame.splitlines() if line[:1].isdigit()]
        if len(rows) == 3 and all(f"| {mode} " in r for r in rows):
            return frame
        time.sleep(every_s)
    raise AssertionError(f"agents not {mode} after {timeout_s} s:\n{frame}\n{f.logs()}")


def _wait_until_idle(f: Flight, timeout_s: float) -> None:
    """Every agent IDLE (the agents compile their OCP to C at start-up)."""
    _watch_until(f, "IDLE", timeout_s)


def test_the_readme_flight_by_hand_is_safe(flight: Flight) -> None:
    f = flight
    f.start("sitl", "flycrane-sitl", "run", "--team", TEAM, "--params", PX4_PARAMS)
    for i in range(3):
        f.start(f"agent{i}", "flycrane-onboard", "run", "--team", TEAM, "--id", str(i))
    f.start("monitor", "flycrane-gs", "monitor", "--team", TEAM)  # the operator's terminal
    _wait_until_idle(f, 300.0)
    recording = f.workdir / "flight.mcap"
    recorder = f.start(
        "record", "flycrane-gs", "record", "-o", str(recording), "--team", TEAM, "--topics", JUDGED
    )
    time.sleep(2.0)

    for step in (("launch",), ("run", "circle"), ("land",)):
        done = f.run("flycrane-gs", *step, "--team", TEAM)
        assert done.returncode == 0, f"{step}: {done.stdout}\n{done.stderr}\n{f.logs()}"
    landed = f.run("flycrane-gs", "monitor", "--team", TEAM, "--once", timeout_s=30).stdout
    assert sum("| IDLE " in line for line in landed.splitlines()) == 3, landed

    recorder.send_signal(signal.SIGINT)
    recorder.wait(timeout=20.0)
    out = f.workdir / "report.json"
    rep = f.run("flycrane-gs", "report", str(recording), "--json", str(out), timeout_s=120)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    m = json.loads(out.read_text())
    assert m["pose_source"] == "sim/truth"
    assert m["tracking_span_s"] > 20.0  # the transfer, the 20 s circle
    for key, limit in ACCEPTANCE.items():
        assert m[key] <= limit, (key, m)
    assert m["alpha_violations"] == 0, m
    assert m["min_separation_m"] >= 0.5, m
    c = load_team(ROOT / TEAM).controller  # the flight's α stayed inside (5) all along
    assert c.alpha_min_rad <= m["flight_alpha_min_rad"], m
    assert m["flight_alpha_max_rad"] <= c.alpha_max_rad, m


def test_the_pilot_taking_a_drone_over_stops_the_team_and_is_never_undone(
    flight: Flight,
) -> None:
    """The same processes; hovering after ``launch``, drone 1's pilot moves the sticks
    (``flycrane-sitl control``: PX4 switches to POSCTL). The monitor shows agent 1 in
    HOLD saying why and the others holding with it; the autopilot's own mode log shows
    no OFFBOARD after the takeover; ``land`` puts every drone down and disarmed."""
    f = flight
    f.start("sitl", "flycrane-sitl", "run", "--team", TEAM, "--params", PX4_PARAMS)
    for i in range(3):
        f.start(f"agent{i}", "flycrane-onboard", "run", "--team", TEAM, "--id", str(i))
    f.start("monitor", "flycrane-gs", "monitor", "--team", TEAM)  # the operator's terminal
    _wait_until_idle(f, 300.0)
    done = f.run("flycrane-gs", "launch", "--team", TEAM)
    assert done.returncode == 0, f"{done.stdout}\n{done.stderr}\n{f.logs()}"
    pilot = '{"rc_override": {"vehicle": 1}}'
    sent = f.run("flycrane-sitl", "control", "--team", TEAM, pilot, timeout_s=30)
    assert sent.returncode == 0, sent.stdout + sent.stderr
    frame = _watch_until(f, "HOLD", 10.0, every_s=0.5)
    assert "agent 1: HOLD entered" in frame, frame
    alerts = " ".join(line.strip() for line in frame.split("alerts:", 1)[1].splitlines())
    reason = alerts.split("agent 1: HOLD entered", 1)[1].split(" agent ", 1)[0]
    assert "POSCTL" in reason and "Pilot took over using sticks" in reason, frame
    time.sleep(3.0)  # the service streams nothing, asks for nothing: the pilot keeps it
    log = (f.workdir / "sitl.log").read_text(errors="replace").splitlines()
    took = next(k for k, line in enumerate(log) if "vehicle 1: Pilot took over" in line)
    assert not [ln for ln in log[took:] if "vehicle 1: mode" in ln and ln.endswith("OFFBOARD")]
    done = f.run("flycrane-gs", "land", "--team", TEAM)
    assert done.returncode == 0, f"{done.stdout}\n{done.stderr}\n{f.logs()}"
    landed = f.run("flycrane-gs", "monitor", "--team", TEAM, "--once", timeout_s=30).stdout
    assert sum("| IDLE " in line for line in landed.splitlines()) == 3, landed
