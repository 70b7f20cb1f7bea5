"""The paper's flights, end to end on the full stack (docs/design.md §7).

``launch (arm → take-off lifts the load → hover) → hover → run (transfer to the
trajectory's start → settle → the trajectory) → hover → land``, flown through
the ground station's own procedures (:mod:`groundstation.flight`: the same
code as ``flycrane-gs launch``, ``run`` and ``land``), judged against the
simulator's ground truth (``sim/truth``) with :mod:`groundstation.report`.

:func:`fly_mission` is the one implementation: a :class:`FlightPlan` says what
to fly between take-off and landing. Its trajectory is built from the load's
hover position after take-off — the bench's line starts there, the demo's
scenarios (:mod:`sitl.testbed.demo`) are in the paper's absolute coordinates and get
the transfer ``flycrane-gs run`` flies. :func:`fly` flies the bench's line on a
:class:`~sitl.testbed.stack.Stack` (``flycrane-sitl bench mission``, the full-stack
test) and adds the tick-log figures.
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

from groundstation import flight as gs_flight
from groundstation import report
from groundstation.heartbeat import heartbeat
from onboard.config import TEAMS_DIR, ConfigError, TeamConfig, dump_team_toml, load_team
from onboard.core.reference import TrajectorySpec
from onboard.protocol import keys, messages
from onboard.protocol.truth import decode_truth
from sitl.plants.world import plate_lowest_z, plate_radius_m
from sitl.profile import drawn, parse_profile
from sitl.testbed import ticks
from sitl.testbed.closed_loop import add_rate_option, with_controller
from sitl.testbed.stack import Stack

FloatArray = NDArray[np.float64]

#: The paper's line (§IV-B2, Fig. 6): [0, 0, 0.675] → [0, 5, 1], from the hover point.
LINE_DELTA_M = (0.0, 5.0, 0.325)

#: A step of the mission did not happen (with the agents' modes and reasons).
MissionError = gs_flight.FlightError


@dataclass(frozen=True)
class FlightPlan:
    """What the team flies between take-off and landing."""

    #: Name of the trajectory phase (progress display, error messages).
    name: str
    #: The trajectory, given the load's hover position after take-off [m].
    trajectory: Callable[[FloatArray], TrajectorySpec]
    #: Hover after take-off, before anything else [s].
    hover_s: float = 3.0
    #: Hover at the trajectory's start after a transfer [s].
    settle_s: float = gs_flight.SETTLE_S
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
    #: The landing from ground truth (:func:`landing_figures`).
    landing: dict[str, Any] = field(default_factory=dict)


#: The load has touched down once its lowest point is this close to the ground it rests on
#: (``load.initial_position_m``'s height) [m].
TOUCHDOWN_TOLERANCE_M = 0.01
#: A robot is down below this height [m].
ROBOT_DOWN_M = 0.3


def landing_figures(
    team: TeamConfig,
    truth: Sequence[tuple[float, dict[str, Any]]],
    tensions: Sequence[tuple[float, NDArray[np.float64]]],
    land_s: float,
) -> dict[str, Any]:
    """From the simulator's ground truth after ``land`` at ``land_s``: when and how fast the
    load touched down, whether it did before every robot, the lowest cable tension until
    then (the coordinated landing keeps the cables taut), and when the last robot was down."""
    touch_z = team.load.initial_position_m[2] + TOUCHDOWN_TOLERANCE_M
    radius = plate_radius_m(team)
    after = [(t, b) for t, b in truth if t >= land_s and "load" in b]
    touch = next(
        ((t, b) for t, b in after if plate_lowest_z(radius, b["load"].p, b["load"].q) <= touch_z),
        None,
    )
    out: dict[str, Any] = {"touchdown_s": None, "touchdown_speed_mps": None}
    if touch is not None:
        t_touch, bodies = touch
        v = bodies["load"].v
        out["touchdown_s"] = t_touch - land_s
        out["touchdown_speed_mps"] = None if v is None else float(np.linalg.norm(v))
        robots = [bodies.get(f"uav{i}") for i in range(team.n_robots)]
        out["load_first"] = all(r is not None and float(r.p[2]) > ROBOT_DOWN_M for r in robots)
        lowering = [x for t, x in tensions if land_s <= t < t_touch]  # the ground takes it then
        out["min_tension_n"] = float(np.min(lowering)) if lowering else None
    down = [
        t
        for t, b in after
        if all(
            f"uav{i}" in b and float(b[f"uav{i}"].p[2]) < ROBOT_DOWN_M for i in range(team.n_robots)
        )
    ]
    out["robots_down_s"] = (down[0] - land_s) if down else None
    return out


@dataclass
class MissionResult:
    rms_pos_m: float = float("nan")
    max_pos_m: float = float("nan")
    rms_ori_deg: float = float("nan")
    max_ori_deg: float = float("nan")
    alpha_min_rad: float = float("nan")
    alpha_max_rad: float = float("nan")
    alpha_violations: int = 0
    min_separation_m: float = float("nan")
    landed_disarmed: bool = False
    solve_ms_p50: float = float("nan")
    #: The tick logs' figures (:mod:`sitl.testbed.ticks`, NaN without tick logs).
    tick_latency_ms_p50: float = float("nan")
    tick_latency_ms_p99: float = float("nan")
    first_send_ms_p50: float = float("nan")
    cpu_ms_per_tick_p50: float = float("nan")
    cpu_ms_per_tick_p99: float = float("nan")
    solve_ms_per_iteration_p50: float = float("nan")
    solve_cpu_ms_per_iteration_p50: float = float("nan")
    deadline_miss_ratio: float = float("nan")
    #: Longest event-loop stall of any agent while it ran the DNMPC (wall time) [ms].
    loop_lag_max_ms: float = float("nan")
    #: Longest stretch an agent's tick held its event loop (CPU time) [ms].
    block_max_ms: float = float("nan")
    dnmpc_ticks: int = 0
    tracking_samples: int = 0
    tracking_span_s: float = 0.0
    commands: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class Observer:
    """Ground-station side: the team's statuses (every one, with its arrival time), the
    simulator's ground truth, the trajectories started, and the mission's phase."""

    def __init__(self, bus: Any, team: TeamConfig) -> None:
        self.bus = bus
        self.team = team
        self.watch = gs_flight.TeamWatch(bus, team, keep_history=True)
        self.truth: list[tuple[float, dict[str, Any]]] = []
        #: Cable tensions (N, 2) [N] from the ground truth's extras, with its time.
        self.tensions: list[tuple[float, FloatArray]] = []
        #: Announcements of the trajectories started so far, in order.
        self.references: list[messages.ReferenceAnnouncement] = []
        self.phase = "start-up"
        self.phase_since_s = time.time()
        bus.subscribe(keys.truth_key(team.name), self._on_truth)

    @property
    def status(self) -> dict[int, messages.AgentStatus]:
        return self.watch.statuses

    @property
    def history(self) -> list[tuple[float, messages.AgentStatus]]:
        return self.watch.history

    def _on_truth(self, key: str, payload: bytes) -> None:
        try:
            t, _, bodies = decode_truth(payload)
        except (ValueError, KeyError):
            return
        self.truth.append((t, bodies))
        try:  # the extras decode_truth leaves out: what the landing is judged on
            tension = np.asarray(json.loads(payload)["extra"]["cable_tensions_n"], dtype=float)
        except (ValueError, KeyError, TypeError):
            return
        if tension.ndim == 2 and np.all(np.isfinite(tension)):
            self.tensions.append((t, tension))

    def set_phase(self, phase: str) -> None:
        self.phase, self.phase_since_s = phase, time.time()

    def say(self, line: str) -> None:
        """What the ground station's procedures report; the demo shows its own progress."""

    def modes(self) -> dict[int, str]:
        return self.watch.modes()

    def load_position(self, samples: int = 30) -> FloatArray:
        """Mean ground-truth load position over the last ``samples`` samples."""
        recent = [b["load"].p for _, b in self.truth[-samples:] if "load" in b]
        if not recent:
            raise MissionError(f"{self.phase}: no ground truth of the load")
        return np.asarray(np.mean(recent, axis=0), dtype=float)

    async def wait_modes(self, wanted: set[str], timeout_s: float, what: str) -> None:
        n = self.team.n_robots
        await self.watch.until(
            lambda s: len(s) == n and all(x.mode in wanted for x in s.values()), timeout_s, what
        )


