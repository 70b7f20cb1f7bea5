"""Sans-IO core of the fake PX4 autopilot: modes, arming, offboard, failsafe.

The core never touches sockets or clocks: every call takes ``now_s`` (the
simulation time of the vehicle it drives) and the core turns commands into
:class:`~sitl.plants.vehicle.Setpoint` calls on its :class:`~sitl.plants.vehicle.SimVehicle`.
Everything here is ENU (docs/design.md §2); NED lives in the MAVLink adapter.

Behaviour, PX4-like (PX4 parameter names in brackets):

- **Modes**: HOLD (AUTO_LOITER: in the air the vehicle brakes its horizontal
  velocity at ``brake_mps2`` [MPC_ACC_HOR] and holds the point where it stops,
  at the height where the mode was entered, as PX4's navigator does for a
  multicopter (it pre-projects the stop point from the velocity rather than
  stepping back to where the mode began); on the ground it means "stay
  landed": the setpoint is pressed below the ground),
  TAKEOFF (climb to ``takeoff_altitude_m`` above home [MIS_TAKEOFF_ALT], then
  HOLD there), LAND (descend at ``land_speed_mps`` [MPC_LAND_SPEED] over the
  horizontal stop point, braked to as in HOLD; disarm
  ``land_disarm_delay_s`` [COM_DISARM_LAND] after touchdown), OFFBOARD (track
  the streamed setpoints), POSCTL (Position: the pilot flies; the simulator
  has no sticks, so they stay centred, and the vehicle brakes along its
  velocity at ``brake_mps2`` [MPC_ACC_HOR] and holds where it stops, as
  PX4's position mode does with the sticks released). The vehicle boots
  disarmed in HOLD.
- **The pilot** (:meth:`AutopilotCore.rc_override`): moving the sticks takes
  an armed vehicle out of an AUTO mode (COM_RC_OVERRIDE bit 0, PX4's default)
  or out of OFFBOARD (bit 1, which PX4 leaves off by default: an indoor team
  must set it, docs/px4-setup.md) into POSCTL with "Pilot took over using
  sticks"; where the bit is clear the sticks are ignored, as on PX4;
  any MAVLink client (a second ground station) may select a mode too. Only a
  new mode command leaves POSCTL: streamed setpoints never do.
- **Arming** is refused unless the vehicle is healthy (finite state, no
  injected sensor fault), on the ground and level (tilt ≤ ``max_arm_tilt_rad``),
  and, in OFFBOARD, the setpoint stream is alive. ``force`` skips the checks,
  like PX4's 21196 magic. Disarming in the air needs ``force`` (kill). A vehicle
  armed but never airborne disarms after ``preflight_disarm_s``
  [COM_DISARM_PRFLT]. Home is (re)set on arming.
- **Offboard acceptance**: OFFBOARD is accepted only while setpoints stream
  faster than ``offboard_min_rate_hz`` (2 Hz): the last setpoint is at most
  ``1 / offboard_min_rate_hz`` old and so is the interval before it (the first
  setpoint of a fresh stream — after more than ``_STREAM_RESTART_GAP_S`` of
  silence — is given the benefit of the doubt, as PX4 does).
- **Offboard-loss failsafe**: in OFFBOARD, no setpoint for
  ``offboard_loss_timeout_s`` [COM_OF_LOSS_T] → ``offboard_loss_action``
  (``"hold"`` or ``"land"``) [COM_OBL_RC_ACT]. The vehicle stays in the
  failsafe mode until it is commanded out of it.
- Disarmed, only HOLD and OFFBOARD can be selected; TAKEOFF and LAND need the
  vehicle armed.
- **Battery** (:meth:`AutopilotCore.set_battery`, the ``battery`` simulator
  control of :mod:`sitl.run`): one 4S LiPo pack. It boots at
  ``battery_start_pct`` (100 %) and drains at ``battery_drain_pct_per_min``
  while armed only (the level is kept while disarmed: a pack does not
  recharge on the ground; PX4's own SITL refills on disarm and never drains
  below SIM_BAT_MIN_PCT = 50 %, which this fake does not copy, so that low
  levels can be flown). The default, 8 %/min (full to empty in 12.5 min), is a
  4S pack hovering a drone with its share of the load for about 12 min; a
  3-minute demo flight ends at 76 %, far above any threshold. The cell
  voltage is linear in the charge, 3.5 V empty to 4.2 V full. The warning
  level follows PX4's battery library: below ``battery_low_frac``
  [BAT_LOW_THR, 0.15] LOW, below ``battery_critical_frac`` [BAT_CRIT_THR,
  0.07] CRITICAL, below ``battery_emergency_frac`` [BAT_EMERGEN_THR, 0.05]
  EMERGENCY; armed it only ever rises, disarmed it follows the charge. Each
  rise sends PX4's failsafe notice once: "Low battery level, return advised"
  (WARNING), "Critical battery level, land now" (CRITICAL), "Emergency battery
  level, land immediately" (EMERGENCY), the texts of PX4's
  commander/failsafe/framework.cpp (which sends them as MAVLink events; this
  fake sends them as STATUSTEXT, the channel MAVSDK's status text reads). No
  mode changes: PX4's default COM_LOW_BAT_ACT is 0 (Warning), so PX4 too only
  warns (2 would land at critical, 3 return at critical and land at
  emergency). As PX4's battery check does, arming is refused at CRITICAL and
  worse ("Arming denied: Low battery").
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.core import quaternion as quat
from onboard.core.brake import Brake
from sitl.plants.vehicle import Setpoint, SimVehicle, VehicleState

FloatArray = NDArray[np.float64]
OffboardLossAction = Literal["hold", "land"]

logger = logging.getLogger(__name__)

#: A setpoint after this much silence starts a new stream (see module docstring).
_STREAM_RESTART_GAP_S = 3.0
#: How far below the touchdown point the LAND position ramp may run [m].
_LAND_RAMP_OVERSHOOT_M = 0.5
#: Acceleration of the TAKEOFF / LAND speed profiles [m/s²].
_RAMP_ACCEL_MPS2 = 1.5
#: COM_RC_OVERRIDE bits: the sticks override the AUTO modes, OFFBOARD.
_RC_OVERRIDE_AUTO = 1
_RC_OVERRIDE_OFFBOARD = 2
#: HOLD on the ground holds this far below the current position (stays landed) [m].
_GROUND_PRESS_M = 0.3


class FlightMode(enum.Enum):
    """The PX4 modes this autopilot implements."""

    HOLD = "hold"
    TAKEOFF = "takeoff"
    LAND = "land"
    OFFBOARD = "offboard"
    POSCTL = "posctl"


class CommandResult(enum.IntEnum):
    """Outcome of a command; values are MAVLink's MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(enum.IntEnum):
    """Values are MAVLink's MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(enum.IntEnum):
    """Status text severity; values are MAVLink's MAV_SEVERITY."""

    EMERGENCY = 0
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


