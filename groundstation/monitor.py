"""Live terminal view of the team (``flycrane-gs monitor``).

Two halves:

- the pure model — :class:`TeamView` is updated from raw payloads with an
  explicit ``now_s`` (``on_status``, ``on_load_pose``, ``on_reference``,
  ``on_liveliness``) and :func:`render` turns it into plain text
  (``render(view, now_s, width) -> str``), so tests render a known state;
- the IO loop — :func:`run_monitor` subscribes on a bus and redraws at
  ``refresh_hz`` (≥ 5 Hz) with plain ANSI escapes (works over SSH, no curses).

Malformed payloads are counted per topic (with the last reason) and shown;
decoding never raises into the loop. An agent whose last status was received
more than ``silent_after_s`` ago (or never) is shown as ``SILENT``, not dropped.

Layout (cells separated by ``|``)::

    agent | mode  | age  | links       | solve ms | iter | resid m | miss | position m | alpha [..]
    0     | HOVER | 0.1s | 1:ok 2:LOST | 12.3     | 10   | 1.2e-03 | 4    | +0.00 ...  | 1.050 !
    team | load +0.00 +0.00 +0.68 rpy +0.0 +0.0 +0.0 deg (mocap) | ref line t=3.2 s of 10.0 | err
    formation | separation min 0.87 m (0-1) | alpha 1.301..1.318 rad
    mocap vicon, bridge p99 0.8 ms | load 120 Hz 0 drop 0 jump | uav0 120 Hz 3 drop 0 jump
    alerts:
      agent 0: peer_lost: agent 2 silent for 0.600 s (peer_lost_s = 0.5)
    malformed: status 3 (last: status.tick: must be an integer, got ...)
"""

from __future__ import annotations

import asyncio
import math
import re
import shutil
import sys
import textwrap
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Final, TextIO

import numpy as np

from groundstation.heartbeat import heartbeat
from onboard.config import TeamConfig
from onboard.core import quaternion as quat
from onboard.core.formation import RobotPositions
from onboard.core.reference import Trajectory, make_trajectory
from onboard.io.ports import Bus, Subscription
from onboard.protocol import keys, messages

#: An agent not heard for longer than this is SILENT [s].
SILENT_AFTER_S: Final = 1.0
#: A load pose from ``mocap/load`` older than this is not used [s].
LOAD_POSE_FRESH_S: Final = 1.0
#: Default redraw rate of the live view [Hz].
REFRESH_HZ: Final = 10.0
#: An autopilot message (PX4's STATUSTEXT) younger than this is shown with the alerts [s].
AUTOPILOT_TEXT_SHOWN_S: Final = 10.0
#: A MoCap body whose newest pose the bridge published longer ago than this is an alert [s].
MOCAP_BODY_STALE_S: Final = 0.5
#: The bridge's status (1 Hz) unheard for this long is an alert [s].
MOCAP_STATUS_SILENT_S: Final = 3.0
#: Marker after α when it is within ``safety.alpha_margin_rad`` of a bound.
ALPHA_MARK: Final = "!"
#: Modes in which the team carries the load on taut cables (α is judged).
CARRYING: Final = frozenset({"HOVER", "TRACKING", "HOLD"})
#: Most alert lines rendered (the rest are summarised in one line).
MAX_ALERT_LINES: Final = 20

_STATUS_KEY_RE = re.compile(r"/agent/(\d+)/status$")
_PEER_RE = re.compile(r"^(peer_lost|peer_late): agent (\d+)\b")
#: (header, width) of the agent table; the alpha header carries the bounds.
_COLUMNS: Final = (
    ("agent", 5),
    ("mode", 17),
    ("age", 5),
    ("links", 11),
    ("solve ms", 8),
    ("iter", 4),
    ("resid m", 7),
    ("miss", 4),
    ("position m", 17),
    ("alpha rad", 0),
)


@dataclass
class AgentState:
    """What the monitor knows about one agent."""

    status: messages.AgentStatus | None = None
    #: Local receive time of the last well-formed status [s].
    heard_s: float | None = None
    #: Liveliness token state (None until a liveliness event is seen).
    alive: bool | None = None
    #: Local time the agent was first seen in HOLD (None when not in HOLD).
    hold_since_s: float | None = None


@dataclass
class Malformed:
    """Count and last reason of dropped payloads of one topic."""

    count: int = 0
    last_reason: str = ""