async def fly_mission(
    obs: Observer, plan: FlightPlan, flight: FlightLog | None = None
) -> FlightLog:
    """Fly ``plan`` from the ground back to the ground; :class:`MissionError` if a step fails.

    ``flight`` (filled in as the mission goes, so a caller keeps what was flown when a
    later step fails) is returned; a new one by default. The driver is the operator's
    ground station: it beats the ground-station heartbeat all along (docs/design.md §8).
    """
    flight = FlightLog() if flight is None else flight
    async with heartbeat(obs.bus, obs.team, "mission"):
        return await _fly_mission(obs, plan, flight)


async def _fly_mission(obs: Observer, plan: FlightPlan, flight: FlightLog) -> FlightLog:
    await obs.wait_modes({"IDLE"}, 120.0, "start-up")
    obs.set_phase("launch")
    await gs_flight.launch(obs.bus, obs.watch, say=obs.say)
    flight.commands += ["preflight", "arm", "takeoff"]
    obs.set_phase("hover")
    await asyncio.sleep(plan.hover_s)
    hover = obs.load_position()
    flight.hover_m = hover.tolist()
    spec = plan.trajectory(hover)
    obs.set_phase(plan.name)
    run = gs_flight.RunLog()
    try:
        await gs_flight.run_trajectory(
            obs.bus,
            obs.watch,
            spec,
            start_in_s=plan.start_in_s,
            settle_s=plan.settle_s,
            say=_phases(obs, plan.name),
            log=run,
        )
    finally:
        flight.transfer, flight.trajectory = run.transfer, run.trajectory
        obs.references += [a for a in (run.transfer, run.trajectory) if a is not None]
        flight.commands += ["start"] * ((run.transfer is not None) + (run.trajectory is not None))
    flight.trajectory_done_s = run.done_s
    obs.set_phase("hover")
    await asyncio.sleep(plan.final_hover_s)
    obs.set_phase("landing")
    flight.land_s = time.time()
    await gs_flight.land(obs.bus, obs.watch, say=obs.say)
    flight.commands.append("land")
    await asyncio.sleep(1.0)
    truth_end = obs.truth[-1][1] if obs.truth else {}
    flight.landing = landing_figures(obs.team, obs.truth, obs.tensions, flight.land_s)
    flight.landed_disarmed = all(m == "IDLE" for m in obs.modes().values()) and all(
        f"uav{i}" in truth_end and float(truth_end[f"uav{i}"].p[2]) < 0.3
        for i in range(obs.team.n_robots)
    )
    obs.set_phase("done")
    return flight


