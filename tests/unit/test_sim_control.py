"""Simulator controls (sitl.run.parse_control): every kind parsed, bad ones named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sitl.px4.autopilot import AutopilotCore
from sitl.run import (
    Battery,
    CableSlip,
    LoadSpin,
    MocapClock,
    MocapDropout,
    Push,
    RcOverride,
    SensorFault,
    WindControl,
    parse_control,
)
from tests.conftest import PointMassVehicle


def _parse(obj: object, n: int = 3) -> object:
    return parse_control(json.dumps(obj).encode(), n)


def test_every_control_kind_is_parsed() -> None:
    assert _parse({"mocap_dropout_s": 2}) == MocapDropout(2.0)
    assert _parse({"mocap_clock_s": -0.3}) == MocapClock(-0.3)
    assert _parse({"push": {"vehicle": 1, "dv_mps": [1, 0, 0.5]}}) == Push(1, (1.0, 0.0, 0.5))
    fault = {"sensor_fault": {"vehicle": 2, "sensor": "gyro", "faulty": True}}
    assert _parse(fault) == SensorFault(2, "gyro", True)
    assert _parse({"rc_override": {"vehicle": 0}}) == RcOverride(0)
    battery = {"battery": {"vehicle": 1, "remaining_pct": 12.5, "drain_pct_per_min": 30}}
    assert _parse(battery) == Battery(1, 12.5, 30.0)
    assert _parse({"battery": {"vehicle": 0, "remaining_pct": 0}}) == Battery(0, 0.0, None)
    assert _parse({"battery": {"vehicle": 2, "drain_pct_per_min": 0}}) == Battery(2, None, 0.0)
    assert _parse({"load_spin": {"dw_radps": [3, 0, 0]}}) == LoadSpin((3.0, 0.0, 0.0))
    slip = {"cable_slip": {"vehicle": 1, "cable": 0, "dl_m": 0.15}}
    assert _parse(slip) == CableSlip(1, 0, 0.15)
    assert _parse({"wind": {"mean_mps": [8, 0, 0]}}) == WindControl((8.0, 0.0, 0.0), 0.0)
    gusty = {"wind": {"mean_mps": [0, 2, 0], "gust_std_mps": 1.5}}
    assert _parse(gusty) == WindControl((0.0, 2.0, 0.0), 1.5)


@pytest.mark.parametrize(
    ("obj", "match"),
    [
        ([1], "one of the keys"),
        ({"mocap_dropout_s": 1, "push": {}}, "one of the keys"),
        ({"mocap_dropout_s": 0}, r"mocap_dropout_s: must be in"),
        ({"mocap_clock_s": 11}, r"mocap_clock_s: must be in \[-10, 10\]"),
        ({"mocap_clock_s": True}, r"mocap_clock_s: must be in"),
        ({"warp": {"vehicle": 0}}, "unknown control 'warp'"),
        (
            {"push": {"vehicle": 3, "dv_mps": [0, 0, 0]}},
            r"push\.vehicle: must be an integer in 0..2",
        ),
        ({"push": {"vehicle": True, "dv_mps": [0, 0, 0]}}, r"push\.vehicle"),
        ({"push": {"vehicle": 0, "dv_mps": [0, 0]}}, r"push\.dv_mps: must be 3 finite"),
        ({"push": {"vehicle": 0, "dv_mps": [9, 0, 0]}}, r"push\.dv_mps: at most 5"),
        ({"sensor_fault": {"vehicle": 0, "sensor": "sonar", "faulty": True}}, r"sensor: must"),
        ({"sensor_fault": {"vehicle": 0, "sensor": "gyro", "faulty": 1}}, r"faulty: must"),
        ({"rc_override": {"vehicle": 5}}, r"rc_override\.vehicle: must be an integer"),
        ({"rc_override": 1}, "unknown control 'rc_override' \\(or not an object\\)"),
        ({"battery": 50}, "unknown control 'battery' \\(or not an object\\)"),
        ({"battery": {"remaining_pct": 50}}, r"battery\.vehicle: must be an integer"),
        ({"battery": {"vehicle": 0}}, r"battery: needs 'remaining_pct' and/or"),
        ({"battery": {"vehicle": 0, "remaining_pct": 101}}, r"battery\.remaining_pct: must be"),
        ({"battery": {"vehicle": 0, "remaining_pct": -1}}, r"battery\.remaining_pct: must be"),
        ({"battery": {"vehicle": 0, "remaining_pct": "50"}}, r"battery\.remaining_pct: must"),
        ({"battery": {"vehicle": 0, "remaining_pct": True}}, r"battery\.remaining_pct: must"),
        ({"battery": {"vehicle": 0, "drain_pct_per_min": -2}}, r"battery\.drain_pct_per_min"),
        ({"battery": {"vehicle": 0, "drain_pct_per_min": 1e5}}, r"battery\.drain_pct_per_min"),
        ({"battery": {"vehicle": 0, "remaining": 5}}, r"battery: unknown key 'remaining'"),
        ({"load_spin": {"dw_radps": [0, 0]}}, r"load_spin\.dw_radps: must be 3 finite"),
        ({"load_spin": {"dw_radps": [11, 0, 0]}}, r"load_spin\.dw_radps: at most 10 rad/s"),
        ({"load_spin": [1, 0, 0]}, "unknown control 'load_spin'"),
        ({"cable_slip": {"vehicle": 0, "cable": 2, "dl_m": 0.1}}, r"cable_slip\.cable: must"),
        ({"cable_slip": {"vehicle": 0, "cable": True, "dl_m": 0.1}}, r"cable_slip\.cable"),
        ({"cable_slip": {"vehicle": 0, "cable": 0, "dl_m": 0}}, r"cable_slip\.dl_m: must"),
        ({"cable_slip": {"vehicle": 0, "cable": 0, "dl_m": 0.9}}, r"cable_slip\.dl_m: must"),
        ({"cable_slip": {"vehicle": 4, "cable": 0, "dl_m": 0.1}}, r"cable_slip\.vehicle"),
        ({"wind": {"mean_mps": [30, 0, 0]}}, r"wind\.mean_mps: at most 20 m/s"),
        ({"wind": {"mean_mps": [1, 0, 0], "gust_std_mps": -1}}, r"wind\.gust_std_mps: must"),
        ({"wind": {"mean_mps": [1, 0, 0], "gusts": 1}}, r"wind\.gusts: unknown key"),
        ({"wind": [1, 0, 0]}, "unknown control 'wind'"),
    ],
)
def test_bad_controls_are_refused_with_the_key(obj: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _parse(obj)
    with pytest.raises(ValueError, match="not JSON"):
        parse_control(b"{", 3)


def test_a_push_changes_the_drones_velocity_at_once() -> None:
    from onboard.config import TEAMS_DIR, load_team
    from sitl.plants.world import World

    world = World(load_team(TEAMS_DIR / "paper3.toml"))
    before = world.vehicle_state(1).velocity_mps
    world.push(1, [0.5, -0.2, 0.1])
    np.testing.assert_allclose(world.vehicle_state(1).velocity_mps - before, [0.5, -0.2, 0.1])
    np.testing.assert_allclose(world.vehicle_state(0).velocity_mps, 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        world.push(0, [float("nan"), 0.0, 0.0])


def test_a_load_spin_and_a_cable_slip_act_on_the_world() -> None:
    from onboard.config import TEAMS_DIR, load_team
    from sitl.plants.world import World

    world = World(load_team(TEAMS_DIR / "paper3.toml"))
    _, w0 = world.load_twist()
    world.spin_load([2.0, 0.0, -1.0])
    np.testing.assert_allclose(world.load_twist()[1] - w0, [2.0, 0.0, -1.0])
    rest = world.truth().cable_rest_lengths_m.copy()
    tendon = world.model.tendon(  # what MuJoCo enforces
        "cable_1_0"
    ).id
    limit = float(world.model.tendon_range[tendon, 1])
    world.slip_cable(1, 0, 0.15)
    assert float(world.model.tendon_range[tendon, 1]) == pytest.approx(limit + 0.15)
    expected = rest.copy()
    expected[1, 0] += 0.15
    np.testing.assert_allclose(world.truth().cable_rest_lengths_m, expected)
    with pytest.raises(ValueError, match="dl_m"):
        world.slip_cable(0, 1, float("nan"))
    with pytest.raises(ValueError, match="finite"):
        world.spin_load([float("inf"), 0.0, 0.0])


def test_a_wind_blows_on_drones_and_load_until_it_is_calm_again() -> None:
    from onboard.config import TEAMS_DIR, load_team
    from sitl.plants.world import Wind, World

    world = World(load_team(TEAMS_DIR / "paper3.toml"))
    bodies = [world.model.body(name).id for name in ("uav0", "uav2", "load")]
    world.set_wind(Wind((8.0, 0.0, 0.0)))
    world.step(4)
    assert all(world.data.xfrc_applied[b, 0] > 0.5 for b in bodies)  # c |u| u, c = 0.02..0.05
    world.set_wind(None)
    world.step(4)
    assert all(np.all(world.data.xfrc_applied[b] == 0.0) for b in bodies)


def test_a_battery_control_reaches_that_vehicles_autopilot() -> None:
    from types import SimpleNamespace

    from sitl.run import _Outputs

    cores = [AutopilotCore(PointMassVehicle(i)) for i in range(2)]
    world = SimpleNamespace(vehicles=[None, None], time_s=0.0)
    outputs = _Outputs(world, None, None, None, 10.0, None, None, cores=cores)  # type: ignore[arg-type]
    outputs.control(b'{"battery": {"vehicle": 1, "remaining_pct": 6, "drain_pct_per_min": 3}}')
    assert cores[1].battery_remaining_pct == 6.0
    assert cores[1].config.battery_drain_pct_per_min == 3.0
    assert [s.text for s in cores[1].drain_status_texts()] == ["Critical battery level, land now"]
    assert cores[0].battery_remaining_pct == 100.0  # the other vehicle is untouched
    outputs.control(b'{"battery": {"vehicle": 1}}')  # refused, counted, nothing changes
    assert outputs.bad_controls == 1 and cores[1].battery_remaining_pct == 6.0
