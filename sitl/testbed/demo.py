"""``flycrane-sitl demo``: one command flies a paper experiment (§IV) on the full stack.

It writes the team file, launches the SITL and N ``flycrane-onboard`` processes
(:class:`sitl.testbed.stack.Stack`, loopback, free ports), records every team key from
the ground station's Zenoh session into ``flight.mcap``
(:class:`groundstation.recorder.Recorder`), flies the whole mission with
:func:`sitl.testbed.mission.fly_mission` — arm, take-off, hover, a minimum-jerk transfer
to the scenario's start, settle, the scenario, hover, land — while a progress
line shows the phase, the agents' modes and the current load error, then
scores the **scenario** (not the transfer) from the recording, draws the
figures (:func:`groundstation.plots.plot_recording`) and prints the report.

Scenarios (:data:`SCENARIOS`; trajectories of :mod:`onboard.core.reference` in the
paper's absolute coordinates) and their acceptance figures (N = 3,
distributed, paper parameters):

``circle``, ``line``, ``yaw``
    ``rms_pos_m ≤ 0.03``, ``max_pos_m ≤ 0.06``, ``max_ori_deg ≤ 5``,
    ``alpha_violations = 0``.
``obstacle``
    The line past the paper's sphere ([0.6, 3, 1] m, radius 0.5 m, 1 m safety
    distance from its centre, added to ``controller.obstacles``):
    ``min_obstacle_center_dist_m ≥ 0.98`` and ``goal_error_m ≤ 0.10``.
``spiral``
    No absolute figure: with ``--controller both`` (the spiral's default) the
    distributed RMS must be ≤ 1.25 × the centralized RMS of the same settings.

``--controller both`` flies the scenario twice (distributed, then centralized,
each in its own sub-directory of ``--out``); each run is judged like a single
run and, in addition, ``rms_ratio`` = distributed / centralized ``rms_pos_m``
must be ≤ 1.25. The same figures apply whatever ``--agents`` / ``--graph``.

Figures of a run (JSON ``report.json``; NaN is ``null``): the keys of
:mod:`groundstation.report` computed over the scenario's window
``[start, start + duration]`` only (poses *and* agent statuses), plus

``min_obstacle_center_dist_m``
    Smallest robot-centre-to-obstacle-centre distance in the window
    (``null`` without obstacles).
``peak_pitch_deviation_deg``
    Largest |pitch(q_L) − pitch(q_ref)| in the window (Z-Y-X Euler angles).
``goal_error_m``
    |p_L − p_ref(end)|, p_L averaged over the last 0.5 s of the final hover
    (before ``land``).
``solve_ms_per_iteration_p50``
    Median over the window's DNMPC statuses of ``solve_ms / admm_iterations``.
``tick_latency_ms_p50`` / ``_p99``, ``first_send_ms_p50``, ``cpu_ms_per_tick_p50`` / ``_p99``,
``solve_cpu_ms_per_iteration_p50``, ``loop_lag_max_ms``, ``block_max_ms``, ``dnmpc_ticks``
    From the agents' tick logs (``logs/``), the ticks that began in the window
    (:mod:`sitl.testbed.ticks`).

and ``scenario``, ``agents``, ``graph``, ``controller``, ``completed`` (the
mission landed with every agent IDLE), ``passed``, ``acceptance`` (one entry
per figure; a figure of a flight that did not complete is never ``ok`` and is
printed ``NOT JUDGED``), ``reference`` (the scored announcement), ``land_s``, ``error``,
``out_dir``, ``files``.

Output directory (default ``./demo-out/<scenario>-<controller>``): ``team.toml``,
``flight.mcap``, the PNG figures, ``report.json``, the processes' logs
(``sitl.log``, ``agent<i>.log``, tick logs in ``logs/``) and Zenoh configs.

Exit status: 0 when every run completed and met its acceptance figures; 1 when
an acceptance figure failed (each failing figure is printed); 2 when the
mission could not be flown (the failing step, the agents' modes and the tails
of the logs are printed).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import math
import signal
import sys
import time
import traceback
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Literal, TextIO, cast

import numpy as np

from groundstation import report as gs_report
from onboard.config import (
    TEAMS_DIR,
    ConfigError,
    ControllerKind,
    GraphConfig,
    GraphKind,
    Obstacle,
    TeamConfig,
    dump_team_toml,
    load_team,
    regular_team,
)
from onboard.core import quaternion as quat
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.protocol import messages
from sitl.profile import drawn, parse_profile
from sitl.testbed import ticks
from sitl.testbed.bench.closed_loop import PAPER_OBSTACLE  # the paper's sphere (§IV-B2)
from sitl.testbed.closed_loop import (
    add_disturbance_option,
    add_rate_option,
    with_controller,
    with_disturbance,
)
from sitl.testbed.mission import FlightLog, FlightPlan, MissionError, Observer, fly_mission
from sitl.testbed.stack import Stack

CONTROLLERS = ("distributed", "centralized")
#: Acceptance of ``--controller both``: distributed RMS ≤ this × centralized RMS.
RMS_RATIO_LIMIT = 1.25
#: The final hover's last stretch averaged for ``goal_error_m`` [s].
GOAL_AVERAGE_S = 0.5


@dataclass(frozen=True)
class Criterion:
    """One acceptance figure: ``run[key] op limit`` (a missing or NaN value fails)."""

    key: str
    op: Literal["<=", ">="]
    limit: float

    def check(self, value: Any, completed: bool = True) -> dict[str, Any]:
        """The verdict on ``value``; a figure of a run that did not complete never passes."""
        ok = completed and isinstance(value, int | float) and math.isfinite(value)
        if ok:
            ok = value <= self.limit if self.op == "<=" else value >= self.limit
        return {
            "figure": self.key,
            "op": self.op,
            "limit": self.limit,
            "value": value,
            "ok": ok,
            "completed": completed,
        }


TRACKING = (
    Criterion("rms_pos_m", "<=", 0.03),
    Criterion("max_pos_m", "<=", 0.06),
    Criterion("max_ori_deg", "<=", 5.0),
    Criterion("alpha_violations", "<=", 0),
)


@dataclass(frozen=True)
class Scenario:
    """A paper experiment: trajectory (absolute), team adjustments, acceptance."""

    name: str
    spec: TrajectorySpec
    obstacles: tuple[Obstacle, ...] = ()
    acceptance: tuple[Criterion, ...] = ()
    #: ``--controller`` when none is given.
    default_controller: str = "distributed"


SCENARIOS: dict[str, Scenario] = {
    "circle": Scenario("circle", TrajectorySpec("circle", {}), acceptance=TRACKING),
    "line": Scenario("line", TrajectorySpec("line", {}), acceptance=TRACKING),
    "yaw": Scenario("yaw", TrajectorySpec("yaw_rotation", {}), acceptance=TRACKING),
    "spiral": Scenario("spiral", TrajectorySpec("spiral", {}), default_controller="both"),
    "obstacle": Scenario(
        "obstacle",
        TrajectorySpec("line", {}),
        obstacles=(PAPER_OBSTACLE,),
        acceptance=(
            Criterion("min_obstacle_center_dist_m", ">=", 0.98),
            Criterion("goal_error_m", "<=", 0.10),
        ),
    ),
}

#: Rows of the report table, in order (rows without any value are left out).
TABLE_KEYS = (
    "rms_pos_m",
    "max_pos_m",
    "rms_ori_deg",
    "max_ori_deg",
    "alpha_violations",
    "alpha_min_rad",
    "alpha_max_rad",
    "min_obstacle_dist_m",
    "min_obstacle_center_dist_m",
    "peak_pitch_deviation_deg",
    "goal_error_m",
    "solve_ms_p50",
    "solve_ms_p99",
    "solve_ms_per_iteration_p50",
    "solve_cpu_ms_per_iteration_p50",
    "deadline_miss_ratio",
    "tick_latency_ms_p50",
    "tick_latency_ms_p99",
    "first_send_ms_p50",
    "cpu_ms_per_tick_p50",
    "cpu_ms_per_tick_p99",
    "loop_lag_max_ms",
    "consensus_residual_p50_m",
    "consensus_residual_max_m",
    "tracking_samples",
    "tracking_span_s",
)


class DemoError(RuntimeError):
    """The demo cannot be set up as asked (message names the option or key)."""


# --- team -----------------------------------------------------------------------------


def build_team(
    agents: int, graph: str, controller: str, scenario: Scenario, team_file: str | None = None
) -> TeamConfig:
    """The team flown: ``team_file`` if given, else ``paper3`` for N = 3 on the complete
    graph, else the regular N-gon; the scenario's obstacles; ``controller.kind``."""
    if team_file is not None:
        team = load_team(team_file)
    elif agents == 3 and graph == "complete":
        team = load_team(TEAMS_DIR / "paper3.toml")
    else:
        try:
            kind = cast(GraphKind, graph)
            team = regular_team(agents, name=f"{graph}{agents}", graph=GraphConfig(kind))
        except ValueError as exc:
            raise DemoError(f"--agents {agents} --graph {graph}: {exc}") from exc
    ctl = team.controller
    if scenario.obstacles:
        ctl = dataclasses.replace(ctl, obstacles=ctl.obstacles + scenario.obstacles)
    ctl = dataclasses.replace(ctl, kind=cast(ControllerKind, controller))
    return dataclasses.replace(team, controller=ctl)


