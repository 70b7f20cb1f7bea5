"""The operator's flight procedures: launch, run a trajectory, land (docs/design.md §7).

These are what ``flycrane-gs launch``, ``run`` and ``land`` do, and what the
SITL demo and the fault campaign fly through (:mod:`sitl.testbed.mission`), so that
the demo's flight is the operator's flight.

Each procedure sends team commands (:func:`team_command`: one request id for
every agent, carried out only once every agent accepted it, see
:mod:`onboard.control.agreement`) and then watches the agents' statuses
(:class:`TeamWatch`) until the team has done it — or says which agent did
not, and why (its mode and the reason it gave). Nothing here retries a
command on its own: a team that did not do what it was asked is reported, and
the operator decides.

- :func:`preflight`: every agent checks its autopilot (docs/px4-setup.md); one
  line per agent and check. ``arm`` is refused by an agent whose last pre-flight
  did not pass (``force`` overrides).
- :func:`arm`: ``arm``, then every autopilot reports armed.
- :func:`launch`: every agent IDLE and healthy → :func:`preflight` passes →
  ``arm`` → every autopilot
  reports armed → ``takeoff`` at once (never racing PX4's pre-flight
  auto-disarm, COM_DISARM_PRFLT) → every agent HOVER with the load lifted.
- :func:`run_trajectory`: a hovering, healthy team → a minimum-jerk transfer
  from where the load is to the trajectory's start (when it is farther than
  :data:`TRANSFER_TOLERANCE_M`), a settling hover, then the trajectory; by
  default until the team hovers again at its end. The agents refuse a start
  farther than ``safety.max_start_offset_m`` from the measured load anyway.
- :func:`land`: ``land`` → every agent back in IDLE.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation import commands
from onboard.config import TeamConfig
from onboard.control.preflight import Check
from onboard.core import arena
from onboard.core import quaternion as quat
from onboard.core.reference import (
    DESCENT_START_IN_S,
    TrajectorySpec,
    descent_spec,
    make_trajectory,
)
from onboard.io.ports import Bus
from onboard.protocol import keys, messages
from onboard.protocol.modes import LOWER_FROM

FloatArray = NDArray[np.float64]

#: A trajectory starting closer than this to the load needs no transfer [m].
TRANSFER_TOLERANCE_M = 0.01
#: Peak speed of the transfer's minimum-jerk line (1.875 · length / duration) [m/s].
TRANSFER_PEAK_MPS = 0.5
#: Shortest transfer [s].
TRANSFER_MIN_S = 3.0
#: Hover at the trajectory's start after a transfer [s].
SETTLE_S = 3.0
#: How long the autopilots have to report armed after ``arm`` [s] (the agents' own limit is 5 s).
ARMING_TIMEOUT_S = 6.0
#: How long ``launch`` waits for every agent to be IDLE and healthy (links to every peer
#: up: agents just started find each other after the ground station finds them) [s].
LAUNCH_READY_S = 10.0
#: How long the take-off may take until every agent hovers [s].
TAKEOFF_TIMEOUT_S = 90.0
#: How long the landing may take until every agent is IDLE [s].
LANDING_TIMEOUT_S = 60.0
#: Modes in which the team is carrying out a command already past (never "done").
GIVEN_UP = frozenset({"HOLD", "ABORT", "CONNECTING", "LANDING", "IDLE"})


class FlightError(RuntimeError):
    """A step of a procedure did not happen; the message says which agents, where and why."""


Say = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


class TeamWatch:
    """The newest well-formed status of every agent (a subscription on ``agent/*/status``)."""

    def __init__(self, bus: Bus, team: TeamConfig, *, keep_history: bool = False) -> None:
        self.team = team
        self.statuses: dict[int, messages.AgentStatus] = {}
        #: With ``keep_history``: every status with its arrival time (UNIX s).
        self.history: list[tuple[float, messages.AgentStatus]] = []
        self._keep_history = keep_history
        self._changed = asyncio.Event()
        self._sub = bus.subscribe(keys.status_key(team.name, "*"), self._on_status)

    def _on_status(self, key: str, payload: bytes) -> None:
        try:
            status = messages.AgentStatus.from_json(payload)
        except messages.MessageError:
            return
        if status.agent_id < self.team.n_robots:
            self.statuses[status.agent_id] = status
            if self._keep_history:
                self.history.append((time.time(), status))
            self._changed.set()

    def close(self) -> None:
        self._sub.close()

    def modes(self) -> dict[int, str]:
        return {i: s.mode for i, s in sorted(self.statuses.items())}

    def describe(self) -> str:
        """``agent 0 HOVER (load lifted and settled); agent 1 …`` for error messages."""
        parts = []
        for i in range(self.team.n_robots):
            s = self.statuses.get(i)
            parts.append(
                f"agent {i}: no status" if s is None else f"agent {i} {s.mode} ({s.reason})"
            )
        return "; ".join(parts)

    async def until(
        self,
        check: Callable[[Mapping[int, messages.AgentStatus]], bool | str],
        timeout_s: float,
        what: str,
    ) -> None:
        """Wait until ``check(statuses)`` is True; a string from it is a failure (raised
        as :class:`FlightError`), and so is ``timeout_s`` passing."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            verdict = check(self.statuses)
            if verdict is True:
                return
            if isinstance(verdict, str):
                raise FlightError(f"{what}: {verdict}")
            left = deadline - loop.time()
            if left <= 0:
                raise FlightError(f"{what}: not done after {timeout_s:g} s: {self.describe()}")
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), min(left, 0.25))

    async def heard_all(self, timeout_s: float) -> None:
        n = self.team.n_robots
        await self.until(lambda s: len(s) == n, timeout_s, "waiting for every agent's status")

    def load_pose(self) -> tuple[FloatArray, FloatArray]:
        """The load pose the agents report (mean position; the first agent's attitude)."""
        poses = [
            (s.load_p, s.load_q)
            for s in self.statuses.values()
            if s.load_p is not None and s.load_q is not None
        ]
        if not poses:
            raise FlightError(f"no agent reports a load pose: {self.describe()}")
        p = np.mean(np.array([p for p, _ in poses], dtype=float), axis=0)
        return p, np.asarray(poses[0][1], dtype=float)


def _dropped(status: messages.AgentStatus, name: str, rid: str) -> str | None:
    prefix = f"team_command: {name} ({rid}) dropped"
    return next((a for a in status.alerts if a.startswith(prefix)), None)


async def team_command(
    bus: Bus,
    watch: TeamWatch,
    name: str,
    done: Callable[[messages.AgentStatus], bool],
    *,
    timeout_s: float = commands.DEFAULT_TIMEOUT_S,
    say: Say = _quiet,
    **kw: Any,
) -> str:
    """Send team command ``name`` and wait until every agent has carried it out.

    Carried out: the agent's status shows the command's id and ``done(status)``.
    :class:`FlightError` if an agent refused or was absent (then nobody acts),
    or if the team dropped it (not every agent accepted it within
    ``safety.team_agree_s``). Returns the request id.
    """
    team = watch.team
    rid = commands.new_request_id()
    answers = await commands.send_command(
        bus, team, name, timeout_s=timeout_s, request_id=rid, **kw
    )
    for a in answers:
        say(a.line())
    if not commands.all_acked(answers):
        refused = "; ".join(a.line() for a in answers if not a.ok)
        raise FlightError(f"{name} not carried out by anyone: {refused}")

    def carried_out(statuses: Mapping[int, messages.AgentStatus]) -> bool | str:
        for i in range(team.n_robots):
            s = statuses.get(i)
            if s is None:
                return False
            why = _dropped(s, name, rid)
            if why is not None:
                return f"agent {i}: {why}"
            if s.command_id != rid or not done(s):
                return False
        return True

    grace = team.safety.team_agree_s + timeout_s
    await watch.until(carried_out, grace, f"{name} ({rid})")
    say(f"{name}: carried out by every agent")
    return rid


def _all_in(
    modes: frozenset[str], failing: frozenset[str] = GIVEN_UP
) -> Callable[[Mapping[int, messages.AgentStatus]], bool | str]:
    def check(statuses: Mapping[int, messages.AgentStatus]) -> bool | str:
        for i, s in sorted(statuses.items()):
            if s.mode in failing and s.mode not in modes:
                return f"agent {i} in {s.mode} ({s.reason})"
        return len(statuses) > 0 and all(s.mode in modes for s in statuses.values())

    return check


def launch_problems(team: TeamConfig, statuses: Mapping[int, messages.AgentStatus]) -> list[str]:
    """Why the team may not launch (empty when it may): every agent heard, IDLE (or an
    ABORT that is over: down and disarmed; the ``arm`` clears its latch), healthy."""
    ready = {
        i: dataclasses.replace(s, mode="IDLE") if s.mode == "ABORT" and s.armed is False else s
        for i, s in statuses.items()
    }
    return commands.agent_problems(team, ready, "IDLE", _unhealthy)


#: What an operator does about a health flag that is false.
HEALTH_HINTS = {
    "ground_station": "no ground-station heartbeat: keep flycrane-gs monitor (or live) running",
    "autopilot_health": "the autopilot's pre-arm checks fail: see its messages",
}


def _unhealthy(s: messages.AgentStatus) -> list[str]:
    return [
        f"health {k} false" + (f" ({HEALTH_HINTS[k]})" if k in HEALTH_HINTS else "")
        for k, ok in sorted(s.health.items())
        if not ok
    ]


async def preflight(
    bus: Bus,
    team: TeamConfig,
    *,
    timeout_s: float = commands.PREFLIGHT_TIMEOUT_S,
    say: Say = _quiet,
) -> None:
    """Every agent checks its autopilot (:mod:`onboard.control.preflight`); one line per
    agent and check. :class:`FlightError` naming every failure and every agent that
    did not answer."""
    answers = await commands.send_command(bus, team, "preflight", timeout_s=timeout_s)
    failed: list[str] = []
    for a in answers:
        if a.reply is None or not a.reply.checks:
            say(a.line())
            failed.append(a.line())
            continue
        for row in a.reply.checks:
            check = Check(*row)
            say(f"agent {a.agent_id} {check.line()}")
            if not check.ok:
                failed.append(f"agent {a.agent_id} {check.name}")
    if failed:
        raise FlightError(
            f"pre-flight failed ({len(failed)}): "
            + "; ".join(failed)
            + " (docs/px4-setup.md says how to set each; arm --force overrides)"
        )
    say(f"pre-flight passed on every agent ({len(answers)})")


async def arm(bus: Bus, watch: TeamWatch, *, force: bool = False, say: Say = _quiet) -> None:
    """``arm`` (a team command) and wait until every autopilot reports armed, so that a
    ``takeoff`` right after finds the team ready (:class:`FlightError` otherwise).
    ``force``: the agents arm without a passed pre-flight (and log it)."""
    await team_command(
        bus, watch, "arm", lambda s: s.mode in ("ARMED", "TAKEOFF"), say=say, force=force
    )

    def armed(statuses: Mapping[int, messages.AgentStatus]) -> bool | str:
        for i, s in sorted(statuses.items()):
            if s.mode == "IDLE":
                return f"agent {i} did not arm: {s.reason}"
        return all(s.armed is True for s in statuses.values())

    await watch.until(armed, ARMING_TIMEOUT_S, "arming")
    say("every autopilot reports armed")


async def launch(bus: Bus, watch: TeamWatch, *, say: Say = _quiet) -> None:
    """Arm every drone, wait until every autopilot reports armed, take off at once, and
    wait until the team hovers with the load lifted (:class:`FlightError` otherwise)."""
    team = watch.team
    await watch.heard_all(commands.DEFAULT_TIMEOUT_S)
    try:  # agents just started may not have found each other yet: give them a moment
        await watch.until(lambda s: not launch_problems(team, s), LAUNCH_READY_S, "launch")
    except FlightError:
        problems = launch_problems(team, watch.statuses)
        raise FlightError("launch refused: " + ("; ".join(problems) or "not ready")) from None
    await preflight(bus, team, say=say)
    await arm(bus, watch, say=say)
    await team_command(bus, watch, "takeoff", lambda s: s.mode in ("TAKEOFF", "HOVER"), say=say)
    say("taking off: the team lifts the load")
    await watch.until(_all_in(frozenset({"HOVER"})), TAKEOFF_TIMEOUT_S, "take-off")
    say("hovering: load lifted and settled")


def transfer_spec(
    load_m: FloatArray, target: TrajectorySpec, peak_mps: float, min_s: float
) -> TrajectorySpec | None:
    """Minimum-jerk ``line`` from ``load_m`` to ``target``'s start pose, or ``None`` if close.

    The duration makes the peak speed ``peak_mps`` (at least ``min_s``); the yaw
    is the start's. ``ValueError`` if the target starts tilted (a line cannot
    get there) — every trajectory of :mod:`onboard.core.reference` starts level.
    """
    start = make_trajectory(target).sample(0.0)
    roll, pitch, yaw = quat.to_euler(start.q)
    if max(abs(roll), abs(pitch)) > 1e-6:
        raise ValueError(f"{target.kind}: starts tilted (roll {roll}, pitch {pitch}); no transfer")
    end = np.asarray(start.p, dtype=float)
    distance = float(np.linalg.norm(end - load_m))
    if distance < TRANSFER_TOLERANCE_M:
        return None
    duration = max(min_s, 1.875 * distance / peak_mps)
    return TrajectorySpec(
        "line",
        {
            "start_m": np.asarray(load_m, dtype=float).tolist(),
            "end_m": end.tolist(),
            "duration_s": duration,
            "yaw_rad": float(yaw),
        },
    )


@dataclass
class RunLog:
    """What :func:`run_trajectory` flew: the announcements (UNIX times) a report needs."""

    transfer: messages.ReferenceAnnouncement | None = None
    trajectory: messages.ReferenceAnnouncement | None = None
    #: When every agent hovered again after the trajectory (NaN: not waited for).
    done_s: float = math.nan
    request_ids: list[str] = field(default_factory=list)


async def start(
    bus: Bus,
    watch: TeamWatch,
    spec: TrajectorySpec,
    start_in_s: float,
    *,
    say: Say = _quiet,
) -> messages.ReferenceAnnouncement:
    """``start`` ``spec`` at now + ``start_in_s`` on every agent (a team command), then
    announce it on ``reference`` for recorders and reports."""
    start_time_s = time.time() + start_in_s
    await team_command(
        bus,
        watch,
        "start",
        lambda s: s.mode == "TRACKING" or s.mode == "HOVER",
        trajectory=spec,
        start_time_s=start_time_s,
        say=say,
    )
    announcement = messages.ReferenceAnnouncement(trajectory=spec, start_time_s=start_time_s)
    bus.publish(keys.reference_key(watch.team.name), announcement.to_json())
    return announcement


async def follow(watch: TeamWatch, announcement: messages.ReferenceAnnouncement, what: str) -> None:
    """Wait until the announced trajectory ended and every agent hovers again; a team that
    leaves the formation meanwhile (HOLD, landing, …) is a :class:`FlightError`."""
    end = announcement.start_time_s + make_trajectory(announcement.trajectory).duration_s
    fly = frozenset({"TRACKING", "HOVER"})
    left = max(0.0, end - time.time())
    with_team = _all_in(fly)

    def flying_on(statuses: Mapping[int, messages.AgentStatus]) -> bool | str:
        verdict = with_team(statuses)
        return verdict if isinstance(verdict, str) else time.time() >= end

    await watch.until(flying_on, left + 1.0, what)
    await watch.until(_all_in(frozenset({"HOVER"})), 10.0, f"end of {what}")


async def run_trajectory(
    bus: Bus,
    watch: TeamWatch,
    spec: TrajectorySpec,
    *,
    start_in_s: float = commands.DEFAULT_START_IN_S,
    settle_s: float = SETTLE_S,
    wait_end: bool = True,
    force: bool = False,
    say: Say = _quiet,
    log: RunLog | None = None,
) -> RunLog:
    """Transfer the load to ``spec``'s start (if it is elsewhere), settle, fly ``spec``.

    Refused (:class:`FlightError`) unless every agent hovers with healthy links
    (``force`` starts anyway, as ``flycrane-gs run --force``). With
    ``wait_end`` (default) it returns once the team hovers again at the end of
    a finite trajectory; otherwise once the trajectory has started. ``log``
    (filled in as it goes, so a caller keeps what was flown when a later step
    fails) is returned; a new one by default.
    """
    log = RunLog() if log is None else log
    outside = arena.reference_problem(make_trajectory(spec), watch.team)
    if outside is not None:  # before anything moves (docs/design.md §8, the arena)
        raise FlightError(f"run refused: {spec.kind}: {outside}")
    await watch.heard_all(commands.DEFAULT_TIMEOUT_S)
    problems = commands.readiness_problems(watch.team, watch.statuses)
    if problems and not force:
        raise FlightError("run refused: the team is not hovering healthy: " + "; ".join(problems))
    for p in problems:
        say(f"--force: starting despite {p}")
    await watch.until(
        lambda s: any(x.load_p is not None for x in s.values()),
        commands.DEFAULT_TIMEOUT_S,
        "waiting for a load pose from the agents",
    )
    load_p, _ = watch.load_pose()
    transfer = transfer_spec(load_p, spec, TRANSFER_PEAK_MPS, TRANSFER_MIN_S)
    if transfer is not None:
        distance = float(np.linalg.norm(np.asarray(transfer.params["end_m"]) - load_p))
        say(f"transfer: {distance:.2f} m to the start of {spec.kind}")
        log.transfer = await start(bus, watch, transfer, start_in_s, say=say)
        await follow(watch, log.transfer, "the transfer")
        say(f"settling {settle_s:g} s at the start")
        await asyncio.sleep(settle_s)
    log.trajectory = await start(bus, watch, spec, start_in_s, say=say)
    duration = make_trajectory(spec).duration_s
    say(f"{spec.kind}: starts at {log.trajectory.start_time_s:.3f}, lasts {duration:g} s")
    if wait_end and math.isfinite(duration):
        await follow(watch, log.trajectory, f"the {spec.kind}")
        log.done_s = time.time()
        say(f"{spec.kind}: done, hovering at its end")
    return log


#: The modes from which the team lowers the load together, by their wire names.
LOWER_FROM_NAMES = frozenset(m.value for m in LOWER_FROM)
#: How long ``abort`` waits for every agent's status before it sends a plain abort [s].
ABORT_LOOK_S = 0.5


def descent_args(watch: TeamWatch, command: str, say: Say = _quiet) -> dict[str, Any]:
    """The coordinated landing's descent for ``command`` (``land`` or ``abort``) as its
    arguments, when every agent reports a mode of :data:`~onboard.protocol.modes.LOWER_FROM`
    and a load pose
    is known: straight down from the load (:func:`onboard.core.reference.descent_spec`),
    starting DESCENT_START_IN_S from now; else {} (every drone lands on its own, PX4's Land)."""
    statuses = watch.statuses
    together = len(statuses) == watch.team.n_robots and all(
        s.mode in LOWER_FROM_NAMES for s in statuses.values()
    )
    if not (together and any(s.load_p is not None for s in statuses.values())):
        return {}
    load_p, load_q = watch.load_pose()
    rest_z = watch.team.load.initial_position_m[2]
    say(f"{command}: lowering the load {load_p[2] - rest_z:.2f} m together")
    return {
        "trajectory": descent_spec(load_p, load_q, rest_z),
        "start_time_s": time.time() + DESCENT_START_IN_S,
    }


async def abort(
    bus: Bus,
    watch: TeamWatch,
    *,
    timeout_s: float = commands.DEFAULT_TIMEOUT_S,
    say: Say = _quiet,
) -> list[commands.AgentAnswer]:
    """``abort`` on every agent there, at once: with the coordinated landing's descent
    when the team can lower the load together (:func:`descent_args`; statuses waited
    for at most ABORT_LOOK_S), else each drone lands on its own (PX4's Land)."""
    with contextlib.suppress(FlightError):
        await watch.heard_all(ABORT_LOOK_S)
    kw = descent_args(watch, "abort", say)
    return await commands.send_command(bus, watch.team, "abort", timeout_s=timeout_s, **kw)


async def land(bus: Bus, watch: TeamWatch, *, say: Say = _quiet) -> None:
    """``land`` on every agent and wait until each is on the ground and disarmed (IDLE).

    A team that hovers, tracks or holds lands together: ``land`` carries the descent
    (:func:`descent_args`), every agent holds until it starts, then the DNMPC lowers
    the load until it rests, and each drone lands beside it. Otherwise (a take-off
    given up) every drone lands on its own (PX4's Land)."""
    await watch.heard_all(commands.DEFAULT_TIMEOUT_S)
    kw = descent_args(watch, "land", say)
    await team_command(bus, watch, "land", lambda s: s.mode in ("LANDING", "IDLE"), say=say, **kw)
    await watch.until(
        _all_in(frozenset({"IDLE"}), failing=frozenset({"HOLD", "ABORT"})),
        LANDING_TIMEOUT_S,
        "landing",
    )
    say("landed and disarmed")