@dataclass
class TeamView:
    """The monitor's state, updated from raw payloads; pure (no IO, explicit time)."""

    team: TeamConfig
    silent_after_s: float = SILENT_AFTER_S
    agents: dict[int, AgentState] = field(default_factory=dict)
    load_pose: messages.PoseSample | None = None
    load_heard_s: float | None = None
    reference: messages.ReferenceAnnouncement | None = None
    trajectory: Trajectory | None = None
    #: The MoCap bridge's newest ``mocap_status`` and when it came (none in SITL).
    mocap_status: messages.MocapStatus | None = None
    mocap_status_heard_s: float | None = None
    malformed: dict[str, Malformed] = field(default_factory=dict)
    received: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        for i in range(self.team.n_robots):
            self.agents.setdefault(i, AgentState())

    # -- updates (never raise for a bad payload) -----------------------------------------

    def _drop(self, topic: str, reason: str) -> None:
        m = self.malformed.setdefault(topic, Malformed())
        m.count += 1
        m.last_reason = reason[:200]

    def on_status(self, key: str, payload: bytes, now_s: float) -> None:
        """An ``agent/<i>/status`` sample received at local time ``now_s``."""
        self.received["status"] += 1
        try:
            status = messages.AgentStatus.from_json(payload)
        except (ValueError, TypeError) as exc:  # MessageError is a ValueError
            self._drop("status", str(exc))
            return
        match = _STATUS_KEY_RE.search(key)
        if match is not None and int(match.group(1)) != status.agent_id:
            self._drop("status", f"{key}: carries agent_id {status.agent_id}")
            return
        if status.agent_id >= self.team.n_robots:
            self._drop("status", f"agent_id {status.agent_id} not in the team")
            return
        state = self.agents[status.agent_id]
        if status.mode == "HOLD":
            if state.hold_since_s is None:
                state.hold_since_s = now_s
        else:
            state.hold_since_s = None
        state.status = status
        state.heard_s = now_s

    def on_load_pose(self, payload: bytes, now_s: float) -> None:
        """A ``mocap/load`` sample."""
        self.received["mocap"] += 1
        try:
            self.load_pose = messages.PoseSample.from_json(payload)
        except (ValueError, TypeError) as exc:
            self._drop("mocap", str(exc))
            return
        self.load_heard_s = now_s

    def on_mocap_status(self, payload: bytes, now_s: float) -> None:
        """The MoCap bridge's ``mocap_status``."""
        self.received["mocap_status"] += 1
        try:
            self.mocap_status = messages.MocapStatus.from_json(payload)
        except (ValueError, TypeError) as exc:
            self._drop("mocap_status", str(exc))
            return
        self.mocap_status_heard_s = now_s

    def on_reference(self, payload: bytes, now_s: float) -> None:
        """A ``reference`` announcement."""
        self.received["reference"] += 1
        try:
            ref = messages.ReferenceAnnouncement.from_json(payload)
            traj = make_trajectory(ref.trajectory)
        except (ValueError, TypeError) as exc:
            self._drop("reference", str(exc))
            return
        self.reference, self.trajectory = ref, traj

    def on_liveliness(self, key: str, alive: bool, now_s: float) -> None:
        """An ``alive/agent/<i>`` token appeared (True) or disappeared (False)."""
        match = re.search(r"/alive/agent/(\d+)$", key)
        if match is None or int(match.group(1)) >= self.team.n_robots:
            self._drop("alive", f"unexpected liveliness key {key!r}")
            return
        self.agents[int(match.group(1))].alive = alive

    # -- derived state ---------------------------------------------------------------------

    def silent(self, i: int, now_s: float) -> bool:
        """True when agent ``i`` has not been heard for more than ``silent_after_s``."""
        heard = self.agents[i].heard_s
        return heard is None or now_s - heard > self.silent_after_s

    def alpha_alarm(self, s: messages.AgentStatus) -> bool:
        """α near a bound while the team carries the load (on the ground, taking off or
        in PX4's Land the cables hang slack and α means nothing)."""
        carried = s.mode in CARRYING or s.descent is not None
        return carried and s.alpha_rad is not None and self.alpha_near_bound(s.alpha_rad)

    def alpha_near_bound(self, alpha_rad: float) -> bool:
        """α within ``safety.alpha_margin_rad`` of (or beyond) a bound."""
        c, margin = self.team.controller, self.team.safety.alpha_margin_rad
        return alpha_rad - c.alpha_min_rad <= margin or c.alpha_max_rad - alpha_rad <= margin

    def links(self, i: int) -> dict[int, str]:
        """Neighbour → ``ok`` / ``late`` / ``LOST`` from agent ``i``'s alerts."""
        out = dict.fromkeys(self.team.neighbours(i), "ok")
        status = self.agents[i].status
        for alert in status.alerts if status is not None else ():
            m = _PEER_RE.match(alert)
            if m is None or int(m.group(2)) not in out:
                continue
            j = int(m.group(2))
            if m.group(1) == "peer_lost":
                out[j] = "LOST"
            elif out[j] == "ok":
                out[j] = "late"
        return out

    def load(self, now_s: float) -> tuple[np.ndarray, np.ndarray, float, str] | None:
        """Load (p, q, t_s, source): fresh ``mocap/load``, else the newest agent estimate."""
        if (
            self.load_pose is not None
            and self.load_heard_s is not None
            and now_s - self.load_heard_s <= LOAD_POSE_FRESH_S
        ):
            return self.load_pose.p, self.load_pose.q, self.load_pose.t_s, "mocap"
        best: tuple[np.ndarray, np.ndarray, float, str] | None = None
        for i, state in sorted(self.agents.items()):
            s = state.status
            if s is None or s.load_p is None or s.load_q is None or self.silent(i, now_s):
                continue
            if best is None or s.t_s > best[2]:
                best = (s.load_p, s.load_q, s.t_s, f"agent {i}")
        return best

    def alerts(self, now_s: float) -> list[str]:
        """Active alerts: silence, HOLD, α near a bound, MoCap stale, then agents' own alerts."""
        out: list[str] = []
        c = self.team.controller
        for i, state in sorted(self.agents.items()):
            s = state.status
            if self.silent(i, now_s):
                if state.heard_s is None:
                    out.append(f"agent {i}: SILENT (never heard)")
                else:
                    out.append(f"agent {i}: SILENT for {now_s - state.heard_s:.1f} s")
            if state.alive is False:
                out.append(f"agent {i}: liveliness token gone")
            if s is None:
                continue
            if state.hold_since_s is not None:
                why = f": {s.reason}" if s.reason else ""
                # the agent's own account when it gives one (on its clock: age at its status,
                # plus how long ago that status came), else since this monitor saw it
                since = state.hold_since_s
                if s.mode_since_s is not None and state.heard_s is not None:
                    since = state.heard_s - (s.t_s - s.mode_since_s)
                out.append(f"agent {i}: HOLD entered {now_s - since:.1f} s ago{why}")
            if s.mode in ("LANDING", "ABORT"):  # together, or each drone on its own?
                how = "in the team's descent" if s.descent is not None else "the autopilot's Land"
                out.append(f"agent {i}: {s.mode}, {how}: {s.reason}")
            if self.alpha_alarm(s):
                out.append(
                    f"agent {i}: alpha {s.alpha_rad:.3f} rad near a bound "
                    f"[{c.alpha_min_rad:.3f}, {c.alpha_max_rad:.3f}]"
                )
            if s.health.get("mocap_fresh") is False and not any(
                a.startswith("mocap_stale") for a in s.alerts
            ):
                out.append(f"agent {i}: MoCap stale")
            out += [f"agent {i}: {a}" for a in s.alerts if not a.startswith("alpha_near_bound")]
            if state.heard_s is not None:
                for t, text in s.autopilot_texts:  # age on the agent's clock, carried to now
                    age = s.t_s - t + (now_s - state.heard_s)
                    if age <= AUTOPILOT_TEXT_SHOWN_S:
                        out.append(f"agent {i}: autopilot said {age:.1f} s ago: {text}")
            out += [
                f"agent {i}: health {flag} false"
                for flag, good in sorted(s.health.items())
                if not good and flag != "mocap_fresh"
            ]
        if self.load_heard_s is not None and now_s - self.load_heard_s > LOAD_POSE_FRESH_S:
            out.append(f"ground station: mocap/load stale for {now_s - self.load_heard_s:.1f} s")
        return out + self._mocap_alerts(now_s)

    def _mocap_alerts(self, now_s: float) -> list[str]:
        """The bridge silent, or a body it has not published lately (in its last status)."""
        st, heard = self.mocap_status, self.mocap_status_heard_s
        if st is None or heard is None:
            return []
        if now_s - heard > MOCAP_STATUS_SILENT_S:
            return [f"mocap bridge: status silent for {now_s - heard:.1f} s"]
        out = []
        for body, figures in st.bodies.items():
            age = figures.get("age_s")
            if age is None:
                out.append(f"mocap bridge: {body} never seen")
            elif age > MOCAP_BODY_STALE_S:
                out.append(f"mocap bridge: {body} not seen for {age:.1f} s")
        return out