# --- figures ----------------------------------------------------------------------------


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def in_window(t_s: float, window: tuple[float, float]) -> bool:
    return window[0] <= t_s <= window[1]


def scenario_figures(
    team: TeamConfig,
    poses: Sequence[gs_report.TeamPose],
    statuses: Iterable[messages.AgentStatus],
    reference: messages.ReferenceAnnouncement,
    land_s: float,
    pose_source: str | None,
) -> dict[str, Any]:
    """The report keys over the scenario's window, plus the demo's own figures (module doc)."""
    traj = make_trajectory(reference.trajectory)
    window = (reference.start_time_s, reference.start_time_s + traj.duration_s)
    scored = [s for s in statuses if in_window(s.t_s, window)]
    metrics = gs_report.metrics_from_samples(team, poses, [reference], scored, pose_source)
    out: dict[str, Any] = metrics.as_json()
    inside = [p for p in poses if in_window(p.t_s, window)]
    centre_dist = math.nan
    pitch_dev = math.nan
    if inside:
        ref = traj.sample(np.array([p.t_s - window[0] for p in inside]))
        pitch = np.array([quat.to_euler(p.load_q)[1] for p in inside])
        ref_pitch = np.array([quat.to_euler(q)[1] for q in ref.q])
        pitch_dev = float(np.degrees(np.max(np.abs(pitch - ref_pitch))))
        robots = np.array([p.robots_p for p in inside])  # (T, N, 3)
        for o in team.controller.obstacles:
            d = float(np.min(np.linalg.norm(robots - np.asarray(o.center_m), axis=2)))
            centre_dist = min(centre_dist, d) if math.isfinite(centre_dist) else d
    goal = np.asarray(traj.sample(traj.duration_s).p)
    final = [p.load_p for p in poses if land_s - GOAL_AVERAGE_S <= p.t_s <= land_s]
    goal_error = float(np.linalg.norm(np.mean(final, axis=0) - goal)) if final else math.nan
    per_iteration = [s.solve_ms / s.admm_iterations for s in gs_report.dnmpc_statuses(scored)]
    out |= {
        "min_obstacle_center_dist_m": centre_dist if team.controller.obstacles else None,
        "peak_pitch_deviation_deg": pitch_dev,
        "goal_error_m": goal_error,
        "solve_ms_per_iteration_p50": float(np.median(per_iteration))
        if per_iteration
        else math.nan,
        "duration_s": traj.duration_s,
    }
    return {k: _finite_or_none(v) for k, v in out.items()}


