"""MuJoCo world of a Fly-Crane team, generated from the team configuration (docs/design.md §9).

* N quadrotors: free bodies with the configured mass, a 0.45 m-class inertia,
  four rotor sites each driven by a thrust actuator (``ctrlrange`` [0, T_max],
  first-order motor lag via ``dyntype="filterexact"``, rotor drag torque via
  the site transmission's yaw gear), landing feet for ground contact.
* The load: a free rigid thin plate with the configured mass and inertia.
* Two cables per robot: spatial tendons from the drone's centre site to the
  load's attachment site, ``limited`` to [0, l]. MuJoCo imposes a tendon
  limit as a unilateral constraint that is active only when the length
  exceeds l, so a cable pulls when stretched and is slack otherwise (massless,
  no compression). Its softness comes from ``solreflimit``/``solimplimit``:
  we use a 4 ms critically-damped reference (≥ 2 × the 1 ms physics step, the
  ``refsafe`` floor) and impedance 0.95–0.99, which keeps the stretch under
  hover load well below a millimetre while staying stable at 1 kHz.
* A ground plane; optional wind (constant + Gauss-Markov gusts, seeded) as
  quadratic drag in the relative air velocity, applied via ``xfrc_applied``;
  optional deliberate :class:`Mismatch` between the configured and simulated
  team (never seen by the controllers).

:class:`World` steps the physics and runs one
:class:`~sitl.plants.lowlevel.LowLevelController` per drone at its own rate (a whole
number of physics steps); autopilots drive it through :attr:`World.vehicles`
(:class:`~sitl.plants.vehicle.SimVehicle`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.config import RobotConfig, TeamConfig, Vec3
from onboard.core import quaternion as quat
from onboard.core.model import robot_positions, team_circles
from sitl.plants.lowlevel import Airframe, Gains, LowLevelController, team_airframes
from sitl.plants.vehicle import Setpoint, VehicleState

FloatArray = NDArray[np.float64]

#: Cable limit constraint: time constant [s], damping ratio; impedance (dmin, dmax, width).
CABLE_SOLREF = (0.004, 1.0)
CABLE_SOLIMP = (0.95, 0.99, 0.001)
#: Drone geometry [m]: landing-foot offset below the centre and foot radius.
FOOT_DROP_M = 0.08
FOOT_RADIUS_M = 0.012
#: Centre height of a drone resting on flat ground [m].
DRONE_REST_HEIGHT_M = FOOT_DROP_M + FOOT_RADIUS_M
#: Load plate half thickness [m]; its centre rests this high on the ground.
PLATE_HALF_THICKNESS_M = 0.01
#: A drone whose centre is below rest height + this is reported on the ground [m].
ON_GROUND_TOLERANCE_M = 0.02
#: A cable carrying more than this is reported taut [N].
TAUT_TENSION_N = 1e-3
#: MuJoCo's constraint type of a tendon limit (the cables), as a plain int.
_LIMIT_TENDON = int(mujoco.mjtConstraint.mjCNSTR_LIMIT_TENDON)
#: Initial cable length used at most, as a fraction of the cable length.
INITIAL_SLACK_FRACTION = 0.85


def physics_timestep_for(rate_hz: float, max_timestep_s: float = 0.001) -> float:
    """Largest physics step ≤ ``max_timestep_s`` that divides the period 1/``rate_hz``.

    E.g. 30 Hz control → 1/1020 s, so that every control step is 34 physics steps.
    """
    if rate_hz <= 0 or max_timestep_s <= 0:
        raise ValueError("rate_hz and max_timestep_s must be > 0")
    period = 1.0 / rate_hz
    return period / math.ceil(period / max_timestep_s - 1e-9)


@dataclass(frozen=True)
class Wind:
    """Wind: constant mean plus first-order Gauss-Markov gusts (per axis).

    The force on a body is ``c |u| u`` with u the air velocity relative to the
    body and c the body's drag coefficient [kg/m] (½ ρ C_d A).
    """

    mean_mps: Vec3 = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    gust_time_constant_s: float = 2.0
    drone_drag_coeff_kgpm: float = 0.05
    load_drag_coeff_kgpm: float = 0.02


@dataclass(frozen=True)
class Mismatch:
    """Deliberate differences between the configured team and the simulated one.

    Used only to build the simulated world; controllers keep the nominal
    configuration. Empty tuples mean "no offset".
    """

    load_mass_scale: float = 1.0
    robot_mass_scale: float = 1.0
    #: Per robot, a mass scale on top of ``robot_mass_scale`` (empty: none).
    robot_mass_scales: tuple[float, ...] = ()
    #: Per robot (l_i1, l_i2) offsets added to the cable lengths [m].
    cable_length_offsets_m: tuple[tuple[float, float], ...] = ()
    #: Per robot (ΔB_i1, ΔB_i2) added to the attachment points (load frame) [m].
    attach_point_errors_m: tuple[tuple[Vec3, Vec3], ...] = ()
    #: Per robot, the thrust each of its four rotors gives per commanded newton (a
    #: worn propeller, a weaker motor; empty: 1). The controllers do not know them.
    rotor_thrust_scales: tuple[tuple[float, float, float, float], ...] = ()

    @classmethod
    def random(
        cls,
        team: TeamConfig,
        rng: np.random.Generator,
        *,
        mass_rel_std: float = 0.05,
        cable_std_m: float = 0.01,
        attach_std_m: float = 0.005,
    ) -> Mismatch:
        """A random mismatch (Gaussian, seeded through ``rng``) for robustness runs."""
        n = team.n_robots
        lengths = rng.normal(0.0, cable_std_m, size=(n, 2))
        attach = rng.normal(0.0, attach_std_m, size=(n, 2, 3))
        return cls(
            load_mass_scale=float(1.0 + rng.normal(0.0, mass_rel_std)),
            robot_mass_scale=float(1.0 + rng.normal(0.0, mass_rel_std)),
            cable_length_offsets_m=tuple((float(a), float(b)) for a, b in lengths),
            attach_point_errors_m=tuple((_vec3(a[0]), _vec3(a[1])) for a in attach),
        )

    def apply(self, team: TeamConfig) -> TeamConfig:
        """The team as simulated: ``team`` with this mismatch applied."""
        n = team.n_robots
        for name, value in (
            ("cable_length_offsets_m", self.cable_length_offsets_m),
            ("attach_point_errors_m", self.attach_point_errors_m),
            ("robot_mass_scales", self.robot_mass_scales),
            ("rotor_thrust_scales", self.rotor_thrust_scales),
        ):
            if value and len(value) != n:
                raise ValueError(f"mismatch.{name}: expected {n} entries, got {len(value)}")
        scales = [self.load_mass_scale, self.robot_mass_scale, *self.robot_mass_scales]
        scales += [x for rotors in self.rotor_thrust_scales for x in rotors]
        if not all(math.isfinite(x) and x > 0 for x in scales):
            raise ValueError("mismatch: mass and thrust scales must be finite and > 0")
        robots = []
        for i, r in enumerate(team.robots):
            lengths = r.cable_lengths_m
            if self.cable_length_offsets_m:
                d = self.cable_length_offsets_m[i]
                lengths = (lengths[0] + d[0], lengths[1] + d[1])
            attach = r.attach_points_m
            if self.attach_point_errors_m:
                e = self.attach_point_errors_m[i]
                attach = (_add3(attach[0], e[0]), _add3(attach[1], e[1]))
            own = self.robot_mass_scales[i] if self.robot_mass_scales else 1.0
            robots.append(
                replace(
                    r,
                    cable_lengths_m=lengths,
                    attach_points_m=attach,
                    mass_kg=r.mass_kg * self.robot_mass_scale * own,
                )
            )
        load = replace(team.load, mass_kg=team.load.mass_kg * self.load_mass_scale)
        return replace(team, robots=tuple(robots), load=load)


def _vec3(a: NDArray[np.float64]) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))


def _add3(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@dataclass(frozen=True)
class InitialLayout:
    """Where everything starts: the load resting on the ground, drones landed."""

    load_position_m: FloatArray
    drone_positions_m: FloatArray  # (N, 3)
    drone_yaw_rad: FloatArray  # (N,)


def initial_layout(team: TeamConfig, simulated: TeamConfig | None = None) -> InitialLayout:
    """Load on the ground at ``team.load.initial_position_m`` (xy), drones landed below
    their nominal positions (team's nominal cable angle), pulled towards the load
    where needed so both cables of the *simulated* team stay slack.
    """
    sim = simulated or team
    x0, y0, _ = team.load.initial_position_m
    p_load = np.array([x0, y0, PLATE_HALF_THICKNESS_M])
    alpha = np.full(team.n_robots, team.controller.alpha_nominal_rad)
    circles = team_circles(team)
    nominal = robot_positions(circles, p_load, quat.IDENTITY, alpha)
    drones = np.zeros((team.n_robots, 3))
    for i, robot in enumerate(sim.robots):
        centre = p_load[:2] + circles[i].center[:2]
        for k in range(21):
            xy = nominal[i, :2] + (k / 20.0) * (centre - nominal[i, :2])
            pos = np.array([xy[0], xy[1], DRONE_REST_HEIGHT_M])
            if _cables_slack(robot, p_load, pos):
                break
        else:
            raise ValueError(f"robots[{i}]: cannot land the drone with slack cables")
        drones[i] = pos
    return InitialLayout(p_load, drones, np.zeros(team.n_robots))


def _cables_slack(robot: RobotConfig, p_load: FloatArray, p_drone: FloatArray) -> bool:
    for b, length in zip(robot.attach_points_m, robot.cable_lengths_m, strict=True):
        if (
            float(np.linalg.norm(p_load + np.asarray(b) - p_drone))
            > INITIAL_SLACK_FRACTION * length
        ):
            return False
    return True


def _fmt(values: Iterable[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def realizable_inertia(inertia: Vec3) -> Vec3:
    """Principal moments clamped to the triangle inequality MuJoCo enforces.

    A thin plate sits exactly on the bound I_z = I_x + I_y; rounding in the
    config can put it a hair beyond. Each moment is clamped to just below the
    sum of the other two (a relative change of at most 1e-12 for such inputs).
    """
    a, b, c = (float(x) for x in inertia)
    k = 1.0 - 1e-12
    return (min(a, (b + c) * k), min(b, (a + c) * k), min(c, (a + b) * k))


def build_mjcf(
    team: TeamConfig,
    *,
    mismatch: Mismatch | None = None,
    wind: Wind | None = None,
    timestep_s: float = 0.001,
) -> str:
    """MJCF text of the simulated world for ``team`` (with ``mismatch`` applied).

    Names: bodies ``uav<i>`` and ``load``; sites ``uav<i>_hook``,
    ``load_attach_<i>_<k>``; tendons ``cable_<i>_<k>``; actuators
    ``uav<i>_rotor<j>``. The wind's mean is recorded in ``<option wind>``,
    which is inert here (fluid density 0): :class:`World` applies wind forces.
    """
    sim = mismatch.apply(team) if mismatch is not None else team
    airframes = team_airframes(team)
    layout = initial_layout(team, sim)
    wind_mean = wind.mean_mps if wind is not None else (0.0, 0.0, 0.0)
    out = _header(f"flycrane_{team.name}", timestep_s, wind_mean)
    out += _load_body(sim, layout.load_position_m)
    for i, (robot, af) in enumerate(zip(sim.robots, airframes, strict=True)):
        af_sim = replace(af, mass_kg=robot.mass_kg)
        out += _drone_body(i, af_sim, layout.drone_positions_m[i], float(layout.drone_yaw_rad[i]))
    out.append("  </worldbody>")
    out.append("  <tendon>")
    for i, robot in enumerate(sim.robots):
        for k, length in enumerate(robot.cable_lengths_m):
            out.append(
                f'    <spatial name="cable_{i}_{k}" limited="true" range="0 {length!r}"'
                f' solreflimit="{_fmt(CABLE_SOLREF)}" solimplimit="{_fmt(CABLE_SOLIMP)}"'
                ' width="0.004" rgba="0.9 0.9 0.2 1">'
            )
            out.append(f'      <site site="uav{i}_hook"/><site site="load_attach_{i}_{k}"/>')
            out.append("    </spatial>")
    out.append("  </tendon>")
    gains = mismatch.rotor_thrust_scales if mismatch is not None else ()
    out += _actuators(airframes, gains)
    out.append("</mujoco>")
    return "\n".join(out) + "\n"


def _header(name: str, timestep_s: float, wind_mean: Vec3) -> list[str]:
    if timestep_s <= 0:
        raise ValueError(f"timestep_s must be > 0, got {timestep_s}")
    return [
        f'<mujoco model="{name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{timestep_s!r}" gravity="0 0 -9.81" integrator="implicitfast"'
        f' wind="{_fmt(wind_mean)}"/>',
        "  <default>",
        '    <geom contype="1" conaffinity="0" friction="0.8 0.02 0.001"/>',
        '    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>',
        "  </default>",
        "  <worldbody>",
        '    <light pos="0 0 6" dir="0 0 -1" directional="true"/>',
        '    <geom name="ground" type="plane" size="0 0 0.05" contype="1" conaffinity="1"'
        ' rgba="0.55 0.6 0.55 1"/>',
    ]


def _actuators(airframes: list[Airframe], gains: Sequence[Sequence[float]] = ()) -> list[str]:
    """Rotor j of drone i: thrust = gain · (lagged command), gain ``gains[i][j]`` (1)."""
    out = ["  <actuator>"]
    for i, af in enumerate(airframes):
        for j in range(4):
            yaw_gear = af.yaw_sign[j] * af.yaw_moment_coeff_m
            gain = gains[i][j] if gains else 1.0
            out.append(
                f'    <general name="uav{i}_rotor{j}" site="uav{i}_rotor{j}"'
                f' gear="0 0 1 0 0 {yaw_gear:.9g}" ctrlrange="0 {af.max_thrust_per_rotor_n!r}"'
                f' dyntype="filterexact" dynprm="{af.motor_time_constant_s:.9g}"'
                f' gaintype="fixed" gainprm="{gain:.9g}" biastype="none"/>'
            )
    out.append("  </actuator>")
    return out


def build_solo_mjcf(airframe: Airframe, *, timestep_s: float = 0.001) -> str:
    """MJCF of one drone (named ``uav0``) landed at the origin, without load or cables."""
    out = _header("flycrane_solo", timestep_s, (0.0, 0.0, 0.0))
    out += _drone_body(0, airframe, np.array([0.0, 0.0, DRONE_REST_HEIGHT_M]), 0.0)
    out.append("  </worldbody>")
    out += _actuators([airframe])
    out.append("</mujoco>")
    return "\n".join(out) + "\n"


def plate_radius_m(team: TeamConfig) -> float:
    """The simulated load's radius: a flat cylinder out to its farthest attachment point."""
    attach = np.array([b for r in team.robots for b in r.attach_points_m], dtype=float)
    return max(0.05, float(np.max(np.linalg.norm(attach[:, :2], axis=1))))


def plate_lowest_z(radius_m: float, position: ArrayLike, attitude: ArrayLike) -> float:
    """Height of the lowest point of the simulated load (radius ``radius_m``, from
    :func:`plate_radius_m`), its centre at ``position`` and turned by the quaternion
    ``attitude``: a tilted plate reaches lower with its rim."""
    axis_z = float(quat.to_rotation_matrix(np.asarray(attitude, dtype=float))[2, 2])
    rim = radius_m * math.sqrt(max(0.0, 1.0 - axis_z * axis_z))
    return float(np.asarray(position, dtype=float)[2]) - PLATE_HALF_THICKNESS_M * abs(axis_z) - rim


def _load_body(team: TeamConfig, position: FloatArray) -> list[str]:
    radius = plate_radius_m(team)
    load = team.load
    lines = [
        f'    <body name="load" pos="{_fmt(position)}">',
        '      <freejoint name="load"/>',
        f'      <inertial pos="0 0 0" mass="{load.mass_kg!r}"'
        f' diaginertia="{_fmt(realizable_inertia(load.inertia_kgm2))}"/>',
        f'      <geom name="load_plate" type="cylinder" size="{radius:.9g}'
        f' {PLATE_HALF_THICKNESS_M:.9g}" rgba="0.3 0.4 0.8 1"/>',
    ]
    for i, robot in enumerate(team.robots):
        for k, b in enumerate(robot.attach_points_m):
            lines.append(
                f'      <site name="load_attach_{i}_{k}" pos="{_fmt(b)}" size="0.015"'
                ' rgba="0.9 0.2 0.2 1"/>'
            )
    lines.append("    </body>")
    return lines


def _drone_body(i: int, af: Airframe, position: FloatArray, yaw: float) -> list[str]:
    q = quat.from_euler(0.0, 0.0, yaw)
    foot = 0.7 * af.arm_length_m / math.sqrt(2.0)
    lines = [
        f'    <body name="uav{i}" pos="{_fmt(position)}" quat="{_fmt(q)}">',
        f'      <freejoint name="uav{i}"/>',
        f'      <inertial pos="0 0 0" mass="{af.mass_kg!r}"'
        f' diaginertia="{_fmt(af.inertia_kgm2)}"/>',
        '      <geom class="visual" type="box" size="0.08 0.08 0.03" rgba="0.2 0.2 0.2 1"/>',
        f'      <site name="uav{i}_hook" pos="0 0 0" size="0.01"/>',
    ]
    for j, (x, y, z) in enumerate(af.rotor_positions_m()):
        lines.append(f'      <site name="uav{i}_rotor{j}" pos="{x:.9g} {y:.9g} {z + 0.03:.9g}"/>')
        lines.append(
            f'      <geom class="visual" type="cylinder" pos="{x:.9g} {y:.9g} {z + 0.035:.9g}"'
            ' size="0.11 0.004" rgba="0.7 0.7 0.7 0.5"/>'
        )
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        lines.append(
            f'      <geom name="uav{i}_foot{sx}{sy}" type="sphere" size="{FOOT_RADIUS_M:.9g}"'
            f' pos="{sx * foot:.9g} {sy * foot:.9g} {-FOOT_DROP_M:.9g}"/>'
        )
    lines.append("    </body>")
    return lines


@dataclass(frozen=True)
class Truth:
    """Ground truth of the whole world at ``t_s`` (world ENU; ω of the load in its body frame)."""

    t_s: float
    load_position_m: FloatArray
    load_attitude: FloatArray
    load_velocity_mps: FloatArray
    load_body_rates_radps: FloatArray
    vehicles: tuple[VehicleState, ...]
    #: Per robot and cable (N, 2): current length [m], tension [N], taut flag.
    cable_lengths_m: FloatArray
    cable_tensions_n: FloatArray
    cable_taut: NDArray[np.bool_]
    #: Cable lengths of the simulated team (N, 2) [m].
    cable_rest_lengths_m: FloatArray


class WorldVehicle:
    """:class:`~sitl.plants.vehicle.SimVehicle` of one drone of a plant."""

    def __init__(self, plant: DronePlant, index: int) -> None:
        self._plant = plant
        self._index = index

    @property
    def index(self) -> int:
        return self._index

    @property
    def controller(self) -> LowLevelController:
        return self._plant.controllers[self._index]

    def state(self) -> VehicleState:
        return self._plant.vehicle_state(self._index)

    def set_armed(self, armed: bool) -> None:
        self.controller.set_armed(armed)

    def set_setpoint(self, setpoint: Setpoint) -> None:
        self.controller.set_setpoint(setpoint)


class DronePlant:
    """MuJoCo model with drones ``uav0..`` and one low-level controller per drone.

    The common part of :class:`World` and :class:`SoloDrone`: physics stepping,
    controller scheduling (every ``lowlevel_rate_hz`` period, which must be a
    whole number of physics steps), vehicle states and wind.
    """

    def __init__(
        self,
        xml: str,
        airframes: list[Airframe],
        *,
        seed: int = 0,
        wind: Wind | None = None,
        lowlevel_rate_hz: float = 250.0,
        gains: Gains | None = None,
        mass_guesses_kg: list[float] | None = None,
    ) -> None:
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.timestep_s = float(self.model.opt.timestep)
        self._ctrl_every = self.steps_for(1.0 / lowlevel_rate_hz)
        self.airframes = list(airframes)
        guesses = mass_guesses_kg or [af.mass_kg for af in airframes]
        rate = 1.0 / (self._ctrl_every * self.timestep_s)
        self.controllers = [
            LowLevelController(af, mass_guess_kg=mg, gains=gains, rate_hz=rate)
            for af, mg in zip(airframes, guesses, strict=True)
        ]
        n = len(airframes)
        self._vehicles = tuple(WorldVehicle(self, i) for i in range(n))
        self._wind = wind
        self._rng = np.random.default_rng(seed)
        self._gust = np.zeros(3)
        self._steps = 0
        m = self.model
        joints = [m.joint(f"uav{i}").id for i in range(n)]
        self._drone_qpos = [int(m.jnt_qposadr[j]) for j in joints]
        self._drone_qvel = [int(m.jnt_dofadr[j]) for j in joints]
        self._ctrl_adr = [int(m.actuator(f"uav{i}_rotor0").id) for i in range(n)]
        #: (body id, dof address, drag coefficient) of every body the wind pushes.
        self._wind_bodies: list[tuple[int, int, float]] = []
        self.set_wind(wind)

    #: (body id, dof address) of a body the wind pushes besides the drones (the load).
    _load_body: tuple[int, int] | None = None

    def set_wind(self, wind: Wind | None) -> None:
        """From now on blow ``wind`` on the drones and the load (None: calm; the forces it
        applied are removed)."""
        for body, _, _ in self._wind_bodies:
            self.data.xfrc_applied[body, 0:3] = 0.0
        self._wind = wind
        self._wind_bodies = []
        if wind is not None:
            m = self.model
            self._wind_bodies = [
                (m.body(f"uav{i}").id, self._drone_qvel[i], wind.drone_drag_coeff_kgpm)
                for i in range(len(self.airframes))
            ]
            if self._load_body is not None:
                self._wind_bodies.append((*self._load_body, wind.load_drag_coeff_kgpm))
        mujoco.mj_forward(self.model, self.data)

    # -- time ---------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time [s] (whole physics steps since start)."""
        return self._steps * self.timestep_s

    @property
    def lowlevel_dt_s(self) -> float:
        """Period of the low-level controllers [s]."""
        return self._ctrl_every * self.timestep_s

    def steps_for(self, dt_s: float) -> int:
        """Number of physics steps in ``dt_s``; ValueError unless a whole positive multiple."""
        n = round(dt_s / self.timestep_s)
        if n < 1 or abs(n * self.timestep_s - dt_s) > 1e-9 * max(1.0, abs(dt_s)):
            raise ValueError(
                f"step of {dt_s!r} s is not a whole multiple of the physics step "
                f"{self.timestep_s!r} s"
            )
        return n

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps, running the controllers on their schedule."""
        if n < 0:
            raise ValueError(f"cannot step {n} times")
        m, d = self.model, self.data
        while n > 0:
            phase = self._steps % self._ctrl_every
            if phase == 0:
                self._control_tick()
            k = min(n, self._ctrl_every - phase)
            mujoco.mj_step(m, d, nstep=k)
            self._steps += k
            n -= k

    def step_to(self, t_s: float) -> None:
        """Advance to the last physics step at or before ``t_s`` (no-op if in the past)."""
        n = math.floor((t_s - self.time_s) / self.timestep_s + 1e-9)
        if n > 0:
            self.step(n)

    def _control_tick(self) -> None:
        ctrl = self.data.ctrl
        for i, c in enumerate(self.controllers):
            a = self._ctrl_adr[i]
            ctrl[a : a + 4] = c.update(self.vehicle_state(i))
        if self._wind is not None:
            self._apply_wind(self._wind)

    def _apply_wind(self, wind: Wind) -> None:
        dt = self.lowlevel_dt_s
        if wind.gust_std_mps > 0:
            phi = math.exp(-dt / wind.gust_time_constant_s)
            noise = self._rng.standard_normal(3)
            self._gust = phi * self._gust + wind.gust_std_mps * math.sqrt(1 - phi * phi) * noise
        air = np.asarray(wind.mean_mps, dtype=float) + self._gust
        d = self.data
        for body, adr, coeff in self._wind_bodies:
            u = air - d.qvel[adr : adr + 3]
            d.xfrc_applied[body, 0:3] = coeff * float(np.linalg.norm(u)) * u

    @property
    def air_velocity_mps(self) -> FloatArray:
        """Current wind (mean + gust) [m/s]; zero without wind."""
        if self._wind is None:
            return np.zeros(3)
        return np.asarray(self._wind.mean_mps, dtype=float) + self._gust

    # -- state --------------------------------------------------------------------

    @property
    def vehicles(self) -> tuple[WorldVehicle, ...]:
        """One :class:`~sitl.plants.vehicle.SimVehicle` per drone, in robot order."""
        return self._vehicles

    def vehicle_state(self, i: int) -> VehicleState:
        """Ground-truth state of drone ``i``."""
        d = self.data
        qa, va = self._drone_qpos[i], self._drone_qvel[i]
        p = d.qpos[qa : qa + 3].copy()
        return VehicleState(
            t_s=self.time_s,
            position_m=p,
            velocity_mps=d.qvel[va : va + 3].copy(),
            attitude=d.qpos[qa + 3 : qa + 7].copy(),
            body_rates_radps=d.qvel[va + 3 : va + 6].copy(),
            on_ground=bool(p[2] < DRONE_REST_HEIGHT_M + ON_GROUND_TOLERANCE_M),
        )

    def push(self, i: int, dv_mps: ArrayLike) -> None:
        """An impulse on drone ``i``: its velocity changes by ``dv_mps`` (world ENU) at once
        (a gust, a bump; the kick of the formation tests)."""
        dv = np.asarray(dv_mps, dtype=float).reshape(3)
        if not np.all(np.isfinite(dv)):
            raise ValueError(f"push: dv_mps must be finite, got {dv_mps!r}")
        adr = self._drone_qvel[i]
        self.data.qvel[adr : adr + 3] += dv
        mujoco.mj_forward(self.model, self.data)

    def set_thrust_scale(self, i: int, scale: float) -> None:
        """Drone ``i``'s rotors give ``scale`` times their built-in thrust from now on (a
        sagging battery: thrust ∝ voltage²), limit included."""
        if not (math.isfinite(scale) and 0.0 < scale <= 2.0):
            raise ValueError(f"thrust scale: must be in (0, 2], got {scale!r}")
        a = self._ctrl_adr[i]
        if self._base_gains is None:
            self._base_gains = self.model.actuator_gainprm[:, 0].copy()
        self.model.actuator_gainprm[a : a + 4, 0] = self._base_gains[a : a + 4] * scale

    _base_gains: FloatArray | None = None

    def rotor_thrusts(self) -> FloatArray:
        """Actual rotor thrusts (N, 4) [N]: the lagged commands times the rotors' gains."""
        n = len(self.airframes)
        gains = self.model.actuator_gainprm[: 4 * n, 0]
        return (np.asarray(self.data.act[: 4 * n], dtype=float) * gains).reshape(n, 4)


