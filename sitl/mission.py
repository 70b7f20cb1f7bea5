"""The paper's flight, end to end on the full stack (DESIGN §7; issue: onboard service).

``arm → takeoff (lifts the load) → hover → time-polynomial straight line →
hover → land``, commanded over Zenoh exactly as a ground station would
(``agent/<i>/cmd`` queries), judged against the simulator's ground truth
(``sim/truth``) and the agents' MCAP tick logs. Used by the full-stack test and
by ``flycrane-sitl bench mission``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation import commands, report
from onboard import messages
from onboard.config import TEAMS_DIR, TeamConfig
from onboard.reference import TrajectorySpec, make_trajectory
from sitl.mocap import decode_truth
from sitl.stack import Stack

FloatArray = NDArray[np.float64]

#: The paper's line (§IV-B2, Fig. 6): [0, 0, 0.675] → [0, 5, 1], from the hover point.
LINE_DELTA_M = (0.0, 5.0, 0.325)


class MissionError(RuntimeError):
    """A step of the mission did not happen (with the agents' modes)."""


@dataclass
class MissionResult:
    rms_pos_m: float = float("nan")
    max_pos_m: float = float("nan")
    rms_ori_deg: float = float("nan")
    max_ori_deg: float = float("nan")
    alpha_min_rad: float = float("nan")
    alpha_max_rad: float = float("nan")
    alpha_violations: int = 0
    landed_disarmed: bool = False
    deadline_miss_ratio: float = float("nan")
    setpoint_latency_p99_ms: float = float("nan")
    solve_ms_p50: float = float("nan")
    dnmpc_ticks: int = 0
    #: Longest event-loop stall of any agent while it ran the DNMPC (wall time) [ms].
    loop_lag_max_ms: float = float("nan")
    #: Longest stretch an agent's tick held its event loop (CPU time) [ms].
    block_max_ms: float = float("nan")
    tracking_samples: int = 0
    commands: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class Observer:
    """Ground-station side: statuses, truth, commands."""

    def __init__(self, bus: Any, team: TeamConfig) -> None:
        self.bus = bus
        self.team = team
        self.status: dict[int, messages.AgentStatus] = {}
        self.truth: list[tuple[float, dict[str, Any]]] = []
        bus.subscribe(messages.status_key(team.name, "*"), self._on_status)
        bus.subscribe(messages.truth_key(team.name), self._on_truth)

    def _on_status(self, key: str, payload: bytes) -> None:
        try:
            s = messages.AgentStatus.from_json(payload)
        except messages.MessageError:
            return
        self.status[s.agent_id] = s

    def _on_truth(self, key: str, payload: bytes) -> None:
        try:
            t, _, bodies = decode_truth(payload)
        except (ValueError, KeyError):
            return
        self.truth.append((t, bodies))

    def modes(self) -> dict[int, str]:
        return {i: s.mode for i, s in sorted(self.status.items())}

    async def wait_modes(self, wanted: set[str], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        n = self.team.n_robots
        while not (len(self.status) == n and all(m in wanted for m in self.modes().values())):
            if time.monotonic() > deadline:
                raise MissionError(f"{what}: agents in {self.modes()} after {timeout_s} s")
            await asyncio.sleep(0.1)

    async def command(
        self, name: str, retry_s: float = 0.0, **kw: Any
    ) -> list[commands.AgentAnswer]:
        """Ask every agent (the ground station's code); raises unless all acknowledged."""
        answers = await commands.send_command(self.bus, self.team, name, retry_s=retry_s, **kw)
        if not commands.all_acked(answers):
            refused = [a.line() for a in answers if not a.ok]
            raise MissionError(f"{name} refused: {refused}")
        return answers


async def fly(stack: Stack, line_delta_m: Sequence[float] = LINE_DELTA_M) -> MissionResult:
    """Fly the mission on a running stack and measure it."""
    from onboard.io.zenoh_bus import ZenohBus
    from onboard.io.zenoh_config import load_config

    team = stack.team
    result = MissionResult()
    async with ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus:
        obs = Observer(bus, team)
        await obs.wait_modes({"IDLE"}, 120.0, "start-up")
        await obs.command("arm")
        # take-off is refused until the autopilot reports armed: retry briefly
        await obs.command("takeoff", retry_s=5.0)
        result.commands += ["arm", "takeoff"]
        await obs.wait_modes({"HOVER"}, 60.0, "take-off")
        await asyncio.sleep(3.0)
        hover = np.mean([t[1]["load"].p for t in obs.truth[-30:]], axis=0)
        spec = TrajectorySpec(
            "line",
            {"start_m": hover.tolist(), "end_m": (hover + np.asarray(line_delta_m)).tolist()},
        )
        start = time.time() + 1.0
        await obs.command("start", trajectory=spec, start_time_s=start)
        result.commands.append("start")
        duration = make_trajectory(spec).duration_s
        await asyncio.sleep(1.0 + duration + 0.5)
        await obs.wait_modes({"HOVER"}, 10.0, "end of the line")
        await asyncio.sleep(2.0)
        await obs.command("land")
        result.commands.append("land")
        await obs.wait_modes({"IDLE"}, 40.0, "landing")
        await asyncio.sleep(1.0)
        truth_end = obs.truth[-1][1] if obs.truth else {}
        result.landed_disarmed = all(m == "IDLE" for m in obs.modes().values()) and all(
            float(truth_end[f"uav{i}"].p[2]) < 0.3 for i in range(team.n_robots)
        )
        tracking(result, team, obs.truth, spec, start)
    stack.stop()  # flush the tick logs before reading them
    tick_figures(result, stack.workdir / "logs")
    return result


def tracking(
    result: MissionResult,
    team: TeamConfig,
    truth: list[tuple[float, dict[str, Any]]],
    spec: TrajectorySpec,
    start_s: float,
) -> None:
    """Load pose error against the reference, and α, over the line (ground truth).

    The same computation as ``flycrane-gs report`` on a recording of the flight.
    """
    poses = report.poses_from_truth(truth, team.n_robots)
    reference = messages.ReferenceAnnouncement(trajectory=spec, start_time_s=start_s)
    m = report.metrics_from_samples(team, poses, [reference], pose_source="sim/truth")
    if m.tracking_samples == 0:
        raise MissionError("no ground truth during the line")
    result.rms_pos_m, result.max_pos_m = m.rms_pos_m, m.max_pos_m
    result.rms_ori_deg, result.max_ori_deg = m.rms_ori_deg, m.max_ori_deg
    result.alpha_min_rad, result.alpha_max_rad = m.alpha_min_rad, m.alpha_max_rad
    result.alpha_violations = m.alpha_violations
    result.tracking_samples = m.tracking_samples


def tick_figures(result: MissionResult, log_dir: Path) -> None:
    """Deadline misses, tick-start → setpoint latency and solve times from the tick logs."""
    from onboard.io.ticklog import read_records

    latencies, solves, lags, busy = [], [], [], []
    missed = iterations = ticks = 0
    if not log_dir.exists():
        return
    for rec in read_records(log_dir, topics=["tick"]):
        r = rec.record
        ticks += 1
        missed += int(r.get("missed_iterations", 0))
        iterations += int(r.get("iterations", 0))
        latencies.append(float(r.get("latency_s", np.nan)))
        solves.append(float(r.get("solve_ms", np.nan)))
        lags.append(float(r.get("loop_lag_max_s", np.nan)))
        busy.append(float(r.get("block_max_s", np.nan)))
    if ticks:
        result.dnmpc_ticks = ticks
        result.deadline_miss_ratio = missed / max(1, iterations)
        result.setpoint_latency_p99_ms = float(1e3 * np.nanpercentile(latencies, 99))
        result.solve_ms_p50 = float(np.nanmedian(solves))
        result.loop_lag_max_ms = float(1e3 * np.nanmax(lags))
        result.block_max_ms = float(1e3 * np.nanmax(busy))


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl bench mission", description=__doc__)
    ap.add_argument("--team", default=str(TEAMS_DIR / "paper3.toml"))
    ap.add_argument("--workdir", help="keep logs and configs here (default: a temp dir)")
    ap.add_argument("--compile", action="store_true", help="compile the OCP to C onboard")
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(list(argv))
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(args.workdir or tmp)
        onboard_args = () if args.compile else ("--no-compile",)
        with Stack(Path(args.team), workdir, onboard_args=onboard_args) as stack:
            result = asyncio.run(fly(stack))
            codes = stack.returncodes()
    out = result.as_dict() | {"returncodes": codes}
    for key, value in out.items():
        print(f"{key:>26}: {value:.4g}" if isinstance(value, float) else f"{key:>26}: {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0
