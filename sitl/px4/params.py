"""The PX4 parameters the fake autopilot exposes, with PX4's names, types and defaults.

Each parameter is backed either by a field of
:class:`~sitl.px4.autopilot.AutopilotConfig` (so a PARAM_SET changes the
behaviour, e.g. MIS_TAKEOFF_ALT, COM_OF_LOSS_T or COM_RC_OVERRIDE) or by a plain
stored value that nothing here acts on but a client can read and set (e.g. the
EKF2 settings: this fake's local position is the simulator's state, whatever
EKF2 would fuse). Every default, type and range is PX4 v1.15.2's (module.yaml and
``*_params.c``; the same in v1.14), with the multicopter start-up script's
MAV_TYPE 2 and RTL_RETURN_ALT 30, except SIM_BAT_DRAIN below. The ranges PX4
leaves open are closed here at the values ``AutopilotConfig`` accepts. The
values a MoCap-only indoor team needs
are checked by ``flycrane-gs preflight`` and listed in ``docs/px4-indoor.params``.

Battery: BAT_LOW_THR 0.15, BAT_CRIT_THR 0.07, BAT_EMERGEN_THR 0.05 (fractions;
emergency < critical < low is enforced), SIM_BAT_DRAIN (PX4 SITL's battery
simulator: the seconds from full to empty while armed; here ``6000 /
battery_drain_pct_per_min``, 0 meaning "no drain", which PX4's minimum of 1 s
does not allow) and COM_LOW_BAT_ACT, of which only 0 (Warning, PX4's default)
is implemented (see :mod:`sitl.px4.autopilot`).

MAV_SYS_ID is the vehicle's MAVLink system id. As on PX4, where a new value
takes effect at the next boot, a PARAM_SET changes nothing here; the simulator
sets it at boot (``flycrane-sitl run --param I:MAV_SYS_ID=S``).

On the wire REAL32 values travel as floats; INT32 values use PX4's byte-wise
encoding (the int's four bytes reinterpreted as the float ``param_value``), as
announced by MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from sitl.px4.autopilot import AutopilotCore


class ParamType(enum.IntEnum):
    """MAVLink MAV_PARAM_TYPE values used here."""

    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (≤ 16 chars), type, PX4's default and range.

    ``field`` names the :class:`~sitl.px4.autopilot.AutopilotConfig` field it
    drives (``to_config`` / ``from_config`` convert, default identity); None: a
    stored value. ``allowed``: the only values accepted (an enum of which this
    fake implements some); ``read_only``: PARAM_SET is refused.
    """

    name: str
    type: ParamType
    default: float
    minimum: float
    maximum: float
    field: str | None = None
    to_config: Callable[[float], object] = float
    from_config: Callable[[object], float] = float  # type: ignore[assignment]
    allowed: frozenset[int] | None = None
    read_only: bool = False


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


#: COM_OBL_RC_ACT values PX4 uses for the actions implemented here: 0 Position mode
#: (PX4's default; with the sticks centred it brakes and holds, like hold here),
#: 4 Land, 5 Hold.
_OBL_ACTIONS = {0: "hold", 4: "land", 5: "hold"}
#: 100 % / (1 %/min), in s: SIM_BAT_DRAIN = this / battery_drain_pct_per_min.
_DRAIN_PCT_S = 6000.0


def _drain_to_config(value: float) -> object:
    return _DRAIN_PCT_S / value if value > 0.0 else 0.0


def _drain_from_config(rate: object) -> float:
    r = float(rate)  # type: ignore[arg-type]
    return _DRAIN_PCT_S / r if r > 0.0 else 0.0


I, R = ParamType.INT32, ParamType.REAL32

