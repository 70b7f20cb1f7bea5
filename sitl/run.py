"""``flycrane-sitl run``: the MuJoCo world, one fake PX4 per drone, and the MoCap emulator.

Everything runs in one process on one asyncio loop: the world is stepped in
(scaled) real time from a monotonic clock (:mod:`sitl.px4.realtime`); after
each batch of physics steps the autopilots tick, telemetry goes out over UDP
(vehicle i → 127.0.0.1:base_port+i, MAVLink sysid i+1) and the MoCap samples
and ground truth go out over Zenoh (``flycrane/<team>/mocap/*``,
``flycrane/<team>/sim/truth``). The MoCap samples take the MoCap bridge's code
path (:mod:`groundstation.mocap.bridge`, as ``flycrane-gs mocap`` runs it on a
real team): one frame per capture instant, gated, stamped and encoded by the
bridge, whose ``mocap_status`` goes out every second too.

Without ``--zenoh-config`` the Zenoh session is a loopback peer listening on
``tcp/127.0.0.1:7447`` with multicast scouting off; onboard services connect
to that endpoint. At start the profile's draw is printed on stdout (``profile:
{...}``, JSON; :mod:`sitl.profile`, ``--profile``, ``--seed``), then one line per
vehicle when it is ready, e.g. ``vehicle 0 ready: sysid 1 udp 127.0.0.1:14540``.
SIGINT/SIGTERM shut down cleanly (exit 0). Exit 2 on a bad command line or team file.

MAVLink sockets bind on ``--mavlink-bind`` (default 127.0.0.1); vehicle i's
telemetry goes to ``--mavlink-targets``' i-th host (default: the bind host),
so the autopilots can sit on a bridge that reaches one network namespace per
companion computer (:mod:`sitl.testbed.netns`).

**Simulator control** (for fault and formation tests): a JSON object published
on ``flycrane/<team>/sim/control`` acts on the simulation (:class:`MocapDropout`,
:class:`MocapClock`, :class:`Push`, :class:`SensorFault`, :class:`RcOverride`, :class:`Battery`,
:class:`LoadSpin`, :class:`CableSlip`).
``{"mocap_dropout_s": D}`` stops every MoCap publication (load and drones; ground
truth goes on) for D seconds of simulation time from its arrival, like a
motion-capture system that loses its cameras;
``{"mocap_clock_s": D}`` puts the emulated MoCap computer's clock D s off the wall
clock from now on (-0.3: 0.3 s behind), as the capture times its bridge stamps show;
``{"push": {"vehicle": I, "dv_mps": [x, y, z]}}`` kicks drone I;
``{"sensor_fault": {"vehicle": I, "sensor": "gyro", "faulty": true}}`` fails a
sensor of autopilot I, so that its pre-arm checks refuse arming as PX4's do;
``{"rc_override": {"vehicle": I}}`` is drone I's pilot moving the sticks: its
autopilot switches to Position mode (:meth:`sitl.px4.autopilot.AutopilotCore.rc_override`);
``{"battery": {"vehicle": I, "remaining_pct": X, "drain_pct_per_min": R}}`` sets
autopilot I's battery charge to X % (0..100) and/or its drain while armed to R %/min
(0: none; at least one of the two), and its low-battery warnings follow as PX4's do
(:meth:`sitl.px4.autopilot.AutopilotCore.set_battery`);
``{"load_spin": {"dw_radps": [x, y, z]}}`` bumps the load (its body rates change by dw);
``{"cable_slip": {"vehicle": I, "cable": K, "dl_m": D}}`` makes robot I's cable K
(0 or 1) D m longer, as a knot that slips;
``{"wind": {"mean_mps": [x, y, z], "gust_std_mps": G}}`` blows that wind on every
drone from now on (quadratic drag, :class:`sitl.plants.world.Wind`; G, the
Gauss-Markov gusts' standard deviation, 0 by default); ``[0, 0, 0]`` with no gusts
is calm again.
A malformed or unknown control is logged, counted and ignored.

Timestamps: the UNIX time of a sample is the wall-clock time at start plus
the elapsed *simulation* time, so with ``--realtime-factor`` ≠ 1 message
stamps follow the simulation, not the wall clock. When the simulation falls
behind real time (a starved machine) the missing time is dropped, and the
stamps jump with it: at factor 1 they stay on the wall clock.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from groundstation.mocap.bridge import (
    STATUS_PERIOD_S,
    Bridge,
    BridgeConfig,
    Frame,
    body_map,
    team_bodies,
)
from onboard.io.zenoh_config import config_or_local
from onboard.protocol import keys
from onboard.protocol.messages import PoseSample
from onboard.protocol.truth import BodyState, encode_truth
from sitl.mocap import MocapConfig, MocapEmulator, RateGate, ZenohMocapPublisher
from sitl.profile import EFFECTS, LOG_PREFIX, draw, parse_profile, sag_thrust_scale
from sitl.px4.autopilot import SENSORS, AutopilotConfig
from sitl.px4.params import param_problem, read_params_file
from sitl.px4.realtime import run_realtime
from sitl.px4.service import DEFAULT_BASE_PORT, AutopilotService

logger = logging.getLogger(__name__)

VIEWER_RATE_HZ = 30.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="flycrane-sitl run",
        description="Run the MuJoCo world with fake PX4 autopilots and MoCap emulation.",
    )
    p.add_argument("--team", required=True, help="team file (TOML)")
    p.add_argument("--realtime-factor", type=float, default=1.0, help="sim s per wall s")
    p.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT, help="UDP port of vehicle 0")
    p.add_argument(
        "--mavlink-bind", default="127.0.0.1", help="local address of the MAVLink sockets"
    )
    p.add_argument(
        "--mavlink-targets",
        help="comma-separated host per vehicle that its MAVLink goes to (default: the bind host)",
    )
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config (default: loopback peer)")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of wind gusts, MoCap noise and the profile"
    )
    p.add_argument(
        "--profile",
        default="nominal",
        help="what the world gets wrong against the team file: nominal, realistic, or "
        f"effects among {','.join(EFFECTS)} (sitl.profile; drawn from --seed)",
    )
    p.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer (needs a display)")
    p.add_argument(
        "--params",
        metavar="FILE",
        help="PX4 parameters for every autopilot, a QGroundControl .params file "
        "(e.g. onboard/config/px4/indoor.params; default: PX4's defaults)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="[I:]NAME=VALUE",
        help="a PX4 parameter at boot, for vehicle I only or for every vehicle "
        "(repeatable; after --params)",
    )
    p.add_argument(
        "--vision-timeout",
        type=float,
        default=0.0,
        help="local position needs external vision this fresh [s] (0: not needed)",
    )
    p.add_argument("--mocap-rate", type=float, default=MocapConfig.rate_hz, help="[Hz]")
    p.add_argument("--mocap-latency", type=float, default=MocapConfig.latency_s, help="[s]")
    p.add_argument("--mocap-noise", type=float, default=MocapConfig.position_noise_m, help="[m]")
    p.add_argument(
        "--mocap-dropout", type=float, default=MocapConfig.dropout_probability, help="probability"
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        autopilot_config = AutopilotConfig(vision_timeout_s=args.vision_timeout)
        mocap_config = MocapConfig(
            rate_hz=args.mocap_rate,
            latency_s=args.mocap_latency,
            position_noise_m=args.mocap_noise,
            dropout_probability=args.mocap_dropout,
        )
        args.effects = parse_profile(args.profile)
        if not args.realtime_factor > 0:
            raise ValueError(f"--realtime-factor: must be > 0, got {args.realtime_factor}")
        targets = args.mavlink_targets.split(",") if args.mavlink_targets else None
        if targets is not None and not all(targets):
            raise ValueError(f"--mavlink-targets: empty host in {args.mavlink_targets!r}")
        args.mavlink_targets = targets
    except ValueError as exc:
        parser.error(str(exc))

    from onboard.config import ConfigError, load_team

    try:
        team = load_team(args.team)
    except (ConfigError, OSError) as exc:
        sys.stderr.write(f"flycrane-sitl run: {args.team}: {exc}\n")
        return 2
    try:
        from sitl.plants.world import World
    except ImportError as exc:
        sys.stderr.write(
            f"flycrane-sitl run: the MuJoCo world (sitl.plants.world) is unavailable: {exc}\n"
        )
        return 2
    try:
        zenoh_config = config_or_local(args.zenoh_config, hub=True)
    except Exception as exc:  # zenoh.ZError and file errors
        sys.stderr.write(f"flycrane-sitl run: --zenoh-config: {exc}\n")
        return 2

    perturbation = draw(team, args.effects, args.seed, mocap_config)
    autopilot_config = replace(autopilot_config, position_lag_s=perturbation.position_lag_s)
    args.perturbation = perturbation
    try:
        world = World(team, seed=args.seed, mismatch=perturbation.mismatch, wind=perturbation.wind)
    except ValueError as exc:  # e.g. a geometry the world cannot lay out
        sys.stderr.write(f"flycrane-sitl run: {args.team}: cannot build the world: {exc}\n")
        return 2
    if args.mavlink_targets is not None and len(args.mavlink_targets) != len(world.vehicles):
        parser.error(
            f"--mavlink-targets: need {len(world.vehicles)} hosts, got {len(args.mavlink_targets)}"
        )
    try:
        args.boot_params = boot_params(args.params, args.param, len(world.vehicles))
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    print(LOG_PREFIX + json.dumps(perturbation.summary()), flush=True)
    return asyncio.run(
        _serve(world, team.name, args, autopilot_config, perturbation.mocap, zenoh_config)
    )


def boot_params(path: str | None, items: Sequence[str], n_vehicles: int) -> list[dict[str, float]]:
    """Per vehicle, the PX4 parameters it boots with: ``path`` (a QGroundControl
    ``.params`` file, :func:`sitl.px4.params.read_params_file`) for every vehicle,
    then each ``[I:]NAME=VALUE`` of ``items`` for vehicle I or every vehicle.
    ValueError naming the option and the bad item."""
    base = read_params_file(path) if path is not None else {}
    out = [dict(base) for _ in range(n_vehicles)]
    for item in items:
        target, _, assignment = item.rpartition(":")
        name, sep, text = assignment.partition("=")
        if not sep or not name:
            raise ValueError(f"--param: expected [I:]NAME=VALUE, got {item!r}")
        if target and not (target.isdigit() and int(target) < n_vehicles):
            raise ValueError(f"--param {item}: vehicle must be in 0..{n_vehicles - 1}")
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--param {item}: {text!r} is not a number") from None
        problem = param_problem(name, value)
        if problem is not None:
            raise ValueError(f"--param {item}: {problem}")
        for i in [int(target)] if target else range(n_vehicles):
            out[i][name] = value
    return out


def control_key(team_name: str) -> str:
    """``flycrane/<team>/sim/control``: simulator controls (module docstring)."""
    return keys.key(team_name, "sim", "control")


#: Longest MoCap dropout a control may ask for [s].
MAX_DROPOUT_S = 600.0
#: Largest velocity change a ``push`` may give a drone [m/s].
MAX_PUSH_MPS = 5.0
#: Strongest mean wind, and gusts' largest standard deviation, a ``wind`` may ask for [m/s].
MAX_WIND_MPS = 20.0
#: Fastest battery drain a ``battery`` control may ask for [%/min] (full to empty in
#: 1 s, the shortest SIM_BAT_DRAIN PX4 allows).
MAX_DRAIN_PCT_PER_MIN = 6000.0


@dataclass(frozen=True)
class MocapDropout:
    """``{"mocap_dropout_s": D}``: no MoCap publication for D s of simulation time."""

    seconds: float


@dataclass(frozen=True)
class MocapClock:
    """``{"mocap_clock_s": D}``: from now on the emulated MoCap computer's clock is D s off
    the wall clock (negative: behind), as the capture times its bridge stamps show."""

    offset_s: float


@dataclass(frozen=True)
class Push:
    """``{"push": {"vehicle": I, "dv_mps": [x, y, z]}}``: an impulse on drone I."""

    vehicle: int
    dv_mps: tuple[float, float, float]


@dataclass(frozen=True)
class SensorFault:
    """``{"sensor_fault": {"vehicle": I, "sensor": S, "faulty": B}}``: autopilot I's sensor
    S (gyro, accel, mag, position) fails (its pre-arm checks refuse arming) or recovers."""

    vehicle: int
    sensor: str
    faulty: bool


@dataclass(frozen=True)
class RcOverride:
    """``{"rc_override": {"vehicle": I}}``: drone I's pilot takes over with the sticks."""

    vehicle: int


