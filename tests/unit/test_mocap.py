"""MoCap emulator (sitl.mocap): noise / latency / dropouts, truth codec, Zenoh loopback.

The pose-sample codec itself is onboard.protocol.messages.PoseSample (tests/unit/test_messages.py).
"""

from __future__ import annotations

import itertools
import threading
from typing import Any

import numpy as np
import pytest

from onboard.core import quaternion as quat
from onboard.io.zenoh_config import loopback_config
from onboard.protocol.keys import mocap_key
from onboard.protocol.messages import PoseSample
from onboard.protocol.truth import BodyState, decode_truth, encode_truth
from sitl.mocap import MocapConfig, MocapEmulator, RateGate, ZenohMocapPublisher

pytestmark = pytest.mark.timeout(30)

DT = 0.001


def bodies_at(t: float) -> dict[str, BodyState]:
    """A load moving on a line and a drone spinning in place."""
    return {
        "load": BodyState(np.array([0.5 * t, 0.0, 0.7]), quat.IDENTITY.copy()),
        "uav0": BodyState(np.array([1.0, 2.0, 3.0]), quat.from_euler(0.1, -0.2, 0.3 * t)),
    }


def run(emulator: MocapEmulator, seconds: float) -> list[tuple[float, str, PoseSample]]:
    """Update every DT; returns (delivery time, body, sample)."""
    out: list[tuple[float, str, PoseSample]] = []
    for k in range(round(seconds / DT)):
        t = k * DT
        for body, sample in emulator.update(t, 1000.0 + t, bodies_at(t)):
            out.append((t, body, sample))
    return out


def test_truth_round_trip() -> None:
    bodies = bodies_at(1.0)
    t, sim_t, back = decode_truth(encode_truth(5.0, 1.0, bodies, {"cable_taut": [True]}))
    assert (t, sim_t) == (5.0, 1.0) and set(back) == set(bodies)
    assert np.allclose(back["uav0"].q, bodies["uav0"].q)


# --- emulator --------------------------------------------------------------------------------


def test_rate_latency_and_stamps() -> None:
    cfg = MocapConfig(
        rate_hz=120.0, latency_s=0.02, position_noise_m=0.0, orientation_noise_rad=0.0
    )
    out = run(MocapEmulator(cfg, np.random.default_rng(0)), 2.0)
    load = [(t, s) for t, b, s in out if b == "load"]
    assert len(load) == pytest.approx(2.0 * 120 - 0.02 * 120, abs=2)
    for delivered, sample in load:
        captured = sample.t_s - 1000.0
        assert delivered - captured == pytest.approx(0.02, abs=DT + 1e-9)
        # noise-free: exactly the truth at capture time
        assert np.allclose(sample.p, bodies_at(captured)["load"].p, atol=1e-12)
    stamps = np.array([s.t_s for _, s in load])
    assert np.allclose(np.diff(stamps), 1 / 120, atol=DT + 1e-9)


def test_noise_statistics_match_the_config() -> None:
    cfg = MocapConfig(position_noise_m=0.002, orientation_noise_rad=0.01, latency_s=0.0)
    out = run(MocapEmulator(cfg, np.random.default_rng(1)), 10.0)
    drone = [s for _, b, s in out if b == "uav0"]
    err = np.array([s.p for s in drone]) - np.array([1.0, 2.0, 3.0])
    assert np.all(np.abs(err.mean(axis=0)) < 0.0003)
    assert np.allclose(err.std(axis=0), 0.002, rtol=0.1)
    angles = np.array([quat.angle_between(s.q, bodies_at(s.t_s - 1000.0)["uav0"].q) for s in drone])
    # |δ| of a 3-D Gaussian rotation vector: Maxwell, mean 2σ·sqrt(2/π)
    assert angles.mean() == pytest.approx(0.01 * 2 * np.sqrt(2 / np.pi), rel=0.1)
    assert all(abs(np.linalg.norm(s.q) - 1.0) < 1e-12 and s.q[0] >= 0 for s in drone)


def test_dropouts_and_determinism() -> None:
    cfg = MocapConfig(dropout_probability=0.2)
    a = MocapEmulator(cfg, np.random.default_rng(7))
    out_a = run(a, 5.0)
    assert a.stats.dropped / a.stats.captured == pytest.approx(0.2, abs=0.03)
    out_b = run(MocapEmulator(cfg, np.random.default_rng(7)), 5.0)
    assert len(out_a) == len(out_b)
    for (_, body_a, sample_a), (_, body_b, sample_b) in zip(out_a, out_b, strict=True):
        assert body_a == body_b and np.array_equal(sample_a.p, sample_b.p)


def test_jitter_delays_and_can_reorder() -> None:
    cfg = MocapConfig(latency_s=0.005, latency_jitter_s=0.03)
    out = run(MocapEmulator(cfg, np.random.default_rng(3)), 3.0)
    stamps = [s.t_s for _, b, s in out if b == "load"]
    assert any(b < a for a, b in itertools.pairwise(stamps)), "expected out-of-order samples"
    for delivered, _, s in out:
        assert 0.005 - DT <= delivered - (s.t_s - 1000.0) <= 0.035 + DT


