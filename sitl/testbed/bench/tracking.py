"""``flycrane-sitl bench tracking``: figures of the drones' low-level controller.

(a) Circle: one drone without load (:class:`~sitl.plants.world.SoloDrone`, the
    airframe of robot 0 of the paper's team) takes off to the start of a
    1.3 m-radius circle at 1.5 m altitude, then follows the circle from
    position + velocity + acceleration setpoints, streamed at the low-level
    rate (250 Hz). The angular speed ramps up smoothly over ``ramp_s`` (not
    scored); the position error against the reference at the current time is
    scored over the following laps at 1.5 m/s: ``circle_rms_pos_m``.
(b) Lift: the paper's three drones lift the load with plain position setpoints
    (:meth:`~sitl.plants.lockstep.Lockstep.lift`) to 1.0 m and hold their last
    setpoints. ``lift_settle_s`` is the time from the start of the hold until
    the load's speed stays below 2 cm/s; ``lift_all_cables_taut`` tells
    whether every cable stayed taut (tension > 0) at every sample of the hold.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from onboard.config import regular_team
from sitl.plants.lockstep import LIFT_CLIMB_S, LIFT_HEIGHT_M, LIFT_TAUTEN_S, Lockstep
from sitl.plants.lowlevel import team_airframes
from sitl.plants.vehicle import Setpoint
from sitl.plants.world import SoloDrone, World

FloatArray = NDArray[np.float64]

CIRCLE_RADIUS_M = 1.3
CIRCLE_SPEED_MPS = 1.5
CIRCLE_ALTITUDE_M = 1.5
#: The load counts as settled below this speed [m/s].
SETTLE_SPEED_MPS = 0.02
#: Sampling period of the lift hold [s].
HOLD_SAMPLE_S = 0.02


@dataclass(frozen=True)
class CircleResult:
    circle_rms_pos_m: float
    circle_max_pos_m: float
    circle_scored_s: float
    circle_setpoint_rate_hz: float


@dataclass(frozen=True)
class LiftResult:
    lift_settle_s: float
    lift_all_cables_taut: bool
    lift_min_cable_length_ratio: float
    lift_max_cable_stretch_m: float
    lift_min_tension_n: float
    lift_height_error_m: float
    lift_duration_s: float
    lift_hold_s: float


class CircleReference:
    """Circle in the horizontal plane whose angular speed ramps up smoothly.

    θ̇(t) = ω s(t / T_ramp) with the smoothstep s(x) = 3x² − 2x³ (then constant ω).
    """

    def __init__(
        self, center: FloatArray, radius_m: float, speed_mps: float, ramp_s: float
    ) -> None:
        self.center = np.asarray(center, dtype=float)
        self.radius = radius_m
        self.omega = speed_mps / radius_m
        self.ramp_s = ramp_s

    def angle(self, t: float) -> tuple[float, float, float]:
        """θ, θ̇, θ̈ at time ``t`` ≥ 0."""
        w, T = self.omega, self.ramp_s
        if t < T:
            x = t / T
            return w * T * (x**3 - 0.5 * x**4), w * (3 * x * x - 2 * x**3), w / T * 6 * x * (1 - x)
        return w * T * 0.5 + w * (t - T), w, 0.0

    def sample(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at ``t``."""
        th, thd, thdd = self.angle(t)
        c, s = math.cos(th), math.sin(th)
        radial = np.array([c, s, 0.0])
        tangent = np.array([-s, c, 0.0])
        r = self.radius
        return (
            self.center + r * radial,
            r * thd * tangent,
            r * thdd * tangent - r * thd * thd * radial,
        )


def circle_tracking(
    *,
    laps: float = 2.0,
    ramp_s: float = 4.0,
    takeoff_s: float = 6.0,
    radius_m: float = CIRCLE_RADIUS_M,
    speed_mps: float = CIRCLE_SPEED_MPS,
) -> CircleResult:
    """Figure (a): position RMS of one unloaded drone on the circle."""
    airframe = team_airframes(regular_team(3))[0]
    sim = SoloDrone(airframe)
    vehicle = sim.vehicles[0]
    ref = CircleReference(
        np.array([-radius_m, 0.0, CIRCLE_ALTITUDE_M]), radius_m, speed_mps, ramp_s
    )
    vehicle.set_armed(True)
    vehicle.set_setpoint(Setpoint(position_m=ref.sample(0.0)[0], yaw_rad=0.0))
    sim.step_to(takeoff_s)
    t0 = sim.time_s
    dt = sim.lowlevel_dt_s
    scored_s = laps * 2.0 * math.pi / ref.omega
    n = sim.steps_for(dt)
    errors: list[float] = []
    while sim.time_s - t0 < ramp_s + scored_s - 1e-9:
        p, v, a = ref.sample(sim.time_s - t0)
        vehicle.set_setpoint(
            Setpoint(position_m=p, velocity_mps=v, acceleration_mps2=a, yaw_rad=0.0)
        )
        sim.step(n)
        t = sim.time_s - t0
        if t > ramp_s:
            errors.append(float(np.linalg.norm(vehicle.state().position_m - ref.sample(t)[0])))
    e = np.asarray(errors)
    return CircleResult(
        circle_rms_pos_m=float(np.sqrt(np.mean(e * e))),
        circle_max_pos_m=float(np.max(e)),
        circle_scored_s=scored_s,
        circle_setpoint_rate_hz=1.0 / dt,
    )


