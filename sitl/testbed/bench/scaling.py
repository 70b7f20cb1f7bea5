"""``flycrane-sitl bench scaling``: how the DNMPC scales with N.

Every configuration flies the same closed loop as ``bench closed-loop --plant
mujoco`` (:func:`sitl.testbed.closed_loop.run_closed_loop` on the lockstep MuJoCo plant
:func:`sitl.plants.lockstep.lifted_plant`, no sockets): the regular N-robot platform
of :func:`onboard.config.regular_team` (the 0.866 m edge is kept, so a bigger N
is a bigger platform), with the paper's controller parameters (30 Hz, H = 20,
K = 3 ADMM iterations per tick on the paper's synchronous schedule,
docs/design.md §5: the bench counts the iterations a tick needs to agree).

Scenario
    ``line`` (paper §IV-B.2): a 10 s time-polynomial line from [0, 0, 0.675] to
    [0, 5, 1] m (peak load speed ≈ 0.9 m/s), then 2 s at rest; 12 s in all
    (``--duration`` overrides). It is moderate enough for every N to fly. The
    load is lifted to the start and settled first (not part of the run).

Configurations
    ``--agents`` × ``--graphs`` for the distributed controller, ``--agents`` for
    the centralized one (8). The centralized MPC has no communication graph, so
    it runs once per N and its rows have ``"graph": null``.

Columns (JSON ``{"rows": [...]}``, one row per configuration)
    ``step_ms``
        Distributed: each agent's own compute per tick (its ``begin_tick``, K
        primal and dual steps and ``end_tick``, as timed by
        :meth:`sitl.testbed.closed_loop.DistributedTeam.tick` in thread CPU time, i.e.
        as if each agent had its own core, whatever else the machine runs),
        median over agents and ticks. Centralized: the one solver's CPU time per
        tick (median over ticks); it solves for every robot, so it is not a
        per-agent figure.
    ``rms_pos_m``
        Load position RMS error after the first ``min(2 s, duration / 2)``.
    ``consensus_residual_m``
        Median over ticks of the closed loop's consensus residual
        (:meth:`~sitl.testbed.closed_loop.DistributedTeam.load_position_disagreement`:
        the largest ||p_L,i − p_L,j|| over edges and plan nodes) after the K
        iterations of the tick. Centralized: ``null`` (no consensus).
    ``iterations_for_1cm``
        Measured on probe ticks: tick 0 (cold start: no plans, no duals) and
        one every 0.2 s after it. The agents are copied just before the tick
        (the warm start of the closed loop running at K), the copies start the
        tick with the same measurements and reference and run ADMM iterations
        (16)–(17) until the residual above is ≤ 1 cm, at most 50. A probe's
        count is that number of iterations (≥ 1: a tick's plans come from at
        least one primal step). The row's value is the largest count over the
        probe ticks, i.e. the smallest K that would have reached 1 cm on every
        one of them; ``null`` if some probe did not reach it within 50. The
        probes work on copies and are not timed: the closed loop and
        ``step_ms`` are exactly those of a run without them. Centralized:
        ``null``.

Output: the table (printed; ``--json PATH``), the ratio step_ms(N_max) /
step_ms(N_min) of each graph, distributed (the target: N = 12 over
N = 3, ≤ 1.2), a PNG with ``--plot PATH`` (per-agent step_ms vs N and RMS vs N
side by side), and with ``--doc PATH`` the block between
``<!-- scaling:begin -->`` and ``<!-- scaling:end -->`` in that file replaced
by a markdown table of the rows and a link to the plot (so the scaling
section of docs/results.md is generated, not typed). Timings are medians measured in
this process; on a shared machine they include its load.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from onboard.config import GraphConfig, TeamConfig, regular_team
from onboard.core.mpc import LoadMeasurement, RobotMeasurement
from onboard.core.reference import ReferenceSample, make_trajectory
from onboard.core.solver import SolverOptions
from sitl.testbed.bench.closed_loop import SCENARIOS, make_plant
from sitl.testbed.closed_loop import (
    CentralizedTeam,
    DistributedTeam,
    TickResult,
    metrics,
    run_closed_loop,
    with_controller,
)

SCENARIO = "line"
AGENTS = (3, 4, 6, 8, 12)
GRAPHS = ("complete", "ring")
CONTROLLERS = ("distributed", "centralized")
#: Tracking RMS starts this long into the run (at most half of it) [s].
SKIP_S = 2.0
#: Probe ticks for iterations_for_1cm: tick 0 and one every PROBE_EVERY_S.
PROBE_EVERY_S = 0.2
TOLERANCE_M = 0.01
ITERATION_CAP = 50
BEGIN_MARKER = "<!-- scaling:begin -->"
END_MARKER = "<!-- scaling:end -->"
ROW_KEYS = (
    "agents",
    "graph",
    "controller",
    "step_ms",
    "rms_pos_m",
    "consensus_residual_m",
    "iterations_for_1cm",
)

Row = dict[str, Any]


# -- iterations to a 1 cm residual --------------------------------------------------


def agreement_trace(
    team: DistributedTeam,
    load: LoadMeasurement,
    robots: list[RobotMeasurement],
    ref: ReferenceSample,
    tol_m: float,
    cap: int,
) -> list[float]:
    """Residual after each ADMM iteration of a tick started on a copy of ``team``.

    Stops after the first iteration whose residual is ≤ ``tol_m``, or after
    ``cap`` iterations; ``team`` itself is not touched.
    """
    # The solvers (CasADi, shared) and the team config are immutable: share them.
    memo: dict[int, Any] = {id(team.team): team.team}
    memo |= {id(a.mpc.solver): a.mpc.solver for a in team.agents}
    probe = copy.copy(team)
    probe.agents = copy.deepcopy(team.agents, memo)
    probe.begin(load, robots, ref)
    trace: list[float] = []
    while len(trace) < cap and (not trace or trace[-1] > tol_m):
        probe.iterate()
        trace.append(probe.load_position_disagreement())
    return trace


class ProbedTeam(DistributedTeam):
    """The distributed team, probing iterations-to-agreement on chosen ticks."""

    def __init__(
        self,
        team: TeamConfig,
        options: SolverOptions | None,
        probe_ticks: frozenset[int],
        tol_m: float = TOLERANCE_M,
        cap: int = ITERATION_CAP,
    ) -> None:
        super().__init__(team, options)
        self.probe_ticks = probe_ticks
        self.tol_m, self.cap = tol_m, cap
        #: One entry per probe tick: iterations needed, None if not within the cap.
        self.counts: list[int | None] = []
        self._tick = 0

    def tick(
        self, load: LoadMeasurement, robots: list[RobotMeasurement], ref: ReferenceSample
    ) -> TickResult:
        if self._tick in self.probe_ticks:
            trace = agreement_trace(self, load, robots, ref, self.tol_m, self.cap)
            self.counts.append(len(trace) if trace[-1] <= self.tol_m else None)
        self._tick += 1
        return super().tick(load, robots, ref)


def worst_count(counts: Sequence[int | None]) -> int | None:
    """Largest count; None ("not reached within the cap") if any probe is None."""
    if not counts:
        raise ValueError("iterations_for_1cm: no probe tick in the run")
    return None if None in counts else max(c for c in counts if c is not None)


def probe_ticks(rate_hz: float, duration_s: float) -> frozenset[int]:
    """Tick 0 and one every :data:`PROBE_EVERY_S` of a ``duration_s`` run."""
    every = max(1, round(PROBE_EVERY_S * rate_hz))
    return frozenset(range(0, round(duration_s * rate_hz), every))


# -- one configuration ----------------------------------------------------------------


def run_row(
    n: int,
    graph: str | None,
    controller: str,
    duration_s: float,
    options: SolverOptions,
    seed: int = 0,
) -> Row:
    """Fly one configuration on the MuJoCo lockstep plant; its row of the table."""
    team = with_controller(
        regular_team(n, graph=GraphConfig(graph or "complete")),  # type: ignore[arg-type]
        schedule="synchronous",
    )
    trajectory = make_trajectory(SCENARIOS[SCENARIO][0])
    plant = make_plant("mujoco", team, trajectory, seed)
    skip_s = min(SKIP_S, duration_s / 2)
    ctl: ProbedTeam | CentralizedTeam
    if controller == "distributed":
        ticks = probe_ticks(team.controller.rate_hz, duration_s)
        ctl = ProbedTeam(team, options, ticks)
    else:
        ctl = CentralizedTeam(team, options)
    log = run_closed_loop(team, trajectory, plant, ctl, duration_s)
    m = metrics(team, log, skip_s=skip_s)
    if log.failures or m["alpha_violations"]:
        print(
            f"warning: N={n} {graph} {controller}: {log.failures} solver failures, "
            f"{m['alpha_violations']} alpha violations",
            file=sys.stderr,
        )
    distributed = isinstance(ctl, ProbedTeam)
    return {
        "agents": n,
        "graph": graph if distributed else None,
        "controller": controller,
        "step_ms": m["step_ms"],
        "rms_pos_m": m["rms_pos_m"],
        "consensus_residual_m": m["consensus_residual_m"] if distributed else None,
        "iterations_for_1cm": worst_count(ctl.counts) if isinstance(ctl, ProbedTeam) else None,
    }


def configurations(
    agents: Sequence[int], graphs: Sequence[str], controllers: Sequence[str]
) -> list[tuple[int, str | None, str]]:
    """(N, graph, controller) in table order: by controller, graph, then N."""
    out: list[tuple[int, str | None, str]] = []
    for controller in controllers:
        for graph in graphs if controller == "distributed" else [None]:
            out += [(n, graph, controller) for n in agents]
    return out


def step_ratios(rows: Sequence[Row]) -> dict[str, float]:
    """step_ms(N_max) / step_ms(N_min) of each graph, distributed rows."""
    out: dict[str, float] = {}
    for graph in dict.fromkeys(r["graph"] for r in rows if r["controller"] == "distributed"):
        by_n = {r["agents"]: r["step_ms"] for r in rows if r["graph"] == graph}
        if len(by_n) > 1:
            out[graph] = by_n[max(by_n)] / by_n[min(by_n)]
    return out


# -- table, markdown block, plot ----------------------------------------------------------


def _cells(row: Row) -> list[str]:
    def mm(x: float | None) -> str:
        return "—" if x is None else f"{1e3 * x:.1f}"

    its = row["iterations_for_1cm"]
    distributed = row["controller"] == "distributed"
    return [
        str(row["agents"]),
        row["graph"] or "—",
        row["controller"],
        f"{row['step_ms']:.2f}",
        mm(row["rms_pos_m"]),
        mm(row["consensus_residual_m"]),
        str(its) if its is not None else (f"> {ITERATION_CAP}" if distributed else "—"),
    ]


HEADER = [
    "N",
    "graph",
    "controller",
    "step ms ¹",
    "load RMS mm",
    "consensus residual mm",
    "ADMM iterations for 1 cm",
]
FOOTNOTE = (
    "¹ median compute per tick: per agent (distributed); "
    "the one solver's, for every robot (centralized)"
)


def ratio_lines(rows: Sequence[Row]) -> list[str]:
    ns = [r["agents"] for r in rows if r["controller"] == "distributed"]
    if not ns:
        return []
    lo, hi = min(ns), max(ns)
    return [
        f"step_ms(N={hi}) / step_ms(N={lo}), distributed, {graph}: {ratio:.2f} (target ≤ 1.2)"
        for graph, ratio in step_ratios(rows).items()
    ]


def text_table(rows: Sequence[Row]) -> str:
    cells = [HEADER] + [_cells(r) for r in rows]
    widths = [max(len(c[k]) for c in cells) for k in range(len(HEADER))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)) for line in cells]
    return "\n".join([*lines, FOOTNOTE, *ratio_lines(rows)])


def markdown_block(rows: Sequence[Row], plot_link: str | None, command: str) -> str:
    lines = [
        f"<!-- generated by `{command}`; edit the bench, not this block -->",
        "",
        "| " + " | ".join(HEADER) + " |",
        "|" + "---|" * len(HEADER),
        *("| " + " | ".join(_cells(r)) + " |" for r in rows),
        "",
        FOOTNOTE + ".",
        "",
        *(f"- {line}" for line in ratio_lines(rows)),
    ]
    if plot_link is not None:
        lines += ["", f"![scaling: step time and load RMS vs N]({plot_link})"]
    return "\n".join(lines)


def replace_block(text: str, block: str, where: str) -> str:
    """``text`` with what lies between the scaling markers replaced by ``block``."""
    found = (text.count(BEGIN_MARKER), text.count(END_MARKER))
    if found != (1, 1):
        raise ValueError(
            f"{where}: needs exactly one {BEGIN_MARKER} and one {END_MARKER} line, "
            f"found {found[0]} and {found[1]}"
        )
    start = text.index(BEGIN_MARKER) + len(BEGIN_MARKER)
    end = text.index(END_MARKER)
    if end < start:
        raise ValueError(f"{where}: {END_MARKER} comes before {BEGIN_MARKER}")
    return text[:start] + "\n" + block.strip("\n") + "\n" + text[end:]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot(rows: Sequence[Row], path: str | os.PathLike[str]) -> None:
    """Per-agent step_ms vs N and load RMS vs N, side by side (PNG)."""
    plt = _pyplot()
    from matplotlib.ticker import FormatStrFormatter, LogLocator, NullFormatter

    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4))
    series = dict.fromkeys((r["controller"], r["graph"]) for r in rows)
    for controller, graph in series:
        sel = sorted(
            (r for r in rows if (r["controller"], r["graph"]) == (controller, graph)),
            key=lambda r: r["agents"],
        )
        ns = [r["agents"] for r in sel]
        label = controller if graph is None else f"{controller}, {graph}"
        style = "o-" if controller == "distributed" else "s--"
        ax_t.plot(ns, [r["step_ms"] for r in sel], style, label=label)
        ax_r.plot(ns, [1e3 * r["rms_pos_m"] for r in sel], style, label=label)
    agents = sorted({r["agents"] for r in rows})
    ax_t.set_yscale("log")
    ax_t.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax_t.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    ax_t.yaxis.set_minor_formatter(NullFormatter())
    ax_t.set_ylabel("median compute per tick [ms]\n(per agent; centralized: whole solver)")
    ax_r.set_ylabel("load position RMS [mm]")
    for ax in (ax_t, ax_r):
        ax.set_xlabel("robots N")
        ax.set_xticks(agents)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"scaling on the MuJoCo lockstep plant, scenario {SCENARIO!r}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# -- command line -----------------------------------------------------------------------


def _list_of(parse: Callable[[str], Any], name: str) -> Callable[[str], list[Any]]:
    def parse_list(text: str) -> list[Any]:
        try:
            items = [parse(part.strip()) for part in text.split(",") if part.strip()]
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name}: {exc}") from exc
        if not items:
            raise argparse.ArgumentTypeError(f"{name}: empty list")
        return items

    return parse_list


def _choice(options: Sequence[str]) -> Callable[[str], str]:
    def parse(text: str) -> str:
        if text not in options:
            raise ValueError(f"{text!r} is not one of {', '.join(options)}")
        return text

    return parse


def _agents(text: str) -> int:
    n = int(text)
    if n < 3:
        raise ValueError(f"{n} robots: need at least 3")
    return n


def _duration(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value >= 0.5):
        raise argparse.ArgumentTypeError(f"--duration: need a finite number ≥ 0.5 s, got {text}")
    return value


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="flycrane-sitl bench scaling",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--agents", type=_list_of(_agents, "--agents"), default=list(AGENTS))
    ap.add_argument(
        "--graphs", type=_list_of(_choice(("complete", "ring", "line")), "--graphs"),
        default=list(GRAPHS),
    )  # fmt: skip
    ap.add_argument(
        "--controllers", type=_list_of(_choice(CONTROLLERS), "--controllers"),
        default=list(CONTROLLERS),
    )  # fmt: skip
    default_s = SCENARIOS[SCENARIO][1]
    ap.add_argument("--duration", type=_duration, default=default_s, help=f"s ({default_s})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-compile", action="store_true", help="do not compile to C")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--plot", metavar="PATH", help="PNG file")
    ap.add_argument(
        "--doc",
        metavar="PATH",
        help="markdown file whose scaling block to regenerate (needs --plot)",
    )
    args = ap.parse_args(list(argv))
    if args.doc:
        if not args.plot:
            ap.error("--doc needs --plot (the block links to the plot)")
        try:  # fail now, not after the runs
            replace_block(Path(args.doc).read_text(), "", args.doc)
        except (OSError, ValueError) as exc:
            print(f"error: --doc: {exc}", file=sys.stderr)
            return 2

    options = SolverOptions(compile=not args.no_compile)
    rows: list[Row] = []
    for n, graph, controller in configurations(args.agents, args.graphs, args.controllers):
        t0 = time.perf_counter()
        rows.append(run_row(n, graph, controller, args.duration, options, args.seed))
        wall = time.perf_counter() - t0
        print(f"N={n} {graph or '-'} {controller}: {wall:.1f} s", file=sys.stderr)
    print(text_table(rows))

    if args.json:
        settings = {
            "scenario": SCENARIO,
            "duration_s": args.duration,
            "seed": args.seed,
            "compile": not args.no_compile,
            "tolerance_m": TOLERANCE_M,
            "iteration_cap": ITERATION_CAP,
            "probe_every_s": PROBE_EVERY_S,
        }
        out = {"rows": rows, "step_ratio_max_over_min_n": step_ratios(rows), "settings": settings}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if args.plot:
        plot(rows, args.plot)
    if args.doc:
        link = Path(os.path.relpath(args.plot, Path(args.doc).resolve().parent)).as_posix()
        command = "flycrane-sitl bench scaling " + " ".join(argv)
        block = markdown_block(rows, link, command.strip())
        doc = Path(args.doc)  # read again: it may have been edited during the runs
        doc.write_text(replace_block(doc.read_text(), block, args.doc))
    return 0