# --- progress ---------------------------------------------------------------------------


def load_error_now(obs: Observer) -> float | None:
    """|p_L − p_ref| at the newest truth sample: the newest trajectory started by then
    (holding its final pose after its end); ``None`` before any start."""
    if not obs.truth or not obs.references:
        return None
    t, bodies = obs.truth[-1]
    started = [a for a in obs.references if a.start_time_s <= t]
    if not started or "load" not in bodies:
        return None
    a = started[-1]
    ref = make_trajectory(a.trajectory).sample(t - a.start_time_s)  # holds its end state
    return float(np.linalg.norm(np.asarray(bodies["load"].p) - np.asarray(ref.p)))


def progress_line(obs: Observer, t0_s: float, label: str) -> str:
    now = time.time()
    modes = obs.modes()
    if modes and len(set(modes.values())) == 1 and len(modes) == obs.team.n_robots:
        mode_text = f"{next(iter(modes.values()))} ×{len(modes)}"
    else:
        mode_text = " ".join(f"{i}:{m}" for i, m in modes.items()) or "no status yet"
    err = load_error_now(obs)
    err_text = "-" if err is None else f"{100.0 * err:5.1f} cm"
    return (
        f"[{label}] {now - t0_s:6.1f} s  {obs.phase:<9} {now - obs.phase_since_s:5.1f} s  "
        f"agents {mode_text:<16} load error {err_text}"
    )