def lift_settling(
    *,
    hold_s: float = 10.0,
    height_m: float = LIFT_HEIGHT_M,
    tauten_s: float = LIFT_TAUTEN_S,
    climb_s: float = LIFT_CLIMB_S,
    n_robots: int = 3,
    seed: int = 0,
) -> LiftResult:
    """Figure (b): lift with plain position setpoints, then watch the hold."""
    plant = Lockstep(World(regular_team(n_robots, name="lift"), seed=seed))
    plan = plant.lift(height_m, tauten_s=tauten_s, climb_s=climb_s)
    t_hold = plant.time_s
    speeds: list[float] = []
    all_taut = True
    min_ratio = math.inf
    max_stretch = -math.inf
    min_tension = math.inf
    for _ in range(round(hold_s / HOLD_SAMPLE_S)):
        plant.step(HOLD_SAMPLE_S)
        truth = plant.truth()
        speeds.append(float(np.linalg.norm(truth.load_velocity_mps)))
        all_taut = all_taut and bool(truth.cable_taut.all())
        ratio = truth.cable_lengths_m / truth.cable_rest_lengths_m
        min_ratio = min(min_ratio, float(ratio.min()))
        max_stretch = max(
            max_stretch, float((truth.cable_lengths_m - truth.cable_rest_lengths_m).max())
        )
        min_tension = min(min_tension, float(truth.cable_tensions_n.min()))
    fast = np.flatnonzero(np.asarray(speeds) >= SETTLE_SPEED_MPS)
    settle = 0.0 if len(fast) == 0 else float(fast[-1] + 1) * HOLD_SAMPLE_S
    if len(fast) and fast[-1] == len(speeds) - 1:
        settle = math.inf  # never settled within the hold
    p_load, _ = plant.load_pose()
    return LiftResult(
        lift_settle_s=settle,
        lift_all_cables_taut=all_taut,
        lift_min_cable_length_ratio=min_ratio,
        lift_max_cable_stretch_m=max_stretch,
        lift_min_tension_n=min_tension,
        lift_height_error_m=float(abs(p_load[2] - height_m)),
        lift_duration_s=plan.duration_s,
        lift_hold_s=plant.time_s - t_hold,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; prints the figures and optionally writes JSON."""
    parser = argparse.ArgumentParser(prog="flycrane-sitl bench tracking", description=__doc__)
    parser.add_argument("--laps", type=float, default=2.0, help="scored circle laps")
    parser.add_argument("--hold-s", type=float, default=10.0, help="observed hold after lift")
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = parser.parse_args(list(argv) if argv is not None else None)
    circle = circle_tracking(laps=args.laps)
    lift = lift_settling(hold_s=args.hold_s)
    doc: dict[str, object] = {**asdict(circle), **asdict(lift)}
    if not math.isfinite(lift.lift_settle_s):
        doc["lift_settle_s"] = None  # did not settle within the hold
    print(
        f"circle: r={CIRCLE_RADIUS_M} m at {CIRCLE_SPEED_MPS} m/s, pos+vel+acc setpoints at "
        f"{circle.circle_setpoint_rate_hz:.0f} Hz: RMS {100 * circle.circle_rms_pos_m:.2f} cm, "
        f"max {100 * circle.circle_max_pos_m:.2f} cm over {circle.circle_scored_s:.1f} s"
    )
    print(
        f"lift:   settled (|v| < {100 * SETTLE_SPEED_MPS:.0f} cm/s) "
        f"{lift.lift_settle_s:.2f} s after a {lift.lift_duration_s:.1f} s lift; "
        f"all cables taut: {lift.lift_all_cables_taut}; "
        f"min length ratio {lift.lift_min_cable_length_ratio:.6f}, "
        f"max stretch {1000 * lift.lift_max_cable_stretch_m:.3f} mm, "
        f"min tension {lift.lift_min_tension_n:.3f} N"
    )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
            fh.write("\n")
    return 0