# -- rendering (pure) ------------------------------------------------------------------------


def _vec(v: np.ndarray | None, fmt: str = "{:+.2f}") -> str:
    return "-" if v is None else " ".join(fmt.format(float(x)) for x in v)


def _row(cells: list[str]) -> str:
    parts = [cell.ljust(w) if w else cell for cell, (_, w) in zip(cells, _COLUMNS, strict=True)]
    return " | ".join(parts).rstrip()


def agent_cells(view: TeamView, i: int, now_s: float) -> list[str]:
    """The cells of agent ``i``'s row, in :data:`_COLUMNS` order."""
    state = view.agents[i]
    s = state.status
    age = "-" if state.heard_s is None else f"{max(0.0, now_s - state.heard_s):.1f}s"
    links = " ".join(f"{j}:{v}" for j, v in view.links(i).items()) or "-"
    if s is None:
        return [str(i), "SILENT", age, links, "-", "-", "-", "-", "-", "-"]
    mode = f"SILENT ({s.mode})" if view.silent(i, now_s) else s.mode
    alpha = "-"
    if s.alpha_rad is not None:
        alpha = f"{s.alpha_rad:.3f}"
        if view.alpha_alarm(s):
            alpha += f" {ALPHA_MARK}"
    return [
        str(i),
        mode,
        age,
        links,
        f"{s.solve_ms:.1f}",
        str(s.admm_iterations),
        f"{s.consensus_residual_m:.1e}",
        str(s.deadline_misses),
        _vec(s.robot_p),
        alpha,
    ]


