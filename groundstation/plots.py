"""``flycrane-gs plot``: the paper's figures (Figs. 4–8) from a recording (deliverable 4).

Matplotlib with the Agg backend (no display needed). Time axes are seconds from
the first pose of the recording. Poses come from ``sim/truth`` when recorded,
else MoCap (:meth:`groundstation.report.Recording.poses`); the reference is the
announced one (:class:`groundstation.report.ActiveReference`), drawn where it
is active. Figures (PNG, :data:`FIGURES`):

``load_position``     x, y, z of the load against the reference
``load_orientation``  roll, pitch, yaw of the load against the reference [deg]
``tracking_error``    position and orientation error norms
``alpha``             every α_i with the bounds α_min, α_max
``robot_speed``       |v_i| of every robot (ground truth, else the agents' status)
``solver``            solve time and consensus residual per agent
``path_3d``           3D paths of load and robots, obstacles as spheres

With ``--ticks LOGS`` also one agent's tick timeline from its tick log
(:mod:`groundstation.timeline`, ``tick_timeline_agent<i>.png``).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from groundstation import timeline
from groundstation.report import ActiveReference, Recording, read_recording
from onboard.config import load_team
from onboard.core import model
from onboard.core import quaternion as quat

FIGURES = (
    "load_position",
    "load_orientation",
    "tracking_error",
    "alpha",
    "robot_speed",
    "solver",
    "path_3d",
)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_recording(rec: Recording, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write every figure of :data:`FIGURES` into ``out_dir``; returns the files written."""
    if rec.team is None:
        raise ValueError("the recording has no team metadata: pass --team")
    plt = _pyplot()
    team = rec.team
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses, source = rec.poses()
    n = team.n_robots
    t = np.array([p.t_s for p in poses])
    t0 = float(t[0]) if t.size else min((s.t_s for s in rec.statuses), default=0.0)
    tt = t - t0
    load_p = np.array([p.load_p for p in poses]).reshape(-1, 3)
    load_q = np.array([p.load_q for p in poses]).reshape(-1, 4)
    robots_p = np.array([p.robots_p for p in poses]).reshape(-1, n, 3)
    active = ActiveReference(rec.references)
    refs = [active.at(float(x)) for x in t]
    ref_p = np.array([r.p if r is not None else [np.nan] * 3 for r in refs]).reshape(-1, 3)
    ref_q = np.array([r.q if r is not None else [np.nan] * 4 for r in refs]).reshape(-1, 4)
    label = f"load ({source or 'no pose'})"
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = out / f"{name}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    def against_reference(actual: np.ndarray, ref: np.ndarray, ylabels: Sequence[str]) -> Any:
        """Three stacked axes: each component of ``actual`` with its reference."""
        fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
        for k, ax in enumerate(axes):
            ax.plot(tt, actual[:, k], label=label)
            ax.plot(tt, ref[:, k], "--", label="reference")
            ax.set_ylabel(ylabels[k])
            ax.grid(True)
        axes[0].legend(loc="best")
        axes[-1].set_xlabel("t [s]")
        return fig

    # load position per axis
    save(against_reference(load_p, ref_p, ["x [m]", "y [m]", "z [m]"]), "load_position")

    # roll / pitch / yaw
    eul = np.degrees(np.array([quat.to_euler(q) for q in load_q]).reshape(-1, 3))
    ref_eul = np.degrees(
        np.array([quat.to_euler(q) if np.all(np.isfinite(q)) else [np.nan] * 3 for q in ref_q])
    ).reshape(-1, 3)
    names = ["roll [deg]", "pitch [deg]", "yaw [deg]"]
    save(against_reference(eul, ref_eul, names), "load_orientation")

    # error norms
    e_pos = np.linalg.norm(load_p - ref_p, axis=1)
    e_ori = np.array(
        [
            np.degrees(quat.angle_between(q, r)) if np.all(np.isfinite(r)) else np.nan
            for q, r in zip(load_q, ref_q, strict=True)
        ]
    )
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    axes[0].plot(tt, e_pos)
    axes[0].set_ylabel("|e_p| [m]")
    axes[1].plot(tt, e_ori)
    axes[1].set_ylabel("|e_q| [deg]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True)
    save(fig, "tracking_error")

    # alpha with bounds
    circles = model.team_circles(team)
    alpha = np.array(
        [model.cable_angles(circles, p.load_p, p.load_q, p.robots_p) for p in poses]
    ).reshape(-1, n)
    c = team.controller
    fig, ax = plt.subplots(figsize=(8, 4))
    for i in range(n):
        ax.plot(tt, np.degrees(alpha[:, i]), label=f"α{i}")
    for bound, name in ((c.alpha_min_rad, "α_min"), (c.alpha_max_rad, "α_max")):
        ax.axhline(np.degrees(bound), color="k", linestyle="--", linewidth=1, label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("α [deg]")
    ax.grid(True)
    ax.legend(loc="best")
    save(fig, "alpha")

    # robot speed norms
    fig, ax = plt.subplots(figsize=(8, 4))
    if poses and poses[0].robots_v is not None:
        v = np.array([p.robots_v for p in poses]).reshape(-1, n, 3)
        for i in range(n):
            ax.plot(tt, np.linalg.norm(v[:, i], axis=1), label=f"robot {i}")
    else:
        for i in range(n):
            st = [s for s in rec.statuses if s.agent_id == i and s.robot_v is not None]
            ax.plot(
                [s.t_s - t0 for s in st],
                [float(np.linalg.norm(np.asarray(s.robot_v))) for s in st],
                label=f"robot {i}",
            )
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|v| [m/s]")
    ax.grid(True)
    ax.legend(loc="best")
    save(fig, "robot_speed")

    # solve time and consensus residual
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    for i in range(n):
        st = sorted((s for s in rec.statuses if s.agent_id == i), key=lambda s: s.t_s)
        ts = [s.t_s - t0 for s in st]
        axes[0].plot(ts, [s.solve_ms for s in st], label=f"agent {i}")
        axes[1].plot(ts, [s.consensus_residual_m for s in st], label=f"agent {i}")
    axes[0].set_ylabel("solve [ms]")
    axes[1].set_ylabel("consensus residual [m]")
    axes[1].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True)
    axes[0].legend(loc="best")
    save(fig, "solver")

    # 3D paths
    fig = plt.figure(figsize=(7, 6))
    ax3 = fig.add_subplot(projection="3d")
    ax3.plot(load_p[:, 0], load_p[:, 1], load_p[:, 2], label="load", linewidth=2)
    for i in range(n):
        ax3.plot(robots_p[:, i, 0], robots_p[:, i, 1], robots_p[:, i, 2], label=f"robot {i}")
    if np.any(np.isfinite(ref_p)):
        ax3.plot(ref_p[:, 0], ref_p[:, 1], ref_p[:, 2], "k--", label="reference")
    u, w = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    for o in c.obstacles:
        cx, cy, cz = o.center_m
        r = o.radius_m
        ax3.plot_wireframe(
            cx + r * np.cos(u) * np.sin(w),
            cy + r * np.sin(u) * np.sin(w),
            cz + r * np.cos(w),
            color="r",
            linewidth=0.5,
        )
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.legend(loc="best")
    save(fig, "path_3d")
    return written


def plot_main(argv: Sequence[str]) -> int:
    """``flycrane-gs plot [FILE.mcap] -o DIR [--team FILE] [--ticks LOGS [--agent I]]``:
    prints each file written."""
    ap = argparse.ArgumentParser(prog="flycrane-gs plot", description=__doc__.split("\n")[0])
    ap.add_argument("recording", nargs="?", help="MCAP file written by flycrane-gs record")
    ap.add_argument("-o", "--output", required=True, help="directory for the PNG files")
    ap.add_argument("--team", help="team TOML (default: the one stored in the recording)")
    ap.add_argument(
        "--ticks",
        metavar="LOGS",
        help="an agent's tick log (a file, or the directory of agent<i>-*.mcap): "
        "also draw its tick timeline (groundstation.timeline)",
    )
    ap.add_argument("--agent", type=int, default=0, help="whose tick log in LOGS (default 0)")
    args = ap.parse_args(list(argv))
    if args.recording is None and args.ticks is None:
        ap.error("give a recording, --ticks LOGS, or both")
    if args.recording is not None:
        rec = read_recording(args.recording, load_team(args.team) if args.team else None)
        if rec.team is None:
            ap.error("the recording has no team metadata: pass --team")
        for path in plot_recording(rec, args.output):
            print(path)
    if args.ticks is not None:
        try:
            ticks = timeline.tick_times(timeline.agent_records(args.ticks, args.agent))
            print(timeline.plot_tick_timeline(_pyplot(), ticks, args.output, args.agent))
        except (FileNotFoundError, ValueError) as exc:
            ap.error(f"--ticks {args.ticks}: {exc}")
    return 0