class BatteryWarning(enum.IntEnum):
    """The battery warning level; values are PX4's battery_status.warning
    (MAVLink's MAV_BATTERY_CHARGE_STATE is this + 1)."""

    NONE = 0
    LOW = 1
    CRITICAL = 2
    EMERGENCY = 3


#: Cells of the simulated pack (4S LiPo).
BATTERY_CELLS = 4
#: Cell voltage of an empty / a full pack; linear in between [V].
CELL_EMPTY_V = 3.5
CELL_FULL_V = 4.2

#: PX4's failsafe notice when the warning rises to each level
#: (src/modules/commander/failsafe/framework.cpp, ``notifyUser``).
_BATTERY_NOTICES: dict[BatteryWarning, tuple[Severity, str]] = {
    BatteryWarning.LOW: (Severity.WARNING, "Low battery level, return advised"),
    BatteryWarning.CRITICAL: (Severity.CRITICAL, "Critical battery level, land now"),
    BatteryWarning.EMERGENCY: (Severity.EMERGENCY, "Emergency battery level, land immediately"),
}


def cell_voltage_v(remaining_pct: float) -> float:
    """Voltage of one cell at ``remaining_pct`` (0..100) of charge, linear [V]."""
    frac = min(1.0, max(0.0, remaining_pct / 100.0))
    return CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * frac


@dataclass(frozen=True)
class Decision:
    """The answer to a command: result code and a human-readable reason."""

    result: CommandResult
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result is CommandResult.ACCEPTED


@dataclass(frozen=True)
class StatusText:
    """A message for the ground (MAVLink STATUSTEXT)."""

    t_s: float
    severity: Severity
    text: str


@dataclass(frozen=True)
class OffboardCommand:
    """One offboard setpoint as received (ENU), plus an optional yaw rate.

    ``setpoint.yaw_rad`` None with ``yaw_rate_radps`` None means "keep the
    heading"; with a yaw rate, the core integrates the heading itself.
    """

    setpoint: Setpoint
    yaw_rate_radps: float | None = None


