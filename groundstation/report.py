"""``flycrane-gs report``: a flight's metrics from a recording.

The figures are computed by :func:`metrics_from_samples`, a pure function that
``sitl.testbed.mission`` can share, so that the SITL bench and a report of a recording
of the same flight agree. Definitions:

Tracking window
    The reference is the newest :class:`~onboard.protocol.messages.ReferenceAnnouncement`
    (``reference`` key) whose ``start_time_s`` is ≤ t; a pose at time t is in the
    window when ``0 ≤ t − start_time_s ≤ duration_s`` of that trajectory (hover
    and circle: unbounded). Poses before the first start, or after a finite
    trajectory ended and before the next one started, are not scored. Without
    any announcement there is no window: the pose figures are ``null``.
Load pose (``rms_pos_m``, ``max_pos_m``, ``rms_ori_deg``, ``max_ori_deg``)
    |p_L − p_ref| and the rotation angle between q_L and q_ref
    (:func:`onboard.core.quaternion.angle_between`), RMS and max over the window.
    The load pose is ``sim/truth`` when the recording has it, else
    ``mocap/load`` (robots: ``mocap/uav<i>``, the newest sample ≤ the load
    sample's time; load samples before every robot has been seen are skipped).
``alpha_violations``
    Number of (pose sample, robot) pairs in the window whose α_i
    (:func:`onboard.core.model.cable_angles` from the load and robot poses) is
    outside ``[controller.alpha_min_rad, controller.alpha_max_rad]``.
``min_obstacle_dist_m``
    Smallest |p_i − c| − radius over robots, obstacles and window samples: the
    clearance of a robot's centre from an obstacle's surface (compare with
    ``safe_distance_m − radius_m``); ``null`` when the team has no obstacles.
``solve_ms_p50``, ``solve_ms_p99``
    Percentiles (numpy, linear interpolation) of ``solve_ms`` over the agent
    statuses of the **whole** recording that report a DNMPC tick
    (``admm_iterations > 0``), one value per (agent, tick).
``deadline_miss_ratio``
    From the status counters, per agent, over consecutive status pairs
    (a, b) of that agent with ``b.admm_iterations > 0``:
    ``Σ (b.deadline_misses − a.deadline_misses) / Σ (b.tick − a.tick) · b.admm_iterations``
    summed over every agent, i.e. missed ADMM iterations over iterations run
    (``deadline_misses`` counts iterations in which some neighbour's vector
    missed its deadline). Pairs where a counter goes backwards (an agent
    restarted) are skipped. ``null`` without such pairs.

``min_separation_m``, ``flight_alpha_min_rad``, ``flight_alpha_max_rad``
    The formation over the whole *carrying* flight, not only the tracking
    window: every pose sample with the load lifted (at least half of
    ``safety.takeoff_height_m`` above its resting height). The smallest distance
    between two robots, and the range of the cable angles. A formation that
    collapses while the load tracks shows here, not in the load figures.

``tracking_samples``, ``tracking_span_s``
    How many pose samples were scored, and the time from the first to the last
    of them [s]. The count follows the pose rate (a busy simulator publishes
    fewer); the span says whether the whole window was covered.

JSON keys are those above plus ``alpha_min_rad``,
``alpha_max_rad``, ``consensus_residual_p50_m``, ``consensus_residual_max_m``
(over the same statuses as the solve times) and ``pose_source``
(``sim/truth``, ``mocap`` or ``null``); NaN is written as ``null``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import tomllib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from numpy.typing import NDArray

from onboard.config import TeamConfig, load_team, team_from_dict
from onboard.core import formation, model
from onboard.core import quaternion as quat
from onboard.core.reference import ReferenceSample, Trajectory, make_trajectory
from onboard.io.mcap import schemas
from onboard.protocol import keys, messages
from onboard.protocol.truth import decode_truth

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

NAN = float("nan")
#: Keys of the issue's metrics table, in table order.
METRIC_KEYS = (
    "rms_pos_m",
    "max_pos_m",
    "rms_ori_deg",
    "max_ori_deg",
    "alpha_violations",
    "min_separation_m",
    "min_obstacle_dist_m",
    "solve_ms_p50",
    "solve_ms_p99",
    "deadline_miss_ratio",
)


@dataclass(frozen=True)
class TeamPose:
    """Load pose and every robot's position at one instant."""

    t_s: float
    load_p: FloatArray
    load_q: FloatArray
    #: (N, 3) robot positions, robot order.
    robots_p: FloatArray
    #: (N, 3) robot velocities when known (ground truth), else ``None``.
    robots_v: FloatArray | None = None


