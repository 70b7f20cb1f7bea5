"""``flycrane-gs mocap``: the motion-capture bridge (runs on the MoCap computer).

::

    flycrane-gs mocap --system vicon|optitrack|qualisys|vrpn|mock --host H --team FILE
                      [--axes zup|yup] [--units m|mm] [--latency-ms L] [--option K=V ...]
                      [--max-speed-mps V] [--max-rate-dps W] [--wait S]
                      [--zenoh-config FILE] [--duration S] [--quiet] [BODY=NAME ...]
    flycrane-gs mocap --system replay --file FLIGHT.mcap --team FILE ...

Reads the team's rigid bodies — ``load`` and ``uav<i>`` under those names unless
a ``BODY=NAME`` pair says what the MoCap software calls them (``load=Platform
uav0=Drone0``) — converts each pose to the team's world frame
(:mod:`groundstation.mocap.frames`), gates it (:mod:`groundstation.mocap.bridge`)
and publishes it on ``flycrane/<team>/mocap/<body>`` stamped with its capture
time, receive time minus ``--latency-ms`` (libmotioncapture's Python binding
reports no latency: measure the system's, e.g. Vicon Tracker's or Motive's
latency display, and give it here). Every second it publishes
``flycrane/<team>/mocap_status`` and prints the same figures on one line.

It refuses to start (exit 1) when, within ``--wait`` seconds, the system has not
shown every body of the body map; the message lists the bodies it does see.
``--system mock`` with no ``--option rigid_bodies=...`` shows the team at rest (the
load at its initial position, the robots on the ground beside it): a dry run.

Exit status: 0 stopped by SIGINT / SIGTERM, ``--duration`` or the end of a replay;
1 the source could not be reached or a body is missing; 2 bad usage.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
import time
from collections.abc import Callable, Sequence

from groundstation.mocap.bridge import (
    STATUS_PERIOD_S,
    Bridge,
    BridgeConfig,
    Frame,
    body_map,
    missing_bodies,
    status_line,
)
from groundstation.mocap.frames import AXES, UNITS, SystemFrame
from groundstation.mocap.sources import (
    LIBMOTIONCAPTURE_SYSTEMS,
    LibMotionCaptureSource,
    ReplaySource,
    SourceError,
    mock_rigid_bodies,
)
from groundstation.usage import parse_with_team
from onboard.config import TeamConfig
from onboard.core.gate import JumpGate
from onboard.io.ports import Bus
from onboard.io.sdnotify import Notifier
from onboard.protocol import keys

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
SYSTEMS = (*LIBMOTIONCAPTURE_SYSTEMS, "replay")

Source = LibMotionCaptureSource | ReplaySource


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="flycrane-gs mocap",
        description="the motion-capture bridge: rigid bodies to flycrane/<team>/mocap/<body>",
    )
    ap.add_argument("--system", required=True, choices=SYSTEMS, help="the MoCap system")
    ap.add_argument("--host", default="", help="the MoCap server's host name or address")
    ap.add_argument("--file", help="--system replay: the recording (MCAP) to replay")
    ap.add_argument("--team", required=True, help="team TOML file")
    ap.add_argument("--axes", choices=AXES, default="zup", help="the system's up axis")
    ap.add_argument("--units", choices=UNITS, default="m", help="the system's length unit")
    ap.add_argument("--latency-ms", type=float, default=0.0, help="capture → receive latency [ms]")
    ap.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a libmotioncapture connection option (repeatable)",
    )
    ap.add_argument(
        "--max-speed-mps", type=float, default=5.0, help="fastest body speed (jump gate) [m/s]"
    )
    ap.add_argument(
        "--max-rate-dps", type=float, default=1000.0, help="fastest body turn (jump gate) [°/s]"
    )
    ap.add_argument(
        "--wait", type=float, default=5.0, help="seconds to wait for every body at start"
    )
    ap.add_argument(
        "--connect-timeout", type=float, default=10.0, help="seconds to wait for the system"
    )
    ap.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    ap.add_argument("--quiet", action="store_true", help="no status line on the console")
    ap.add_argument(
        "--zenoh-config",
        help="Zenoh JSON5 config (default: loopback, the simulator's tcp/127.0.0.1:7447)",
    )
    ap.add_argument("bodies", nargs="*", metavar="BODY=NAME", help="team body → MoCap name")
    return ap


def _options(pairs: Sequence[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--option: expected KEY=VALUE, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def _positive(args: argparse.Namespace, *names: str) -> None:
    for name in names:
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{name.replace('_', '-')}: must be > 0, got {value!r}")


def build(args: argparse.Namespace, team: TeamConfig) -> tuple[BridgeConfig, Source]:
    """The bridge's configuration and its source from the parsed options; ValueError or
    SourceError naming the bad option."""
    _positive(args, "max_speed_mps", "max_rate_dps", "wait", "connect_timeout", "duration")
    if not (math.isfinite(args.latency_ms) and args.latency_ms >= 0):
        raise ValueError(f"--latency-ms: must be >= 0, got {args.latency_ms!r}")
    frame = SystemFrame(args.axes, args.units)
    config = BridgeConfig(
        bodies=body_map(team.n_robots, args.bodies),
        frame=frame,
        latency_s=args.latency_ms * 1e-3,
        gate=JumpGate(
            max_speed_mps=args.max_speed_mps, max_rate_rad_s=math.radians(args.max_rate_dps)
        ),
    )
    if args.system == "replay":
        if not args.file:
            raise ValueError("--file: --system replay needs the recording to replay")
        return config, ReplaySource(args.file)
    options = _options(args.option)
    if args.host:
        options.setdefault("hostname", args.host)
    if args.system == "mock":
        options.setdefault("rigid_bodies", mock_rigid_bodies(team, config.bodies, frame))
    elif "hostname" not in options:
        raise ValueError(f"--host: --system {args.system} needs the MoCap server's address")
    return config, LibMotionCaptureSource(args.system, options)


def mocap_main(argv: Sequence[str]) -> int:
    """Run ``flycrane-gs mocap`` (module docstring); the exit status."""
    parsed = parse_with_team(_parser(), argv, _err)
    if isinstance(parsed, int):
        return parsed
    args, team = parsed
    try:
        config, source = build(args, team)
    except SourceError as exc:
        _err(str(exc))
        return EXIT_FAILED if args.system == "replay" else EXIT_USAGE
    except ValueError as exc:
        _err(str(exc))
        return EXIT_USAGE
    try:
        return asyncio.run(_main(args, team, config, source))
    except KeyboardInterrupt:
        return EXIT_OK
    except ConnectionError as exc:  # the Zenoh session could not be opened
        _err(str(exc))
        return EXIT_FAILED


async def _main(
    args: argparse.Namespace, team: TeamConfig, config: BridgeConfig, src: Source
) -> int:
    from groundstation.recorder import team_bus

    try:
        await src.connect(args.connect_timeout)
    except SourceError as exc:
        _err(str(exc))
        return EXIT_FAILED
    bridge = Bridge(team.name, config, src.system)
    say = (lambda text: None) if args.quiet else print
    async with team_bus(args.zenoh_config) as (bus, stop):
        pump = asyncio.create_task(run(bus, bridge, src, args.wait, say))
        waits = {pump, asyncio.create_task(stop.wait())}
        done, pending = await asyncio.wait(
            waits, timeout=args.duration, return_when="FIRST_COMPLETED"
        )
        src.close()
        for task in pending:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if pump in done:
            return pump.result()
    return EXIT_OK


async def run(
    bus: Bus,
    bridge: Bridge,
    source: Source,
    wait_s: float,
    say: Callable[[str], None] = print,
    clock: Callable[[], float] = time.time,
) -> int:
    """Check that every body shows within ``wait_s``, then publish until the source ends
    (``EXIT_OK``); ``EXIT_FAILED`` when a body is missing (``say`` tells which). The
    status goes out every :data:`STATUS_PERIOD_S` whether frames come or not."""
    frames = source.frames()
    seen: set[str] = set()
    first: Frame | None = None
    deadline = clock() + wait_s
    with contextlib.suppress(TimeoutError, StopAsyncIteration):
        while missing_bodies(bridge.config, seen):
            first = await asyncio.wait_for(anext(frames), max(0.0, deadline - clock()))
            seen.update(first.bodies)
    missing = missing_bodies(bridge.config, seen)
    if missing:
        shown = ", ".join(sorted(seen)) or "no body at all"
        say(
            f"refusing to start: the system does not show {', '.join(missing)} "
            f"within {wait_s:g} s; it shows: {shown}"
        )
        return EXIT_FAILED
    bridge.status(clock())  # the rates count from here
    notifier = Notifier.from_env()
    notifier.ready(f"publishing {len(bridge.config.bodies)} bodies")
    status = asyncio.create_task(_status_loop(bus, bridge, source, say, clock, notifier))
    try:
        frame: Frame | None = first
        while frame is not None:
            for key, payload in bridge.process(frame):
                bus.publish(key, payload)
            bridge.published(frame.receive_s, clock())
            frame = await anext(frames, None)
    finally:
        status.cancel()
    return EXIT_OK


async def _status_loop(
    bus: Bus,
    bridge: Bridge,
    source: Source,
    say: Callable[[str], None],
    clock: Callable[[], float],
    notifier: Notifier,
) -> None:
    """Every :data:`STATUS_PERIOD_S`: the status on the bus, the console and to systemd
    (``STATUS=``, and ``WATCHDOG=1``: the loop is alive)."""
    key = keys.mocap_status_key(bridge.team_name)
    while True:
        await asyncio.sleep(STATUS_PERIOD_S)
        status = bridge.status(clock(), source.dropped)
        bus.publish(key, status.to_json())
        line = status_line(status)
        say(line)
        notifier.notify(STATUS=line[:200], WATCHDOG=1)


def _err(text: str) -> None:
    print(f"flycrane-gs mocap: {text}", file=sys.stderr)
