"""The SITL autopilot's side of the frame boundary.

The conversions themselves are :mod:`onboard.core.frames` (one place for the whole
project); this module adds what only the simulated autopilot needs: whole
vehicle states and setpoints, and the local-NED ↔ geodetic map used for
GLOBAL_POSITION_INT / HOME_POSITION (a local tangent-plane approximation around
a fixed home, accurate to well below a millimetre over the few tens of metres
of an indoor arena).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from onboard.core.frames import (
    FloatArray,
    enu_to_ned,
    euler_from_quat,
    flu_to_frd,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    yaw_ned_to_enu,
)
from sitl.plants.vehicle import Setpoint, VehicleState

#: WGS-84 equatorial radius [m]; used for the local tangent-plane projection.
EARTH_RADIUS_M = 6_378_137.0


# --- whole messages ----------------------------------------------------------------


@dataclass(frozen=True)
class NedState:
    """A :class:`~sitl.plants.vehicle.VehicleState` as MAVLink reports it (NED / FRD)."""

    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    attitude_ned_frd: FloatArray  # [w, x, y, z], FRD → NED
    rates_frd_radps: FloatArray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float  # NED heading


def state_to_ned(state: VehicleState) -> NedState:
    """Convert a simulator state to the NED/FRD quantities of the telemetry messages."""
    q = quat_enu_flu_to_ned_frd(state.attitude)
    roll, pitch, yaw = euler_from_quat(q)
    return NedState(
        position_ned_m=enu_to_ned(state.position_m),
        velocity_ned_mps=enu_to_ned(state.velocity_mps),
        attitude_ned_frd=q,
        rates_frd_radps=flu_to_frd(state.body_rates_radps),
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=yaw,
    )


def setpoint_from_ned(
    position_ned_m: ArrayLike | None = None,
    velocity_ned_mps: ArrayLike | None = None,
    acceleration_ned_mps2: ArrayLike | None = None,
    yaw_ned_rad: float | None = None,
) -> Setpoint:
    """Build an ENU :class:`~sitl.plants.vehicle.Setpoint` from NED parts (None = not given)."""
    return Setpoint(
        position_m=None if position_ned_m is None else ned_to_enu(position_ned_m),
        velocity_mps=None if velocity_ned_mps is None else ned_to_enu(velocity_ned_mps),
        acceleration_mps2=(
            None if acceleration_ned_mps2 is None else ned_to_enu(acceleration_ned_mps2)
        ),
        yaw_rad=None if yaw_ned_rad is None else yaw_ned_to_enu(yaw_ned_rad),
    )


# --- geodetic ------------------------------------------------------------------------


@dataclass(frozen=True)
class GeodeticOrigin:
    """Where local NED (0, 0, 0) is on the Earth. Default: PX4 SITL's home (Zürich)."""

    latitude_deg: float = 47.397742
    longitude_deg: float = 8.545594
    altitude_amsl_m: float = 488.0


def ned_to_geodetic(
    position_ned_m: ArrayLike, origin: GeodeticOrigin
) -> tuple[float, float, float]:
    """Local NED → (latitude_deg, longitude_deg, altitude_amsl_m), tangent-plane approximation."""
    n, e, d = (float(c) for c in np.asarray(position_ned_m, dtype=float))
    lat0 = math.radians(origin.latitude_deg)
    lat = origin.latitude_deg + math.degrees(n / EARTH_RADIUS_M)
    lon = origin.longitude_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(lat0)))
    return lat, lon, origin.altitude_amsl_m - d


def geodetic_to_ned(
    latitude_deg: float, longitude_deg: float, altitude_amsl_m: float, origin: GeodeticOrigin
) -> FloatArray:
    """Inverse of :func:`ned_to_geodetic`."""
    lat0 = math.radians(origin.latitude_deg)
    n = math.radians(latitude_deg - origin.latitude_deg) * EARTH_RADIUS_M
    e = math.radians(longitude_deg - origin.longitude_deg) * EARTH_RADIUS_M * math.cos(lat0)
    return np.array([n, e, origin.altitude_amsl_m - altitude_amsl_m])
