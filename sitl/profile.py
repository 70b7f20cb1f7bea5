"""Realism profiles of the simulator (``flycrane-sitl run --profile``), sans IO.

The nominal world is kind: it is built from the team file exactly, blows no wind and
has a MoCap of 5 ms latency and sub-millimetre noise. A profile draws, from one seed,
what a real team gets wrong against its team file. The controllers keep the team
file; only the simulated world, its autopilots and its MoCap change. The effects,
each on its own or all together (``realistic``):

============  =====================================================================
``wind``      a mean wind, horizontal, of a speed uniform in
              :data:`WIND_MEAN_MPS` and a random direction, plus gusts: first-order
              Gauss-Markov per axis (the form of Dryden's longitudinal spectrum) of
              standard deviation :data:`GUST_STD_MPS` and time constant 2 s, on
              every drone and the load (quadratic drag, ``sitl.plants.world.Wind``).
              Assumed: the drafts of an indoor hall, not a measured site.
``masses``    every robot's and the load's mass off by a factor uniform in
              1 ± :data:`MASS_REL`.
``cables``    every cable's length off by up to ± :data:`CABLE_M` and every
              attachment point by up to ± :data:`ATTACH_M` per axis (uniform).
``thrust``    every rotor's thrust per commanded newton off by up to
              ± :data:`ROTOR_REL` (uniform): propellers and motors differ.
``mocap``     latency uniform in :data:`MOCAP_LATENCY_S` (the bridge is told the
              middle of it, as an operator's ``--latency-ms`` would be),
              :data:`MOCAP_JITTER_S` of jitter, :data:`MOCAP_NOISE_M` /
              :data:`MOCAP_NOISE_RAD` of noise, 1 % of lost samples and short
              occlusions (:data:`OCCLUSION_RATE_HZ` per body, 30–100 ms).
``ekf``       the autopilot's local position and velocity lag the vehicle by a
              time uniform in :data:`EKF_LAG_S`, as an EKF fusing delayed vision
              (the attitude does not).
``battery``   the rotors' thrust follows the pack's voltage squared
              (:func:`sag_thrust_scale`): a drained pack lowers the thrust limit.
============  =====================================================================

Defaults are the issue's ranges (masses ±10 %, cables ±2 cm, attachment points
±1 cm, rotors a few percent, MoCap 10–20 ms); where there is no source the value
is marked assumed above.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from onboard.config import TeamConfig
from sitl.mocap import MocapConfig
from sitl.plants.world import Mismatch, Wind
from sitl.px4.autopilot import CELL_FULL_V, cell_voltage_v

EFFECTS: tuple[str, ...] = ("wind", "masses", "cables", "thrust", "mocap", "ekf", "battery")
#: Named profiles: the effects each turns on.
PROFILES: Mapping[str, tuple[str, ...]] = {"nominal": (), "realistic": EFFECTS}

WIND_MEAN_MPS = (0.0, 1.0)
GUST_STD_MPS = 0.3
MASS_REL = 0.10
CABLE_M = 0.02
ATTACH_M = 0.01
ROTOR_REL = 0.03
MOCAP_LATENCY_S = (0.010, 0.020)
MOCAP_JITTER_S = 0.002
MOCAP_NOISE_M = 0.001
MOCAP_NOISE_RAD = 0.003
MOCAP_DROPOUT = 0.01
OCCLUSION_RATE_HZ = 0.2
EKF_LAG_S = (0.005, 0.015)


def parse_profile(text: str) -> tuple[str, ...]:
    """``nominal``, ``realistic`` or a comma-separated list of :data:`EFFECTS`; the
    effects, in :data:`EFFECTS` order. ValueError naming what is unknown."""
    if text in PROFILES:
        return PROFILES[text]
    asked = [w.strip() for w in text.split(",") if w.strip()]
    unknown = [w for w in asked if w not in EFFECTS]
    if unknown or not asked:
        raise ValueError(
            f"--profile: {', '.join(unknown) or repr(text)} unknown; use "
            f"{' or '.join(PROFILES)}, or effects among {', '.join(EFFECTS)}"
        )
    return tuple(e for e in EFFECTS if e in asked)


@dataclass(frozen=True)
class Perturbation:
    """One draw of a profile: what the simulated world gets wrong."""

    effects: tuple[str, ...]
    seed: int
    mismatch: Mismatch
    wind: Wind | None
    mocap: MocapConfig
    #: The latency the MoCap bridge is told (the operator's estimate) [s].
    bridge_latency_s: float
    #: The autopilots' local-position lag [s].
    position_lag_s: float
    #: Whether the rotors' thrust follows the battery's voltage.
    battery_sag: bool

    def summary(self) -> dict[str, Any]:
        """The drawn values, JSON-ready (a campaign row's perturbation)."""
        m = self.mismatch
        out: dict[str, Any] = {"profile": ",".join(self.effects) or "nominal", "seed": self.seed}
        if "masses" in self.effects:
            out["load_mass_scale"] = round(m.load_mass_scale, 4)
            out["robot_mass_scales"] = [round(x, 4) for x in m.robot_mass_scales]
        if "cables" in self.effects:
            out["cable_offsets_m"] = [[round(x, 4) for x in c] for c in m.cable_length_offsets_m]
            out["attach_errors_m"] = [
                [[round(x, 4) for x in e] for e in pair] for pair in m.attach_point_errors_m
            ]
        if "thrust" in self.effects:
            out["rotor_thrust_scales"] = [[round(x, 4) for x in r] for r in m.rotor_thrust_scales]
        if self.wind is not None:
            out["wind_mean_mps"] = [round(x, 3) for x in self.wind.mean_mps]
            out["gust_std_mps"] = self.wind.gust_std_mps
        if "mocap" in self.effects:
            out["mocap_latency_s"] = round(self.mocap.latency_s, 4)
            out["bridge_latency_s"] = round(self.bridge_latency_s, 4)
        if "ekf" in self.effects:
            out["position_lag_s"] = round(self.position_lag_s, 4)
        out["battery_sag"] = self.battery_sag
        return out


def draw(team: TeamConfig, effects: Collection[str], seed: int, mocap: MocapConfig) -> Perturbation:
    """The perturbation of ``effects`` for ``team``, from ``seed`` (the same seed always
    draws the same world, whichever effects are on: each effect has its own stream)."""
    n = team.n_robots
    streams = {e: np.random.default_rng([seed, k]) for k, e in enumerate(EFFECTS)}

    def uniform(effect: str, half: float, shape: tuple[int, ...]) -> np.ndarray:
        return streams[effect].uniform(-half, half, size=shape)

    drawn: dict[str, Any] = {}  # Mismatch's fields, as the effects draw them
    if "masses" in effects:
        scales = 1.0 + uniform("masses", MASS_REL, (n + 1,))
        drawn["load_mass_scale"] = float(scales[0])
        drawn["robot_mass_scales"] = tuple(float(x) for x in scales[1:])
    if "cables" in effects:
        lengths = uniform("cables", CABLE_M, (n, 2))
        attach = uniform("cables", ATTACH_M, (n, 2, 3))
        drawn["cable_length_offsets_m"] = tuple((float(a), float(b)) for a, b in lengths)
        drawn["attach_point_errors_m"] = tuple((_vec3(e[0]), _vec3(e[1])) for e in attach)
    if "thrust" in effects:
        rotors = 1.0 + uniform("thrust", ROTOR_REL, (n, 4))
        drawn["rotor_thrust_scales"] = tuple(
            (float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in rotors
        )
    mismatch = Mismatch(**drawn)
    wind = None
    if "wind" in effects:
        rng = streams["wind"]
        speed = float(rng.uniform(*WIND_MEAN_MPS))
        heading = float(rng.uniform(0.0, 2.0 * np.pi))
        mean = (speed * float(np.cos(heading)), speed * float(np.sin(heading)), 0.0)
        wind = Wind(mean_mps=mean, gust_std_mps=GUST_STD_MPS)
    bridge_latency = mocap.latency_s
    if "mocap" in effects:
        latency = float(streams["mocap"].uniform(*MOCAP_LATENCY_S))
        bridge_latency = 0.5 * (MOCAP_LATENCY_S[0] + MOCAP_LATENCY_S[1])
        mocap = replace(
            mocap,
            latency_s=latency,
            latency_jitter_s=MOCAP_JITTER_S,
            position_noise_m=MOCAP_NOISE_M,
            orientation_noise_rad=MOCAP_NOISE_RAD,
            dropout_probability=MOCAP_DROPOUT,
            occlusion_rate_hz=OCCLUSION_RATE_HZ,
        )
    lag = float(streams["ekf"].uniform(*EKF_LAG_S)) if "ekf" in effects else 0.0
    return Perturbation(
        effects=tuple(e for e in EFFECTS if e in effects),
        seed=seed,
        mismatch=mismatch,
        wind=wind,
        mocap=mocap,
        bridge_latency_s=bridge_latency,
        position_lag_s=lag,
        battery_sag="battery" in effects,
    )


def sag_thrust_scale(remaining_pct: float) -> float:
    """The thrust a pack at ``remaining_pct`` gives against a full one: (V / V_full)²,
    the cell voltage linear in the charge (``sitl.px4.autopilot``). A full pack 1, an
    empty one (3.5 / 4.2)² = 0.69."""
    return (cell_voltage_v(remaining_pct) / CELL_FULL_V) ** 2


#: How ``flycrane-sitl run`` prints its draw on stdout (then JSON, :meth:`Perturbation.summary`).
LOG_PREFIX = "profile: "


def drawn(sitl_log: Path) -> dict[str, Any] | None:
    """The draw a ``flycrane-sitl run`` printed in ``sitl_log`` (None: none found)."""
    try:
        lines = sitl_log.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in lines:
        if line.startswith(LOG_PREFIX):
            try:
                found = json.loads(line[len(LOG_PREFIX) :])
            except ValueError:
                return None
            return found if isinstance(found, dict) else None
    return None


def _vec3(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


__all__ = [
    "EFFECTS",
    "LOG_PREFIX",
    "PROFILES",
    "Perturbation",
    "draw",
    "drawn",
    "parse_profile",
    "sag_thrust_scale",
]
