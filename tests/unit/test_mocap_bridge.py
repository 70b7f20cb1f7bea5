"""The MoCap bridge's pure half: frame conversion, body map, gating, status."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.mocap.bridge import (
    Bridge,
    BridgeConfig,
    Frame,
    body_map,
    missing_bodies,
    status_line,
)
from groundstation.mocap.frames import SystemFrame
from onboard.core import quaternion as quat
from onboard.core.gate import JumpGate
from onboard.protocol import keys, messages

T0 = 1_800_000_000.0
LEVEL = (1.0, 0.0, 0.0, 0.0)


# --- frames --------------------------------------------------------------------------


def test_zup_metres_is_the_world_frame() -> None:
    q = quat.from_euler(0.1, -0.2, 0.3)
    p, q_w = SystemFrame("zup", "m").to_world([1.0, 2.0, 3.0], q)
    np.testing.assert_allclose(p, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(q_w, q, atol=1e-12)


def test_yup_millimetres_axes() -> None:
    frame = SystemFrame("yup", "mm")
    # the system's up axis (y) is the world's z, its z (towards the viewer) the world's -y
    np.testing.assert_allclose(frame.to_world([0, 1000, 0], LEVEL)[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(frame.to_world([0, 0, 1000], LEVEL)[0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(frame.to_world([1000, 0, 0], LEVEL)[0], [1, 0, 0], atol=1e-12)
    # level stays level; a turn about the system's up axis is a yaw in the world
    np.testing.assert_allclose(frame.to_world([0, 0, 0], LEVEL)[1], LEVEL, atol=1e-12)
    turn = [math.cos(0.25), 0.0, math.sin(0.25), 0.0]  # 0.5 rad about the system's y
    np.testing.assert_allclose(
        frame.to_world([0, 0, 0], turn)[1], quat.from_euler(0.0, 0.0, 0.5), atol=1e-12
    )


@pytest.mark.parametrize("axes", ["zup", "yup"])
@pytest.mark.parametrize("units", ["m", "mm"])
def test_from_world_inverts_to_world(axes: str, units: str) -> None:
    frame = SystemFrame(axes, units)  # type: ignore[arg-type]
    rng = np.random.default_rng(7)
    for _ in range(20):
        p = rng.uniform(-3, 3, 3)
        q = quat.normalize(rng.normal(size=4))
        p2, q2 = frame.to_world(*frame.from_world(p, q))
        np.testing.assert_allclose(p2, p, atol=1e-12)
        assert quat.angle_between(q2, q) < 1e-9


def test_a_frame_names_a_bad_setting() -> None:
    with pytest.raises(ValueError, match="axes"):
        SystemFrame("xup", "m")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="units"):
        SystemFrame("zup", "cm")  # type: ignore[arg-type]


# --- body map ------------------------------------------------------------------------


def test_body_map_defaults_and_renames() -> None:
    assert body_map(2) == {"load": "load", "uav0": "uav0", "uav1": "uav1"}
    assert body_map(2, ["load=Platform", "uav1=Drone1"]) == {
        "load": "Platform",
        "uav0": "uav0",
        "uav1": "Drone1",
    }


@pytest.mark.parametrize(
    ("pair", "match"),
    [
        ("Platform", "TEAM_BODY=MOCAP_NAME"),
        ("uav7=Drone7", "not a body of the team"),
        ("load=", "TEAM_BODY=MOCAP_NAME"),
    ],
)
def test_body_map_refuses_a_bad_pair(pair: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        body_map(2, [pair])


def test_one_mocap_body_cannot_serve_two_team_bodies() -> None:
    with pytest.raises(ValueError, match="Drone0"):
        BridgeConfig(bodies={"uav0": "Drone0", "uav1": "Drone0"})


def test_missing_bodies_names_team_and_mocap_names() -> None:
    config = BridgeConfig(bodies=body_map(1, ["load=Platform"]))
    assert missing_bodies(config, ["uav0", "Wand"]) == ["load (Platform)"]
    assert missing_bodies(config, ["Platform"]) == ["uav0"]
    assert missing_bodies(config, ["Platform", "uav0"]) == []


# --- gating --------------------------------------------------------------------------


def bridge(**kw: object) -> Bridge:
    config = BridgeConfig(bodies={"load": "Platform"}, **kw)  # type: ignore[arg-type]
    return Bridge("team", config, "mock")


def one(b: Bridge, t: float, p: object, q: object = LEVEL) -> messages.PoseSample | None:
    out = b.process(Frame(t, {"Platform": (p, q)}))
    assert len(out) <= 1
    if not out:
        return None
    assert out[0][0] == keys.mocap_key("team", "load")
    return messages.PoseSample.from_json(out[0][1])


def test_capture_time_is_receive_time_minus_latency() -> None:
    b = bridge(latency_s=0.012, frame=SystemFrame("yup", "mm"))
    sample = one(b, T0, [100.0, 1500.0, -200.0])
    assert sample is not None
    assert sample.t_s == pytest.approx(T0 - 0.012)
    np.testing.assert_allclose(sample.p, [0.1, 0.2, 1.5])


def test_absent_and_invalid_bodies_are_counted_not_published() -> None:
    b = bridge()
    assert b.process(Frame(T0, {"Wand": ([0, 0, 0], LEVEL)})) == []
    assert one(b, T0 + 0.01, [math.nan, 0, 0]) is None
    assert one(b, T0 + 0.02, [0, 0, 0], (0.0, 0.0, 0.0, 0.0)) is None  # not a rotation
    assert one(b, T0 + 0.03, [0, 0], LEVEL) is None  # wrong shape
    assert one(b, T0 + 0.04, [0, 0, 1]) is not None
    assert one(b, T0 + 0.04, [0, 0, 1]) is None  # the same instant again
    s = b.stats["load"]
    assert (s.published, s.occluded, s.invalid, s.rejected) == (1, 1, 4, 0)


def test_a_jump_farther_than_the_body_can_move_is_rejected_until_it_could_have() -> None:
    b = bridge(gate=JumpGate(max_speed_mps=2.0, position_slack_m=0.05))
    assert one(b, T0, [0.0, 0.0, 1.0]) is not None
    # 8 ms later 0.5 m away: 2 m/s allows 0.016 + 0.05 m
    assert one(b, T0 + 0.008, [0.5, 0.0, 1.0]) is None
    # a normal step is still accepted (the last accepted pose is the reference)
    assert one(b, T0 + 0.016, [0.01, 0.0, 1.0]) is not None
    # after 0.25 s without an accepted pose, 0.5 m is within reach again
    assert one(b, T0 + 0.27, [0.5, 0.0, 1.0]) is not None
    assert b.stats["load"].rejected == 1


def test_an_orientation_flip_is_rejected() -> None:
    b = bridge(gate=JumpGate(max_rate_rad_s=10.0, angle_slack_rad=0.1))
    assert one(b, T0, [0, 0, 1]) is not None
    flipped = quat.from_euler(math.pi, 0.0, 0.0)  # a marker swap on a symmetric body
    assert one(b, T0 + 0.008, [0, 0, 1], flipped) is None
    assert one(b, T0 + 0.016, [0, 0, 1], quat.from_euler(0.0, 0.0, 0.1)) is not None
    assert b.stats["load"].rejected == 1


def test_status_reports_rates_ages_and_counts() -> None:
    b = bridge(latency_s=0.005)
    b.status(T0)
    for k in range(100):
        one(b, T0 + 0.01 * (k + 1), [0, 0, 1])
        b.published(T0 + 0.01 * (k + 1), T0 + 0.01 * (k + 1) + 0.0004)
    b.process(Frame(T0 + 1.005, {}))
    status = b.status(T0 + 1.01, dropped_frames=2)
    body = status.bodies["load"]
    assert body["rate_hz"] == pytest.approx(100 / 1.01)
    assert body["published"] == 100 and body["occluded"] == 1
    assert body["age_s"] == pytest.approx(0.015, abs=1e-6)
    assert status.bridge_ms_p99 == pytest.approx(0.4, abs=1e-3)
    assert (status.frames, status.dropped_frames, status.latency_ms) == (101, 2, 5.0)
    back = messages.MocapStatus.from_json(status.to_json())
    assert back == status
    assert "load 99 Hz, 1 dropped" in status_line(status)


def test_a_body_never_seen_has_no_age() -> None:
    status = bridge().status(T0)
    assert "age_s" not in status.bodies["load"]
    assert "age never" in status_line(status)


def test_a_bridge_config_names_a_bad_value() -> None:
    with pytest.raises(ValueError, match="max_speed_mps"):
        BridgeConfig(bodies={"load": "load"}, gate=JumpGate(max_speed_mps=0.0))
    with pytest.raises(ValueError, match="latency_s"):
        BridgeConfig(bodies={"load": "load"}, latency_s=-0.001)
    with pytest.raises(ValueError, match="body map is empty"):
        BridgeConfig(bodies={})


def test_mocap_status_refuses_a_malformed_payload() -> None:
    good = bridge().status(T0).to_json()
    assert messages.MocapStatus.from_json(good).system == "mock"
    bad = good.replace(b'"published":0.0', b'"published":-1.0')
    with pytest.raises(messages.MessageError, match=r"mocap_status\.bodies\.load\.published"):
        messages.MocapStatus.from_json(bad)