@dataclass
class Metrics:
    """The metrics table (definitions in the module docstring)."""

    rms_pos_m: float = NAN
    max_pos_m: float = NAN
    rms_ori_deg: float = NAN
    max_ori_deg: float = NAN
    alpha_violations: int = 0
    min_obstacle_dist_m: float | None = None
    solve_ms_p50: float = NAN
    solve_ms_p99: float = NAN
    deadline_miss_ratio: float = NAN
    tracking_samples: int = 0
    tracking_span_s: float = 0.0
    alpha_min_rad: float = NAN
    alpha_max_rad: float = NAN
    min_separation_m: float = NAN
    flight_alpha_min_rad: float = NAN
    flight_alpha_max_rad: float = NAN
    consensus_residual_p50_m: float = NAN
    consensus_residual_max_m: float = NAN
    pose_source: str | None = None

    def as_json(self) -> dict[str, Any]:
        """JSON-ready dict; NaN becomes ``None``."""
        return {
            k: None if isinstance(v, float) and not math.isfinite(v) else v
            for k, v in asdict(self).items()
        }


class ActiveReference:
    """Which announced trajectory is active when (rule in the module docstring)."""

    def __init__(self, announcements: Iterable[messages.ReferenceAnnouncement]) -> None:
        items = sorted(announcements, key=lambda a: a.start_time_s)
        self._starts = np.array([a.start_time_s for a in items], dtype=float)
        self._trajs: list[Trajectory] = [make_trajectory(a.trajectory) for a in items]

    def __bool__(self) -> bool:
        return bool(self._trajs)

    def at(self, t_s: float) -> ReferenceSample | None:
        """The reference at ``t_s``, or ``None`` outside every trajectory."""
        k = int(np.searchsorted(self._starts, t_s, side="right")) - 1
        if k < 0:
            return None
        tau = t_s - float(self._starts[k])
        traj = self._trajs[k]
        if not 0.0 <= tau <= traj.duration_s:
            return None
        return traj.sample(tau)


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else NAN


def dnmpc_statuses(statuses: Iterable[messages.AgentStatus]) -> list[messages.AgentStatus]:
    """Statuses reporting a DNMPC tick, one per (agent, tick), in time order."""
    seen: set[tuple[int, int]] = set()
    out = []
    for s in sorted(statuses, key=lambda s: s.t_s):
        if s.admm_iterations > 0 and (s.agent_id, s.tick) not in seen:
            seen.add((s.agent_id, s.tick))
            out.append(s)
    return out


def deadline_miss_ratio(statuses: Iterable[messages.AgentStatus]) -> float:
    """Missed ADMM iterations over iterations run, from the status counters (see module doc)."""
    by_agent: dict[int, list[messages.AgentStatus]] = {}
    for s in sorted(statuses, key=lambda s: s.t_s):
        by_agent.setdefault(s.agent_id, []).append(s)
    missed = iterations = 0
    for seq in by_agent.values():
        for a, b in itertools.pairwise(seq):
            if b.admm_iterations <= 0:
                continue
            d_miss, d_tick = b.deadline_misses - a.deadline_misses, b.tick - a.tick
            if d_miss < 0 or d_tick < 0:
                continue  # restarted agent
            missed += d_miss
            iterations += d_tick * b.admm_iterations
    return missed / iterations if iterations else NAN


