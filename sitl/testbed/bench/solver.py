"""``flycrane-sitl bench solver``: timings of the local and centralized OCP.

Every figure comes from a closed-loop-like sequence: the kinematic circle at
the configured rate, warm-started calls with a moving reference and (for the
distributed controller) ADMM data that changes every iteration. The QP
back-ends are compared by replaying one agent's recorded calls (the same
warm start, state, reference and ADMM data) through each of them; IPOPT solves
the same recorded problems to convergence, which also gives ``rti_u0_error``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from onboard.config import GraphConfig, TeamConfig, regular_team
from onboard.core.mpc import shared_solver, team_bounds
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.core.solver import OcpSolver, SolverOptions, StepInfo
from sitl.plants.kinematic import KinematicPlant, cableless
from sitl.testbed.closed_loop import (
    CentralizedTeam,
    DistributedTeam,
    initial_plant_state,
    run_closed_loop,
)

FloatArray = NDArray[np.float64]


#: One recorded RTI call: the guess, the parameters and the upper bounds it had.
Call = tuple[FloatArray, FloatArray, FloatArray | None, FloatArray | None]


class RecordingSolver:
    """Times every RTI step of the wrapped solver; optionally keeps its inputs.

    Everything else (bounds, layout, indices) is the wrapped solver's.
    """

    def __init__(self, inner: OcpSolver, keep_calls: bool = False) -> None:
        self.inner = inner
        self.times_s: list[float] = []
        self.calls: list[Call] = []
        self.keep_calls = keep_calls

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def rti_step(
        self,
        w: FloatArray,
        p: FloatArray,
        ubw: FloatArray | None = None,
        lbw: FloatArray | None = None,
    ) -> tuple[FloatArray, StepInfo]:
        if self.keep_calls:
            self.calls.append((w.copy(), p.copy(), _copy(ubw), _copy(lbw)))
        t0 = time.perf_counter()
        out = self.inner.rti_step(w, p, ubw, lbw)
        self.times_s.append(time.perf_counter() - t0)
        return out


def _copy(bound: FloatArray | None) -> FloatArray | None:
    return None if bound is None else bound.copy()


def stats_ms(times_s: Sequence[float]) -> dict[str, float]:
    ms = 1e3 * np.asarray(times_s)
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90)), "n": len(ms)}


def circle_run(team: TeamConfig, controller: DistributedTeam | CentralizedTeam, ticks: int) -> None:
    traj = make_trajectory(TrajectorySpec("circle", {}))
    plant = KinematicPlant(team, *initial_plant_state(team, traj))
    run_closed_loop(team, traj, plant, controller, ticks / team.controller.rate_hz)


def timed(fn: Callable[[], FloatArray], times_s: list[float]) -> Callable[[], FloatArray]:
    """``fn`` that appends the wall time of every call to ``times_s``."""

    def call() -> FloatArray:
        t0 = time.perf_counter()
        out = fn()
        times_s.append(time.perf_counter() - t0)
        return out

    return call


def bench_distributed(
    n: int, graph: str, ticks: int, options: SolverOptions, keep: bool
) -> tuple[dict[str, float], dict[str, float], RecordingSolver]:
    """Every agent's RTI steps, and its primal steps (16): the RTI step with the
    bounds and ADMM terms the local problem builds around it, what the onboard
    service times as its solve (``solve_ms``)."""
    team = cableless(regular_team(n, graph=GraphConfig(graph)))  # type: ignore[arg-type]
    ctl = DistributedTeam(team, options)
    recorders = [RecordingSolver(a.mpc.solver, keep and i == 0) for i, a in enumerate(ctl.agents)]
    primal_s: list[float] = []
    for agent, rec in zip(ctl.agents, recorders, strict=True):
        agent.mpc.solver = rec  # type: ignore[assignment]
        agent.primal = timed(agent.primal, primal_s)  # type: ignore[method-assign]
    circle_run(team, ctl, ticks)
    return stats_ms([t for r in recorders for t in r.times_s]), stats_ms(primal_s), recorders[0]


def bench_centralized(n: int, ticks: int, options: SolverOptions) -> dict[str, float]:
    team = cableless(regular_team(n))
    ctl = CentralizedTeam(team, options)
    rec = RecordingSolver(ctl.mpc.solver)
    ctl.mpc.solver = rec  # type: ignore[assignment]
    circle_run(team, ctl, ticks)
    return stats_ms(rec.times_s)


def replay(solver: OcpSolver, calls: list[Call], u0_ref: list[FloatArray]) -> dict[str, Any]:
    """Time ``solver`` on recorded calls; largest u0 deviation from the references."""
    times, errs, failures = [], [], 0
    u0 = solver.layout.inputs[0]
    for (w, p, ubw, lbw), ref in zip(calls, u0_ref, strict=True):
        t0 = time.perf_counter()
        w_new, info = solver.rti_step(w, p, ubw, lbw)
        times.append(time.perf_counter() - t0)
        failures += 0 if info.ok else 1
        errs.append(float(np.max(np.abs(w_new[u0] - ref))))
    return {**stats_ms(times), "u0_error": max(errs), "failures": failures}


def converged_references(
    solver: OcpSolver, calls: list[Call]
) -> tuple[list[FloatArray], list[float]]:
    """IPOPT to convergence on every recorded call: u0 and the time it took."""
    u0 = solver.layout.inputs[0]
    refs, times = [], []
    for w, p, ubw, lbw in calls:
        t0 = time.perf_counter()
        w_opt, info = solver.solve(w, p, tol=1e-10, max_iter=200, ubw=ubw, lbw=lbw)
        times.append(time.perf_counter() - t0)
        if not info.ok:
            raise RuntimeError(f"IPOPT failed on a recorded problem: {info.message}")
        refs.append(w_opt[u0])
    return refs, times


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl bench solver", description=__doc__)
    ap.add_argument("--agents", default="3,6,12", help="team sizes, comma-separated")
    ap.add_argument("--graphs", default="complete,ring", help="graphs for the distributed runs")
    ap.add_argument("--ticks", type=int, default=200, help="control ticks per run (>= 200)")
    ap.add_argument("--no-compile", action="store_true", help="do not compile to C")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(list(argv))
    sizes = [int(s) for s in args.agents.split(",")]
    graphs = args.graphs.split(",")
    options = SolverOptions(qp="hpipm", compile=not args.no_compile)
    base = regular_team(3)

    by_graph: dict[str, dict[str, dict[str, float]]] = {}
    primal_by_graph: dict[str, dict[str, dict[str, float]]] = {}
    recorded: RecordingSolver | None = None
    for graph in graphs:
        by_graph[graph], primal_by_graph[graph] = {}, {}
        for n in sizes:
            keep = recorded is None and n == min(sizes)
            figures, primal, rec = bench_distributed(n, graph, args.ticks, options, keep)
            by_graph[graph][str(n)], primal_by_graph[graph][str(n)] = figures, primal
            if keep:
                recorded = rec
    central = {str(n): bench_centralized(n, args.ticks, options) for n in sizes}
    assert recorded is not None

    # Back-ends on the same recorded sequence of agent 0 (smallest team, first graph).
    layout = recorded.layout
    calls = recorded.calls
    any_solver = recorded.inner
    u0_ref, ipopt_times = converged_references(any_solver, calls)
    backends: dict[str, dict[str, Any]] = {}
    candidates = {
        "hpipm": replace(options, compile=False),
        "osqp": SolverOptions(qp="osqp"),
        "qrqp": SolverOptions(qp="qrqp"),
    }
    if options.compile:
        candidates = {"hpipm+C": options, **candidates}
    for name, opt in candidates.items():
        backends[name] = replay(shared_solver(layout, team_bounds(base), opt), calls, u0_ref)
    chosen = "hpipm+C" if options.compile else "hpipm"
    result = {
        "horizon": base.controller.horizon_steps,
        "qp_backend": chosen,
        "distributed_step_ms": by_graph[graphs[0]],
        "distributed_step_ms_by_graph": by_graph,
        "distributed_primal_ms_by_graph": primal_by_graph,
        "centralized_step_ms": central,
        "ipopt_agent_ms": stats_ms(ipopt_times),
        "rti_u0_error": backends[chosen]["u0_error"],
        "backends": backends,
        "scaling_ratio": {
            g: by_graph[g][str(max(sizes))]["median"] / by_graph[g][str(min(sizes))]["median"]
            for g in graphs
        },
        "replayed_calls": len(calls),
    }
    print_report(result, sizes, graphs)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


def print_report(r: dict[str, Any], sizes: list[int], graphs: list[str]) -> None:
    print(f"One RTI step (linearise + QP), H = {r['horizon']}, QP = {r['qp_backend']}, ms")
    head = f"{'N':>4} " + " ".join(f"{'dist/' + g:>22}" for g in graphs) + f" {'centralized':>22}"
    print(head)
    for n in sizes:
        cells = [r["distributed_step_ms_by_graph"][g][str(n)] for g in graphs]
        cells.append(r["centralized_step_ms"][str(n)])
        print(f"{n:>4} " + " ".join(f"{c['median']:>9.3f} (p90 {c['p90']:>6.3f})" for c in cells))
    print("One primal step (16): the RTI step with the local problem's bounds and ADMM terms")
    for n in sizes:
        cells = [r["distributed_primal_ms_by_graph"][g][str(n)] for g in graphs]
        print(f"{n:>4} " + " ".join(f"{c['median']:>9.3f} (p90 {c['p90']:>6.3f})" for c in cells))
    ratios = ", ".join(f"{g}: {v:.3f}" for g, v in r["scaling_ratio"].items())
    print(f"per-agent median N={max(sizes)} / N={min(sizes)}: {ratios}")
    print(f"\nBack-ends on {r['replayed_calls']} recorded warm-started calls (agent 0):")
    print(f"{'backend':>10} {'median ms':>10} {'p90 ms':>8} {'u0 error':>10} {'failures':>9}")
    for name, b in r["backends"].items():
        print(
            f"{name:>10} {b['median']:>10.3f} {b['p90']:>8.3f} {b['u0_error']:>10.2e} "
            f"{b['failures']:>9d}"
        )
    ip = r["ipopt_agent_ms"]
    print(f"{'ipopt':>10} {ip['median']:>10.3f} {ip['p90']:>8.3f} {'(reference)':>10}")
    print(f"\nrti_u0_error ({r['qp_backend']}): {r['rti_u0_error']:.2e}")
