"""Tests of the MuJoCo world (sitl.plants.world) and the lockstep plant (sitl.plants.lockstep)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from onboard.config import TeamConfig, regular_team
from onboard.core import quaternion as quat
from onboard.core.reference import TrajectorySpec, make_trajectory
from sitl.plants.lockstep import Lockstep, lifted_plant
from sitl.plants.lowlevel import GRAVITY_MPS2, THRUST_TO_WEIGHT
from sitl.plants.vehicle import Setpoint
from sitl.plants.world import (
    DRONE_REST_HEIGHT_M,
    PLATE_HALF_THICKNESS_M,
    Mismatch,
    Wind,
    World,
    build_mjcf,
    physics_timestep_for,
)
from sitl.testbed.bench.tracking import lift_settling


def _compile(team: TeamConfig, **kwargs: object) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf(team, **kwargs))  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def lifted() -> Lockstep:
    """The paper's team after a lift to 1 m and 1 s of hold."""
    plant = Lockstep(World(regular_team(3)))
    plant.lift()
    plant.step(1.0)
    return plant


@pytest.mark.parametrize("n", [3, 6])
def test_mjcf_matches_config(n: int) -> None:
    team = regular_team(n)
    m = _compile(team)
    assert m.opt.timestep == pytest.approx(0.001)
    assert m.ntendon == 2 * n and m.nu == 4 * n
    share = team.load.mass_kg / n
    for i, robot in enumerate(team.robots):
        assert m.body_mass[m.body(f"uav{i}").id] == pytest.approx(robot.mass_kg, rel=1e-12)
        for k in range(2):
            t = m.tendon(f"cable_{i}_{k}").id
            assert m.tendon_limited[t]
            assert m.tendon_range[t, 0] == 0.0
            assert m.tendon_range[t, 1] == pytest.approx(robot.cable_lengths_m[k], rel=1e-12)
        t_max = THRUST_TO_WEIGHT * (robot.mass_kg + share) * GRAVITY_MPS2 / 4
        for j in range(4):
            a = m.actuator(f"uav{i}_rotor{j}")
            assert a.ctrlrange[0] == 0.0 and a.ctrlrange[1] == pytest.approx(t_max)
            assert a.dyntype[0] == mujoco.mjtDyn.mjDYN_FILTEREXACT
            assert a.dynprm[0] == pytest.approx(0.03)
    load = m.body("load").id
    assert m.body_mass[load] == pytest.approx(team.load.mass_kg, rel=1e-12)
    assert m.body_inertia[load] == pytest.approx(np.array(team.load.inertia_kgm2), rel=1e-9)
    # Attachment sites are where the config says (load frame).
    for i, robot in enumerate(team.robots):
        for k in range(2):
            site = m.site(f"load_attach_{i}_{k}")
            assert site.pos == pytest.approx(np.array(robot.attach_points_m[k]), abs=1e-12)


def test_mismatch_changes_only_the_simulated_world() -> None:
    team = regular_team(3)
    mismatch = Mismatch(
        load_mass_scale=1.2,
        cable_length_offsets_m=((0.01, -0.02), (0.0, 0.0), (0.0, 0.03)),
        attach_point_errors_m=(((0.01, 0.0, 0.0), (0.0, 0.0, 0.0)),) + (((0.0,) * 3,) * 2,) * 2,
    )
    m = _compile(team, mismatch=mismatch)
    assert m.body_mass[m.body("load").id] == pytest.approx(1.2 * team.load.mass_kg)
    assert m.tendon_range[m.tendon("cable_0_1").id, 1] == pytest.approx(1.08)
    assert m.tendon_range[m.tendon("cable_2_1").id, 1] == pytest.approx(1.13)
    b = np.array(team.robots[0].attach_points_m[0]) + np.array([0.01, 0.0, 0.0])
    assert m.site("load_attach_0_0").pos == pytest.approx(b)
    world = World(team, mismatch=mismatch)
    assert world.controllers[0].mass_guess_kg == team.robots[0].mass_kg
    assert world.team is team
    with pytest.raises(ValueError, match="cable_length_offsets_m"):
        Mismatch(cable_length_offsets_m=((0.0, 0.0),)).apply(team)


