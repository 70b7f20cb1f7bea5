"""The simulator's realism profiles (sitl.profile): what each effect draws, from a seed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from onboard.config import TEAMS_DIR, load_team
from onboard.protocol.truth import BodyState
from sitl import profile
from sitl.mocap import MocapConfig, MocapEmulator
from sitl.plants.world import Mismatch

TEAM = load_team(TEAMS_DIR / "paper3.toml")
BASE = MocapConfig()


def test_profiles_and_effect_lists_parse_and_bad_ones_are_named() -> None:
    assert profile.parse_profile("nominal") == ()
    assert profile.parse_profile("realistic") == profile.EFFECTS
    assert profile.parse_profile("mocap, wind") == ("wind", "mocap")  # in EFFECTS order
    with pytest.raises(ValueError, match="--profile: gusts unknown"):
        profile.parse_profile("wind,gusts")
    with pytest.raises(ValueError, match="--profile"):
        profile.parse_profile("")


def test_nominal_draws_nothing() -> None:
    p = profile.draw(TEAM, (), 7, BASE)
    assert p.wind is None and p.mocap == BASE and p.position_lag_s == 0.0
    assert p.mismatch == Mismatch() and not p.battery_sag
    assert p.bridge_latency_s == BASE.latency_s
    assert p.summary() == {"profile": "nominal", "seed": 7, "battery_sag": False}


def test_realistic_draws_within_the_documented_ranges_and_a_seed_repeats() -> None:
    p = profile.draw(TEAM, profile.EFFECTS, 3, BASE)
    m = p.mismatch
    n = TEAM.n_robots
    assert len(m.robot_mass_scales) == n
    assert all(abs(x - 1.0) <= profile.MASS_REL for x in (m.load_mass_scale, *m.robot_mass_scales))
    assert all(abs(d) <= profile.CABLE_M for c in m.cable_length_offsets_m for d in c)
    assert all(
        abs(x) <= profile.ATTACH_M for pair in m.attach_point_errors_m for e in pair for x in e
    )
    assert all(abs(x - 1.0) <= profile.ROTOR_REL for r in m.rotor_thrust_scales for x in r)
    assert p.wind is not None and p.wind.mean_mps[2] == 0.0
    assert math.hypot(*p.wind.mean_mps[:2]) <= profile.WIND_MEAN_MPS[1]
    lo, hi = profile.MOCAP_LATENCY_S
    assert lo <= p.mocap.latency_s <= hi and p.bridge_latency_s == pytest.approx(0.015)
    assert p.mocap.occlusion_rate_hz > 0 and p.mocap.dropout_probability > 0
    assert profile.EKF_LAG_S[0] <= p.position_lag_s <= profile.EKF_LAG_S[1]
    assert p.battery_sag
    assert profile.draw(TEAM, profile.EFFECTS, 3, BASE) == p  # the same seed, the same world
    assert profile.draw(TEAM, profile.EFFECTS, 4, BASE) != p
    # each effect has its own stream: the masses of seed 3 do not depend on the wind
    alone = profile.draw(TEAM, ("masses",), 3, BASE)
    assert alone.mismatch.robot_mass_scales == m.robot_mass_scales and alone.wind is None
    summary = p.summary()
    assert (
        summary["profile"] == ",".join(profile.EFFECTS) and len(summary["rotor_thrust_scales"]) == n
    )


def test_a_sagging_pack_lowers_the_thrust_with_the_voltage_squared() -> None:
    assert profile.sag_thrust_scale(100.0) == pytest.approx(1.0)
    assert profile.sag_thrust_scale(0.0) == pytest.approx((3.5 / 4.2) ** 2)
    assert profile.sag_thrust_scale(76.0) == pytest.approx(((3.5 + 0.7 * 0.76) / 4.2) ** 2)


def test_occlusions_take_a_body_away_for_tens_of_milliseconds() -> None:
    cfg = MocapConfig(rate_hz=120.0, latency_s=0.0, occlusion_rate_hz=2.0, occlusion_s=(0.03, 0.1))
    emu = MocapEmulator(cfg, np.random.default_rng(1))
    body = {"load": BodyState(p=np.zeros(3), q=np.array([1.0, 0.0, 0.0, 0.0]))}
    seen = []
    for k in range(30_000):  # 30 s of 1 ms physics batches
        t = k * 0.001
        seen += [t for _, _ in emu.update(t, 1.8e9 + t, body)]
    gaps = np.diff(seen)
    long = gaps[gaps > 1.5 / 120.0]
    assert emu.stats.occluded > 0 and emu.stats.occluded == emu.stats.dropped
    assert 30 <= len(long) <= 90  # about 2 per second
    # a gap is one occlusion (uniform 30-100 ms) plus a frame; two back to back are rare
    assert long.min() >= 0.03 and np.quantile(long, 0.9) <= 0.1 + 2 / 120.0


def test_the_draw_is_read_back_from_the_simulators_log(tmp_path: Path) -> None:
    p = profile.draw(TEAM, ("wind", "ekf"), 5, BASE)
    log = tmp_path / "sitl.log"
    log.write_text(f"starting\n{profile.LOG_PREFIX}{json.dumps(p.summary())}\nvehicle 0 ready\n")
    assert profile.drawn(log) == json.loads(json.dumps(p.summary()))
    log.write_text(f"{profile.LOG_PREFIX}{{not json\n")
    assert profile.drawn(log) is None
    assert profile.drawn(tmp_path / "missing.log") is None
