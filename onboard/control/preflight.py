"""The pre-flight check of one drone (docs/px4-setup.md), sans IO.

``flycrane-gs preflight`` asks every agent; each reads its autopilot's
parameters and identity through its :class:`~onboard.io.ports.Autopilot` port
and judges them here against **one** table, :data:`PARAMS`: what a PX4 must be
set to for a MoCap-only indoor team flown in offboard by this service. The
table is the source of docs/px4-setup.md (a test keeps the two equal) and of
``onboard/config/px4/indoor.params``, the file an operator loads into PX4 and the
simulator's ``--params`` reads.

Besides the parameters, :func:`evaluate` checks

- the PX4 version (AUTOPILOT_VERSION): at least :data:`MIN_PX4_VERSION`, the
  oldest PX4 whose offboard mode flies a position + velocity + acceleration
  setpoint as one (the service streams exactly that);
- identity: the autopilot's MAVLink system id is the one this drone's service is
  configured for, and the drone stands where robot i of the team takes off
  (:func:`stand_problem`, also the arm-time check);
- the battery (at least ``safety.battery_hold_pct``), the autopilot's health
  (sensors, local position, pre-arm checks) and that it is disarmed.

Every result is a :class:`Check` row: the name, what was expected, what was
found, and whether it passed. A value that could not be read is a failed row
that says why (a real PX4 of another version may lack a parameter).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from onboard.config import TeamConfig

#: The PX4 parameters file of :func:`params_file_text` (package data).
PARAMS_FILE = Path(__file__).resolve().parents[1] / "config" / "px4" / "indoor.params"
#: The oldest PX4 release whose offboard mode takes position, velocity and
#: acceleration of one SET_POSITION_TARGET_LOCAL_NED together: v1.12, the first with
#: PX4 PR #16739 (docs/px4-setup.md; before it an acceleration turned position and
#: velocity control off).
MIN_PX4_VERSION: tuple[int, int, int] = (1, 12, 0)


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


@dataclass(frozen=True)
class Requirement:
    """What a value must be: ``text`` for people, ``ok`` for the check."""

    text: str
    ok: Callable[[float], bool]


def equal(value: float, label: str) -> Requirement:
    return Requirement(f"= {_number(value)} ({label})", lambda x: x == value)


def bits_set(mask: int, labels: str) -> Requirement:
    """Every bit of ``mask`` set, the others free: ``has bits 1+2+8 (…)``."""
    bits = "+".join(str(1 << k) for k in range(mask.bit_length()) if mask >> k & 1)
    word = "bits" if "+" in bits else "bit"
    return Requirement(f"has {word} {bits} ({labels})", lambda x: int(x) & mask == mask)


def between(low: float, high: float) -> Requirement:
    return Requirement(f"in [{_number(low)}, {_number(high)}]", lambda x: low <= x <= high)


def at_least(value: float, what: str = "") -> Requirement:
    label = f" ({what})" if what else ""
    return Requirement(f">= {_number(value)}{label}", lambda x: x >= value)


@dataclass(frozen=True)
class ParamRule:
    """One row of the PX4 table: the parameter, its MAVLink type, what it must be and why.

    ``requirement`` may depend on the team (the controller's v_max / a_max);
    ``doc`` is the requirement as docs/px4-setup.md writes it, ``value`` the one
    ``onboard/config/px4/indoor.params`` sets (None: PX4's default already meets it)."""

    name: str
    integer: bool
    requirement: Callable[[TeamConfig], Requirement]
    doc: str
    value: float | None
    why: str


def _fixed(req: Requirement) -> Callable[[TeamConfig], Requirement]:
    return lambda _team: req


#: EKF2_EV_CTRL bits: 1 horizontal position, 2 vertical position, 4 velocity, 8 yaw.
_EV_POS_YAW = 1 | 2 | 8
#: COM_RC_OVERRIDE bits: 1 the sticks override the auto modes, 2 offboard.
_RC_OVERRIDE_OFFBOARD = 2

#: The table (docs/px4-setup.md has the same rows and explains them; PX4 v1.15's
#: defaults are in :mod:`sitl.px4.params`).
PARAMS: tuple[ParamRule, ...] = (
    ParamRule(
        "EKF2_EV_CTRL",
        True,
        _fixed(bits_set(_EV_POS_YAW, "horizontal position, vertical position, yaw")),
        "has bits 1+2+8 (horizontal position, vertical position, yaw)",
        None,
        "indoors the MoCap pose (VISION_POSITION_ESTIMATE, --forward-vision) is the only "
        "position and heading source; PX4's default 15 fuses all of it",
    ),
    ParamRule(
        "EKF2_HGT_REF",
        True,
        _fixed(equal(3, "Vision")),
        "= 3 (Vision)",
        3,
        "the height must be the MoCap's, the frame of the team's plans; PX4's default "
        "(1, GPS) has no GPS indoors and the barometer drifts in the rotors' downwash",
    ),
    ParamRule(
        "EKF2_GPS_CTRL",
        True,
        _fixed(equal(0, "GPS not fused")),
        "= 0 (GPS not fused)",
        0,
        "no GPS indoors; a fix through a window would pull the estimate out of the MoCap frame",
    ),
    ParamRule(
        "EKF2_EV_DELAY",
        False,
        _fixed(between(0.0, 50.0)),
        "in [0, 50] ms",
        None,
        "the vision samples carry their capture time, which MAVSDK's timesync maps into "
        "PX4's clock, so no extra delay is needed; more than 50 ms is a wrong setting or "
        "a MoCap too slow for a 30 Hz controller",
    ),
    ParamRule(
        "COM_OF_LOSS_T",
        False,
        lambda team: between(0.1, team.safety.peer_lost_s),
        "in [0.1 s, safety.peer_lost_s]",
        0.5,
        "a drone whose service died must be in PX4's own failsafe by the time its "
        "neighbours hold (they lose it after safety.peer_lost_s); shorter than 0.1 s "
        "trips on a late tick",
    ),
    ParamRule(
        "COM_OBL_RC_ACT",
        True,
        _fixed(equal(5, "Hold mode")),
        "= 5 (Hold mode)",
        5,
        "on an offboard loss the drone must stop where it is: PX4's default (0, "
        "Position mode) needs a pilot on the sticks, and Return or Land would drag the "
        "load and the other drones",
    ),
    ParamRule(
        "COM_RC_OVERRIDE",
        True,
        _fixed(bits_set(_RC_OVERRIDE_OFFBOARD, "override during offboard mode")),
        "has bit 2 (override during offboard mode)",
        3,
        "the pilot outranks the service: moving the sticks must take the drone out of "
        "offboard; PX4's default (1) allows it in the auto modes only",
    ),
    ParamRule(
        "COM_DISARM_PRFLT",
        False,
        _fixed(between(5.0, 60.0)),
        "in [5, 60] s",
        None,
        "the team arms together and takes off seconds later: a drone left armed on the "
        "ground must disarm by itself, but not before the take-off command arrives",
    ),
    ParamRule(
        "COM_LOW_BAT_ACT",
        True,
        _fixed(equal(0, "Warning")),
        "= 0 (Warning)",
        None,
        "a drone that lands or returns on its own drags the load and the others; the "
        "services hold and land the team together (safety.battery_hold_pct, "
        "battery_land_pct)",
    ),
    ParamRule(
        "NAV_DLL_ACT",
        True,
        _fixed(equal(0, "Disabled")),
        "= 0 (Disabled)",
        None,
        "the ground station talks Zenoh to the services, not MAVLink to PX4, and the "
        "service registers as a companion computer (PX4 counts only GCS heartbeats); a "
        "QGroundControl radio that drops must not send one drone home",
    ),
    ParamRule(
        "MAV_FWDEXTSP",
        True,
        _fixed(equal(1, "forward external setpoints")),
        "= 1 (forward external setpoints)",
        None,
        "with 0 PX4 ignores the offboard setpoints the service streams",
    ),
    ParamRule(
        "MPC_XY_VEL_MAX",
        False,
        lambda team: at_least(team.controller.v_max_mps, "controller.v_max_mps"),
        ">= controller.v_max_mps",
        None,
        "PX4 clamps offboard velocity setpoints to it: a lower value cuts the plans the "
        "MPC computes",
    ),
    ParamRule(
        "MPC_ACC_HOR",
        False,
        lambda team: at_least(team.arena.max_accel_mps2, "arena.max_accel_mps2"),
        ">= arena.max_accel_mps2",
        None,
        "PX4's own modes (Hold after an offboard loss) accelerate and brake at most this "
        "much (in offboard the acceleration is a feed-forward, bounded by the tilt "
        "limit): it must stop a drone as fast as a reference may have made it move",
    ),
)


@dataclass(frozen=True)
class Check:
    """One line of the pre-flight report."""

    name: str
    expected: str
    actual: str
    ok: bool

    def line(self) -> str:
        verdict = "ok" if self.ok else "FAIL"
        return f"{self.name}: {verdict} (expected {self.expected}, got {self.actual})"


@dataclass(frozen=True)
class Facts:
    """What the service read from its autopilot and the MoCap for one pre-flight.

    ``params`` maps each name of :data:`PARAMS` to its value, or to the reason it
    could not be read (e.g. ``"DOES_NOT_EXIST"``); ``version`` is PX4's
    (major, minor, patch) or the reason it is unknown; likewise ``system_id``.
    """

    params: Mapping[str, float | str]
    version: tuple[int, int, int] | str
    system_id: int | str
    expected_system_id: int
    battery_pct: float | None
    healthy: bool
    armed: bool
    #: Why the drone or the load is not where the team takes off (:func:`stand_problem`),
    #: None when they are.
    stand: str | None


def evaluate(team: TeamConfig, facts: Facts) -> list[Check]:
    """Every check of one drone, in the report's order (module docstring)."""
    checks = [_param_check(rule, team, facts.params.get(rule.name, "not read")) for rule in PARAMS]
    checks.append(_version_check(facts.version))
    sysid_ok = facts.system_id == facts.expected_system_id
    checks.append(
        Check("MAVLink system id", str(facts.expected_system_id), str(facts.system_id), sysid_ok)
    )
    checks.append(
        Check(
            "stands at its take-off place",
            "drone and load within safety.max_stand_offset_m",
            "yes" if facts.stand is None else facts.stand,
            facts.stand is None,
        )
    )
    hold = team.safety.battery_hold_pct
    battery = "unknown" if facts.battery_pct is None else f"{facts.battery_pct:.0f} %"
    battery_ok = facts.battery_pct is not None and facts.battery_pct >= hold
    checks.append(Check("battery", f">= {_number(hold)} % (battery_hold_pct)", battery, battery_ok))
    checks.append(
        Check("autopilot health", "sensors, local position, pre-arm checks ok",
              "ok" if facts.healthy else "not ok (see the autopilot's messages)", facts.healthy)
    )  # fmt: skip
    checks.append(Check("disarmed", "yes", "no" if facts.armed else "yes", not facts.armed))
    return checks


def failures(checks: Sequence[Check]) -> list[Check]:
    return [c for c in checks if not c.ok]


def _param_check(rule: ParamRule, team: TeamConfig, value: float | str) -> Check:
    req = rule.requirement(team)
    if isinstance(value, str):
        return Check(rule.name, req.text, f"unreadable: {value}", False)
    ok = math.isfinite(value) and req.ok(value)
    return Check(rule.name, req.text, _number(value), ok)


def _version_check(version: tuple[int, int, int] | str) -> Check:
    want = ">= " + ".".join(map(str, MIN_PX4_VERSION))
    if isinstance(version, str):
        return Check("PX4 version", want, f"unknown: {version}", False)
    return Check("PX4 version", want, ".".join(map(str, version)), version >= MIN_PX4_VERSION)


def stand_problem(
    index: int,
    position_m: ArrayLike,
    load_p: ArrayLike | None,
    takeoff_spots: Sequence[ArrayLike],
    load_start_m: ArrayLike,
    limit_m: float,
) -> str | None:
    """Why the team cannot take off from here, or None: drone ``index`` must stand under
    its TAKEOFF target and the load lie under the lifted load, each within ``limit_m``
    horizontally (``safety.max_stand_offset_m``). TAKEOFF flies to those places (the
    team file's ``load.initial_position_m``, docs/design.md §7), so from anywhere else
    it would fly sideways with the load on its cables, and two drones in each other's
    places would cross."""
    if load_p is None:
        return "no fresh load pose: cannot check that the load lies where the team lifts it"
    start = np.asarray(load_start_m, dtype=float)
    load_off = float(np.hypot(*(np.asarray(load_p, dtype=float)[:2] - start[:2])))
    if load_off > limit_m:
        return (
            f"the load lies {load_off:.2f} m from where the team lifts it "
            f"(load.initial_position_m; max_stand_offset_m = {limit_m:g}): carry it back"
        )
    spots = np.array(takeoff_spots, dtype=float)[:, :2]
    here = np.hypot(*(spots - np.asarray(position_m, dtype=float)[:2]).T)
    offset = float(here[index])
    if offset <= limit_m:
        return None
    closest = int(np.argmin(here))
    where = "" if closest == index else f", at robot {closest}'s place"
    return (
        f"drone {index} stands {offset:.2f} m from where robot {index} of the "
        f"team takes off{where} (max_stand_offset_m = {limit_m:g}): swapped or misplaced"
    )


#: The MAVLink types of QGroundControl's ``.params`` files: INT32, REAL32.
_QGC_TYPES = {True: 6, False: 9}


def params_file_text() -> str:
    """``onboard/config/px4/indoor.params``: the values of :data:`PARAMS` that PX4's
    defaults do not already meet, in QGroundControl's format (Parameters → Tools →
    Load from file; ``flycrane-sitl run --params`` reads it too)."""
    lines = [
        "# PX4 parameters of a MoCap-only indoor Fly-Crane team (docs/px4-setup.md).",
        "# Generated from onboard.control.preflight.PARAMS; flycrane-gs preflight checks",
        "# these and the rows PX4's defaults already meet. The vehicle id is ignored:",
        "# load the file into every drone.",
        "#",
        "# Vehicle-Id\tComponent-Id\tName\tValue\tType",
    ]
    for rule in PARAMS:
        if rule.value is not None:
            value = str(int(rule.value)) if rule.integer else f"{rule.value:.6f}"
            lines.append(f"1\t1\t{rule.name}\t{value}\t{_QGC_TYPES[rule.integer]}")
    return "\n".join(lines) + "\n"