#: Every parameter, in PARAM_VALUE index order (name, type, PX4 v1.15 default, range).
SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("MIS_TAKEOFF_ALT", R, 2.5, 0.0, 100.0, "takeoff_altitude_m"),
    ParamSpec("MPC_TKO_SPEED", R, 1.5, 1.0, 5.0, "takeoff_speed_mps"),
    ParamSpec("MPC_LAND_SPEED", R, 0.7, 0.6, 5.0, "land_speed_mps"),
    ParamSpec("MPC_ACC_HOR", R, 3.0, 2.0, 15.0, "brake_mps2"),
    ParamSpec("MPC_XY_VEL_MAX", R, 12.0, 0.0, 20.0),
    ParamSpec("COM_OF_LOSS_T", R, 1.0, 0.0, 60.0, "offboard_loss_timeout_s"),
    ParamSpec(
        "COM_OBL_RC_ACT",
        I,
        0,
        0,
        7,
        "offboard_loss_action",
        to_config=lambda v: _OBL_ACTIONS[int(v)],
        from_config=lambda a: 4.0 if a == "land" else 0.0,
        allowed=frozenset(_OBL_ACTIONS),
    ),
    ParamSpec("COM_RC_OVERRIDE", I, 1, 0, 3, "rc_override_mask", to_config=int),
    ParamSpec("COM_DISARM_LAND", R, 2.0, -1.0, 20.0, "land_disarm_delay_s"),
    ParamSpec("COM_DISARM_PRFLT", R, 10.0, -1.0, 60.0, "preflight_disarm_s"),
    ParamSpec("COM_LOW_BAT_ACT", I, 0, 0, 3, allowed=frozenset({0})),
    ParamSpec("COM_DL_LOSS_T", I, 10, 5, 300),
    ParamSpec("NAV_DLL_ACT", I, 0, 0, 6),
    ParamSpec("NAV_RCL_ACT", I, 2, 1, 6),
    ParamSpec("MAV_FWDEXTSP", I, 1, 0, 1),
    ParamSpec("EKF2_EV_CTRL", I, 15, 0, 15),
    ParamSpec("EKF2_HGT_REF", I, 1, 0, 3),
    ParamSpec("EKF2_GPS_CTRL", I, 7, 0, 15),
    ParamSpec("EKF2_EV_DELAY", R, 0.0, 0.0, 300.0),
    ParamSpec("EKF2_EV_NOISE_MD", I, 0, 0, 1),
    ParamSpec("EKF2_EVP_NOISE", R, 0.1, 0.01, 1.0),
    ParamSpec("EKF2_EVA_NOISE", R, 0.1, 0.05, 1.0),
    ParamSpec("BAT_LOW_THR", R, 0.15, 0.12, 0.5, "battery_low_frac"),
    ParamSpec("BAT_CRIT_THR", R, 0.07, 0.05, 0.25, "battery_critical_frac"),
    ParamSpec("BAT_EMERGEN_THR", R, 0.05, 0.03, 0.1, "battery_emergency_frac"),
    ParamSpec(
        "SIM_BAT_DRAIN",
        R,
        750.0,
        0.0,
        86400.0,
        "battery_drain_pct_per_min",
        to_config=_drain_to_config,
        from_config=_drain_from_config,
    ),
    ParamSpec("RTL_RETURN_ALT", R, 30.0, 0.0, 150.0),  # rc.mc_defaults (PX4: 60)
    ParamSpec("MAV_SYS_ID", I, 1, 1, 250, read_only=True),
    ParamSpec("MAV_TYPE", I, 2, 0, 23, read_only=True),  # rc.mc_defaults: quadrotor
    ParamSpec("SYS_HITL", I, 0, -1, 2, read_only=True),
)
BY_NAME: Mapping[str, ParamSpec] = {s.name: s for s in SPECS}


def check_value(spec: ParamSpec, value: float) -> str | None:
    """Why ``value`` is not a value of ``spec`` (None: it is): range, integrality, the
    values this fake implements."""
    if not math.isfinite(value):
        return f"{spec.name}: must be finite, got {value!r}"
    if spec.type is ParamType.INT32 and value != int(value):
        return f"{spec.name}: an INT32 parameter, got {value!r}"
    if not spec.minimum <= value <= spec.maximum:
        return f"{spec.name}: must be in [{spec.minimum:g}, {spec.maximum:g}], got {value:g}"
    if spec.allowed is not None and int(value) not in spec.allowed:
        return f"{spec.name}: this simulator implements {sorted(spec.allowed)}, got {value:g}"
    return None