@dataclass(frozen=True)
class Battery:
    """``{"battery": {"vehicle": I, "remaining_pct": X, "drain_pct_per_min": R}}``:
    autopilot I's battery charge becomes X % and/or its drain while armed R %/min
    (None: unchanged; at least one is set)."""

    vehicle: int
    remaining_pct: float | None = None
    drain_pct_per_min: float | None = None


@dataclass(frozen=True)
class LoadSpin:
    """``{"load_spin": {"dw_radps": [x, y, z]}}``: an angular impulse on the load (its body
    rates change by dw, load frame): a bump that tips it."""

    dw_radps: tuple[float, float, float]


@dataclass(frozen=True)
class CableSlip:
    """``{"cable_slip": {"vehicle": I, "cable": K, "dl_m": D}}``: robot I's cable K (0 or 1)
    slips at its knot and is D m longer from then on."""

    vehicle: int
    cable: int
    dl_m: float


@dataclass(frozen=True)
class WindControl:
    """``{"wind": {"mean_mps": [x, y, z], "gust_std_mps": G}}``: the wind from now on."""

    mean_mps: tuple[float, float, float]
    gust_std_mps: float = 0.0


SimControl = (
    MocapDropout
    | MocapClock
    | Push
    | SensorFault
    | RcOverride
    | Battery
    | LoadSpin
    | CableSlip
    | WindControl
)
#: The controls that act on one vehicle (an object with "vehicle").
_VEHICLE_CONTROLS = ("push", "sensor_fault", "rc_override", "battery", "cable_slip")
_KINDS = (
    "'mocap_dropout_s', 'mocap_clock_s', 'load_spin', 'wind', 'push', 'sensor_fault', "
    "'rc_override', 'battery' or 'cable_slip'"
)
#: Largest MoCap clock offset a ``mocap_clock_s`` may set [s].
MAX_MOCAP_CLOCK_S = 10.0
#: Largest angular impulse a ``load_spin`` may give [rad/s].
MAX_SPIN_RADPS = 10.0
#: Longest slip of a ``cable_slip`` [m].
MAX_SLIP_M = 0.5
_BATTERY_KEYS = ("vehicle", "remaining_pct", "drain_pct_per_min")


