"""Partition-based ADMM on the load trajectory (paper §III-B, docs/design.md §5).

Robot i keeps a consensus vector z_i (H nodes × n_z numbers: the configured
parts of its load copy) and a dual q_i of the same shape. Per iteration:

* primal (16): argmin J_i + q_iᵀ z_i + Σ_{j∈N_i} ||z_i − ½(z_i^k + z_j^k)||²_ρ,
  which the OCP receives expanded as Σ_h zᵀ diag(W) z + G_hᵀ z with
  W = |N_i| ρ and G = q_i − ρ Σ_j (z_i^k + z_j^k)  (constant terms dropped);
* exchange z_i^{k+1} with the neighbours;
* dual (17): q_i ← q_i + ρ Σ_{j∈N_i} (z_i^{k+1} − z_j^{k+1}).

Pure functions on arrays: no networking here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from onboard.config import ConsensusPart
from onboard.core.ocp import Z_FULL

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Where each part sits in the OCP's full 9-entry consensus node [p_L, v_L, ω_L].
PART_COLUMNS: dict[str, tuple[int, int, int]] = {
    "position": (0, 1, 2),
    "velocity": (3, 4, 5),
    "angular_velocity": (6, 7, 8),
}


@dataclass(frozen=True)
class ConsensusLayout:
    """Which entries of the load trajectory are agreed on, and their ρ."""

    columns: IntArray
    rho: FloatArray

    @classmethod
    def from_parts(cls, parts: Sequence[ConsensusPart]) -> ConsensusLayout:
        cols = [c for part in parts for c in PART_COLUMNS[part.name]]
        rho = [part.rho for part in parts for _ in PART_COLUMNS[part.name]]
        return cls(np.array(cols, dtype=np.int64), np.array(rho, dtype=float))

    @property
    def n_z(self) -> int:
        return int(self.columns.size)

    def select(self, full: FloatArray) -> FloatArray:
        """(H, 9) full consensus trajectory → (H, n_z) consensus vector z."""
        return np.ascontiguousarray(full[:, self.columns])

    def embed(self, z: FloatArray) -> FloatArray:
        """(…, n_z) → (…, 9) with zeros in the parts not agreed on."""
        out = np.zeros((*z.shape[:-1], Z_FULL))
        out[..., self.columns] = z
        return out


def primal_terms(
    layout: ConsensusLayout,
    dual: FloatArray,
    z_self: FloatArray,
    z_neighbours: Sequence[FloatArray],
) -> tuple[FloatArray, FloatArray]:
    """(W, G) of the expanded ADMM penalty of (16), in the OCP's 9-entry layout.

    W (9,) multiplies z² per node, G (H, 9) is the linear term.
    """
    deg = len(z_neighbours)
    W = layout.embed(deg * layout.rho)
    lin = dual - layout.rho * sum((z_self + zj for zj in z_neighbours), np.zeros_like(z_self))
    return W, layout.embed(lin)


def dual_update(
    layout: ConsensusLayout,
    dual: FloatArray,
    z_self: FloatArray,
    z_neighbours: Sequence[FloatArray],
) -> FloatArray:
    """Dual step (17): q_i + ρ Σ_j (z_i − z_j)."""
    diff = sum((z_self - zj for zj in z_neighbours), np.zeros_like(z_self))
    return dual + layout.rho * diff


def disagreement(z_self: FloatArray, z_neighbours: Sequence[FloatArray]) -> float:
    """Largest ∞-norm difference between z_i and any neighbour's z_j."""
    if not z_neighbours:
        return 0.0
    return max(float(np.max(np.abs(z_self - zj))) for zj in z_neighbours)


def shift_nodes(values: FloatArray, nodes: float) -> FloatArray:
    """Warm-start shift of a node trajectory by ``nodes`` (may be fractional).

    Row h of the result is the linear interpolation of ``values`` at h + nodes,
    holding the last row beyond the end. A shift by exactly one node is the
    classic "drop the first node, repeat the last".
    """
    n = values.shape[0]
    t = np.minimum(np.arange(n) + nodes, n - 1)
    lo = np.floor(t).astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    frac = (t - lo)[:, None]
    return (1 - frac) * values[lo] + frac * values[hi]