class SoloDrone(DronePlant):
    """One drone (``uav0``) alone, landed at the origin: the plant for low-level tests."""

    def __init__(
        self,
        airframe: Airframe,
        *,
        mass_guess_kg: float | None = None,
        timestep_s: float = 0.001,
        lowlevel_rate_hz: float = 250.0,
        gains: Gains | None = None,
        wind: Wind | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(
            build_solo_mjcf(airframe, timestep_s=timestep_s),
            [airframe],
            seed=seed,
            wind=wind,
            lowlevel_rate_hz=lowlevel_rate_hz,
            gains=gains,
            mass_guesses_kg=None if mass_guess_kg is None else [mass_guess_kg],
        )


class World(DronePlant):
    """The simulated team: drones, load and cables, one low-level controller per drone.

    ``timestep_s`` is the physics step; ``lowlevel_rate_hz`` must correspond to
    a whole number of physics steps (ValueError otherwise). ``seed`` drives
    the wind gusts. The controllers use the *nominal* ``team`` (masses, thrust
    limits); ``mismatch`` changes only the simulated bodies and cables.
    """

    def __init__(
        self,
        team: TeamConfig,
        *,
        seed: int = 0,
        mismatch: Mismatch | None = None,
        wind: Wind | None = None,
        timestep_s: float = 0.001,
        lowlevel_rate_hz: float = 250.0,
        gains: Gains | None = None,
    ) -> None:
        self.team = team
        self.simulated_team = mismatch.apply(team) if mismatch is not None else team
        super().__init__(
            build_mjcf(team, mismatch=mismatch, wind=wind, timestep_s=timestep_s),
            team_airframes(team),
            seed=seed,
            wind=wind,
            lowlevel_rate_hz=lowlevel_rate_hz,
            gains=gains,
        )
        m = self.model
        n = team.n_robots
        joint = m.joint("load").id
        self._load_qpos = int(m.jnt_qposadr[joint])
        self._load_qvel = int(m.jnt_dofadr[joint])
        self._load_body = (m.body("load").id, self._load_qvel)
        self.set_wind(wind)  # the load too
        self._cable_ids = np.array(
            [[m.tendon(f"cable_{i}_{k}").id for k in range(2)] for i in range(n)]
        )
        self.cable_rest_lengths_m = np.array(
            [list(r.cable_lengths_m) for r in self.simulated_team.robots], dtype=float
        )

    def load_pose(self) -> tuple[FloatArray, FloatArray]:
        """Load position [m] and attitude quaternion (body → world)."""
        a = self._load_qpos
        return self.data.qpos[a : a + 3].copy(), self.data.qpos[a + 3 : a + 7].copy()

    def load_twist(self) -> tuple[FloatArray, FloatArray]:
        """Load velocity (world) [m/s] and angular velocity (load frame) [rad/s]."""
        a = self._load_qvel
        return self.data.qvel[a : a + 3].copy(), self.data.qvel[a + 3 : a + 6].copy()

    def spin_load(self, dw_radps: ArrayLike) -> None:
        """An angular impulse on the load: its body rates (load frame) change by
        ``dw_radps`` at once (a bump that tips it; the load-tip fault row)."""
        dw = np.asarray(dw_radps, dtype=float).reshape(3)
        if not np.all(np.isfinite(dw)):
            raise ValueError(f"spin_load: dw_radps must be finite, got {dw_radps!r}")
        a = self._load_qvel
        self.data.qvel[a + 3 : a + 6] += dw
        mujoco.mj_forward(self.model, self.data)

    def slip_cable(self, i: int, k: int, dl_m: float) -> None:
        """Robot ``i``'s cable ``k`` slips at its knot: ``dl_m`` longer from now on (the
        robot, flying where the team file says, leaves it slack; the slack-cable row)."""
        if not (math.isfinite(dl_m) and dl_m > 0.0):
            raise ValueError(f"slip_cable: dl_m must be finite and > 0, got {dl_m!r}")
        tendon = int(self._cable_ids[i, k])
        self.model.tendon_range[tendon, 1] += dl_m
        self.cable_rest_lengths_m[i, k] += dl_m
        mujoco.mj_forward(self.model, self.data)

    def cable_lengths(self) -> FloatArray:
        """Current cable lengths (N, 2) [m]."""
        return np.asarray(self.data.ten_length[self._cable_ids], dtype=float)

    def cable_tensions(self) -> FloatArray:
        """Cable tensions (N, 2) [N] of the last physics step (0 when slack)."""
        d = self.data
        nefc = int(d.nefc)
        out = np.zeros(self.model.ntendon)
        if nefc:
            # an int, not the enum: numpy compares an array with a pybind11 enum element by
            # element in Python (0.15 ms a call, at the MoCap and truth rates)
            rows = np.flatnonzero(d.efc_type[:nefc] == _LIMIT_TENDON)
            out = np.bincount(d.efc_id[rows], weights=d.efc_force[rows], minlength=out.size)
        return out[self._cable_ids]

    def truth(self) -> Truth:
        """Ground truth of the load, the drones and the cables."""
        p, q = self.load_pose()
        v, w = self.load_twist()
        tensions = self.cable_tensions()
        return Truth(
            t_s=self.time_s,
            load_position_m=p,
            load_attitude=q,
            load_velocity_mps=v,
            load_body_rates_radps=w,
            vehicles=tuple(self.vehicle_state(i) for i in range(self.team.n_robots)),
            cable_lengths_m=self.cable_lengths(),
            cable_tensions_n=tensions,
            cable_taut=tensions > TAUT_TENSION_N,
            cable_rest_lengths_m=self.cable_rest_lengths_m.copy(),
        )