def _vehicle(obj: dict[str, Any], where: str, n_vehicles: int) -> int:
    v = obj.get("vehicle")
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n_vehicles:
        raise ValueError(f"{where}.vehicle: must be an integer in 0..{n_vehicles - 1}, got {v!r}")
    return v


def parse_control(payload: bytes, n_vehicles: int) -> SimControl:
    """A simulator control (module docstring); ``ValueError`` naming the problem."""
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise ValueError(f"sim control: not JSON: {exc}") from None
    if not isinstance(obj, dict) or len(obj) != 1:
        raise ValueError(f"sim control: must be a JSON object with one of the keys {_KINDS}")
    ((kind, value),) = obj.items()
    where = f"sim control.{kind}"
    if kind == "mocap_dropout_s":
        d = value
        if isinstance(d, bool) or not isinstance(d, int | float) or not 0.0 < d <= MAX_DROPOUT_S:
            raise ValueError(f"{where}: must be in (0, {MAX_DROPOUT_S:g}], got {d!r}")
        return MocapDropout(float(d))
    if kind == "mocap_clock_s":
        d = value
        if isinstance(d, bool) or not isinstance(d, int | float) or not abs(d) <= MAX_MOCAP_CLOCK_S:
            raise ValueError(
                f"{where}: must be in [-{MAX_MOCAP_CLOCK_S:g}, {MAX_MOCAP_CLOCK_S:g}], got {d!r}"
            )
        return MocapClock(float(d))
    if kind == "load_spin" and isinstance(value, dict):
        dw = _triple(value.get("dw_radps"), f"{where}.dw_radps", MAX_SPIN_RADPS, "rad/s")
        return LoadSpin(dw)
    if kind == "wind" and isinstance(value, dict):
        return _parse_wind(value, where)
    if kind not in _VEHICLE_CONTROLS or not isinstance(value, dict):
        raise ValueError(
            f"sim control: unknown control {kind!r} (or not an object); expected {_KINDS}"
        )
    vehicle = _vehicle(value, where, n_vehicles)
    if kind == "rc_override":
        return RcOverride(vehicle)
    if kind == "battery":
        return _parse_battery(value, where, vehicle)
    if kind == "push":
        return Push(vehicle, _triple(value.get("dv_mps"), f"{where}.dv_mps", MAX_PUSH_MPS, "m/s"))
    if kind == "cable_slip":
        cable, dl = value.get("cable"), value.get("dl_m")
        if cable not in (0, 1) or isinstance(cable, bool):
            raise ValueError(f"{where}.cable: must be 0 or 1, got {cable!r}")
        if isinstance(dl, bool) or not isinstance(dl, int | float) or not 0.0 < dl <= MAX_SLIP_M:
            raise ValueError(f"{where}.dl_m: must be in (0, {MAX_SLIP_M:g}], got {dl!r}")
        return CableSlip(vehicle, int(cable), float(dl))
    sensor, faulty = value.get("sensor"), value.get("faulty")
    if sensor not in SENSORS:
        raise ValueError(f"{where}.sensor: must be one of {list(SENSORS)}, got {sensor!r}")
    if not isinstance(faulty, bool):
        raise ValueError(f"{where}.faulty: must be true or false, got {faulty!r}")
    return SensorFault(vehicle, sensor, faulty)


