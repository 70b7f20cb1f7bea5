"""Mission commands of the ground station (docs/design.md §6–§7), as reusable async functions.

Every command is a query on each agent's ``agent/<i>/cmd`` queryable; each
agent answers with a :class:`~onboard.protocol.messages.CommandReply` (ack, or nack with
a reason). :func:`send_command` gathers one :class:`AgentAnswer` per agent —
ack, nack, an error reply, a malformed reply or no answer at all — and never
raises for what an agent says. :func:`start_trajectory` sends ``start`` with a
common start time and publishes the :class:`~onboard.protocol.messages.ReferenceAnnouncement`.
:func:`readiness_problems` is the pre-flight check of ``flycrane-gs run``.

The functions only need a bus with ``query``, ``publish`` and ``subscribe``
(:class:`onboard.io.ports.Bus`): :class:`onboard.io.bus.zenoh.ZenohBus` in flight
and SITL, :class:`onboard.io.bus.memory.MemoryBus` in unit tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import time
import uuid
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Final, cast

from onboard.config import TeamConfig
from onboard.core.reference import ParamValue, TrajectorySpec, make_trajectory
from onboard.io.ports import Bus
from onboard.protocol import keys, messages

#: Default time an agent has to be seen and to answer one command query [s].
DEFAULT_TIMEOUT_S: Final = 3.0
#: How long each agent has to be seen and to answer ``preflight`` (it reads about a
#: dozen parameters from its autopilot, one round trip each) [s].
PREFLIGHT_TIMEOUT_S: Final = 15.0
#: Commands carried out only once every agent accepted them (onboard.control.mission.TEAM_COMMANDS):
#: they are sent to nobody unless every agent of the team is present.
TEAM_COMMANDS: Final = frozenset({"arm", "takeoff", "start", "land"})
#: How long ``run`` listens to statuses before deciding whether the team is ready [s].
STATUS_WINDOW_S: Final = 0.5
#: Default delay between sending ``start`` and the trajectory's t = 0 [s].
DEFAULT_START_IN_S: Final = 2.0
#: Health flags that must be true before ``run`` (those the onboard service reports).
REQUIRED_HEALTH: Final = ("autopilot", "mocap_fresh")

_PEER_LOST_RE = re.compile(r"^peer_lost\b")


class ParamError(ValueError):
    """A ``--param`` or a trajectory spec is malformed (message names the parameter)."""


@dataclass(frozen=True)
class AgentAnswer:
    """What one agent said to one command.

    ``reply`` is the decoded reply when there was a readable one; ``problem``
    says why there is none (``"no answer"``, an error reply, a malformed reply).
    """

    agent_id: int
    command: str
    reply: messages.CommandReply | None = None
    problem: str | None = None

    @property
    def ok(self) -> bool:
        """True for an ack."""
        return self.reply is not None and self.reply.ok

    def line(self) -> str:
        """One human-readable line: ``agent 0: ack (mode HOVER)``, ``agent 1: NACK: …``."""
        head = f"agent {self.agent_id}"
        if self.reply is None:
            return f"{head}: {self.problem or 'no answer'}"
        if self.reply.ok:
            return f"{head}: ack (mode {self.reply.mode})"
        return f"{head}: NACK: {self.reply.reason} (mode {self.reply.mode})"


def all_acked(answers: Sequence[AgentAnswer]) -> bool:
    """True when there is at least one answer and every answer is an ack."""
    return bool(answers) and all(a.ok for a in answers)


def decode_reply(agent_id: int, command: str, request_id: str, payload: bytes) -> AgentAnswer:
    """Interpret one reply payload; never raises."""
    try:
        reply = messages.CommandReply.from_json(payload)
    except messages.MessageError as exc:
        return AgentAnswer(agent_id, command, problem=_non_reply(payload, exc.reason))
    if reply.request_id not in (request_id, ""):
        return AgentAnswer(
            agent_id,
            command,
            problem=f"reply for another request ({reply.request_id!r}, asked {request_id!r})",
        )
    return AgentAnswer(agent_id, command, reply=reply)


def _non_reply(payload: bytes, reason: str) -> str:
    """An error reply of the bus (``{"error": ..., "key": ...}``) or a malformed reply."""
    try:
        obj = json.loads(payload)
    except (ValueError, RecursionError):  # RecursionError: JSON nested too deeply
        obj = None
    if isinstance(obj, dict) and isinstance(obj.get("error"), str):
        return f"error reply: {obj['error']}"
    return f"malformed reply: {reason}"


def new_request_id() -> str:
    """A fresh request id: one per team command, the same for every agent."""
    return uuid.uuid4().hex[:12]


async def wait_for_agents(
    bus: Bus, team: TeamConfig, ids: Collection[int], timeout_s: float
) -> dict[int, str]:
    """Wait (up to ``timeout_s``) until every agent in ``ids`` is seen: its liveliness
    token ``alive/agent/<i>`` and its command queryable ``agent/<i>/cmd``.

    A fresh Zenoh session learns of the team a moment after it opens; a query
    sent before reaches nobody. Returns, for each agent not seen in time, what
    was missing (empty: every agent is there).
    """
    wanted = set(ids)
    alive: set[int] = set()
    everyone = asyncio.Event()

    def on_token(key: str, present: bool) -> None:
        tail = key.rsplit("/", 1)[-1]
        if not tail.isdigit():
            return
        (alive.add if present else alive.discard)(int(tail))
        if wanted <= alive:
            everyone.set()

    loop = asyncio.get_running_loop()
    start = loop.time()
    watch = bus.watch_liveliness(keys.alive_key(team.name, "*"), on_token)
    try:
        serving = await asyncio.gather(
            *(bus.wait_serving(keys.cmd_key(team.name, i), timeout_s) for i in sorted(wanted))
        )
        if not wanted <= alive:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(everyone.wait(), max(0.0, start + timeout_s - loop.time()))
    finally:
        watch.close()
    waited = loop.time() - start
    missing: dict[int, str] = {}
    for i, served in zip(sorted(wanted), serving, strict=True):
        gone = [
            *([] if i in alive else ["no liveliness token"]),
            *([] if served else ["no command queryable"]),
        ]
        if gone:
            missing[i] = f"absent: {' and '.join(gone)} seen in {waited:.1f} s"
    return missing


async def ask_agent(
    bus: Bus,
    team: TeamConfig,
    agent_id: int,
    name: str,
    *,
    trajectory: TrajectorySpec | None = None,
    start_time_s: float | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    request_id: str | None = None,
    force: bool = False,
) -> AgentAnswer:
    """Send command ``name`` to one agent and wait up to ``timeout_s`` for its reply."""
    request_id = request_id or new_request_id()
    cmd = messages.Command(
        name=cast(messages.CommandName, name),  # checked by Command itself
        request_id=request_id,
        trajectory=trajectory,
        start_time_s=start_time_s,
        force=force,
    )
    try:
        replies = await bus.query(keys.cmd_key(team.name, agent_id), cmd.to_json(), timeout_s)
    except (OSError, RuntimeError) as exc:  # bus closed or transport failure
        return AgentAnswer(agent_id, name, problem=f"query failed: {exc}")
    if not replies:
        return AgentAnswer(agent_id, name, problem=f"no answer within {timeout_s:g} s")
    answers = [decode_reply(agent_id, name, request_id, p) for p in replies]
    # a readable reply wins over an error reply from a stale or duplicate server
    return next((a for a in answers if a.reply is not None), answers[0])


async def send_command(
    bus: Bus,
    team: TeamConfig,
    name: str,
    *,
    trajectory: TrajectorySpec | None = None,
    start_time_s: float | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    retry_s: float = 0.0,
    agents: Collection[int] | None = None,
    request_id: str | None = None,
    force: bool = False,
) -> list[AgentAnswer]:
    """Ask every agent (or ``agents``) at once; one answer per agent, sorted by id.

    First waits (up to ``timeout_s``) until it sees each agent
    (:func:`wait_for_agents`). A team command (:data:`TEAM_COMMANDS`) goes to
    nobody unless every addressed agent is there (the agents would wait for the
    absent one and drop it); ``hold`` and ``abort`` go to every agent that is.
    Every agent gets the same ``request_id`` (a new one by default): it is how
    the agents agree on a team command. With ``retry_s`` > 0, agents that did
    not ack are asked again (only them, same id) every 0.25 s until they do or
    ``retry_s`` has passed. ``ValueError`` for an unknown command name or a bad
    ``start`` argument.
    """
    if name not in messages.COMMANDS:
        raise ValueError(f"unknown command {name!r}; expected one of {list(messages.COMMANDS)}")
    ids = sorted(range(team.n_robots) if agents is None else agents)
    # validate the command once, before anything is sent
    messages.Command(
        name=cast(messages.CommandName, name),
        request_id="check",
        trajectory=trajectory,
        start_time_s=start_time_s,
        force=force,
    )
    rid = request_id or new_request_id()
    absent = await wait_for_agents(bus, team, ids, timeout_s)
    result: dict[int, AgentAnswer] = {
        i: AgentAnswer(i, name, problem=why) for i, why in absent.items()
    }
    if absent and name in TEAM_COMMANDS:
        who = ", ".join(map(str, sorted(absent)))
        for i in ids:
            result.setdefault(i, AgentAnswer(i, name, problem=f"not sent: agent {who} absent"))
        return [result[i] for i in ids]
    deadline = time.monotonic() + retry_s
    pending = [i for i in ids if i not in absent]
    while True:
        answers = await asyncio.gather(
            *(
                ask_agent(
                    bus,
                    team,
                    i,
                    name,
                    trajectory=trajectory,
                    start_time_s=start_time_s,
                    timeout_s=timeout_s,
                    request_id=rid,
                    force=force,
                )
                for i in pending
            )
        )
        result.update((a.agent_id, a) for a in answers)
        pending = [a.agent_id for a in answers if not a.ok]
        if not pending or time.monotonic() >= deadline:
            return [result[i] for i in ids]
        await asyncio.sleep(0.25)


async def collect_statuses(
    bus: Bus, team: TeamConfig, duration_s: float = STATUS_WINDOW_S
) -> dict[int, messages.AgentStatus]:
    """The latest well-formed status of every agent heard within ``duration_s``."""
    latest: dict[int, messages.AgentStatus] = {}

    def on_status(key: str, payload: bytes) -> None:
        try:
            status = messages.AgentStatus.from_json(payload)
        except messages.MessageError:
            return
        if status.agent_id < team.n_robots:
            latest[status.agent_id] = status

    sub = bus.subscribe(keys.status_key(team.name, "*"), on_status)
    try:
        await asyncio.sleep(duration_s)
    finally:
        sub.close()
    return latest


def agent_problems(
    team: TeamConfig,
    statuses: Mapping[int, messages.AgentStatus],
    mode: str,
    check: Callable[[messages.AgentStatus], list[str]],
) -> list[str]:
    """What keeps the team from going on, agent by agent (empty: nothing): an agent
    not heard, not in ``mode``, or whatever ``check`` finds wrong in its status."""
    problems = []
    for i in range(team.n_robots):
        s = statuses.get(i)
        if s is None:
            problems.append(f"agent {i}: no status heard")
            continue
        if s.mode != mode:
            problems.append(f"agent {i}: in {s.mode}, not {mode}")
        problems += [f"agent {i}: {problem}" for problem in check(s)]
    return problems


def readiness_problems(team: TeamConfig, statuses: Mapping[int, messages.AgentStatus]) -> list[str]:
    """Why the team may not start a trajectory (empty when it may): every agent
    heard, in HOVER, no ``peer_lost`` alert, autopilot and MoCap health true."""
    return agent_problems(team, statuses, "HOVER", _flight_problems)


def _flight_problems(s: messages.AgentStatus) -> list[str]:
    problems = [a for a in s.alerts if _PEER_LOST_RE.match(a)]
    for flag in REQUIRED_HEALTH:
        if not s.health.get(flag, False):
            state = "missing" if flag not in s.health else "false"
            problems.append(f"health {flag} {state}")
    problems += [
        f"health {flag} false"
        for flag, good in sorted(s.health.items())
        if not good and flag not in REQUIRED_HEALTH
    ]
    return problems


def parse_params(items: Sequence[str]) -> dict[str, ParamValue]:
    """``["k=1.5", "v=1,2,3"]`` → ``{"k": 1.5, "v": [1.0, 2.0, 3.0]}``; :class:`ParamError`."""
    params: dict[str, ParamValue] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ParamError(f"--param {item!r}: expected NAME=VALUE")
        if name in params:
            raise ParamError(f"--param {name}: given twice")
        parts = [p.strip() for p in text.split(",")]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ParamError(
                f"--param {name}: {text!r} is not a number or a comma-separated list of numbers"
            ) from None
        params[name] = values if "," in text else values[0]
    return params


def build_spec(kind: str, params: Mapping[str, ParamValue]) -> TrajectorySpec:
    """The complete, validated spec (defaults filled) of ``kind``; :class:`ParamError`."""
    try:
        return make_trajectory(TrajectorySpec(kind, dict(params))).spec
    except ValueError as exc:
        raise ParamError(f"trajectory {kind}: {exc}") from exc


async def start_trajectory(
    bus: Bus,
    team: TeamConfig,
    spec: TrajectorySpec,
    start_time_s: float,
    *,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> list[AgentAnswer]:
    """Send ``start`` (``spec``, common ``start_time_s``) to every agent, then publish
    the :class:`~onboard.protocol.messages.ReferenceAnnouncement` on ``reference`` when at
    least one agent acked (what the acking agents now fly)."""
    answers = await send_command(
        bus, team, "start", trajectory=spec, start_time_s=start_time_s, timeout_s=timeout_s
    )
    if any(a.ok for a in answers):
        announcement = messages.ReferenceAnnouncement(trajectory=spec, start_time_s=start_time_s)
        bus.publish(keys.reference_key(team.name), announcement.to_json())
    return answers