def metrics_from_samples(
    team: TeamConfig,
    poses: Iterable[TeamPose],
    references: Iterable[messages.ReferenceAnnouncement],
    statuses: Iterable[messages.AgentStatus] = (),
    pose_source: str | None = None,
) -> Metrics:
    """The metrics table from poses, reference announcements and agent statuses (pure)."""
    active = ActiveReference(references)
    c = team.controller
    circles = model.team_circles(team)
    pos: list[float] = []
    scored_t: list[float] = []
    ori: list[float] = []
    alphas: list[FloatArray] = []
    clearance: list[float] = []
    lifted_z = team.load.initial_position_m[2] + 0.5 * team.safety.takeoff_height_m
    separation: list[float] = []
    flight_alphas: list[FloatArray] = []
    for pose in poses:
        if float(pose.load_p[2]) >= lifted_z:
            separation.append(formation.min_separation(pose.robots_p))
            flight_alphas.append(
                model.cable_angles(circles, pose.load_p, pose.load_q, pose.robots_p)
            )
        ref = active.at(pose.t_s)
        if ref is None:
            continue
        pos.append(float(np.linalg.norm(pose.load_p - np.asarray(ref.p))))
        scored_t.append(pose.t_s)
        ori.append(float(np.degrees(quat.angle_between(pose.load_q, ref.q))))
        alphas.append(model.cable_angles(circles, pose.load_p, pose.load_q, pose.robots_p))
        for o in c.obstacles:
            d = np.linalg.norm(pose.robots_p - np.asarray(o.center_m), axis=1) - o.radius_m
            clearance.append(float(d.min()))
    m = Metrics(pose_source=pose_source if pos else None)
    if pos:
        a = np.array(alphas)
        m.rms_pos_m = float(np.sqrt(np.mean(np.square(pos))))
        m.max_pos_m = float(np.max(pos))
        m.rms_ori_deg = float(np.sqrt(np.mean(np.square(ori))))
        m.max_ori_deg = float(np.max(ori))
        m.alpha_min_rad = float(a.min())
        m.alpha_max_rad = float(a.max())
        m.alpha_violations = int(np.sum((a < c.alpha_min_rad) | (a > c.alpha_max_rad)))
        m.tracking_samples = len(pos)
        m.tracking_span_s = max(scored_t) - min(scored_t)
    if separation:
        m.min_separation_m = float(np.min(separation))
        fa = np.array(flight_alphas)
        m.flight_alpha_min_rad, m.flight_alpha_max_rad = float(fa.min()), float(fa.max())
    if c.obstacles:
        m.min_obstacle_dist_m = min(clearance) if clearance else NAN
    all_statuses = list(statuses)
    dnmpc = dnmpc_statuses(all_statuses)
    solve = [s.solve_ms for s in dnmpc]
    residual = [s.consensus_residual_m for s in dnmpc]
    m.solve_ms_p50 = _percentile(solve, 50)
    m.solve_ms_p99 = _percentile(solve, 99)
    m.consensus_residual_p50_m = _percentile(residual, 50)
    m.consensus_residual_max_m = float(np.max(residual)) if residual else NAN
    m.deadline_miss_ratio = deadline_miss_ratio(all_statuses)
    return m


def poses_from_truth(
    truth: Iterable[tuple[float, dict[str, Any]]], n_robots: int
) -> list[TeamPose]:
    """:class:`TeamPose` list from ``(t, bodies)`` ground truth (``sitl.mocap.decode_truth``)."""
    out = []
    for t, bodies in truth:
        try:
            robots = [bodies[f"uav{i}"] for i in range(n_robots)]
            load = bodies["load"]
        except KeyError:
            continue
        out.append(
            TeamPose(
                t_s=float(t),
                load_p=np.asarray(load.p, dtype=float),
                load_q=np.asarray(load.q, dtype=float),
                robots_p=np.array([r.p for r in robots], dtype=float),
                robots_v=np.array([r.v for r in robots], dtype=float),
            )
        )
    return sorted(out, key=lambda p: p.t_s)


def poses_from_mocap(
    samples: dict[str, list[tuple[float, FloatArray, FloatArray]]], n_robots: int
) -> list[TeamPose]:
    """Align ``mocap/<body>`` samples on the load's: each robot's newest sample ≤ t."""
    load = sorted(samples.get("load", []), key=lambda s: s[0])
    robots = [sorted(samples.get(f"uav{i}", []), key=lambda s: s[0]) for i in range(n_robots)]
    if not load or any(not r for r in robots):
        return []
    times = [np.array([s[0] for s in r]) for r in robots]
    out = []
    for t, p, q in load:
        idx = [int(np.searchsorted(ts, t, side="right")) - 1 for ts in times]
        if min(idx) < 0:
            continue
        rp = np.array([r[k][1] for r, k in zip(robots, idx, strict=True)])
        out.append(TeamPose(t_s=t, load_p=p, load_q=q, robots_p=rp))
    return out


# --- reading a recording -------------------------------------------------------------


@dataclass
class Recording:
    """The decoded content of a ground-station recording."""

    team: TeamConfig | None = None
    truth: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    #: ``mocap/<body>`` samples by body: (t, p, q[w,x,y,z]).
    mocap: dict[str, list[tuple[float, FloatArray, FloatArray]]] = field(default_factory=dict)
    statuses: list[messages.AgentStatus] = field(default_factory=list)
    plans: list[messages.AgentPlan] = field(default_factory=list)
    references: list[messages.ReferenceAnnouncement] = field(default_factory=list)
    #: Messages on the consensus channels, and on ``#raw`` channels.
    consensus_messages: int = 0
    raw_messages: int = 0
    #: Messages this reader could not decode (skipped, logged).
    unreadable: int = 0
    #: False when the file ended early (a recorder that was killed).
    complete: bool = False

    def poses(self) -> tuple[list[TeamPose], str | None]:
        """Team poses from ``sim/truth`` if present, else from MoCap; and which one."""
        if self.team is None:
            return [], None
        n = self.team.n_robots
        if self.truth:
            return poses_from_truth(self.truth, n), keys.TRUTH
        poses = poses_from_mocap(self.mocap, n)
        return poses, ("mocap" if poses else None)


