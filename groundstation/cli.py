"""``flycrane-gs``: the ground station's command line.

::

    flycrane-gs launch --team FILE [--zenoh-config FILE] [--timeout S]
    flycrane-gs run TRAJECTORY [--param k=v ...] [--start-in S] [--no-wait] [--force] --team FILE
    flycrane-gs land --team FILE ...
    flycrane-gs preflight --team FILE [--zenoh-config FILE] [--timeout S]
    flycrane-gs arm [--force] --team FILE [--zenoh-config FILE] [--timeout S]
    flycrane-gs takeoff|hold|abort --team FILE [--zenoh-config FILE] [--timeout S]
    flycrane-gs kill [--agent I ...] [--yes] --team FILE [--zenoh-config FILE] [--timeout S]
    flycrane-gs monitor --team FILE [--zenoh-config FILE] [--once]
    flycrane-gs certs --team FILE --out DIR [--days N] [--host [MEMBER=]HOST] [--force]
    flycrane-gs mocap --system vicon|optitrack|qualisys|vrpn|mock|replay --team FILE ...

Every command first waits (up to ``--timeout``) until it sees each agent — its
liveliness token and its command queryable — and names an agent it never saw
as absent. ``launch``, ``run``, ``land``, ``arm`` and ``takeoff`` are *team
commands*: every agent gets the same request id and acts only once every agent
has accepted it (``onboard.control.agreement``), so the team never splits; they go to
nobody while an agent is absent, and they wait until the team has done them
(:mod:`groundstation.flight`). ``hold`` and ``abort`` go to every agent that
is there and act at once; ``abort`` carries the coordinated landing's descent
when the team can lower the load together (docs/design.md §7).

``preflight`` asks every agent to check its autopilot against docs/px4-setup.md
(PX4 parameters, version, identity, battery, health) and prints one line per
agent and check; ``arm`` (and so ``launch``, which runs ``preflight`` first) is
refused by an agent whose last pre-flight did not pass, unless ``arm --force``
(the agent logs the override).

``kill`` is flight termination: the addressed agents (``--agent``, repeatable;
default every agent) cut their motors at once, in the air too, and their
vehicles fall. It asks for confirmation (type ``kill``) unless ``--yes``, and
refuses to go on without ``--yes`` when there is no terminal to ask on. The
others see the ABORT and hold (docs/design.md §8).

Without ``--zenoh-config`` every command joins the local default session
(``onboard.io.zenoh_config.local_config``: the simulator's
``tcp/127.0.0.1:7447``), as ``flycrane-sitl run`` and ``flycrane-onboard run``
do.

``certs`` writes the team's TLS CA and member identities (and, with
``--endpoint``, each member's Zenoh config with mutual TLS and access
control): see :mod:`groundstation.certs`.

Commands print one line per agent (``agent 0: ack (mode HOVER)``,
``agent 1: NACK: <reason> (mode IDLE)``, ``agent 2: no answer``).

Exit status: 0 every agent acked (team commands: and the team carried it
out); 1 an agent refused, was absent or did not answer, the team did not carry
the command out, ``run`` found the team not ready, or the Zenoh session could
not be opened; 2 bad usage (arguments, trajectory parameters, team or Zenoh
config).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from groundstation import commands
from groundstation.usage import parse_with_team
from onboard.config import TeamConfig

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2

#: Commands sent to every agent that is there, answered ack / nack, carried out at once.
SIMPLE_COMMANDS = ("hold", "abort")
#: Team commands with no arguments, and the procedure each runs.
TEAM_COMMANDS = {
    "launch": "arm every drone, wait until all are armed, take off together, hover",
    "land": "land the team and wait until every drone is on the ground and disarmed",
    "arm": "arm every drone and wait until every autopilot reports armed (all or none)",
    "takeoff": "take off together with the load (a team command: all or none)",
}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flycrane-gs",
        description=(
            "Fly-Crane ground station: commands, monitor; record, report, plot, live; certs."
        ),
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--team", required=True, metavar="FILE", help="team TOML file")
        p.add_argument(
            "--zenoh-config",
            metavar="FILE",
            help="Zenoh JSON5 config (default: loopback, the simulator's tcp/127.0.0.1:7447)",
        )

    def timeout(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--timeout",
            type=float,
            default=commands.DEFAULT_TIMEOUT_S,
            metavar="S",
            help="seconds each agent has to be seen and to answer "
            f"(default {commands.DEFAULT_TIMEOUT_S:g})",
        )

    for name in SIMPLE_COMMANDS:
        p = sub.add_parser(name, help=f"send '{name}' to every agent (acts at once)")
        common(p)
        timeout(p)
    for name, what in TEAM_COMMANDS.items():
        p = sub.add_parser(name, help=what)
        common(p)
        timeout(p)
        if name == "arm":
            p.add_argument(
                "--force", action="store_true", help="arm without a passed pre-flight (logged)"
            )
    pre = sub.add_parser("preflight", help="every agent checks its autopilot (docs/px4-setup.md)")
    common(pre)
    pre.add_argument(
        "--timeout",
        type=float,
        default=commands.PREFLIGHT_TIMEOUT_S,
        metavar="S",
        help="seconds each agent has to be seen and to answer "
        f"(default {commands.PREFLIGHT_TIMEOUT_S:g})",
    )

    kill = sub.add_parser("kill", help="flight termination: motors off at once (asks first)")
    kill.add_argument(
        "--agent",
        type=int,
        action="append",
        metavar="I",
        help="the agent to kill (repeatable; default: every agent)",
    )
    kill.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    common(kill)
    timeout(kill)

    run = sub.add_parser("run", help="start a trajectory on a hovering team")
    run.add_argument(
        "trajectory",
        metavar="TRAJECTORY",
        help="trajectory kind (hover, line, spiral, circle, yaw_rotation; onboard.core.reference)",
    )
    run.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="K=V",
        help="trajectory parameter: a number or comma-separated numbers (repeatable)",
    )
    run.add_argument(
        "--start-in",
        type=float,
        default=commands.DEFAULT_START_IN_S,
        metavar="S",
        help=f"trajectory t = 0 this long from now (default {commands.DEFAULT_START_IN_S:g} s)",
    )
    run.add_argument(
        "--force", action="store_true", help="start even if the team is not hovering healthy"
    )
    run.add_argument(
        "--no-wait",
        action="store_true",
        help="return once the trajectory has started (default: wait until its end)",
    )
    common(run)
    timeout(run)

    mon = sub.add_parser("monitor", help="live terminal view of the team")
    common(mon)
    mon.add_argument("--once", action="store_true", help="print one frame after ~1 s and exit")
    for name, (_, what) in OFFLINE_COMMANDS.items():  # listed here, parsed by their own module
        sub.add_parser(name, help=what, add_help=False)
    return ap


#: Sub-commands with their own argument parser: name → ("module:function", what it does).
OFFLINE_COMMANDS = {
    "record": ("groundstation.recorder:record_main", "record every team topic into one MCAP file"),
    "report": ("groundstation.report:report_main", "a flight's metrics from a recording"),
    "plot": ("groundstation.plots:plot_main", "plots of a recording"),
    "live": ("groundstation.live:live_main", "the team on a Foxglove WebSocket server"),
    "certs": ("groundstation.certs:certs_main", "the team's TLS CA and member identities"),
    "mocap": ("groundstation.mocap.cli:mocap_main", "the motion-capture bridge"),
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``flycrane-gs`` with ``argv`` (default: ``sys.argv[1:]``); the exit status."""
    words = list(sys.argv[1:] if argv is None else argv)
    if words and words[0] in OFFLINE_COMMANDS:
        module_name, func_name = OFFLINE_COMMANDS[words[0]][0].split(":")
        func = getattr(importlib.import_module(module_name), func_name)
        return int(func(words[1:]))
    parsed = parse_with_team(_parser(), words, _err)
    if isinstance(parsed, int):
        return parsed
    args, team = parsed
    if args.command == "run":
        if not args.start_in >= 0.0:
            _err(f"--start-in: must be >= 0, got {args.start_in!r}")
            return EXIT_USAGE
        try:
            spec = commands.build_spec(args.trajectory, commands.parse_params(args.param))
        except commands.ParamError as exc:
            _err(str(exc))
            return EXIT_USAGE
        args.spec = spec
    if args.command == "kill":
        status = _confirm_kill(args, team)
        if status is not None:
            return status
    if getattr(args, "timeout", 1.0) <= 0.0:
        _err(f"--timeout: must be > 0, got {args.timeout!r}")
        return EXIT_USAGE
    try:
        config = _zenoh_config(args.zenoh_config)
    except ValueError as exc:
        _err(f"--zenoh-config: {exc}")
        return EXIT_USAGE
    try:
        return asyncio.run(_run(args, team, config))
    except KeyboardInterrupt:
        return EXIT_REFUSED if args.command != "monitor" else EXIT_OK
    except ConnectionError as exc:  # the Zenoh session could not be opened
        _err(str(exc))
        return EXIT_REFUSED