def _bounds(view: TeamView) -> str:
    c = view.team.controller
    return f"[{c.alpha_min_rad:.3f},{c.alpha_max_rad:.3f}]"


def team_cells(view: TeamView, now_s: float) -> list[str]:
    """The team row: ``team``, load pose (and its source), reference, tracking error."""
    load = view.load(now_s)
    if load is None:
        load_cell = "load -"
    else:
        p, q, _, source = load
        rpy = np.degrees(quat.to_euler(q))
        load_cell = f"load {_vec(p)} rpy {_vec(rpy, '{:+.1f}')} deg ({source})"
    ref_cell, err_cell = "ref -", "err -"
    if view.reference is not None and view.trajectory is not None:
        traj = view.trajectory
        tau = now_s - view.reference.start_time_s
        dur = traj.duration_s
        dur_text = "inf" if math.isinf(dur) else f"{dur:.1f}"
        ref_cell = f"ref {view.reference.trajectory.kind} t={tau:.1f} s of {dur_text}"
        if load is not None:
            p, q, t_s, _ = load
            ref = traj.sample(min(max(t_s - view.reference.start_time_s, 0.0), dur))
            e_p = float(np.linalg.norm(p - np.asarray(ref.p)))
            e_q = math.degrees(quat.angle_between(q, ref.q))
            err_cell = f"err {e_p:.3f} m {e_q:.1f} deg"
    return ["team", load_cell, ref_cell, err_cell]


def formation_cells(view: TeamView, now_s: float) -> list[str]:
    """The formation row: the closest two robots (the agents' reported positions, carried
    to now along their velocities, as the agents' own guard does) and the range of
    their cable angles, over the agents heard lately."""
    fresh = {
        i: a.status
        for i, a in view.agents.items()
        if a.status is not None and not view.silent(i, now_s)
    }
    positions = RobotPositions(view.team.n_robots, view.silent_after_s)
    for i, s in fresh.items():
        if s.robot_p is not None:
            positions.update(i, s.robot_p, s.t_s, s.robot_v)
    closest = positions.closest(max((s.t_s for s in fresh.values()), default=now_s))
    sep = "separation -"
    if closest is not None:
        d, i, j = closest
        low = " LOW" if d < view.team.safety.min_separation_m else ""
        sep = f"separation min {d:.2f} m ({i}-{j}){low}"
    alphas = [s.alpha_rad for s in fresh.values() if s.alpha_rad is not None]
    alpha = f"alpha {min(alphas):.3f}..{max(alphas):.3f} rad" if alphas else "alpha -"
    return ["formation", sep, alpha]


def mocap_cells(view: TeamView) -> list[str]:
    """The MoCap row: the bridge's system and, per body, its rate and what it dropped."""
    st = view.mocap_status
    if st is None:
        return ["mocap", "no bridge status"]
    p99 = f"{st.bridge_ms_p99:.1f} ms" if st.bridge_ms_p99 > 0 else "-"  # 0: not measured
    cells = [f"mocap {st.system}, bridge p99 {p99}"]
    for body, f in st.bodies.items():
        dropped = int(f["occluded"] + f["invalid"] + f["rejected"])
        cells.append(f"{body} {f['rate_hz']:.0f} Hz {dropped} drop {int(f['rejected'])} jump")
    return cells


