"""``flycrane-gs`` mission commands against real onboard services (SITL stack).

One stack (``flycrane-sitl run`` + three ``flycrane-onboard``, loopback Zenoh)
serves every test of this module; the CLI's ``main()`` runs in-process with its
own Zenoh session on the stack's ground-station config. The Stack context
manager stops every process, also when a test fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from groundstation import commands
from groundstation.cli import main
from groundstation.heartbeat import heartbeat
from onboard.config import TEAMS_DIR, load_team
from onboard.io.bus.zenoh import ZenohBus
from onboard.io.zenoh_config import load_config
from onboard.protocol import keys, messages
from sitl.testbed.stack import Stack
from tests.system.helpers import wait_all_idle

pytestmark = pytest.mark.timeout(240)
TEAM = TEAMS_DIR / "paper3.toml"


@contextlib.contextmanager
def _operator_watching(stack: Stack, workdir: Path) -> Iterator[None]:
    """A ground station beating its heartbeat (as ``flycrane-gs monitor`` does in the
    operator's terminal) on its own session in a thread, while the block runs. The
    session connects to every member but listens nowhere: the commands' sessions
    listen on the ground station's endpoint."""
    conf = json.loads(stack.zenoh_configs["gs"].read_text())
    conf["listen"] = {"endpoints": []}
    path = workdir / "zenoh-heartbeat.json5"
    path.write_text(json.dumps(conf))
    stop = threading.Event()

    async def beat() -> None:
        async with ZenohBus.open(load_config(path)) as bus, heartbeat(bus, stack.team, "test"):
            await asyncio.to_thread(stop.wait)

    thread = threading.Thread(target=asyncio.run, args=(beat(),), daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=10.0)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    workdir = tmp_path_factory.mktemp("gs")
    with (
        Stack(TEAM, workdir, onboard_args=("--no-compile",)) as s,
        _operator_watching(s, workdir),
    ):
        try:
            asyncio.run(wait_all_idle(s, 120.0))
            yield s
        except BaseException:
            print(s.logs())
            raise


def gs(stack: Stack, *args: str) -> list[str]:
    return [*args, "--team", str(TEAM), "--zenoh-config", str(stack.zenoh_configs["gs"])]


def test_illegal_command_is_nacked_with_reason(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(gs(stack, "land"))
    captured = capsys.readouterr()
    out = captured.out.splitlines()
    assert code != 0
    assert len(out) == 3, out
    for i, line in enumerate(out):
        assert re.fullmatch(rf"agent {i}: NACK: .+ \(mode IDLE\)", line), line
        assert "land" in line  # the reason names the refused command
    assert "land not carried out by anyone" in captured.err


def test_run_refused_when_not_hovering(stack: Stack, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(gs(stack, "run", "line", "--param", "duration_s=5"))
    captured = capsys.readouterr()
    assert code == 1
    assert "run refused: the team is not hovering healthy" in captured.err
    for i in range(3):
        assert f"agent {i}: in IDLE, not HOVER" in captured.err
    assert captured.out == ""  # nothing was sent


def test_run_with_a_bad_parameter_is_a_usage_error(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(gs(stack, "run", "line", "--param", "duration_s=-1")) == 2
    assert "line.duration_s: must be > 0" in capsys.readouterr().err
    assert main(gs(stack, "run", "line", "--param", "start_m=1,x,3")) == 2
    assert "--param start_m" in capsys.readouterr().err
    assert main(gs(stack, "run", "zigzag")) == 2
    assert "unknown trajectory kind" in capsys.readouterr().err


def test_an_absent_agent_is_named_and_a_team_command_goes_to_nobody(stack: Stack) -> None:
    async def ask(name: str, agents: list[int]) -> list[commands.AgentAnswer]:
        async with ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus:
            return await commands.send_command(
                bus, load_team(TEAM), name, agents=agents, timeout_s=1.0
            )

    (answer,) = asyncio.run(ask("hold", [7]))
    assert not answer.ok
    assert answer.line() == (
        "agent 7: absent: no liveliness token and no command queryable seen in 1.0 s"
    )
    answers = asyncio.run(ask("arm", [0, 1, 7]))
    assert [a.line() for a in answers[:2]] == [
        f"agent {i}: not sent: agent 7 absent" for i in (0, 1)
    ]
    assert "absent" in answers[2].line()


def test_commands_right_after_each_other_reach_every_agent(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each command is a fresh process (a fresh Zenoh session): it waits until it sees
    every agent before it speaks, so none is missed while discovery goes on."""
    for _ in range(10):
        assert main(gs(stack, "hold")) == 1  # refused (IDLE) but answered by everyone
        out = capsys.readouterr().out.splitlines()
        assert len(out) == 3 and all(": NACK: hold is only accepted in" in x for x in out), out


def test_arm_needs_a_passed_preflight_then_is_acked_by_every_agent(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(gs(stack, "arm")) == 1  # no pre-flight yet: every agent refuses
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and all("NACK: no passed pre-flight" in x for x in out), out
    assert main(gs(stack, "preflight")) == 0  # the stack's PX4s are set up as documented
    out = capsys.readouterr().out.splitlines()
    for i in range(3):
        mine = [x for x in out if x.startswith(f"agent {i} ")]
        assert len(mine) >= 13 and all(": ok (expected" in x for x in mine), mine
        assert f"agent {i} MAVLink system id: ok (expected {i + 1}, got {i + 1})" in mine
    assert out[-1] == "pre-flight passed on every agent (3)"
    code = main(gs(stack, "arm"))
    out = capsys.readouterr().out.splitlines()
    assert code == 0, out
    assert all(
        re.fullmatch(rf"agent {i}: ack \(mode (IDLE|ARMED)\)", x) for i, x in enumerate(out[:3])
    )
    assert out[3:] == ["arm: carried out by every agent", "every autopilot reports armed"]
    # repeating it is acknowledged (a retry after a lost reply), hold is illegal in ARMED
    assert main(gs(stack, "arm")) == 0
    capsys.readouterr()
    assert main(gs(stack, "hold")) == 1
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and all(": NACK: " in line and "ARMED" in line for line in out), out


def test_takeoff_run_and_monitor_on_a_hovering_team(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    """After arm: takeoff (refused until the autopilot reports armed), HOVER, then
    ``run`` acks, the reference is announced, and ``monitor --once`` shows it."""
    team = stack.team
    deadline = time.monotonic() + 10.0
    while main(gs(stack, "takeoff")) != 0:
        assert time.monotonic() < deadline, capsys.readouterr().out
        time.sleep(0.5)
    capsys.readouterr()

    # a second ground-station session beside main()'s: same peers, no listener of its own
    conf = json.loads(stack.zenoh_configs["gs"].read_text())
    conf["listen"] = {"endpoints": []}
    observer = stack.workdir / "zenoh-observer.json5"
    observer.write_text(json.dumps(conf))

    async def hover_then_run() -> tuple[int, list[bytes]]:
        async with ZenohBus.open(load_config(observer)) as bus:
            end = time.monotonic() + 60.0
            while True:
                statuses = await commands.collect_statuses(bus, team, 0.3)
                if not commands.readiness_problems(team, statuses):
                    break
                assert time.monotonic() < end, commands.readiness_problems(team, statuses)
            load_p = statuses[0].load_p
            assert load_p is not None
            announced: list[bytes] = []
            sub = bus.subscribe(keys.reference_key(team.name), lambda k, p: announced.append(p))
            position = ",".join(f"{x:.3f}" for x in load_p)
            # main() opens its own session: run it in a thread, off this loop
            code = await asyncio.to_thread(
                main, gs(stack, "run", "hover", "--param", f"position_m={position}")
            )
            await asyncio.sleep(0.5)
            sub.close()
            return code, announced

    code, announced = asyncio.run(hover_then_run())
    out = capsys.readouterr().out.splitlines()
    assert code == 0, out
    assert "start: carried out by every agent" in out, out
    assert len(announced) == 1
    ref = messages.ReferenceAnnouncement.from_json(announced[0])
    assert ref.trajectory.kind == "hover" and ref.start_time_s > time.time() - 5.0

    assert main([*gs(stack, "monitor"), "--once"]) == 0
    frame = capsys.readouterr().out
    for i in range(3):
        assert re.search(rf"^{i} +\| TRACKING ", frame, re.MULTILINE), frame
    assert "SILENT" not in frame
    assert main(gs(stack, "abort")) == 0


def test_kill_asks_first_and_goes_only_to_the_agent_named(
    stack: Stack, capsys: pytest.CaptureFixture[str]
) -> None:
    """No terminal to confirm on (pytest's stdin) and no ``--yes``: nothing is sent;
    with ``--yes`` only ``--agent 1`` is killed (flight termination), the others
    are not addressed."""
    assert main(gs(stack, "kill", "--agent", "1")) == 2
    assert "add --yes" in capsys.readouterr().err
    assert main(gs(stack, "kill", "--agent", "7", "--yes")) == 2
    assert "--agent: must be in 0..2, got 7" in capsys.readouterr().err
    assert main(gs(stack, "kill", "--agent", "1", "--yes")) == 0
    out = capsys.readouterr().out.splitlines()
    assert out == ["agent 1: ack (mode ABORT)"], out