def _iter_messages(path: Path, rec: Recording) -> Iterator[tuple[Channel, Message]]:
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30).records
        while True:
            try:
                r = next(records)
            except StopIteration:
                rec.complete = True
                return
            except Exception as exc:  # torn tail of a killed recorder
                log.info("%s: ends early (%s)", path, exc or type(exc).__name__)
                return
            if isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Metadata) and r.name == schemas.TEAM_METADATA:
                text = r.metadata.get("toml", "")
                if text and rec.team is None:
                    try:
                        rec.team = team_from_dict(tomllib.loads(text), source=str(path))
                    except (ValueError, tomllib.TOMLDecodeError) as exc:
                        log.warning("%s: team metadata unusable: %s", path, exc)
            elif isinstance(r, Message) and r.channel_id in channels:
                yield channels[r.channel_id], r
            elif isinstance(r, Schema):
                pass


#: What decoding a recorded payload may raise (OverflowError: ``int(1e400)``;
#: RecursionError: JSON nested too deeply); such a message is counted, not fatal.
_UNREADABLE = (ValueError, KeyError, TypeError, AttributeError, OverflowError, RecursionError)


def read_recording(path: str | os.PathLike[str], team: TeamConfig | None = None) -> Recording:
    """Decode a recording (also one cut short by a crash); ``team`` overrides the file's."""
    rec = Recording(team=team)
    for channel, msg in _iter_messages(Path(path), rec):
        if channel.message_encoding == schemas.CONSENSUS_ENCODING:
            rec.consensus_messages += 1
            continue
        if channel.message_encoding == schemas.RAW_ENCODING:
            rec.raw_messages += 1
            continue
        split = schemas.split_key(channel.topic)
        if split is None:
            continue
        rest = split[1]
        parts = rest.split("/")
        try:
            if parts[0] == "mocap" and len(parts) == 2:
                t, p, q = schemas.pose_from_foxglove(json.loads(msg.data))
                rec.mocap.setdefault(parts[1], []).append((t, p, q))
            elif rest == keys.TRUTH:
                t, _, bodies = decode_truth(msg.data)
                rec.truth.append((t, bodies))
            elif rest == keys.REFERENCE:
                rec.references.append(messages.ReferenceAnnouncement.from_json(msg.data))
            elif parts[0] == "agent" and len(parts) == 3 and parts[2] == "status":
                rec.statuses.append(messages.AgentStatus.from_json(msg.data))
            elif parts[0] == "agent" and len(parts) == 3 and parts[2] == "plan":
                rec.plans.append(messages.AgentPlan.from_json(msg.data))
        except _UNREADABLE as exc:  # any MCAP file may be read: its payloads are untrusted
            rec.unreadable += 1
            log.warning("%s: unreadable message on %s: %s", path, channel.topic, exc)
    return rec


def report(recording: Recording) -> Metrics:
    """The metrics of a decoded recording (needs its team)."""
    if recording.team is None:
        raise ValueError("the recording has no team metadata: pass --team")
    poses, source = recording.poses()
    return metrics_from_samples(
        recording.team, poses, recording.references, recording.statuses, source
    )


def format_table(m: Metrics) -> str:
    """The metrics as an aligned two-column text table."""
    rows = []
    for k, v in m.as_json().items():
        text = "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        rows.append(f"{k:>26}  {text}")
    return "\n".join(rows)


def report_main(argv: Sequence[str]) -> int:
    """``flycrane-gs report FILE.mcap [--json PATH] [--team FILE]``; 1 if nothing to score."""
    ap = argparse.ArgumentParser(prog="flycrane-gs report", description=__doc__.split("\n")[0])
    ap.add_argument("recording", help="MCAP file written by flycrane-gs record")
    ap.add_argument("--json", metavar="PATH", help="also write the metrics as JSON here")
    ap.add_argument("--team", help="team TOML (default: the one stored in the recording)")
    args = ap.parse_args(list(argv))
    team = load_team(args.team) if args.team else None
    rec = read_recording(args.recording, team)
    if rec.team is None:
        ap.error("the recording has no team metadata: pass --team")
    m = report(rec)
    print(format_table(m))
    if not rec.complete:
        print("note: the recording ends early (recorder killed?); figures up to its end")
    if args.json:
        Path(args.json).write_text(json.dumps(m.as_json(), indent=2) + "\n")
    return 0 if m.tracking_samples or m.solve_ms_p50 == m.solve_ms_p50 else 1
