"""``flycrane-gs launch`` waits for a team that has found itself (groundstation.flight),
on the in-memory bus: agents just started are heard by the ground station before they
hear each other, and an ``arm`` sent then is dropped by the team (the agreement needs
every agent to see the others' statuses)."""

from __future__ import annotations

import asyncio

import pytest

from groundstation import flight
from onboard.io.bus.memory import MemoryNetwork
from onboard.protocol import keys, messages
from tests.helpers import team

pytestmark = pytest.mark.timeout(60)

TEAM = team(3)


def _status(i: int, peers: bool) -> bytes:
    health = {"autopilot": True, "mocap_fresh": True, "peers": peers}
    return messages.AgentStatus(i, "IDLE", 1.8e9, 1, "reuse_last", health=health).to_json()


async def _launch_while(
    peers_of_2: list[bool], ready_s: float, monkeypatch: pytest.MonkeyPatch
) -> str:
    """Agent 2's ``peers`` flag over the status rounds, ``launch`` waiting ``ready_s`` for
    a healthy team; what it did."""
    monkeypatch.setattr(flight, "LAUNCH_READY_S", ready_s)
    reached: list[str] = []

    async def arm(*_a: object, **_k: object) -> None:
        reached.append("arm")
        raise flight.FlightError("stop here")

    async def preflight(*_a: object, **_k: object) -> None:
        reached.append("preflight")

    monkeypatch.setattr(flight, "arm", arm)
    monkeypatch.setattr(flight, "preflight", preflight)
    net = MemoryNetwork()
    async with net.bus("gs") as gs, net.bus("agents") as agents:
        watch = flight.TeamWatch(gs, TEAM)

        async def publish() -> None:
            for peers in peers_of_2:
                for i in range(3):
                    key = keys.status_key(TEAM.name, i)
                    agents.publish(key, _status(i, peers if i == 2 else True))
                await asyncio.sleep(0.1)

        task = asyncio.create_task(publish())
        try:
            await flight.launch(gs, watch)
        except flight.FlightError as exc:
            return f"{reached} {exc}"
        finally:
            await task
            watch.close()
    return "launched"


def test_launch_waits_until_every_agent_hears_the_others(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # a generous wait: launch goes on as soon as the team is healthy, however busy the machine
    out = asyncio.run(_launch_while([False] * 3 + [True] * 12, 60.0, monkeypatch))
    # it went on (pre-flight, then arm) once agent 2 heard the team
    assert out == "['preflight', 'arm'] stop here"


def test_launch_refuses_a_team_that_does_not_find_itself(monkeypatch: pytest.MonkeyPatch) -> None:
    out = asyncio.run(_launch_while([False] * 15, 1.0, monkeypatch))
    assert out == "[] launch refused: agent 2: health peers false"


def test_a_team_nobody_watches_is_refused_with_what_to_do() -> None:
    health = {"autopilot": True, "mocap_fresh": True, "peers": True, "ground_station": False}
    statuses = {
        i: messages.AgentStatus.from_json(
            messages.AgentStatus(i, "IDLE", 1.8e9, 1, "reuse_last", health=health).to_json()
        )
        for i in range(3)
    }
    problems = flight.launch_problems(TEAM, statuses)
    assert problems[0] == (
        "agent 0: health ground_station false (no ground-station heartbeat: keep flycrane-gs "
        "monitor (or live) running)"
    ), problems
    assert len(problems) == 3


def test_an_abort_that_is_over_may_launch_again_one_in_the_air_may_not() -> None:
    """ABORT latches until the next ``arm``; down and disarmed, ``launch`` is that arm."""
    health = {"autopilot": True, "mocap_fresh": True, "peers": True, "ground_station": True}

    def status(i: int, mode: str, armed: bool | None) -> messages.AgentStatus:
        return messages.AgentStatus(i, mode, 1.8e9, 1, "reuse_last", health=health, armed=armed)

    over = {0: status(0, "ABORT", False), 1: status(1, "IDLE", False), 2: status(2, "IDLE", False)}
    assert flight.launch_problems(TEAM, over) == []
    landing = {**over, 0: status(0, "ABORT", True)}
    assert flight.launch_problems(TEAM, landing) == ["agent 0: in ABORT, not IDLE"]


def test_abort_carries_the_descent_when_the_team_can_lower_the_load_together() -> None:
    """``flycrane-gs abort``: a descent straight down from the load the agents report when
    every agent hovers, tracks or holds; none (each drone PX4's Land) otherwise."""

    def status(i: int, mode: str) -> bytes:
        return messages.AgentStatus(
            i, mode, 1.8e9, 1, "reuse_last", load_p=[0.1, 0.2, 1.2], load_q=[1.0, 0, 0, 0]
        ).to_json()

    async def args(modes: list[str]) -> dict[str, object]:
        net = MemoryNetwork()
        async with net.bus("gs") as gs, net.bus("agents") as agents:
            watch = flight.TeamWatch(gs, TEAM)
            for i, mode in enumerate(modes):
                agents.publish(keys.status_key(TEAM.name, i), status(i, mode))
            await watch.heard_all(5.0)
            watch.close()
            return flight.descent_args(watch, "abort")

    kw = asyncio.run(args(["TRACKING", "HOLD", "HOVER"]))
    spec = kw["trajectory"]
    assert isinstance(spec, flight.TrajectorySpec) and spec.kind == "line"
    assert spec.params["start_m"] == pytest.approx([0.1, 0.2, 1.2])
    assert spec.params["end_m"] == pytest.approx([0.1, 0.2, TEAM.load.initial_position_m[2]])
    assert asyncio.run(args(["TRACKING", "TAKEOFF", "HOVER"])) == {}
