"""The paper's flights, end to end on the full stack (DESIGN §7; issues: onboard service, demo).

``arm → takeoff (lifts the load) → hover → [transfer to the trajectory's start →
settle] → the trajectory → hover → land``, commanded over Zenoh exactly as a
ground station would (``agent/<i>/cmd`` queries through
:mod:`groundstation.commands`; each ``start`` also publishes its
:class:`~onboard.messages.ReferenceAnnouncement`), judged against the
simulator's ground truth (``sim/truth``) with :mod:`groundstation.report`.

:func:`fly_mission` is the one implementation: a :class:`FlightPlan` says what
to fly between take-off and landing. Its trajectory is built from the load's
hover position after take-off — the bench's line starts there, the demo's
scenarios (:mod:`sitl.demo`) are in the paper's absolute coordinates. When the
trajectory starts elsewhere, the team first flies a minimum-jerk ``line``
transfer to its start pose and hovers ``settle_s`` there. :func:`fly` flies
the bench's line on a :class:`~sitl.stack.Stack` (``flycrane-sitl bench
mission``, the full-stack test) and adds the tick-log figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation import commands, report
from onboard import messages
from onboard import quaternion as quat
from onboard.config import TEAMS_DIR, TeamConfig
from onboard.reference import TrajectorySpec, make_trajectory
from sitl.mocap import decode_truth
from sitl.stack import Stack

FloatArray = NDArray[np.float64]

#: The paper's line (§IV-B2, Fig. 6): [0, 0, 0.675] → [0, 5, 1], from the hover point.
LINE_DELTA_M = (0.0, 5.0, 0.325)
#: A trajectory starting closer than this to the hover point needs no transfer [m].
TRANSFER_TOLERANCE_M = 0.01


class MissionError(RuntimeError):
    """A step of the mission did not happen (with the agents' modes)."""


@dataclass(frozen=True)
class FlightPlan:
    """What the team flies between take-off and landing."""

    #: Name of the trajectory phase (progress display, error messages).
    name: str
    #: The trajectory, given the load's hover position after take-off [m].
    trajectory: Callable[[FloatArray], TrajectorySpec]
    #: Hover after take-off, before anything else [s].
    hover_s: float = 3.0
    #: Peak speed of the transfer's minimum-jerk line (1.875 · length / duration) [m/s].
    transfer_peak_mps: float = 0.5
    #: Shortest transfer [s].
    transfer_min_s: float = 3.0
    #: Hover at the trajectory's start after a transfer [s].
    settle_s: float = 3.0
    #: Hover after the trajectory, before landing [s].
    final_hover_s: float = 2.0
    #: Delay between each ``start`` command and the trajectory's t = 0 [s].
    start_in_s: float = 1.0


def line_plan(delta_m: Sequence[float] = LINE_DELTA_M) -> FlightPlan:
    """The bench's flight: a minimum-jerk line from the hover point by ``delta_m``."""
    delta = np.asarray(delta_m, dtype=float)

    def line(hover: FloatArray) -> TrajectorySpec:
        return TrajectorySpec(
            "line", {"start_m": hover.tolist(), "end_m": (hover + delta).tolist()}
        )

    return FlightPlan("line", line)


def transfer_spec(
    hover_m: FloatArray, target: TrajectorySpec, peak_mps: float, min_s: float
) -> TrajectorySpec | None:
    """Minimum-jerk ``line`` from ``hover_m`` to ``target``'s start pose, or ``None`` if close.

    The duration makes the peak speed ``peak_mps`` (at least ``min_s``); the yaw
    is the start's. ``ValueError`` if the target starts tilted (a line cannot
    get there) — every trajectory of :mod:`onboard.reference` starts level.
    """
    start = make_trajectory(target).sample(0.0)
    roll, pitch, yaw = quat.to_euler(start.q)
    if max(abs(roll), abs(pitch)) > 1e-6:
        raise ValueError(f"{target.kind}: starts tilted (roll {roll}, pitch {pitch}); no transfer")
    end = np.asarray(start.p, dtype=float)
    distance = float(np.linalg.norm(end - hover_m))
    if distance < TRANSFER_TOLERANCE_M:
        return None
    duration = max(min_s, 1.875 * distance / peak_mps)
    return TrajectorySpec(
        "line",
        {
            "start_m": np.asarray(hover_m, dtype=float).tolist(),
            "end_m": end.tolist(),
            "duration_s": duration,
            "yaw_rad": float(yaw),
        },
    )


@dataclass
class FlightLog:
    """What :func:`fly_mission` did, with the times a report needs (UNIX s)."""

    hover_m: list[float] | None = None
    transfer: messages.ReferenceAnnouncement | None = None
    trajectory: messages.ReferenceAnnouncement | None = None
    #: When every agent was back in HOVER after the trajectory.
    trajectory_done_s: float = math.nan
    #: When ``land`` was sent (the end of the final hover).
    land_s: float = math.nan
    landed_disarmed: bool = False
    commands: list[str] = field(default_factory=list)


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
    """Ground-station side: statuses, truth, commands, and the mission's phase."""

    def __init__(self, bus: Any, team: TeamConfig) -> None:
        self.bus = bus
        self.team = team
        self.status: dict[int, messages.AgentStatus] = {}
        self.truth: list[tuple[float, dict[str, Any]]] = []
        #: Announcements of the trajectories started so far, in order.
        self.references: list[messages.ReferenceAnnouncement] = []
        self.phase = "start-up"
        self.phase_since_s = time.time()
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

    def set_phase(self, phase: str) -> None:
        self.phase, self.phase_since_s = phase, time.time()

    def modes(self) -> dict[int, str]:
        return {i: s.mode for i, s in sorted(self.status.items())}

    def load_position(self, samples: int = 30) -> FloatArray:
        """Mean ground-truth load position over the last ``samples`` samples."""
        recent = [b["load"].p for _, b in self.truth[-samples:] if "load" in b]
        if not recent:
            raise MissionError(f"{self.phase}: no ground truth of the load")
        return np.asarray(np.mean(recent, axis=0), dtype=float)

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

    async def start(
        self, spec: TrajectorySpec, start_in_s: float
    ) -> messages.ReferenceAnnouncement:
        """``start`` on every agent and the reference announcement; raises unless all acked."""
        start = time.time() + start_in_s
        answers = await commands.start_trajectory(self.bus, self.team, spec, start)
        if not commands.all_acked(answers):
            refused = [a.line() for a in answers if not a.ok]
            raise MissionError(f"start {spec.kind} refused: {refused}")
        announcement = messages.ReferenceAnnouncement(trajectory=spec, start_time_s=start)
        self.references.append(announcement)
        return announcement

    async def follow(self, announcement: messages.ReferenceAnnouncement, what: str) -> None:
        """Wait until the announced trajectory has ended and every agent hovers again."""
        end = announcement.start_time_s + make_trajectory(announcement.trajectory).duration_s
        await asyncio.sleep(max(0.0, end - time.time()) + 0.5)
        await self.wait_modes({"HOVER"}, 10.0, f"end of {what}")


async def fly_mission(
    obs: Observer, plan: FlightPlan, flight: FlightLog | None = None
) -> FlightLog:
    """Fly ``plan`` from the ground back to the ground; :class:`MissionError` if a step fails.

    ``flight`` (filled in as the mission goes, so a caller keeps what was flown when a
    later step fails) is returned; a new one by default.
    """
    flight = FlightLog() if flight is None else flight
    await obs.wait_modes({"IDLE"}, 120.0, "start-up")
    obs.set_phase("arm")
    await obs.command("arm")
    # take-off is refused until the autopilot reports armed: retry briefly
    obs.set_phase("take-off")
    await obs.command("takeoff", retry_s=5.0)
    flight.commands += ["arm", "takeoff"]
    await obs.wait_modes({"HOVER"}, 60.0, "take-off")
    obs.set_phase("hover")
    await asyncio.sleep(plan.hover_s)
    hover = obs.load_position()
    flight.hover_m = hover.tolist()
    spec = plan.trajectory(hover)
    transfer = transfer_spec(hover, spec, plan.transfer_peak_mps, plan.transfer_min_s)
    if transfer is not None:
        obs.set_phase("transfer")
        flight.transfer = await obs.start(transfer, plan.start_in_s)
        flight.commands.append("start")
        await obs.follow(flight.transfer, "the transfer")
        obs.set_phase("settle")
        await asyncio.sleep(plan.settle_s)
    obs.set_phase(plan.name)
    flight.trajectory = await obs.start(spec, plan.start_in_s)
    flight.commands.append("start")
    await obs.follow(flight.trajectory, f"the {plan.name}")
    flight.trajectory_done_s = time.time()
    obs.set_phase("hover")
    await asyncio.sleep(plan.final_hover_s)
    obs.set_phase("landing")
    flight.land_s = time.time()
    await obs.command("land")
    flight.commands.append("land")
    await obs.wait_modes({"IDLE"}, 40.0, "landing")
    await asyncio.sleep(1.0)
    truth_end = obs.truth[-1][1] if obs.truth else {}
    flight.landed_disarmed = all(m == "IDLE" for m in obs.modes().values()) and all(
        f"uav{i}" in truth_end and float(truth_end[f"uav{i}"].p[2]) < 0.3
        for i in range(obs.team.n_robots)
    )
    obs.set_phase("done")
    return flight


async def fly(stack: Stack, line_delta_m: Sequence[float] = LINE_DELTA_M) -> MissionResult:
    """Fly the bench's mission (the paper's line from the hover point) and measure it."""
    from onboard.io.zenoh_bus import ZenohBus
    from onboard.io.zenoh_config import load_config

    team = stack.team
    result = MissionResult()
    async with ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus:
        obs = Observer(bus, team)
        flight = await fly_mission(obs, line_plan(line_delta_m))
        result.commands = flight.commands
        result.landed_disarmed = flight.landed_disarmed
        assert flight.trajectory is not None  # fly_mission raises otherwise
        tracking(result, team, obs.truth, flight.trajectory)
    stack.stop()  # flush the tick logs before reading them
    tick_figures(result, stack.workdir / "logs")
    return result


def tracking(
    result: MissionResult,
    team: TeamConfig,
    truth: list[tuple[float, dict[str, Any]]],
    reference: messages.ReferenceAnnouncement,
) -> None:
    """Load pose error against the reference, and α, over the line (ground truth).

    The same computation as ``flycrane-gs report`` on a recording of the flight.
    """
    poses = report.poses_from_truth(truth, team.n_robots)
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