def test_per_robot_masses_rotor_gains_and_a_sagging_pack() -> None:
    """The realistic profile's plant effects: each robot its own mass, each rotor its own
    thrust per commanded newton, and a thrust scale (the battery) on top, limit included."""
    team = regular_team(3)
    rotors = ((1.0, 0.97, 1.03, 1.0), (1.0,) * 4, (0.98, 1.0, 1.0, 1.02))
    mismatch = Mismatch(robot_mass_scales=(1.1, 0.9, 1.0), rotor_thrust_scales=rotors)
    m = _compile(team, mismatch=mismatch)
    assert m.body_mass[m.body("uav0").id] == pytest.approx(1.1 * team.robots[0].mass_kg)
    assert m.body_mass[m.body("uav1").id] == pytest.approx(0.9 * team.robots[1].mass_kg)
    gain = [m.actuator(f"uav0_rotor{j}").gainprm[0] for j in range(4)]
    assert gain == pytest.approx(rotors[0])
    world = World(team, mismatch=mismatch)
    world.set_thrust_scale(0, 0.8)
    assert world.model.actuator_gainprm[0:4, 0] == pytest.approx(0.8 * np.array(rotors[0]))
    world.set_thrust_scale(0, 1.0)  # back: the built-in gains again, not compounded
    assert world.model.actuator_gainprm[0:4, 0] == pytest.approx(rotors[0])
    with pytest.raises(ValueError, match="thrust scale"):
        world.set_thrust_scale(1, 0.0)
    with pytest.raises(ValueError, match="rotor_thrust_scales"):
        Mismatch(rotor_thrust_scales=((1.0,) * 4,)).apply(team)


def test_initial_state_load_on_ground_cables_slack() -> None:
    team = regular_team(3)
    world = World(team)
    truth = world.truth()
    assert truth.load_position_m[2] == pytest.approx(PLATE_HALF_THICKNESS_M)
    assert np.all(truth.cable_lengths_m < 0.9 * truth.cable_rest_lengths_m)
    assert not truth.cable_taut.any()
    for s in truth.vehicles:
        assert s.on_ground and s.position_m[2] == pytest.approx(DRONE_REST_HEIGHT_M)
    # Disarmed for a second: nothing moves, no thrust, cables stay slack.
    world.step(1000)
    truth = world.truth()
    assert np.all(world.rotor_thrusts() == 0.0)
    assert truth.load_position_m[2] == pytest.approx(PLATE_HALF_THICKNESS_M, abs=2e-3)
    assert not truth.cable_taut.any()
    for s in truth.vehicles:
        assert s.on_ground and float(np.linalg.norm(s.velocity_mps)) < 1e-3


def test_armed_idle_stays_on_ground() -> None:
    plant = Lockstep(World(regular_team(3)))
    plant.step(1.0)
    thrust = plant.world.rotor_thrusts().sum(axis=1)
    weight = np.array([r.mass_kg * GRAVITY_MPS2 for r in plant.team.robots])
    assert np.all(thrust > 0.0) and np.all(thrust < 0.2 * weight)
    assert all(s.on_ground for s in plant.vehicle_states())


def test_lift_makes_every_cable_taut(lifted: Lockstep) -> None:
    truth = lifted.truth()
    assert truth.cable_taut.all()
    assert np.all(truth.cable_tensions_n > 0.1)
    assert truth.load_position_m[2] == pytest.approx(1.0, abs=0.02)
    # At rest the cables carry the load: their vertical components sum to its weight.
    R = quat.to_rotation_matrix(truth.load_attitude)
    lift_n = 0.0
    for i, robot in enumerate(lifted.team.robots):
        for k, b in enumerate(robot.attach_points_m):
            d = truth.vehicles[i].position_m - (truth.load_position_m + R @ np.array(b))
            lift_n += truth.cable_tensions_n[i, k] * d[2] / np.linalg.norm(d)
    assert lift_n == pytest.approx(lifted.team.load.mass_kg * GRAVITY_MPS2, rel=0.02)
    p, _ = lifted.robot_states()
    assert np.allclose(p, lifted.nominal_positions(truth.load_position_m), atol=0.02)


def test_cables_never_overstretch_under_hover_load(lifted: Lockstep) -> None:
    stretch = []
    for _ in range(50):
        lifted.step(0.02)
        truth = lifted.truth()
        stretch.append((truth.cable_lengths_m - truth.cable_rest_lengths_m).max())
    assert max(stretch) < 0.003  # a few mm at most
    assert min(stretch) > -1e-3  # and taut throughout


def test_cable_stretch_bounded_with_heavier_load() -> None:
    """Even with 3x the configured load (unknown to the drones) the cables hold."""
    plant = Lockstep(World(regular_team(3), mismatch=Mismatch(load_mass_scale=3.0)))
    worst = 0.0

    def watch(p: Lockstep) -> None:
        nonlocal worst
        t = p.truth()
        worst = max(worst, float((t.cable_lengths_m - t.cable_rest_lengths_m).max()))

    plant.lift(on_step=watch)
    plant.step(1.0)
    watch(plant)
    assert worst < 0.005
    assert plant.truth().cable_taut.all()


