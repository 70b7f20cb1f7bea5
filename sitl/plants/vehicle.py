"""The boundary between a simulated drone and its autopilot logic.

The MuJoCo world (``sitl.plants.world``) implements :class:`SimVehicle` for each drone;
the fake PX4 autopilot (``sitl.px4``) drives it. Everything here is ENU/FLU and
SI (docs/design.md §2); NED conversion happens only in the MAVLink adapter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VehicleState:
    """Ground-truth state of one drone at simulation time ``t_s``."""

    t_s: float
    position_m: FloatArray  # world ENU
    velocity_mps: FloatArray  # world ENU
    attitude: FloatArray  # quaternion [w, x, y, z], body FLU -> world ENU
    body_rates_radps: FloatArray  # body FLU
    on_ground: bool


@dataclass(frozen=True)
class Setpoint:
    """A trajectory setpoint for the low-level controller (any part may be None).

    Mirrors PX4's trajectory setpoint: position, velocity and acceleration
    feed-forward in world ENU, plus yaw (ENU, rad). Missing parts are not
    tracked (e.g. velocity-only control holds no position).
    """

    position_m: FloatArray | None = None
    velocity_mps: FloatArray | None = None
    acceleration_mps2: FloatArray | None = None
    yaw_rad: float | None = None


class SimVehicle(Protocol):
    """What an autopilot needs from a simulated drone."""

    @property
    def index(self) -> int: ...

    def state(self) -> VehicleState: ...

    def set_armed(self, armed: bool) -> None:
        """Spin the motors up (armed) or cut them (disarmed)."""

    def set_setpoint(self, setpoint: Setpoint) -> None:
        """Track this setpoint with the low-level controller until replaced."""