def _zenoh_config(path: str | None) -> Any:
    from onboard.io.zenoh_config import config_or_local

    return config_or_local(path)


async def _run(args: argparse.Namespace, team: TeamConfig, config: Any) -> int:
    from onboard.io.bus.zenoh import ZenohBus

    async with ZenohBus.open(config) as bus:
        if args.command == "monitor":
            from groundstation.monitor import run_monitor

            with contextlib.suppress(asyncio.CancelledError):
                await run_monitor(bus, team, once=args.once)
            return EXIT_OK
        if args.command == "abort":
            return await _abort(bus, team, args.timeout)
        if args.command in SIMPLE_COMMANDS:
            answers = await commands.send_command(bus, team, args.command, timeout_s=args.timeout)
            return _report(answers)
        if args.command == "kill":
            answers = await commands.send_command(
                bus, team, "kill", agents=args.agent, timeout_s=args.timeout
            )
            return _report(answers)
        return await _fly(bus, team, args)


async def _abort(bus: Any, team: TeamConfig, timeout_s: float) -> int:
    from groundstation import flight

    watch = flight.TeamWatch(bus, team)
    try:
        return _report(await flight.abort(bus, watch, timeout_s=timeout_s, say=print))
    finally:
        watch.close()


async def _fly(bus: Any, team: TeamConfig, args: argparse.Namespace) -> int:
    """A team command or procedure of :mod:`groundstation.flight`, reported as it goes."""
    from groundstation import flight

    watch = flight.TeamWatch(bus, team)
    try:
        if args.command == "launch":
            await flight.launch(bus, watch, say=print)
        elif args.command == "land":
            await flight.land(bus, watch, say=print)
        elif args.command == "preflight":
            await flight.preflight(bus, team, timeout_s=args.timeout, say=print)
        elif args.command == "arm":
            await watch.heard_all(args.timeout)
            await flight.arm(bus, watch, force=args.force, say=print)
        elif args.command == "run":
            await flight.run_trajectory(
                bus,
                watch,
                args.spec,
                start_in_s=args.start_in,
                wait_end=not args.no_wait,
                force=args.force,
                say=print,
            )
        else:
            done = {"arm": ("ARMED", "TAKEOFF"), "takeoff": ("TAKEOFF", "HOVER")}[args.command]
            await watch.heard_all(args.timeout)
            await flight.team_command(
                bus,
                watch,
                args.command,
                lambda s: s.mode in done,
                timeout_s=args.timeout,
                say=print,
            )
    except flight.FlightError as exc:
        _err(str(exc))
        return EXIT_REFUSED
    finally:
        watch.close()
    return EXIT_OK


