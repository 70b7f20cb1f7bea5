"""Full stack: ``flycrane-sitl run`` + three ``flycrane-onboard`` processes (real
MAVSDK, real Zenoh, loopback only, free ports), commanded like a ground station.

The first test flies the paper's mission end to end; the others inject faults
into a hovering team. Every process is stopped when the test ends, failed or not.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from groundstation import flight as gs_flight
from groundstation.heartbeat import heartbeat
from onboard.config import TEAMS_DIR
from onboard.io.bus.zenoh import ZenohBus
from onboard.io.zenoh_config import load_config
from onboard.protocol import codec, keys
from sitl.testbed.mission import MissionError, Observer, fly
from sitl.testbed.stack import Stack

pytestmark = pytest.mark.timeout(300)
TEAM = TEAMS_DIR / "paper3.toml"


def _running(stack: Stack) -> Iterator[Stack]:
    """``stack`` started for a fixture; its logs are printed if it fails."""
    with stack as s:
        try:
            yield s
        except BaseException:
            print(s.logs())
            raise


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Stack]:
    yield from _running(Stack(TEAM, tmp_path, onboard_args=("--no-compile",)))


def test_mission_arm_takeoff_line_land(stack: Stack) -> None:
    result = asyncio.run(fly(stack))
    # generous versions of the figures `flycrane-sitl bench mission` reports
    assert result.tracking_span_s > 9.5, result  # the whole 10 s line was scored
    assert result.rms_pos_m < 0.10 and result.max_pos_m < 0.20, result
    assert result.max_ori_deg < 15.0, result
    assert result.alpha_violations == 0, result
    assert result.min_separation_m >= stack.team.safety.min_separation_m, result
    assert result.landed_disarmed, result
    # deadline misses, latencies and loop stalls are benchmark figures
    # (flycrane-sitl bench mission), not assertions: they depend on the machine
    assert all(code == 0 for code in stack.returncodes().values()), stack.returncodes()


@pytest.fixture
def vision_stack(tmp_path: Path) -> Iterator[Stack]:
    """Autopilots that need external vision for local position; agents forward MoCap."""
    sitl = ("--vision-timeout", "0.5")
    onboard = ("--no-compile", "--forward-vision")
    yield from _running(Stack(TEAM, tmp_path, onboard_args=onboard, sitl_args=sitl))


def test_faults_on_a_hovering_team(vision_stack: Stack) -> None:
    """Illegal command, malformed consensus, a silent neighbour, a restart (docs/design.md §8).

    The autopilots here refuse to arm without fresh external vision, so arming at
    all shows that each agent forwards its own MoCap pose.
    """
    stack = vision_stack
    team = stack.team

    async def main() -> None:
        async with (
            ZenohBus.open(load_config(stack.zenoh_configs["gs"])) as bus,
            heartbeat(bus, team, "test"),
        ):
            obs = Observer(bus, team)
            await obs.wait_modes({"IDLE"}, 120.0, "start-up")
            # illegal command: `land` in IDLE is refused with a reason, nothing changes
            with pytest.raises(MissionError, match=r"land not carried out by anyone.*NACK"):
                await gs_flight.land(bus, obs.watch)
            assert set(obs.modes().values()) == {"IDLE"}

            await gs_flight.launch(bus, obs.watch)

            # malformed and misconfigured consensus messages: dropped and counted
            key = keys.consensus_key(team.name, 1)
            bus.publish(key, b"\x00garbage")
            z = codec.ConsensusMessage(1, 0x1234, 1, 0, False, time.time(), np.zeros((20, 6)))
            bus.publish(key, codec.encode_consensus(z))
            await asyncio.sleep(1.0)
            rejected = obs.status[0].rejected_messages
            assert rejected["size"] >= 1 and rejected["layout_mismatch"] >= 1, rejected
            assert obs.modes()[0] == "HOVER"

            # a silent neighbour: agent 2 stops (SIGSTOP) → its neighbours HOLD
            agent2 = next(m for m in stack.members if m.name == "agent2")
            os.kill(agent2.process.pid, signal.SIGSTOP)
            t0 = time.monotonic()
            while not (obs.modes()[0] == "HOLD" and obs.modes()[1] == "HOLD"):
                assert time.monotonic() - t0 < 3.0, obs.modes()
                await asyncio.sleep(0.05)
            assert any("peer_lost" in a for a in obs.status[0].alerts), obs.status[0].alerts

            # restart: agent 2 is killed and started again; it rejoins in HOLD (in the air)
            agent2.process.send_signal(signal.SIGKILL)
            agent2.process.wait()
            restarted = subprocess.Popen(
                [
                    *(sys.executable, "-m", "onboard.cli", "run", "--team", str(TEAM), "--id", "2"),
                    *("--mavlink", f"udpin://127.0.0.1:{stack.base_port + 2}"),
                    *("--no-compile", "--forward-vision"),
                    *("--zenoh-config", str(stack.zenoh_configs["agent2"])),
                ],
                stdout=agent2.log_path.open("ab"),
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
            agent2.process = restarted
            del obs.status[2]
            t0 = time.monotonic()
            while obs.status.get(2) is None or obs.status[2].mode == "CONNECTING":
                assert time.monotonic() - t0 < 60.0, "restarted agent never reported"
                await asyncio.sleep(0.1)
            seen = {obs.status[2].mode}
            for _ in range(20):
                seen.add(obs.status[2].mode)
                await asyncio.sleep(0.1)
            assert seen == {"HOLD"}, seen
            await gs_flight.land(bus, obs.watch)  # from HOLD every agent lands at once

    asyncio.run(main())