async def show_progress(obs: Observer, label: str, stream: TextIO) -> None:
    """Carriage-return updates on a TTY (4 Hz), a line every 2 s otherwise; until cancelled."""
    tty = stream.isatty()
    t0 = time.time()
    try:
        while True:
            line = progress_line(obs, t0, label)
            stream.write(f"\r\x1b[K{line}" if tty else f"{line}\n")
            stream.flush()
            await asyncio.sleep(0.25 if tty else 2.0)
    finally:
        if tty:
            stream.write("\n")
            stream.flush()


# --- one run ----------------------------------------------------------------------------


@dataclass
class Run:
    """One flight of one controller, and everything needed to report it."""

    scenario: Scenario
    controller: str
    team: TeamConfig
    out_dir: Path
    flight: FlightLog | None = None
    obs: Observer | None = None
    error: str | None = None
    gs_samples_dropped: int | None = None


async def _fly(run: Run, stack: Stack, team_toml: str, stream: TextIO) -> None:
    from groundstation.recorder import Recorder, record
    from onboard.io.bus.zenoh import ZenohBus
    from onboard.io.zenoh_config import load_config

    spec = make_trajectory(run.scenario.spec).spec  # complete: the recording says it all
    plan = FlightPlan(run.scenario.name, lambda _hover: spec)
    async with ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus:
        recorder = Recorder(
            run.out_dir / "flight.mcap",
            run.team,
            team_toml=team_toml,
            team_source=str(run.out_dir / "team.toml"),
        )
        stop = asyncio.Event()
        recording = asyncio.create_task(record(bus, recorder, stop=stop))
        run.obs = Observer(bus, run.team)
        label = f"{run.scenario.name} {run.controller}"
        progress = asyncio.create_task(show_progress(run.obs, label, stream))
        try:
            run.flight = FlightLog()
            await fly_mission(run.obs, plan, run.flight)
        finally:
            progress.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await progress
            stop.set()
            await recording
            run.gs_samples_dropped = bus.stats().dropped


def fly_run(run: Run, compile_ocp: bool, stream: TextIO, sitl_args: Sequence[str] = ()) -> None:
    """Launch the stack in ``run.out_dir``, fly and record; a failure goes to ``run.error``.
    ``sitl_args``: extra ``flycrane-sitl run`` options (``--profile``, ``--seed``)."""
    run.out_dir.mkdir(parents=True, exist_ok=True)
    team_toml = dump_team_toml(run.team)
    team_file = run.out_dir / "team.toml"
    team_file.write_text(team_toml, encoding="utf-8")
    onboard_args = () if compile_ocp else ("--no-compile",)
    stack = Stack(team_file, run.out_dir, onboard_args=onboard_args, sitl_args=sitl_args)
    try:
        with stack:
            asyncio.run(_fly(run, stack, team_toml, stream))
    except (MissionError, RuntimeError, TimeoutError, OSError) as exc:
        run.error = f"{type(exc).__name__}: {exc}"
        modes = run.obs.modes() if run.obs is not None else {}
        sys.stderr.write(
            f"\nmission failed ({run.scenario.name}, {run.controller}): {run.error}\n"
            f"agents' modes: {modes}\n{stack.logs(tail_chars=1500)}\n"
        )