@dataclass(frozen=True)
class AutopilotConfig:
    """Tunables of the fake autopilot (PX4 parameter in brackets)."""

    #: Offboard-loss timeout [COM_OF_LOSS_T] [s].
    offboard_loss_timeout_s: float = 1.0
    #: When the pilot's sticks take over [COM_RC_OVERRIDE]: bit 0 (1) in the AUTO
    #: modes (HOLD, TAKEOFF, LAND), bit 1 (2) in OFFBOARD; PX4's default 1.
    rc_override_mask: int = 1
    #: What the failsafe does on offboard loss [COM_OBL_RC_ACT]: "hold" or "land".
    offboard_loss_action: OffboardLossAction = "hold"
    #: OFFBOARD is accepted only if setpoints stream faster than this [Hz].
    offboard_min_rate_hz: float = 2.0
    #: Take-off altitude above home [MIS_TAKEOFF_ALT] [m].
    takeoff_altitude_m: float = 2.5
    #: Take-off climb rate [MPC_TKO_SPEED] [m/s].
    takeoff_speed_mps: float = 1.5
    #: Take-off is complete within this distance of the target altitude [m].
    takeoff_tolerance_m: float = 0.15
    #: Landing descent rate [MPC_LAND_SPEED] [m/s].
    land_speed_mps: float = 0.7
    #: Disarm this long after touchdown [COM_DISARM_LAND] [s]; <= 0 disables.
    land_disarm_delay_s: float = 2.0
    #: Disarm if armed this long without taking off [COM_DISARM_PRFLT] [s]; <= 0 disables.
    preflight_disarm_s: float = 10.0
    #: Largest tilt at which arming is allowed [rad].
    max_arm_tilt_rad: float = math.radians(20.0)
    #: If > 0, the local position estimate needs external vision
    #: (VISION_POSITION_ESTIMATE) no older than this, as an indoor PX4 fusing
    #: MoCap in EKF2 [EKF2_EV_CTRL]; 0: the simulator's state is the estimate [s].
    vision_timeout_s: float = 0.0
    #: The local position and velocity it reports lag the vehicle by this, as an EKF's
    #: estimate fusing delayed vision does (the attitude, from the gyros, does not);
    #: 0: the simulator's state as it is [s].
    position_lag_s: float = 0.0
    #: HOLD and LAND brake the horizontal velocity, POSCTL with the sticks centred
    #: the whole velocity, at this deceleration [MPC_ACC_HOR] [m/s²].
    brake_mps2: float = 3.0
    #: Battery charge at boot [%], 0..100.
    battery_start_pct: float = 100.0
    #: Battery drain while armed [%/min], >= 0 (0: no drain); 8 = full to empty in
    #: 12.5 min (module docstring) [SIM_BAT_DRAIN = 6000 / this, in s].
    battery_drain_pct_per_min: float = 8.0
    #: LOW below this fraction of charge [BAT_LOW_THR]; > ``battery_critical_frac``.
    battery_low_frac: float = 0.15
    #: CRITICAL below this fraction [BAT_CRIT_THR]; > ``battery_emergency_frac``.
    battery_critical_frac: float = 0.07
    #: EMERGENCY below this fraction [BAT_EMERGEN_THR]; > 0.
    battery_emergency_frac: float = 0.05

    def __post_init__(self) -> None:
        positive = {
            "brake_mps2": self.brake_mps2,
            "offboard_loss_timeout_s": self.offboard_loss_timeout_s,
            "offboard_min_rate_hz": self.offboard_min_rate_hz,
            "takeoff_altitude_m": self.takeoff_altitude_m,
            "takeoff_speed_mps": self.takeoff_speed_mps,
            "takeoff_tolerance_m": self.takeoff_tolerance_m,
            "land_speed_mps": self.land_speed_mps,
            "max_arm_tilt_rad": self.max_arm_tilt_rad,
        }
        for key, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{key}: must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.position_lag_s) and 0.0 <= self.position_lag_s <= 1.0):
            raise ValueError(f"position_lag_s: must be in [0, 1], got {self.position_lag_s!r}")
        for key, value in {
            "land_disarm_delay_s": self.land_disarm_delay_s,
            "preflight_disarm_s": self.preflight_disarm_s,
        }.items():
            if not math.isfinite(value):
                raise ValueError(f"{key}: must be finite, got {value!r}")
        if not 0 <= self.rc_override_mask <= 3:
            raise ValueError(f"rc_override_mask: must be in 0..3, got {self.rc_override_mask!r}")
        if self.offboard_loss_action not in ("hold", "land"):
            raise ValueError(
                f"offboard_loss_action: must be 'hold' or 'land', got {self.offboard_loss_action!r}"
            )
        if not (math.isfinite(self.battery_start_pct) and 0.0 <= self.battery_start_pct <= 100.0):
            raise ValueError(
                f"battery_start_pct: must be in [0, 100], got {self.battery_start_pct!r}"
            )
        drain = self.battery_drain_pct_per_min
        if not (math.isfinite(drain) and drain >= 0.0):
            raise ValueError(f"battery_drain_pct_per_min: must be finite and >= 0, got {drain!r}")
        thresholds = (
            ("battery_emergency_frac", self.battery_emergency_frac),
            ("battery_critical_frac", self.battery_critical_frac),
            ("battery_low_frac", self.battery_low_frac),
        )
        below = 0.0
        for key, value in thresholds:
            if not (math.isfinite(value) and below < value < 1.0):
                raise ValueError(
                    f"{key}: must be in ({below:g}, 1) (emergency < critical < low), got {value!r}"
                )
            below = value


@dataclass(frozen=True)
class Health:
    """What the autopilot reports in SYS_STATUS."""

    gyro_ok: bool
    accel_ok: bool
    mag_ok: bool
    #: Local (vision/MoCap) position estimate valid.
    local_position_ok: bool
    #: Pre-arm checks pass (MAVSDK's ``is_armable``).
    armable: bool


#: Sensor names accepted by :meth:`AutopilotCore.inject_fault`.
SENSORS = ("gyro", "accel", "mag", "position")


@dataclass
class _Ramp:
    """A straight position ramp used by TAKEOFF and LAND."""

    start_m: FloatArray
    start_s: float
    speed_mps: float  # signed, along z
    end_z_m: float
    yaw_rad: float