def test_config_validation_and_rate_gate() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        MocapConfig(rate_hz=0.0)
    with pytest.raises(ValueError, match="dropout_probability"):
        MocapConfig(dropout_probability=1.5)
    gate = RateGate(100.0)
    hits = sum(gate.due(k * DT) for k in range(1000))
    assert hits == 100


# --- over Zenoh (loopback only, multicast scouting off) -------------------------------------


def test_samples_and_truth_over_zenoh(tcp_port: int) -> None:
    import zenoh

    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    received: dict[str, list[Any]] = {}
    lock = threading.Lock()
    done = threading.Event()

    def on_sample(sample: Any) -> None:
        with lock:
            received.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())
            if len(received) == 3 and all(len(v) >= 20 for v in received.values()):
                done.set()

    pub_conf = loopback_config(listen=[endpoint])
    sub_conf = loopback_config(connect=[endpoint])
    with zenoh.open(pub_conf) as pub_session, zenoh.open(sub_conf) as sub_session:
        sub = sub_session.declare_subscriber("flycrane/team_a/**", on_sample)
        publisher = ZenohMocapPublisher(pub_session, "team_a", ["load", "uav0"])
        emulator = MocapEmulator(MocapConfig(), np.random.default_rng(0))
        try:
            t = 0.0
            for _ in range(3000):  # ≤ 3 s of simulated time; stop as soon as enough arrived
                samples = emulator.update(t, 2000.0 + t, bodies_at(t))
                publisher.publish_encoded(
                    (mocap_key("team_a", body), sample.to_json()) for body, sample in samples
                )
                if round(t / DT) % 10 == 0:
                    publisher.publish_truth(encode_truth(2000.0 + t, t, bodies_at(t)))
                t += DT
                if done.wait(DT):
                    break
            assert done.is_set(), f"received only { ({k: len(v) for k, v in received.items()}) }"
        finally:
            publisher.close()
            sub.undeclare()
    with lock:
        assert set(received) == {
            "flycrane/team_a/mocap/load",
            "flycrane/team_a/mocap/uav0",
            "flycrane/team_a/sim/truth",
        }
        sample = PoseSample.from_json(received["flycrane/team_a/mocap/uav0"][-1])
        assert np.linalg.norm(sample.p - [1.0, 2.0, 3.0]) < 0.005  # 0.5 mm noise
        decode_truth(received["flycrane/team_a/sim/truth"][-1])


def test_the_simulators_mocap_takes_the_bridges_code_path() -> None:
    """``flycrane-sitl run`` sends the emulator's samples through the MoCap bridge: the
    poses come out as the emulator captured them, stamped with their capture time;
    one reordered by the jitter is dropped (and counted) as a real bridge's would be."""
    from groundstation.mocap.bridge import Bridge, BridgeConfig
    from sitl.run import _bridged

    cfg = MocapConfig(latency_s=0.005, latency_jitter_s=0.02, dropout_probability=0.05)
    emulator = MocapEmulator(cfg, np.random.default_rng(5))
    bridge = Bridge(
        "t", BridgeConfig(bodies={"load": "load", "uav0": "uav0"}, latency_s=0.005), "sitl"
    )
    sent: list[tuple[str, PoseSample]] = []
    got: list[tuple[str, PoseSample]] = []
    for k in range(round(2.0 / DT)):
        t = k * DT
        samples = emulator.update(t, 1000.0 + t, bodies_at(t))
        sent += samples
        got += [
            (key.rsplit("/", 1)[1], PoseSample.from_json(payload))
            for key, payload in _bridged(bridge, samples)
        ]
    by_stamp = {(body, s.t_s): s for body, s in sent}
    assert len(got) > 0.8 * len(sent)
    for body, s in got:
        match = [o for (b, t), o in by_stamp.items() if b == body and abs(t - s.t_s) < 1e-6]
        assert len(match) == 1, (body, s.t_s)
        np.testing.assert_allclose(s.p, match[0].p, atol=1e-12)
        assert quat.angle_between(s.q, match[0].q) < 1e-9
    stats = bridge.stats
    assert sum(st.published for st in stats.values()) == len(got)
    # the jitter reorders: those come after a newer one and are refused, never flown on
    assert sum(st.invalid for st in stats.values()) == len(sent) - len(got) > 0
    assert sum(st.rejected for st in stats.values()) == 0


def test_a_mocap_clock_offset_shifts_the_stamps_the_bridge_writes() -> None:
    """``{"mocap_clock_s": -0.3}``: the bridge stamps on a MoCap computer's clock 0.3 s
    behind, so every pose it publishes is stamped 0.3 s before it was captured."""
    from groundstation.mocap.bridge import Bridge, BridgeConfig
    from sitl.run import _bridged

    bridge = Bridge("t", BridgeConfig(bodies={"load": "load"}, latency_s=0.005), "sitl")
    sample = PoseSample(t_s=1000.0, p=np.array([0.0, 0.0, 1.0]), q=quat.IDENTITY.copy())
    ((_, payload),) = _bridged(bridge, [("load", sample)])
    assert PoseSample.from_json(payload).t_s == pytest.approx(1000.0)
    later = PoseSample(t_s=1001.0, p=np.array([0.0, 0.0, 1.0]), q=quat.IDENTITY.copy())
    ((_, payload),) = _bridged(bridge, [("load", later)], clock_offset_s=-0.3)
    assert PoseSample.from_json(payload).t_s == pytest.approx(1000.7)