def render(view: TeamView, now_s: float, width: int = 120) -> str:
    """The whole view as plain text (no escapes), every line cut to ``width`` characters
    but the alerts, which wrap."""
    lines = [
        f"flycrane team {view.team.name}: {view.team.n_robots} agents  "
        f"(silent after {view.silent_after_s:g} s; alpha in rad, {ALPHA_MARK} = within "
        f"{view.team.safety.alpha_margin_rad:g} rad of a bound)",
        _row([name for name, _ in _COLUMNS[:-1]] + [f"alpha {_bounds(view)}"]),
    ]
    lines += [_row(agent_cells(view, i, now_s)) for i in sorted(view.agents)]
    lines.append(" | ".join(team_cells(view, now_s)))
    lines.append(" | ".join(formation_cells(view, now_s)))
    lines.append(" | ".join(mocap_cells(view)))
    alerts = view.alerts(now_s)
    lines.append(f"alerts: {len(alerts) or 'none'}")
    width = max(20, width)
    for a in alerts[:MAX_ALERT_LINES]:  # wrapped, not cut: a HOLD's reason is the news
        lines += textwrap.wrap(a, width, initial_indent="  ", subsequent_indent="    ")
    if len(alerts) > MAX_ALERT_LINES:
        lines.append(f"  ... and {len(alerts) - MAX_ALERT_LINES} more")
    if view.malformed:
        lines.append(
            "malformed: "
            + "; ".join(
                f"{topic} {m.count} (last: {m.last_reason})"
                for topic, m in sorted(view.malformed.items())
            )
        )
    else:
        lines.append("malformed: 0")
    return "\n".join(line if len(line) <= width else line[: width - 1] + "~" for line in lines)


# -- IO loop ---------------------------------------------------------------------------------

_HOME_CLEAR: Final = "\x1b[H\x1b[2J"
_HIDE_CURSOR: Final = "\x1b[?25l"
_SHOW_CURSOR: Final = "\x1b[?25h"


def subscribe_view(bus: Bus, view: TeamView) -> list[Subscription]:
    """Feed ``view`` from ``bus`` (statuses, ``mocap/load``, ``reference``, liveliness)."""
    team = view.team.name
    subscribe = bus.subscribe
    subs: list[Subscription] = [
        subscribe(
            keys.status_key(team, "*"),
            lambda k, p: view.on_status(k, p, time.time()),
        ),
        subscribe(keys.mocap_key(team, "load"), lambda k, p: view.on_load_pose(p, time.time())),
        subscribe(keys.reference_key(team), lambda k, p: view.on_reference(p, time.time())),
        subscribe(keys.mocap_status_key(team), lambda k, p: view.on_mocap_status(p, time.time())),
    ]
    watch = getattr(bus, "watch_liveliness", None)
    if watch is not None:
        subs.append(
            watch(keys.alive_key(team, "*"), lambda k, a: view.on_liveliness(k, a, time.time()))
        )
    return subs


async def run_monitor(
    bus: Bus,
    team: TeamConfig,
    *,
    once: bool = False,
    refresh_hz: float = REFRESH_HZ,
    settle_s: float = 1.0,
    out: TextIO | None = None,
    duration_s: float | None = None,
) -> TeamView:
    """Show the team until cancelled (or ``duration_s``); with ``once``, listen for
    ``settle_s`` and print one plain frame. Returns the final view."""
    stream = sys.stdout if out is None else out
    view = TeamView(team)
    subs = subscribe_view(bus, view)
    try:
        if once:
            await asyncio.sleep(settle_s)
            stream.write(render(view, time.time(), _width(stream)) + "\n")
            stream.flush()
            return view
        period = 1.0 / max(refresh_hz, 5.0)
        end = None if duration_s is None else time.monotonic() + duration_s
        stream.write(_HIDE_CURSOR)
        try:  # an operator is watching: the agents' ground-station watchdog hears it
            async with heartbeat(bus, team, "monitor"):
                while end is None or time.monotonic() < end:
                    frame = render(view, time.time(), _width(stream))
                    stream.write(_HOME_CLEAR + frame.replace("\n", "\r\n") + "\r\n")
                    stream.flush()
                    await asyncio.sleep(period)
        finally:
            stream.write(_SHOW_CURSOR)
            stream.flush()
        return view
    finally:
        for sub in subs:
            sub.close()


def _width(stream: TextIO) -> int:
    if stream is sys.stdout:
        return shutil.get_terminal_size((120, 40)).columns
    return 160
