"""Ground-truth samples of the simulator (``sim/truth``, docs/design.md §6, §9).

Wire format, UTF-8 JSON::

    {"t": unix_s, "sim_time_s": s,
     "bodies": {"load": {"p": [...], "q": [...], "v": [...], "w": [...]},
                "uav0": {...}, ...},
     "extra": {...}}

``v`` is the world-frame velocity [m/s], ``w`` the body-frame angular
velocity [rad/s]; ``extra`` carries simulator specifics (e.g. cable tensions).
The simulator writes it, the ground station's recorder and report read it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BodyState:
    """Ground truth of one body (world ENU; ``w`` in the body frame)."""

    p: FloatArray
    q: FloatArray
    v: FloatArray = field(default_factory=lambda: np.zeros(3))
    w: FloatArray = field(default_factory=lambda: np.zeros(3))


def encode_truth(
    t_unix: float,
    sim_time_s: float,
    bodies: Mapping[str, BodyState],
    extra: Mapping[str, Any] | None = None,
) -> bytes:
    """Serialise a ground-truth snapshot (JSON)."""
    payload = {
        "t": float(t_unix),
        "sim_time_s": float(sim_time_s),
        "bodies": {
            name: {
                "p": _floats(b.p),
                "q": _floats(b.q),
                "v": _floats(b.v),
                "w": _floats(b.w),
            }
            for name, b in bodies.items()
        },
        "extra": dict(extra or {}),
    }
    return json.dumps(payload, separators=(",", ":")).encode("utf-8")


#: Length of each vector of a body in the ground truth.
_TRUTH_VECTORS: dict[str, int] = {"p": 3, "q": 4, "v": 3, "w": 3}


def decode_truth(payload: bytes | str) -> tuple[float, float, dict[str, BodyState]]:
    """Inverse of :func:`encode_truth` (``extra`` is dropped).

    Network input: anything that is not a ground-truth object (wrong types,
    missing keys, non-finite numbers, vectors of the wrong length, invalid
    UTF-8, JSON nested too deeply) raises ``ValueError`` naming the field,
    never another exception.
    """
    try:
        obj = json.loads(payload)
    except RecursionError:
        raise ValueError("truth: not valid JSON: nested too deeply") from None
    except TypeError as exc:
        raise ValueError(f"truth: payload must be bytes or str: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"truth: must be a JSON object, got {type(obj).__name__}")
    t = _truth_number(obj, "t", "truth")
    sim_time = _truth_number(obj, "sim_time_s", "truth")
    raw_bodies = obj.get("bodies")
    if not isinstance(raw_bodies, dict):
        raise ValueError("truth.bodies: must be an object")
    bodies: dict[str, BodyState] = {}
    for name, b in raw_bodies.items():
        where = f"truth.bodies.{name[:40]}"
        if not isinstance(b, dict):
            raise ValueError(f"{where}: must be an object")
        vectors = [_truth_vector(b, k, n, where) for k, n in _TRUTH_VECTORS.items()]
        bodies[name] = BodyState(*vectors)
    return t, sim_time, bodies


def _truth_number(obj: Mapping[str, Any], key: str, where: str) -> float:
    value = obj.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where}.{key}: must be a number")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"{where}.{key}: must be finite")
    return x


def _truth_vector(obj: Mapping[str, Any], key: str, n: int, where: str) -> FloatArray:
    value = obj.get(key)
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{where}.{key}: must be a list of {n} numbers")
    return np.array([_truth_number({key: x}, key, where) for x in value], dtype=float)


def _floats(a: ArrayLike) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).ravel()]