@dataclass
class _StreamClock:
    """Arrival times of offboard setpoints (for the >2 Hz rule and the failsafe)."""

    last_s: float | None = None
    previous_s: float | None = None
    count: int = 0

    def mark(self, now_s: float) -> None:
        if self.last_s is not None and now_s - self.last_s > _STREAM_RESTART_GAP_S:
            self.previous_s = None  # a new stream
        else:
            self.previous_s = self.last_s
        self.last_s = now_s
        self.count += 1


@dataclass
class AutopilotStats:
    """Counters for tests and logs."""

    setpoints_received: int = 0
    failsafes: int = 0
    commands_denied: int = 0
    vision_estimates: int = 0
    #: When the last offboard-loss failsafe fired (simulation time) [s].
    last_failsafe_s: float | None = None


class AutopilotCore:
    """The fake PX4 for one vehicle. Not thread-safe: call it from one thread."""

    def __init__(
        self,
        vehicle: SimVehicle,
        config: AutopilotConfig | None = None,
        *,
        now_s: float = 0.0,
    ) -> None:
        self.vehicle = vehicle
        self.config = config if config is not None else AutopilotConfig()
        self.stats = AutopilotStats()
        self._armed = False
        self._mode = FlightMode.HOLD
        self._faults: set[str] = set()
        self._stream = _StreamClock()
        self._last_vision_s: float | None = None
        self._offboard: OffboardCommand | None = None
        self._yaw_hold_rad = 0.0
        self._yaw_rate_last_s: float | None = None
        self._ramp: _Ramp | None = None
        #: HOLD, LAND, POSCTL in the air: when the stop began and its profile
        #: (:mod:`onboard.core.brake`); LAND descends over its horizontal part.
        self._brake: tuple[float, Brake] | None = None
        self._armed_at_s = now_s
        self._airborne_since_arm = False
        self._ground_since_s: float | None = None
        self._status: list[StatusText] = []
        self._battery_pct = self.config.battery_start_pct
        self._battery_last_s = now_s
        #: Starts at NONE, so a pack that boots low is announced on the first tick.
        self._battery_warning = BatteryWarning.NONE
        state = self.vehicle.state()
        self._home_m = np.array(state.position_m, dtype=float)
        self._yaw_hold_rad = _yaw_of(state)

    # --- read-only views -------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FlightMode:
        return self._mode

    @property
    def home_position_m(self) -> FloatArray:
        """Home (ENU): the position at boot, reset on every arming."""
        return self._home_m.copy()

    @property
    def last_setpoint_s(self) -> float | None:
        """When the last offboard setpoint arrived (None: never)."""
        return self._stream.last_s

    @property
    def offboard_command(self) -> OffboardCommand | None:
        """The last offboard setpoint received (applied only in OFFBOARD)."""
        return self._offboard

    @property
    def battery_remaining_pct(self) -> float:
        """Battery charge [%], 0..100 (as of the last :meth:`tick`)."""
        return self._battery_pct

    @property
    def battery_voltage_v(self) -> float:
        """Pack voltage [V] (:data:`BATTERY_CELLS` cells, :func:`cell_voltage_v`)."""
        return BATTERY_CELLS * cell_voltage_v(self._battery_pct)

    @property
    def battery_warning(self) -> BatteryWarning:
        return self._battery_warning

    def landed_state(self) -> LandedState:
        """PX4's land detector, from the simulator's ground contact and the mode."""
        state = self.vehicle.state()
        if state.on_ground:
            if self._armed and self._mode is FlightMode.TAKEOFF:
                return LandedState.TAKEOFF
            return LandedState.ON_GROUND
        if self._mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self._mode is FlightMode.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    def health(self, now_s: float) -> Health:
        """Sensor health and the pre-arm result (the SYS_STATUS bits)."""
        state = self.vehicle.state()
        finite = _finite(state)
        return Health(
            gyro_ok=finite and "gyro" not in self._faults,
            accel_ok=finite and "accel" not in self._faults,
            mag_ok=finite and "mag" not in self._faults,
            local_position_ok=finite
            and "position" not in self._faults
            and self._vision_fresh(now_s),
            armable=self._armed or self._arming_checks(now_s, state).accepted,
        )

    def vision_estimate(self, now_s: float) -> None:
        """An external-vision pose arrived (VISION_POSITION_ESTIMATE)."""
        self._last_vision_s = now_s
        self.stats.vision_estimates += 1

    def _vision_fresh(self, now_s: float) -> bool:
        timeout = self.config.vision_timeout_s
        if timeout <= 0:
            return True
        return self._last_vision_s is not None and now_s - self._last_vision_s <= timeout

    def offboard_available(self, now_s: float) -> bool:
        """True while setpoints stream faster than ``offboard_min_rate_hz``."""
        last, prev = self._stream.last_s, self._stream.previous_s
        if last is None:
            return False
        window = 1.0 / self.config.offboard_min_rate_hz
        if now_s - last > window:
            return False
        return prev is None or last - prev <= window

    def drain_status_texts(self) -> list[StatusText]:
        """Status texts produced since the last call (oldest first)."""
        out, self._status = self._status, []
        return out

    # --- configuration and fault injection ---------------------------------------------

    def reconfigure(self, **changes: object) -> None:
        """Replace config fields (validated), e.g. from a PARAM_SET."""
        self.config = replace(self.config, **changes)  # type: ignore[arg-type]

    def set_battery(
        self,
        now_s: float,
        *,
        remaining_pct: float | None = None,
        drain_pct_per_min: float | None = None,
    ) -> None:
        """Set the battery charge [%] and/or its drain while armed [%/min] (the
        ``battery`` simulator control); the warning level follows at once."""
        if remaining_pct is not None and not (
            math.isfinite(remaining_pct) and 0.0 <= remaining_pct <= 100.0
        ):
            raise ValueError(f"remaining_pct: must be in [0, 100], got {remaining_pct!r}")
        self._drain_battery(now_s)  # up to now at the old rate
        if drain_pct_per_min is not None:
            self.reconfigure(battery_drain_pct_per_min=float(drain_pct_per_min))
        if remaining_pct is not None:
            self._battery_pct = float(remaining_pct)
        self._update_battery_warning(now_s)

    def inject_fault(self, sensor: str, faulty: bool = True) -> None:
        """Mark a sensor (one of :data:`SENSORS`) faulty or healthy again."""
        if sensor not in SENSORS:
            raise ValueError(f"unknown sensor {sensor!r}; expected one of {SENSORS}")
        if faulty:
            self._faults.add(sensor)
        else:
            self._faults.discard(sensor)

    # --- commands ----------------------------------------------------------------------

    def arm(self, now_s: float, *, force: bool = False) -> Decision:
        """Arm the motors, unless unsafe (``force`` skips the pre-arm checks)."""
        if self._armed:
            return Decision(CommandResult.ACCEPTED, "already armed")
        state = self.vehicle.state()
        if not force:
            check = self._arming_checks(now_s, state)
            if not check.accepted:
                return self._deny(now_s, check.reason)
        self._drain_battery(now_s)
        self._armed = True
        self._armed_at_s = now_s
        self._airborne_since_arm = not state.on_ground
        self._ground_since_s = now_s if state.on_ground else None
        if state.on_ground and _finite(state):
            self._home_m = np.array(state.position_m, dtype=float)
        self.vehicle.set_armed(True)
        self._info(now_s, "Armed" + (" (forced)" if force else ""))
        self._apply_mode_setpoint(now_s, state)
        return Decision(CommandResult.ACCEPTED)

    def disarm(self, now_s: float, *, force: bool = False) -> Decision:
        """Cut the motors; in the air only with ``force`` (kill)."""
        if not self._armed:
            return Decision(CommandResult.ACCEPTED, "already disarmed")
        state = self.vehicle.state()
        if not state.on_ground and not force:
            return self._deny(now_s, "Disarming denied: vehicle in air")
        self._disarm(now_s, "Disarmed" + (" (kill)" if force and not state.on_ground else ""))
        return Decision(CommandResult.ACCEPTED)

    def set_mode(self, now_s: float, mode: FlightMode) -> Decision:
        """Switch mode (TAKEOFF and LAND use the default altitude / speed)."""
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(now_s)
        if mode is FlightMode.LAND:
            return self.land(now_s)
        if mode is FlightMode.HOLD:
            return self.hold(now_s)
        if mode is FlightMode.POSCTL:
            self._enter(now_s, FlightMode.POSCTL)
            return Decision(CommandResult.ACCEPTED)
        if not self.offboard_available(now_s):
            return self._deny(now_s, "Switching to Offboard denied: no setpoint stream > 2 Hz")
        if self._mode is not FlightMode.OFFBOARD:
            self._enter(now_s, FlightMode.OFFBOARD)
        return Decision(CommandResult.ACCEPTED)

    def rc_override(self, now_s: float) -> Decision:
        """The pilot moves the sticks: armed, not already in POSCTL and allowed in the
        current mode by COM_RC_OVERRIDE → POSCTL."""
        if not self._armed:
            return self._deny(now_s, "Stick input ignored: disarmed")
        bit = _RC_OVERRIDE_OFFBOARD if self._mode is FlightMode.OFFBOARD else _RC_OVERRIDE_AUTO
        if self._mode is not FlightMode.POSCTL and not self.config.rc_override_mask & bit:
            # PX4 ignores the sticks then; only the RC mode switch would change the mode
            return Decision(CommandResult.DENIED, "stick override not enabled in this mode")
        if self._mode is not FlightMode.POSCTL:
            self._enter(now_s, FlightMode.POSCTL)
            self._info(now_s, "Pilot took over using sticks")
        return Decision(CommandResult.ACCEPTED)

    def hold(self, now_s: float) -> Decision:
        """Position hold: in the air at the point the horizontal velocity brakes to."""
        self._enter(now_s, FlightMode.HOLD)
        return Decision(CommandResult.ACCEPTED)

    def takeoff(self, now_s: float, altitude_m: float | None = None) -> Decision:
        """Climb to ``altitude_m`` above home (default MIS_TAKEOFF_ALT), then hold."""
        if not self._armed:
            return self._deny(now_s, "Takeoff denied: disarmed")
        alt = self.config.takeoff_altitude_m if altitude_m is None else altitude_m
        if not (math.isfinite(alt) and alt > 0.0):
            return self._deny(now_s, f"Takeoff denied: bad altitude {alt!r}")
        state = self.vehicle.state()
        start = np.array(state.position_m, dtype=float)
        target_z = float(self._home_m[2]) + alt
        speed = math.copysign(self.config.takeoff_speed_mps, target_z - start[2])
        self._ramp = _Ramp(start, now_s, speed, target_z, _yaw_of(state))
        self._brake = None
        self._set_mode(now_s, FlightMode.TAKEOFF)
        self._apply_mode_setpoint(now_s, state)
        return Decision(CommandResult.ACCEPTED)

    def land(self, now_s: float) -> Decision:
        """Brake the horizontal velocity and descend over the stop point; disarm after
        touchdown."""
        if not self._armed:
            return self._deny(now_s, "Land denied: disarmed")
        state = self.vehicle.state()
        start = np.array(state.position_m, dtype=float)
        end_z = min(float(self._home_m[2]), float(start[2])) - _LAND_RAMP_OVERSHOOT_M
        self._ramp = _Ramp(start, now_s, -self.config.land_speed_mps, end_z, _yaw_of(state))
        self._brake = self._stop(now_s, state, horizontal=True)
        self._set_mode(now_s, FlightMode.LAND)
        self._apply_mode_setpoint(now_s, state)
        return Decision(CommandResult.ACCEPTED)

    def offboard_setpoint(self, now_s: float, command: OffboardCommand) -> None:
        """Record one streamed setpoint; track it if in OFFBOARD and armed."""
        self._stream.mark(now_s)
        self.stats.setpoints_received += 1
        self._offboard = command
        self._yaw_rate_last_s = now_s
        if command.setpoint.yaw_rad is not None:
            self._yaw_hold_rad = command.setpoint.yaw_rad
        if self._mode is FlightMode.OFFBOARD and self._armed:
            self.vehicle.set_setpoint(self._offboard_setpoint(now_s))

    # --- time --------------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Advance timers: battery, failsafe, ramps, land detector, auto-disarm. Call often
        (≥ 50 Hz)."""
        self._drain_battery(now_s)
        self._update_battery_warning(now_s)
        state = self.vehicle.state()
        if self._mode is FlightMode.OFFBOARD:
            last = self._stream.last_s
            if last is None or now_s - last > self.config.offboard_loss_timeout_s:
                self._offboard_lost(now_s)
            elif (
                self._armed
                and self._offboard is not None
                and self._offboard.yaw_rate_radps is not None
            ):
                self.vehicle.set_setpoint(self._offboard_setpoint(now_s))  # integrate yaw
        if not self._armed:
            return
        if state.on_ground:
            if self._ground_since_s is None:
                self._ground_since_s = now_s
        else:
            self._ground_since_s = None
            self._airborne_since_arm = True
        if self._mode in (FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.POSCTL) or (
            self._mode is FlightMode.HOLD and self._brake is not None
        ):
            self._apply_mode_setpoint(now_s, state)
            if self._mode is FlightMode.TAKEOFF:
                self._check_takeoff_done(now_s, state)
        self._check_auto_disarm(now_s)

    # --- internals ---------------------------------------------------------------------

    def _arming_checks(self, now_s: float, state: VehicleState) -> Decision:
        if not _finite(state):
            return Decision(CommandResult.DENIED, "Arming denied: no valid state estimate")
        if self._faults:
            names = ", ".join(sorted(self._faults))
            return Decision(CommandResult.DENIED, f"Arming denied: sensor fault ({names})")
        if not self._vision_fresh(now_s):
            return Decision(CommandResult.DENIED, "Arming denied: no local position (vision)")
        if not state.on_ground:
            return Decision(CommandResult.DENIED, "Arming denied: not landed")
        tilt = quat.tilt_rad(state.attitude)
        if tilt > self.config.max_arm_tilt_rad:
            return Decision(
                CommandResult.DENIED, f"Arming denied: tilted {math.degrees(tilt):.0f} deg"
            )
        if self._mode is FlightMode.OFFBOARD and not self.offboard_available(now_s):
            return Decision(CommandResult.DENIED, "Arming denied: offboard signal lost")
        if self._battery_level() >= BatteryWarning.CRITICAL:
            return Decision(CommandResult.DENIED, "Arming denied: Low battery")
        return Decision(CommandResult.ACCEPTED)

    def _drain_battery(self, now_s: float) -> None:
        """Drain the battery over [last call, ``now_s``] if armed all that time."""
        dt = now_s - self._battery_last_s
        if self._armed and dt > 0.0:
            drained = self.config.battery_drain_pct_per_min * dt / 60.0
            self._battery_pct = max(0.0, self._battery_pct - drained)
        self._battery_last_s = max(self._battery_last_s, now_s)

    def _battery_level(self) -> BatteryWarning:
        """The warning level of the charge now (PX4's battery library: strictly below)."""
        frac, cfg = self._battery_pct / 100.0, self.config
        if frac < cfg.battery_emergency_frac:
            return BatteryWarning.EMERGENCY
        if frac < cfg.battery_critical_frac:
            return BatteryWarning.CRITICAL
        if frac < cfg.battery_low_frac:
            return BatteryWarning.LOW
        return BatteryWarning.NONE

    def _update_battery_warning(self, now_s: float) -> None:
        """Armed, the warning only rises (as PX4's battery check); disarmed it follows the
        charge. Each rise sends PX4's notice for the new level once."""
        level = self._battery_level()
        if self._armed:
            level = max(level, self._battery_warning)
        if level > self._battery_warning:
            severity, text = _BATTERY_NOTICES[level]
            self._emit(now_s, severity, text)
            logger.warning("vehicle %d: %s (%.1f %%)", self.vehicle.index, text, self._battery_pct)
        self._battery_warning = level

    def _check_takeoff_done(self, now_s: float, state: VehicleState) -> None:
        ramp = self._ramp
        if ramp is None:
            return
        ramp_done = _ramp_z(ramp, now_s)[0] == ramp.end_z_m
        if ramp_done and abs(float(state.position_m[2]) - ramp.end_z_m) <= (
            self.config.takeoff_tolerance_m
        ):
            target = np.array([ramp.start_m[0], ramp.start_m[1], ramp.end_z_m])
            self._info(now_s, "Takeoff complete")
            self._set_mode(now_s, FlightMode.HOLD)
            self._ramp = None
            self.vehicle.set_setpoint(
                Setpoint(position_m=target, velocity_mps=np.zeros(3), yaw_rad=ramp.yaw_rad)
            )

    def _check_auto_disarm(self, now_s: float) -> None:
        if self._ground_since_s is None:
            return
        on_ground_s = now_s - self._ground_since_s
        cfg = self.config
        if self._airborne_since_arm:
            if 0.0 < cfg.land_disarm_delay_s <= on_ground_s:
                self._disarm(now_s, "Landing detected, disarmed")
        elif (
            self._mode is not FlightMode.TAKEOFF
            and 0.0 < cfg.preflight_disarm_s <= now_s - self._armed_at_s
        ):
            self._disarm(now_s, "Disarmed: no takeoff after arming")

    def _offboard_lost(self, now_s: float) -> None:
        if not self._armed:
            self._set_mode(now_s, FlightMode.HOLD)
            return
        self.stats.failsafes += 1
        self.stats.last_failsafe_s = now_s
        action = self.config.offboard_loss_action
        self._emit(now_s, Severity.CRITICAL, f"Failsafe: offboard signal lost, {action}")
        logger.warning("vehicle %d: offboard signal lost -> %s", self.vehicle.index, action)
        if action == "land":
            self.land(now_s)
        else:
            self.hold(now_s)

    def _enter(self, now_s: float, mode: FlightMode) -> None:
        self._ramp = None
        state = self.vehicle.state()
        self._brake = None
        if mode in (FlightMode.HOLD, FlightMode.POSCTL):
            self._brake = self._stop(now_s, state, horizontal=mode is FlightMode.HOLD)
            self._yaw_hold_rad = _yaw_of(state)
        self._set_mode(now_s, mode)
        self._apply_mode_setpoint(now_s, state)

    def _stop(
        self, now_s: float, state: VehicleState, *, horizontal: bool
    ) -> tuple[float, Brake] | None:
        """The stop a mode brakes along from ``state``: its whole velocity, or only the
        horizontal part (PX4's pre-projected stop point); ``None`` on the ground or
        without a finite state (the mode then holds the current position)."""
        if state.on_ground or not _finite(state):
            return None
        v = np.array(state.velocity_mps, dtype=float)
        if horizontal:
            v[2] = 0.0
        return now_s, Brake.start(state.position_m, v, self.config.brake_mps2)

    def _set_mode(self, now_s: float, mode: FlightMode) -> None:
        if mode is not self._mode:
            logger.info("vehicle %d: mode %s -> %s", self.vehicle.index, self._mode, mode)
            self._mode = mode

    def _apply_mode_setpoint(self, now_s: float, state: VehicleState) -> None:
        """Issue the setpoint of the current mode (only when armed)."""
        if not self._armed:
            return
        if self._mode is FlightMode.OFFBOARD:
            if self._offboard is not None:
                self.vehicle.set_setpoint(self._offboard_setpoint(now_s))
        elif self._ramp is not None:
            ramp = self._ramp
            z, vz, az = _ramp_z(ramp, now_s)
            p, v, a = self._braked(now_s, ramp.start_m)
            self.vehicle.set_setpoint(
                Setpoint(
                    position_m=np.array([p[0], p[1], z]),
                    velocity_mps=np.array([v[0], v[1], vz]),
                    acceleration_mps2=np.array([a[0], a[1], az]),
                    yaw_rad=ramp.yaw_rad,
                )
            )
        elif self._mode in (FlightMode.HOLD, FlightMode.POSCTL):
            if self._brake is None:  # on the ground: hold here, facing as it stands
                self._yaw_hold_rad = _yaw_of(state)
            p, v, a = self._braked(now_s, state.position_m)
            if state.on_ground and (self._mode is FlightMode.HOLD or not self._airborne_since_arm):
                p = np.array(p, dtype=float)
                p[2] -= _GROUND_PRESS_M  # stay landed: press below the ground (PX4's landed idle)
            self.vehicle.set_setpoint(
                Setpoint(
                    position_m=p, velocity_mps=v, acceleration_mps2=a, yaw_rad=self._yaw_hold_rad
                )
            )

    def _braked(self, now_s: float, here_m: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The stop's setpoint (p, v, a) now; without a stop, ``here_m`` at rest."""
        if self._brake is None:
            return np.array(here_m, dtype=float), np.zeros(3), np.zeros(3)
        t0, brake = self._brake
        return brake.sample(now_s - t0)

    def _offboard_setpoint(self, now_s: float) -> Setpoint:
        command = self._offboard
        assert command is not None
        sp = command.setpoint
        if sp.yaw_rad is not None:
            return sp
        if command.yaw_rate_radps is not None and self._yaw_rate_last_s is not None:
            dt = max(0.0, now_s - self._yaw_rate_last_s)
            self._yaw_hold_rad = _wrap(self._yaw_hold_rad + command.yaw_rate_radps * dt)
            self._yaw_rate_last_s = now_s
        return replace(sp, yaw_rad=self._yaw_hold_rad)

    def _disarm(self, now_s: float, text: str) -> None:
        self._drain_battery(now_s)
        self._armed = False
        self._ramp = None
        self._brake = None
        self._ground_since_s = None
        self.vehicle.set_armed(False)
        if self._mode in (FlightMode.TAKEOFF, FlightMode.LAND):
            self._set_mode(now_s, FlightMode.HOLD)
        self._info(now_s, text)

    def _deny(self, now_s: float, reason: str) -> Decision:
        self.stats.commands_denied += 1
        self._emit(now_s, Severity.WARNING, reason)
        logger.info("vehicle %d: %s", self.vehicle.index, reason)
        return Decision(CommandResult.DENIED, reason)

    def _info(self, now_s: float, text: str) -> None:
        self._emit(now_s, Severity.INFO, text)
        logger.info("vehicle %d: %s", self.vehicle.index, text)

    def _emit(self, now_s: float, severity: Severity, text: str) -> None:
        self._status.append(StatusText(now_s, severity, text))
        if len(self._status) > 64:  # nobody is draining: keep the newest
            del self._status[0]


def _ramp_z(ramp: _Ramp, now_s: float) -> tuple[float, float, float]:
    """Height, vertical speed and acceleration of a trapezoidal-velocity ramp at ``now_s``.

    Accelerates at ``_RAMP_ACCEL_MPS2`` to ``|speed_mps|``, cruises, and
    decelerates to stop exactly at ``end_z_m`` (a triangle if too short).
    """
    z0 = float(ramp.start_m[2])
    distance = abs(ramp.end_z_m - z0)
    sign = 1.0 if ramp.end_z_m >= z0 else -1.0
    v, a = abs(ramp.speed_mps), _RAMP_ACCEL_MPS2
    t = max(0.0, now_s - ramp.start_s)
    if distance <= v * v / a:  # never reaches cruise speed
        v = math.sqrt(distance * a)
    t_acc = v / a
    t_cruise = (distance - v * t_acc) / v if v > 0 else 0.0
    if t < t_acc:
        s, speed, acc = 0.5 * a * t * t, a * t, a
    elif t < t_acc + t_cruise:
        s, speed, acc = 0.5 * v * t_acc + v * (t - t_acc), v, 0.0
    elif t < 2 * t_acc + t_cruise:
        td = 2 * t_acc + t_cruise - t
        s, speed, acc = distance - 0.5 * a * td * td, a * td, -a
    else:
        s, speed, acc = distance, 0.0, 0.0
    return z0 + sign * s, sign * speed, sign * acc


def _finite(state: VehicleState) -> bool:
    return bool(
        np.all(np.isfinite(state.position_m))
        and np.all(np.isfinite(state.velocity_mps))
        and np.all(np.isfinite(state.attitude))
    )


def _yaw_of(state: VehicleState) -> float:
    w, x, y, z = (float(c) for c in state.attitude)
    if not all(math.isfinite(c) for c in (w, x, y, z)):
        return 0.0
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


__all__ = [
    "BATTERY_CELLS",
    "CELL_EMPTY_V",
    "CELL_FULL_V",
    "SENSORS",
    "AutopilotConfig",
    "AutopilotCore",
    "AutopilotStats",
    "BatteryWarning",
    "CommandResult",
    "Decision",
    "FlightMode",
    "Health",
    "LandedState",
    "OffboardCommand",
    "OffboardLossAction",
    "Severity",
    "StatusText",
    "cell_voltage_v",
]
