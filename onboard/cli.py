"""``flycrane-onboard``: the per-drone service (one process per drone).

::

    flycrane-onboard run --team FILE --id I [--mavlink URL] [--system-id S]
                         [--zenoh-config FILE] [--log-dir DIR] [--no-compile]
    flycrane-onboard warmup --team FILE --id I

``warmup`` compiles robot I's OCP linearisation to C into the code-generation
cache (``$FLYCRANE_CACHE/codegen``, else ``~/.cache/flycrane/codegen``) and
exits; ``run`` then loads it instead of compiling while the autopilot and the
peers wait. The systemd unit runs it before the service (``ExecStartPre=``).

Test-only options (the fault matrix; never on a drone in service):
``--clock-offset-s S`` runs the service on this machine's clock shifted by S
(a member whose clock is skewed); ``--inject FAULT`` arms a fault of
:mod:`onboard.inject`, active from SIGUSR1 until SIGUSR2.

A bad team file, id or Zenoh config refuses to start with one message naming
the problem (exit 2). SIGINT / SIGTERM stop the service cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from collections.abc import Sequence

from onboard.config import ConfigError, TeamConfig, load_team
from onboard.core.solver import SolverOptions

log = logging.getLogger("flycrane.onboard")

#: PX4 SITL convention: vehicle i talks to the API port 14540 + i.
BASE_MAVLINK_PORT = 14540


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="flycrane-onboard", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the DNMPC service for one drone")
    run.add_argument("--team", required=True, help="team TOML file")
    run.add_argument("--id", type=int, required=True, help="robot index 0..N-1")
    run.add_argument("--mavlink", help="MAVSDK connection URL (default udpin://0.0.0.0:14540+id)")
    run.add_argument(
        "--system-id",
        type=int,
        help="MAVLink system id of this drone's autopilot (MAV_SYS_ID; default id+1); "
        "the service shares it as a companion computer and preflight checks it",
    )
    run.add_argument(
        "--zenoh-config",
        help="Zenoh JSON5 config (default: loopback, connect to the simulator's "
        "tcp/127.0.0.1:7447; a real team's come from flycrane-gs certs)",
    )
    run.add_argument("--log-dir", help="directory for the onboard MCAP tick log")
    run.add_argument("--no-compile", action="store_true", help="do not compile the OCP to C")
    run.add_argument(
        "--forward-vision",
        action="store_true",
        help="send this drone's MoCap pose (mocap/uav<id>) to the autopilot as external vision",
    )
    run.add_argument("--log-level", default="INFO")
    warmup = sub.add_parser("warmup", help="compile the OCP to C into the cache, then exit")
    warmup.add_argument("--team", required=True, help="team TOML file")
    warmup.add_argument("--id", type=int, required=True, help="robot index 0..N-1")
    warmup.add_argument("--log-level", default="INFO")
    test = run.add_argument_group("test only (fault injection, see onboard.inject)")
    test.add_argument(
        "--clock-offset-s",
        type=float,
        default=0.0,
        help="run on the wall clock shifted by this much (a skewed member) [s]",
    )
    test.add_argument(
        "--inject",
        action="append",
        default=[],
        metavar="FAULT",
        help="arm a fault (solver-nan), active from SIGUSR1 until SIGUSR2",
    )
    return ap.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        format=f"%(asctime)s agent{args.id} %(levelname)s %(name)s: %(message)s",
    )
    try:
        team = load_team(args.team)
    except ConfigError as exc:
        sys.stderr.write(f"flycrane-onboard: {exc}\n")
        return 2
    except OSError as exc:
        sys.stderr.write(f"flycrane-onboard: cannot read team file: {exc}\n")
        return 2
    if not 0 <= args.id < team.n_robots:
        sys.stderr.write(
            f"flycrane-onboard: --id: must be in 0..{team.n_robots - 1} for team "
            f"{team.name!r}, got {args.id}\n"
        )
        return 2
    if args.command == "warmup":
        return warmup(team, args.id)
    if args.system_id is None:
        args.system_id = args.id + 1
    if not 1 <= args.system_id <= 254:
        sys.stderr.write(
            f"flycrane-onboard: --system-id: must be in 1..254, got {args.system_id}\n"
        )
        return 2
    try:
        return asyncio.run(serve(team, args))
    except KeyboardInterrupt:
        return 0


def warmup(team: TeamConfig, index: int) -> int:
    """Build robot ``index``'s solver with the compiled linearisation (filling the cache);
    1 with the reason when it cannot be compiled (no C compiler, a failing build)."""
    import subprocess
    import time

    from onboard.control.central import make_agent
    from onboard.core.codegen import cache_dir

    t0 = time.perf_counter()
    try:
        make_agent(team, index, SolverOptions(compile=True))
    except (RuntimeError, OSError, subprocess.CalledProcessError) as exc:
        sys.stderr.write(f"flycrane-onboard warmup: cannot compile the OCP: {exc}\n")
        return 1
    log.info(
        "%s controller of robot %d ready in %.1f s (cache %s)",
        team.controller.kind,
        index,
        time.perf_counter() - t0,
        cache_dir(),
    )
    return 0


async def serve(team: TeamConfig, args: argparse.Namespace) -> int:
    # The IO adapters are imported here: the math core never needs them.
    from onboard.inject import FaultInjector
    from onboard.io.bus.zenoh import ZenohBus
    from onboard.io.clock import OffsetClock, SystemClock
    from onboard.io.mavsdk_autopilot import MavsdkAutopilot
    from onboard.io.mcap import TickLog
    from onboard.io.sdnotify import Notifier
    from onboard.io.zenoh_config import config_or_local
    from onboard.service import OnboardService

    try:
        zenoh_config = config_or_local(args.zenoh_config)
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"flycrane-onboard: --zenoh-config: {exc}\n")
        return 2
    try:
        injector = FaultInjector(args.inject)
        clock = OffsetClock(args.clock_offset_s) if args.clock_offset_s else SystemClock()
    except ValueError as exc:
        sys.stderr.write(f"flycrane-onboard: {exc}\n")
        return 2
    url = args.mavlink or f"udpin://0.0.0.0:{BASE_MAVLINK_PORT + args.id}"
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    notifier = Notifier.from_env()
    tick_log = TickLog(args.log_dir, prefix=f"agent{args.id}") if args.log_dir else None
    vision = team.vision
    autopilot = MavsdkAutopilot(
        url,
        vision_std=(vision.position_std_m, vision.angle_std_rad),
        system_id=args.system_id,
    )
    bus = await ZenohBus.open(zenoh_config)
    try:
        service = OnboardService(
            team,
            args.id,
            autopilot,
            bus,
            clock,
            solver_options=SolverOptions(compile=not args.no_compile),
            tick_log=tick_log,
            notify=notifier.notify,
            forward_vision=args.forward_vision,
            system_id=args.system_id,
        )
        log.info(
            "agent %d of team %s: mavlink %s, system id %d",
            args.id,
            team.name,
            url,
            args.system_id,
        )
        if args.clock_offset_s:
            log.warning("TEST ONLY: clock offset %+.4f s", args.clock_offset_s)
        if injector:
            injector.install(service.agent.mpc)
            loop.add_signal_handler(signal.SIGUSR1, injector.set_active, True)
            loop.add_signal_handler(signal.SIGUSR2, injector.set_active, False)
            log.warning(
                "TEST ONLY: armed faults %s (SIGUSR1 on, SIGUSR2 off)", list(injector.kinds)
            )
        await service.run(stop)
    finally:
        notifier.notify(STOPPING=1)
        await autopilot.close()
        await bus.close()
        if tick_log is not None:
            tick_log.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
