"""``flycrane-sitl control JSON``: send one simulator control to a running ``flycrane-sitl
run`` (:mod:`sitl.run`: a MoCap dropout, a push, a failing sensor, a pilot's sticks, a battery).

The control is checked as the simulator checks it before it is sent, and sent only once
the simulator is heard (its ground truth), so that a control never vanishes unseen::

    flycrane-sitl control --team onboard/config/teams/paper3.toml '{"rc_override": {"vehicle": 1}}'
"""

from __future__ import annotations

import argparse
import asyncio
from collections.abc import Sequence

from onboard.config import ConfigError, load_team
from onboard.io.bus.zenoh import ZenohBus
from onboard.io.zenoh_config import config_or_local
from onboard.protocol import keys
from sitl.run import control_key, parse_control

#: How long to wait for the simulator's ground truth before giving up [s].
HEAR_TIMEOUT_S = 5.0


async def send(team_name: str, payload: bytes, zenoh_config: str | None) -> bool:
    """Publish ``payload`` on the team's ``sim/control`` once the simulator is heard."""
    heard = asyncio.Event()
    async with ZenohBus.open(config_or_local(zenoh_config)) as bus:
        sub = bus.subscribe(keys.truth_key(team_name), lambda _k, _p: heard.set())
        try:
            await asyncio.wait_for(heard.wait(), HEAR_TIMEOUT_S)
        except TimeoutError:
            return False
        finally:
            sub.close()
        bus.publish(control_key(team_name), payload)
        await asyncio.sleep(0.2)  # let the sample leave before the session closes
    return True


def main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="flycrane-sitl control", description=__doc__.split("\n")[0])
    ap.add_argument("control", help="the control as JSON (see flycrane-sitl run --help)")
    ap.add_argument("--team", required=True, help="team TOML file")
    ap.add_argument("--zenoh-config", help="Zenoh JSON5 config (default: the simulator's)")
    args = ap.parse_args(list(argv))
    try:
        team = load_team(args.team)
    except (ConfigError, OSError) as exc:
        ap.error(str(exc))
    payload = args.control.encode()
    try:
        parse_control(payload, team.n_robots)
    except ValueError as exc:
        ap.error(str(exc))
    if not asyncio.run(send(team.name, payload, args.zenoh_config)):
        print(f"no simulator heard on team {team.name!r} within {HEAR_TIMEOUT_S:g} s: not sent")
        return 1
    print(f"sent to the simulator of team {team.name!r}: {args.control}")
    return 0