def score_run(run: Run) -> dict[str, Any]:
    """The run's JSON: figures from ``flight.mcap`` over the scenario window, the figures'
    PNGs, and the acceptance (module doc)."""
    team = run.team
    flight = run.flight
    completed = run.error is None and flight is not None and flight.landed_disarmed
    out: dict[str, Any] = {k: None for k in gs_report.Metrics().as_json()}
    mcap = run.out_dir / "flight.mcap"
    if mcap.exists():
        from groundstation.plots import plot_recording

        rec = gs_report.read_recording(mcap)
        poses, source = rec.poses()
        if flight is not None and flight.trajectory is not None:
            reference, land_s = flight.trajectory, flight.land_s
            out |= scenario_figures(team, poses, rec.statuses, reference, land_s, source)
            window = (reference.start_time_s, reference.start_time_s + out["duration_s"])
            timing = ticks.tick_figures(run.out_dir / "logs", window)
            out |= {k: _finite_or_none(v) for k, v in timing.items() if out.get(k) is None}
        try:
            plot_recording(rec, run.out_dir)  # also of a failed flight: what happened
        except (ValueError, IndexError) as exc:
            if completed:
                raise
            out["plot_error"] = f"{type(exc).__name__}: {exc}"
    checks = [c.check(out.get(c.key), completed) for c in run.scenario.acceptance]
    out |= {
        "scenario": run.scenario.name,
        "agents": team.n_robots,
        "graph": team.graph.kind,
        "controller": run.controller,
        "disturbance_estimate": team.controller.disturbance.enabled,
        "completed": completed,
        "passed": completed and all(c["ok"] for c in checks),
        "acceptance": checks,
        "reference": None
        if flight is None or flight.trajectory is None
        else json.loads(flight.trajectory.to_json()),
        "land_s": None if flight is None else _finite_or_none(flight.land_s),
        "landing": None if flight is None else flight.landing,
        "gs_samples_dropped": run.gs_samples_dropped,
        "perturbation": drawn(run.out_dir / "sitl.log"),
        "error": run.error
        or (None if completed or flight is None else "not landed and disarmed at the end"),
        "out_dir": str(run.out_dir),
    }
    names = {p.name for p in run.out_dir.iterdir() if p.is_file()} | {"report.json"}
    out["files"] = sorted(names)
    (run.out_dir / "report.json").write_text(json.dumps(out, indent=2) + "\n")
    return out