def _phases(obs: Observer, name: str) -> Callable[[str], None]:
    """Follow ``run_trajectory``'s steps in the observer's phase (for the progress line)."""

    def say(line: str) -> None:
        obs.say(line)
        if line.startswith("transfer:"):
            obs.set_phase("transfer")
        elif line.startswith("settling"):
            obs.set_phase("settle")
        elif line.startswith(f"{name}:") or line.startswith("start:"):
            obs.set_phase(name)

    return say


async def fly(stack: Stack, line_delta_m: Sequence[float] = LINE_DELTA_M) -> MissionResult:
    """Fly the bench's mission (the paper's line from the hover point) and measure it."""
    from onboard.io.bus.zenoh import ZenohBus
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
    result.min_separation_m = m.min_separation_m
    result.tracking_samples, result.tracking_span_s = m.tracking_samples, m.tracking_span_s


def tick_figures(result: MissionResult, log_dir: Path) -> None:
    """The tick logs' figures (:func:`sitl.testbed.ticks.tick_figures`)."""
    for key, value in ticks.tick_figures(log_dir).items():
        setattr(result, key, int(value) if key == "dnmpc_ticks" else value)


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl bench mission", description=__doc__)
    ap.add_argument("--team", default=str(TEAMS_DIR / "paper3.toml"))
    ap.add_argument("--workdir", help="keep logs and configs here (default: a temp dir)")
    ap.add_argument("--compile", action="store_true", help="compile the OCP to C onboard")
    ap.add_argument("--schedule", choices=["synchronous", "pipelined"], help="override")
    add_rate_option(ap)
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument(
        "--profile", default="nominal", help="the simulator's realism profile (sitl.profile)"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the profile's draw")
    args = ap.parse_args(list(argv))
    try:
        parse_profile(args.profile)
        team = with_controller(load_team(args.team), schedule=args.schedule, rate_hz=args.rate_hz)
    except (ConfigError, ValueError) as exc:
        ap.error(str(exc))
    sitl_args = ("--profile", args.profile, "--seed", str(args.seed))
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(args.workdir or tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        team_file = workdir / "team.toml"
        team_file.write_text(dump_team_toml(team), encoding="utf-8")
        onboard_args = () if args.compile else ("--no-compile",)
        with Stack(team_file, workdir, onboard_args=onboard_args, sitl_args=sitl_args) as stack:
            result = asyncio.run(fly(stack))
            codes = stack.returncodes()
        perturbation = drawn(workdir / "sitl.log")
    out = result.as_dict() | {"returncodes": codes, "perturbation": perturbation}
    for key, value in out.items():
        print(f"{key:>26}: {value:.4g}" if isinstance(value, float) else f"{key:>26}: {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0