def test_controller_step_must_be_whole_physics_steps() -> None:
    team = regular_team(3)
    world = World(team)
    assert world.steps_for(0.02) == 20
    for bad in (0.0015, 0.0005, 0.0, -0.01, 1.0 / 30.0):
        with pytest.raises(ValueError, match="whole multiple"):
            world.steps_for(bad)
    plant = Lockstep(World(team))
    with pytest.raises(ValueError, match="whole multiple"):
        plant.step(1.0 / 30.0)
    with pytest.raises(ValueError, match="whole multiple"):
        World(team, lowlevel_rate_hz=300.0)  # 3.33 physics steps
    plant.step(0.004)
    assert plant.time_s == pytest.approx(0.004)


def test_for_rate_divides_the_control_period() -> None:
    ts = physics_timestep_for(30.0)
    assert ts <= 0.001 and (1.0 / 30.0) / ts == pytest.approx(round((1.0 / 30.0) / ts))
    plant = Lockstep.for_rate(regular_team(3), 30.0)
    for _ in range(3):
        plant.step(1.0 / 30.0)
    assert plant.time_s == pytest.approx(0.1)
    assert 240.0 <= plant.world.controllers[0].rate_hz <= 260.0
    plant.lift()
    for _ in range(30):
        plant.step(1.0 / 30.0)
    truth = plant.truth()
    assert truth.cable_taut.all()
    assert truth.load_position_m[2] == pytest.approx(1.0, abs=0.02)


def test_lift_settles_quickly_with_taut_cables() -> None:
    """The lift + settle property, at a reduced duration."""
    result = lift_settling(hold_s=3.0, tauten_s=2.0, climb_s=2.5)
    assert result.lift_settle_s <= 2.0
    assert result.lift_all_cables_taut
    assert result.lift_min_tension_n > 0.1
    assert result.lift_height_error_m < 0.02
    assert result.lift_max_cable_stretch_m < 0.003


def test_truth_and_vehicle_boundary() -> None:
    plant = Lockstep(World(regular_team(3)), armed=False)
    truth = plant.truth()
    assert truth.cable_tensions_n.shape == (3, 2) and truth.cable_taut.dtype == bool
    assert len(truth.vehicles) == 3 and truth.t_s == 0.0
    assert truth.load_attitude == pytest.approx([1.0, 0.0, 0.0, 0.0])
    v = plant.vehicles[1]
    assert v.index == 1
    v.set_armed(True)
    start = v.state().position_m
    v.set_setpoint(Setpoint(position_m=start + np.array([0.0, 0.0, 0.5]), yaw_rad=0.3))
    plant.step(3.0)
    s = v.state()
    assert s.t_s == pytest.approx(3.0) and not s.on_ground
    assert s.position_m == pytest.approx(start + np.array([0.0, 0.0, 0.5]), abs=0.03)
    # The other, disarmed drones stayed put.
    assert all(plant.vehicle_states()[i].on_ground for i in (0, 2))


def test_wind_is_seeded_and_pushes() -> None:
    team = regular_team(3)
    wind = Wind(mean_mps=(4.0, 0.0, 0.0), gust_std_mps=1.0)

    def run(seed: int) -> np.ndarray:
        plant = Lockstep(World(team, wind=wind, seed=seed))
        plant.hold(plant.robot_states()[0] + np.array([0.0, 0.0, 1.0]))
        plant.step(2.0)
        return plant.robot_states()[0]

    a, b, c = run(1), run(1), run(2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    world = World(team, wind=wind, seed=0)
    world.step(4)
    force = world.data.xfrc_applied[world.model.body("uav0").id, :3]
    assert force[0] > 0.5  # ~ c |u| u = 0.05 * 16 N, give or take the gust
    assert world.data.xfrc_applied[world.model.body("load").id, 0] > 0.0
    assert math.isfinite(float(np.sum(a)))


def test_lifted_plant_starts_at_the_trajectory_start() -> None:
    team = regular_team(3)
    trajectory = make_trajectory(TrajectorySpec("circle", {}))
    plant = lifted_plant(team, trajectory, settle_s=1.0)
    start = trajectory.sample(0.0)
    p, q = plant.load_pose()
    assert p == pytest.approx(np.asarray(start.p), abs=0.02)
    assert quat.angle_between(q, start.q) < math.radians(1.0)
    assert plant.truth().cable_taut.all()
    assert float(np.linalg.norm(plant.load_twist()[0])) < 0.02
    plant.step(1.0 / team.controller.rate_hz)  # whole control periods are accepted