# --- report table ---------------------------------------------------------------------


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value).lower()
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def format_runs(runs: Sequence[dict[str, Any]]) -> str:
    """One column per run (``both``: distributed, centralized and their ratio), then the
    acceptance, one line per figure."""
    header = ["", *(r["controller"] for r in runs)]
    ratio = len(runs) == 2
    if ratio:
        header.append("ratio")
    rows = [header]
    for key in TABLE_KEYS:
        values = [r.get(key) for r in runs]
        if all(v is None for v in values):
            continue
        row = [key, *(_cell(v) for v in values)]
        if ratio:
            a, b = values
            ok = isinstance(a, int | float) and isinstance(b, int | float) and b
            row.append(_cell(float(a / b)) if ok else "-")  # type: ignore[operator]
        rows.append(row)
    widths = [max(len(r[k]) for r in rows) for k in range(len(header))]
    lines = [
        "  ".join(
            c.rjust(w) if k else c.rjust(max(26, w))
            for k, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in rows
    ]
    for r in runs:
        status = "completed" if r["completed"] else f"NOT completed: {r.get('error')}"
        lines.append(f"{r['scenario']} / {r['controller']} / N = {r['agents']}: {status}")
        lines += [_check_line(c) for c in r["acceptance"]]
    return "\n".join(lines)


def _check_line(c: dict[str, Any]) -> str:
    line = f"{c['figure']} = {_cell(c['value'])} (must be {c['op']} {c['limit']:g})"
    if not c.get("completed", True):
        return f"  NOT JUDGED {line}: the flight did not complete"
    return f"  {'PASS' if c['ok'] else 'FAIL'} {line}"


# --- command --------------------------------------------------------------------------


def _terminate(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)  # unwinds through Stack, which stops every process


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl demo", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--scenario", choices=sorted(SCENARIOS), default="circle", help="default: circle"
    )
    ap.add_argument("--agents", type=int, default=3, help="N robots (default 3: paper3)")
    ap.add_argument("--graph", choices=["complete", "ring"], default="complete")
    ap.add_argument(
        "--controller",
        choices=[*CONTROLLERS, "both"],
        help="default: both for spiral, else distributed",
    )
    ap.add_argument("--out", help="output directory (default ./demo-out/<scenario>-<controller>)")
    ap.add_argument("--json", metavar="PATH", help="also write the report JSON here")
    ap.add_argument("--compile", action="store_true", help="compile the OCP to C onboard")
    ap.add_argument("--team", metavar="FILE", help="fly this team file (default: the scenario's)")
    ap.add_argument("--schedule", choices=["synchronous", "pipelined"], help="override")
    add_rate_option(ap)
    add_disturbance_option(ap)
    ap.add_argument(
        "--profile",
        default="nominal",
        help="the simulator's realism profile: nominal, realistic or effects (sitl.profile)",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the profile's draw")
    args = ap.parse_args(list(argv))
    try:
        parse_profile(args.profile)
    except ValueError as exc:
        ap.error(str(exc))
    sitl_args = ("--profile", args.profile, "--seed", str(args.seed))
    scenario = SCENARIOS[args.scenario]
    controller = args.controller or scenario.default_controller
    out_dir = Path(args.out or f"demo-out/{scenario.name}-{controller}")
    kinds = list(CONTROLLERS) if controller == "both" else [controller]
    try:
        runs = [
            Run(
                scenario,
                kind,
                with_disturbance(
                    with_controller(
                        build_team(args.agents, args.graph, kind, scenario, args.team),
                        schedule=args.schedule,
                        rate_hz=args.rate_hz,
                    ),
                    args.disturbance,
                ),
                out_dir / kind if controller == "both" else out_dir,
            )
            for kind in kinds
        ]
    except (DemoError, ValueError, ConfigError) as exc:
        ap.error(str(exc))
    previous = signal.signal(signal.SIGTERM, _terminate)
    results = []
    try:
        for run in runs:
            fly_run(run, args.compile, sys.stderr, sitl_args)
            results.append(score_run(run))
    except Exception:  # a bug, not a figure: never exit 1 (= acceptance failed) for it
        traceback.print_exc()
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
    document: dict[str, Any] = results[0]
    if controller == "both":
        document = summarise_both(results)
        (out_dir / "report.json").write_text(json.dumps(document, indent=2) + "\n")
    print(format_runs(results))
    if controller == "both":
        print(_check_line(document["acceptance"][0]))
    if args.json:
        Path(args.json).write_text(json.dumps(document, indent=2) + "\n")
    print(f"outputs in {out_dir}/")
    if not all(r["completed"] for r in results):
        return 2
    return 0 if document["passed"] else 1


def summarise_both(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """``{"runs": [distributed, centralized], "rms_ratio": …}`` with the ratio's acceptance."""
    d, c = (r.get("rms_pos_m") for r in results)
    ratio = d / c if isinstance(d, float) and isinstance(c, float) and c > 0 else None
    completed = all(r["completed"] for r in results)
    check = Criterion("rms_ratio", "<=", RMS_RATIO_LIMIT).check(ratio, completed)
    return {
        "runs": list(results),
        "rms_ratio": ratio,
        "acceptance": [check],
        "completed": completed,
        "passed": check["ok"] and all(r["passed"] for r in results),
    }