class ParamTable:
    """The parameter set of one autopilot, in a fixed order (the PARAM_VALUE index).

    ``boot``: values set before the vehicle starts (``flycrane-sitl run --param``),
    MAV_SYS_ID included (``system_id`` is then ignored for it); ValueError naming
    the first that is unknown or out of range.
    """

    def __init__(
        self, core: AutopilotCore, system_id: int, boot: Mapping[str, float] | None = None
    ) -> None:
        self._core = core
        #: Every value as last set (a config-backed one is read from the config unless
        #: this one stands for it: COM_OBL_RC_ACT 0 and 5 both mean "hold").
        self._stored: dict[str, float] = {s.name: float(s.default) for s in SPECS}
        self._stored["MAV_SYS_ID"] = float(system_id)
        self._by_name = {s.name: i for i, s in enumerate(SPECS)}
        for name, value in (boot or {}).items():
            spec = BY_NAME.get(name)
            if spec is None:
                raise ValueError(f"{name}: not a parameter of this autopilot")
            problem = check_value(spec, value)
            if problem is not None:
                raise ValueError(problem)
            self._write(spec, value)

    @property
    def system_id(self) -> int:
        return int(self._stored["MAV_SYS_ID"])

    def __len__(self) -> int:
        return len(SPECS)

    def index_of(self, name: str) -> int | None:
        return self._by_name.get(name)

    def spec(self, index: int) -> ParamSpec:
        return SPECS[index]

    def value(self, index: int) -> float:
        spec = SPECS[index]
        stored = self._stored[spec.name]
        if spec.field is None:
            return stored
        current = getattr(self._core.config, spec.field)
        if spec.to_config(stored) == current:
            return stored
        return float(spec.from_config(current))

    def set(self, index: int, value: float) -> bool:
        """Set a parameter; False (and no change) if read-only, out of range or invalid."""
        spec = SPECS[index]
        if spec.read_only or check_value(spec, value) is not None:
            return False
        try:
            self._write(spec, value)
        except ValueError:
            return False
        return True

    def _write(self, spec: ParamSpec, value: float) -> None:
        if spec.field is not None:
            self._core.reconfigure(**{spec.field: spec.to_config(value)})
        self._stored[spec.name] = float(value)


def param_problem(name: str, value: float) -> str | None:
    """Why ``name = value`` cannot be set on this autopilot (None: it can)."""
    spec = BY_NAME.get(name)
    if spec is None:
        return f"{name}: not a parameter of this autopilot (known: {', '.join(BY_NAME)})"
    return check_value(spec, value)


def read_params_file(path: str) -> dict[str, float]:
    """The parameters of a QGroundControl ``.params`` file (what QGC's "Save to file"
    writes and "Load from file" reads): tab- or space-separated ``vehicle-id
    component-id NAME VALUE TYPE`` lines, ``#`` comments. The ids are ignored (the
    values go to every vehicle); each TYPE must be the parameter's MAVLink type.
    ValueError naming the file, line and problem; OSError when it cannot be read."""
    out: dict[str, float] = {}
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    for n, raw in enumerate(lines, 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{path}:{n}"
        fields = line.split()
        if len(fields) != 5:
            raise ValueError(f"{where}: expected 'VEHICLE COMPONENT NAME VALUE TYPE', got {raw!r}")
        _, _, name, text, type_text = fields
        try:
            value, kind = float(text), int(type_text)
        except ValueError:
            raise ValueError(f"{where}: VALUE and TYPE must be numbers, got {raw!r}") from None
        problem = param_problem(name, value)
        want = BY_NAME[name].type if problem is None else None
        if want is not None and kind != want:
            problem = f"{name}: type {kind}, but it is {want.name} ({want.value})"
        if problem is not None:
            raise ValueError(f"{where}: {problem}")
        out[name] = value
    return out