def _confirm_kill(args: argparse.Namespace, team: TeamConfig) -> int | None:
    """Check ``--agent`` and ask before a kill; an exit status to stop with, or None: go."""
    bad = [i for i in args.agent or () if not 0 <= i < team.n_robots]
    if bad:
        _err(f"--agent: must be in 0..{team.n_robots - 1}, got {bad[0]}")
        return EXIT_USAGE
    if args.agent:
        args.agent = sorted(set(args.agent))
    if args.yes:
        return None
    who = "every agent" if not args.agent else "agent " + ", ".join(map(str, args.agent))
    if not sys.stdin.isatty():
        _err(f"kill: no terminal to confirm on; add --yes to kill {who}")
        return EXIT_USAGE
    prompt = (
        f"Flight termination of {who} of team {team.name!r}: the motors stop at once "
        "and the vehicles fall. Type 'kill' to confirm: "
    )
    try:
        answer = input(prompt)
    except EOFError:
        answer = ""
    if answer.strip() != "kill":
        print("not confirmed: nothing sent")
        return EXIT_REFUSED
    return None


def _report(answers: Sequence[commands.AgentAnswer]) -> int:
    for a in answers:
        print(a.line())
    return EXIT_OK if commands.all_acked(answers) else EXIT_REFUSED


def _err(text: str) -> None:
    print(f"flycrane-gs: {text}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
