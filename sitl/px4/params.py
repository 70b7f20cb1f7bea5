"""The PX4 parameters the fake autopilot exposes (the ones MAVSDK reads or sets).

Each parameter is backed either by a field of
:class:`~sitl.px4.autopilot.AutopilotConfig` (so a PARAM_SET changes the
behaviour, e.g. MIS_TAKEOFF_ALT or COM_OF_LOSS_T) or by a plain stored value
(e.g. RTL_RETURN_ALT, which nothing here uses but MAVSDK can read).

Battery (PX4 v1.15 names and defaults): BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07,
BAT_EMERGEN_THR 0.05 (fractions, ranges of src/lib/battery; emergency <
critical < low is enforced), SIM_BAT_DRAIN (PX4 SITL's battery simulator: the
seconds from full to empty while armed; here ``6000 / battery_drain_pct_per_min``,
0 meaning "no drain", which PX4's minimum of 1 s does not allow) and
COM_LOW_BAT_ACT, read-only 0 (Warning, PX4's default: the only action
implemented, see :mod:`sitl.px4.autopilot`).

On the wire REAL32 values travel as floats; INT32 values use PX4's byte-wise
encoding (the int's four bytes reinterpreted as the float ``param_value``), as
announced by MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from sitl.px4.autopilot import AutopilotCore


class ParamType(enum.IntEnum):
    """MAVLink MAV_PARAM_TYPE values used here."""

    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (≤ 16 chars), type, range and how to read / write it."""

    name: str
    type: ParamType
    minimum: float
    maximum: float
    get: Callable[[AutopilotCore], float]
    #: None: read-only. Called with a value already range-checked.
    set: Callable[[AutopilotCore, float], None] | None = None


def encode_param_value(param_type: ParamType, value: float) -> float:
    """The float to put in PARAM_VALUE.param_value for ``value``."""
    if param_type is ParamType.INT32:
        return float(struct.unpack("<f", struct.pack("<i", round(value)))[0])
    return float(value)


def decode_param_value(param_type: ParamType, raw: float) -> float:
    """The value carried by PARAM_SET.param_value (inverse of :func:`encode_param_value`)."""
    if param_type is ParamType.INT32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


#: COM_OBL_RC_ACT values PX4 uses for the two actions implemented here.
_OBL_ACT_LAND = 4
_OBL_ACT_HOLD = 5
#: 0 (position mode) is PX4's default; it behaves like hold here.
_OBL_ACT_POSITION = 0


def _set_obl_act(core: AutopilotCore, value: float) -> None:
    core.reconfigure(offboard_loss_action="land" if int(value) == _OBL_ACT_LAND else "hold")


#: 100 % / (1 %/min), in s: SIM_BAT_DRAIN = this / battery_drain_pct_per_min.
_DRAIN_PCT_S = 6000.0


def _get_sim_bat_drain(core: AutopilotCore) -> float:
    rate = core.config.battery_drain_pct_per_min
    return _DRAIN_PCT_S / rate if rate > 0.0 else 0.0


def _set_sim_bat_drain(core: AutopilotCore, value: float) -> None:
    core.reconfigure(battery_drain_pct_per_min=_DRAIN_PCT_S / value if value > 0.0 else 0.0)


def _config_param(name: str, field_name: str, minimum: float, maximum: float) -> ParamSpec:
    """A REAL32 parameter backed by the AutopilotConfig field ``field_name``."""
    return ParamSpec(
        name,
        ParamType.REAL32,
        minimum,
        maximum,
        get=lambda core: float(getattr(core.config, field_name)),
        set=lambda core, v: core.reconfigure(**{field_name: float(v)}),
    )


class ParamTable:
    """The parameter set of one autopilot, in a fixed order (the PARAM_VALUE index)."""

    def __init__(self, core: AutopilotCore, system_id: int) -> None:
        self._core = core
        self._stored: dict[str, float] = {"RTL_RETURN_ALT": 30.0}
        specs = [
            _config_param("MIS_TAKEOFF_ALT", "takeoff_altitude_m", 0.1, 100.0),
            _config_param("COM_OF_LOSS_T", "offboard_loss_timeout_s", 0.05, 60.0),
            ParamSpec(
                "COM_OBL_RC_ACT",
                ParamType.INT32,
                0,
                7,
                get=lambda core: float(
                    _OBL_ACT_LAND if core.config.offboard_loss_action == "land" else _OBL_ACT_HOLD
                ),
                set=_set_obl_act,
            ),
            _config_param("COM_DISARM_LAND", "land_disarm_delay_s", -1.0, 20.0),
            _config_param("COM_DISARM_PRFLT", "preflight_disarm_s", -1.0, 60.0),
            _config_param("MPC_LAND_SPEED", "land_speed_mps", 0.1, 5.0),
            _config_param("MPC_TKO_SPEED", "takeoff_speed_mps", 0.1, 5.0),
            _config_param("MPC_ACC_HOR", "posctl_brake_mps2", 2.0, 15.0),
            _config_param("BAT_LOW_THR", "battery_low_frac", 0.12, 0.5),
            _config_param("BAT_CRIT_THR", "battery_critical_frac", 0.05, 0.25),
            _config_param("BAT_EMERGEN_THR", "battery_emergency_frac", 0.03, 0.1),
            ParamSpec(
                "SIM_BAT_DRAIN",
                ParamType.REAL32,
                0.0,
                86400.0,
                get=_get_sim_bat_drain,
                set=_set_sim_bat_drain,
            ),
            ParamSpec("COM_LOW_BAT_ACT", ParamType.INT32, 0, 3, get=lambda _c: 0.0),
            ParamSpec(
                "RTL_RETURN_ALT",
                ParamType.REAL32,
                0.0,
                150.0,
                get=lambda _core: self._stored["RTL_RETURN_ALT"],
                set=lambda _core, v: self._stored.__setitem__("RTL_RETURN_ALT", float(v)),
            ),
            ParamSpec("MAV_SYS_ID", ParamType.INT32, 1, 255, get=lambda _c: float(system_id)),
            ParamSpec("MAV_TYPE", ParamType.INT32, 0, 50, get=lambda _c: 2.0),
            ParamSpec("SYS_HITL", ParamType.INT32, 0, 2, get=lambda _c: 0.0),
        ]
        self._specs = specs
        self._by_name = {s.name: i for i, s in enumerate(specs)}

    def __len__(self) -> int:
        return len(self._specs)

    def index_of(self, name: str) -> int | None:
        return self._by_name.get(name)

    def spec(self, index: int) -> ParamSpec:
        return self._specs[index]

    def value(self, index: int) -> float:
        return self._specs[index].get(self._core)

    def set(self, index: int, value: float) -> bool:
        """Set a parameter; False (and no change) if read-only, out of range or invalid."""
        spec = self._specs[index]
        if spec.set is None or not math.isfinite(value):
            return False
        if not spec.minimum <= value <= spec.maximum:
            return False
        if spec.name == "COM_OBL_RC_ACT" and int(value) not in (
            _OBL_ACT_POSITION,
            _OBL_ACT_LAND,
            _OBL_ACT_HOLD,
        ):
            return False
        try:
            spec.set(self._core, value)
        except ValueError:
            return False
        return True