def _parse_wind(value: dict[str, Any], where: str) -> WindControl:
    unknown = sorted(set(value) - {"mean_mps", "gust_std_mps"})
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key (mean_mps, gust_std_mps)")
    mean = _triple(value.get("mean_mps"), f"{where}.mean_mps", MAX_WIND_MPS, "m/s")
    gust = value.get("gust_std_mps", 0.0)
    if isinstance(gust, bool) or not isinstance(gust, int | float) or not 0 <= gust <= MAX_WIND_MPS:
        raise ValueError(f"{where}.gust_std_mps: must be in [0, {MAX_WIND_MPS:g}], got {gust!r}")
    return WindControl(mean, float(gust))


def _triple(value: Any, where: str, most: float, unit: str) -> tuple[float, float, float]:
    """Three finite numbers of norm at most ``most``; ValueError naming ``where``."""
    if not (
        isinstance(value, list)
        and len(value) == 3
        and all(not isinstance(x, bool) and isinstance(x, int | float) for x in value)
        and all(math.isfinite(x) for x in value)
    ):
        raise ValueError(f"{where}: must be 3 finite numbers, got {value!r}")
    if math.dist(value, (0.0, 0.0, 0.0)) > most:
        raise ValueError(f"{where}: at most {most:g} {unit}, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


def _number_in(obj: dict[str, Any], key: str, where: str, hi: float) -> float | None:
    """``obj[key]`` as a float in [0, hi], None if absent; ValueError naming the key."""
    if key not in obj:
        return None
    x = obj[key]
    if isinstance(x, bool) or not isinstance(x, int | float) or not 0.0 <= x <= hi:
        raise ValueError(f"{where}.{key}: must be a number in [0, {hi:g}], got {x!r}")
    return float(x)


def _parse_battery(value: dict[str, Any], where: str, vehicle: int) -> Battery:
    unknown = sorted(set(value) - set(_BATTERY_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r}; expected one of {_BATTERY_KEYS}")
    remaining = _number_in(value, "remaining_pct", where, 100.0)
    drain = _number_in(value, "drain_pct_per_min", where, MAX_DRAIN_PCT_PER_MIN)
    if remaining is None and drain is None:
        raise ValueError(f"{where}: needs 'remaining_pct' and/or 'drain_pct_per_min'")
    return Battery(vehicle, remaining, drain)


def _bridged(
    bridge: Bridge, samples: Sequence[tuple[str, PoseSample]], clock_offset_s: float = 0.0
) -> list[tuple[str, bytes]]:
    """The emulator's samples as the MoCap system would send them to the bridge: one
    frame per capture instant, received the system's latency after it on the MoCap
    computer's clock (``clock_offset_s`` off the wall clock), so the bridge stamps the
    capture time back; then converted, gated and encoded by the bridge."""
    frames: dict[float, dict[str, tuple[Any, Any]]] = {}
    for body, sample in samples:
        frames.setdefault(sample.t_s, {})[body] = (sample.p, sample.q)
    delay_s = bridge.config.latency_s + clock_offset_s
    return [
        out for t, bodies in frames.items() for out in bridge.process(Frame(t + delay_s, bodies))
    ]


def _bodies(truth: Any) -> dict[str, BodyState]:
    """Pose and twist of the load and of every drone from :meth:`sitl.plants.world.World.truth`."""
    bodies = {
        "load": BodyState(
            truth.load_position_m,
            truth.load_attitude,
            truth.load_velocity_mps,
            truth.load_body_rates_radps,
        )
    }
    for i, s in enumerate(truth.vehicles):
        bodies[f"uav{i}"] = BodyState(s.position_m, s.attitude, s.velocity_mps, s.body_rates_radps)
    return bodies


def _truth_extra(truth: Any) -> dict[str, Any]:
    return {
        "cable_lengths_m": np.asarray(truth.cable_lengths_m).tolist(),
        "cable_tensions_n": np.asarray(truth.cable_tensions_n).tolist(),
        "cable_taut": np.asarray(truth.cable_taut).tolist(),
        "on_ground": [bool(s.on_ground) for s in truth.vehicles],
    }


def _open_viewer(world: Any) -> Any:
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        logger.warning("--viewer: no display (DISPLAY unset); running headless")
        return None
    try:
        import mujoco.viewer

        return mujoco.viewer.launch_passive(world.model, world.data)
    except Exception as exc:
        logger.warning("--viewer: cannot open the MuJoCo viewer (%s); running headless", exc)
        return None


class _Outputs:
    """What happens after each batch of physics steps, besides the autopilots:
    MoCap samples, ground truth (rate-limited) and the optional viewer."""

    def __init__(
        self,
        world: Any,
        publisher: ZenohMocapPublisher,
        emulator: MocapEmulator,
        bridge: Bridge,
        truth_rate_hz: float,
        viewer: Any,
        stop: asyncio.Event,
        cores: Sequence[Any] = (),
        battery_sag: bool = False,
    ) -> None:
        self._world = world
        #: The rotors' thrust follows each autopilot's battery (sitl.profile), at 1 Hz.
        self._sag_gate = RateGate(1.0) if battery_sag else None
        #: The MoCap bridge's code path between the emulated system and the bus.
        self._bridge = bridge
        self._status_gate = RateGate(1.0 / STATUS_PERIOD_S)
        #: The autopilots (sensor faults, the pilot's sticks, batteries).
        self._cores = list(cores)
        self._publisher = publisher
        self._emulator = emulator
        self._truth_gate = RateGate(truth_rate_hz)
        self._viewer = viewer
        self._viewer_gate = RateGate(VIEWER_RATE_HZ)
        self._stop = stop
        self._sim0, self._unix0 = float(world.time_s), time.time()
        self._last_error_s = -math.inf
        self._sim_now_s = float(world.time_s)
        #: Simulation time until which no MoCap sample is published (``mocap_dropout_s``).
        self.mocap_paused_until_s = -math.inf
        #: The emulated MoCap computer's clock offset (``mocap_clock_s``) [s].
        self.mocap_clock_s = 0.0
        self.bad_controls = 0

    def skip(self, dropped_sim_s: float) -> None:
        """The simulation dropped this much time (it fell behind real time): the stamps
        jump with it, so that they keep following the wall clock."""
        self._unix0 += dropped_sim_s

    def control(self, payload: bytes) -> None:
        """A simulator control (module docstring); bad ones are logged and counted."""
        try:
            ctl = parse_control(payload, len(self._world.vehicles))
        except ValueError as exc:
            self.bad_controls += 1
            logger.warning("sim control refused (%d so far): %s", self.bad_controls, exc)
            return
        if isinstance(ctl, MocapDropout):
            self.mocap_paused_until_s = self._sim_now_s + ctl.seconds
            logger.info("MoCap dropout for %.3f s (sim time %.3f)", ctl.seconds, self._sim_now_s)
        elif isinstance(ctl, MocapClock):
            self.mocap_clock_s = ctl.offset_s
            logger.info("MoCap clock %+.3f s off the wall clock from now", ctl.offset_s)
        elif isinstance(ctl, Push):
            self._world.push(ctl.vehicle, ctl.dv_mps)
            logger.info("vehicle %d pushed by %s m/s", ctl.vehicle, list(ctl.dv_mps))
        elif isinstance(ctl, WindControl):
            from sitl.plants.world import Wind

            calm = ctl.mean_mps == (0.0, 0.0, 0.0) and ctl.gust_std_mps == 0.0
            self._world.set_wind(None if calm else Wind(ctl.mean_mps, ctl.gust_std_mps))
            logger.info("wind %s m/s, gusts %g m/s", list(ctl.mean_mps), ctl.gust_std_mps)
        elif isinstance(ctl, LoadSpin):
            self._world.spin_load(ctl.dw_radps)
            logger.info("load spun by %s rad/s", list(ctl.dw_radps))
        elif isinstance(ctl, CableSlip):
            self._world.slip_cable(ctl.vehicle, ctl.cable, ctl.dl_m)
            logger.info("vehicle %d: cable %d slipped %.3f m", ctl.vehicle, ctl.cable, ctl.dl_m)
        elif isinstance(ctl, RcOverride):
            decision = self._cores[ctl.vehicle].rc_override(self._sim_now_s)
            logger.info("vehicle %d: pilot's sticks moved: %s", ctl.vehicle, decision)
        elif isinstance(ctl, Battery):
            core = self._cores[ctl.vehicle]
            core.set_battery(
                self._sim_now_s,
                remaining_pct=ctl.remaining_pct,
                drain_pct_per_min=ctl.drain_pct_per_min,
            )
            logger.info(
                "vehicle %d: battery %.1f %%, draining %g %%/min while armed",
                ctl.vehicle,
                core.battery_remaining_pct,
                core.config.battery_drain_pct_per_min,
            )
        else:
            self._cores[ctl.vehicle].inject_fault(ctl.sensor, ctl.faulty)
            state = "faulty" if ctl.faulty else "healthy"
            logger.info("vehicle %d: sensor %s %s", ctl.vehicle, ctl.sensor, state)

    def __call__(self, now_s: float) -> None:
        if self._sag_gate is not None and self._sag_gate.due(now_s):
            for i, core in enumerate(self._cores):
                self._world.set_thrust_scale(i, sag_thrust_scale(core.battery_remaining_pct))
        try:
            self._publish(now_s)
        except Exception:  # never let a bus hiccup stop the simulation
            if now_s - self._last_error_s > 5.0:
                logger.exception("MoCap / truth publication failed")
                self._last_error_s = now_s
        viewer = self._viewer
        if viewer is not None and self._viewer_gate.due(now_s):
            if viewer.is_running():
                viewer.sync()
            else:
                self._stop.set()

    def _publish(self, now_s: float) -> None:
        self._sim_now_s = now_s
        unix_s = self._unix0 + (now_s - self._sim0)
        cache: list[Any] = []  # world.truth() at most once per tick, only when needed

        def truth() -> Any:
            if not cache:
                cache.append(self._world.truth())
            return cache[0]

        samples = self._emulator.update(now_s, unix_s, lambda: _bodies(truth()))
        if now_s >= self.mocap_paused_until_s and samples:
            frames = _bridged(self._bridge, samples, self.mocap_clock_s)
            self._publisher.publish_encoded(frames)
        if self._status_gate.due(now_s):
            key = keys.mocap_status_key(self._bridge.team_name)
            self._publisher.publish_encoded([(key, self._bridge.status(unix_s).to_json())])
        if self._truth_gate.due(now_s):
            t = truth()
            self._publisher.publish_truth(encode_truth(unix_s, now_s, _bodies(t), _truth_extra(t)))


async def _serve(
    world: Any,
    team_name: str,
    args: argparse.Namespace,
    autopilot_config: AutopilotConfig,
    mocap_config: MocapConfig,
    zenoh_config: Any,
) -> int:
    import zenoh

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    service = AutopilotService(
        world.vehicles,
        lambda: float(world.time_s),
        base_port=args.base_port,
        host=args.mavlink_bind,
        config=autopilot_config,
        targets=args.mavlink_targets,
        params=args.boot_params,
    )
    emulator = MocapEmulator(mocap_config, np.random.default_rng(args.seed))
    viewer = _open_viewer(world) if args.viewer else None
    names = team_bodies(len(world.vehicles))
    try:
        with zenoh.open(zenoh_config) as session:
            publisher = ZenohMocapPublisher(session, team_name, names)
            try:
                for info in await service.start():
                    host, port = info.target
                    print(
                        f"vehicle {info.index} ready: sysid {info.system_id} udp {host}:{port}",
                        flush=True,
                    )
                bridge_config = BridgeConfig(
                    bodies=body_map(len(world.vehicles)),
                    latency_s=args.perturbation.bridge_latency_s,
                )
                outputs = _Outputs(
                    world,
                    publisher,
                    emulator,
                    Bridge(team_name, bridge_config, "sitl"),
                    mocap_config.truth_rate_hz,
                    viewer,
                    stop,
                    cores=service.cores,
                    battery_sag=args.perturbation.battery_sag,
                )

                def on_control(sample: Any) -> None:  # Zenoh's thread → the loop
                    loop.call_soon_threadsafe(outputs.control, bytes(sample.payload.to_bytes()))

                control_sub = session.declare_subscriber(control_key(team_name), on_control)

                def on_tick(now_s: float) -> None:
                    service.tick(now_s)
                    outputs(now_s)

                await run_realtime(
                    world,
                    on_tick,
                    stop,
                    realtime_factor=args.realtime_factor,
                    on_skip=outputs.skip,
                )
            finally:
                with contextlib.suppress(Exception):
                    control_sub.undeclare()
                service.close()
                publisher.close()
    except OSError as exc:
        sys.stderr.write(f"flycrane-sitl run: cannot open UDP sockets: {exc}\n")
        return 1
    except zenoh.ZError as exc:
        sys.stderr.write(f"flycrane-sitl run: cannot open the Zenoh session: {exc}\n")
        return 1
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        if viewer is not None:
            viewer.close()
    logger.info("stopped")
    return 0
