"""Partition-based ADMM (paper §III-B): the algebra of (16)–(17) and the node shift."""

from __future__ import annotations

import numpy as np

from onboard.config import ConsensusPart
from onboard.core import admm

RNG = np.random.default_rng(11)
PARTS = (ConsensusPart("position", 20.0), ConsensusPart("angular_velocity", 10.0))


def test_expanded_penalty_equals_the_penalty_of_16_up_to_a_constant() -> None:
    layout = admm.ConsensusLayout.from_parts(PARTS)
    H, nz = 5, layout.n_z
    q, zi_k = RNG.normal(size=(H, nz)), RNG.normal(size=(H, nz))
    zj_k = [RNG.normal(size=(H, nz)) for _ in range(3)]
    W, G = admm.primal_terms(layout, q, zi_k, zj_k)

    def direct(z: np.ndarray) -> float:
        pen = sum(np.sum(layout.rho * (z - 0.5 * (zi_k + zj)) ** 2) for zj in zj_k)
        return float(np.sum(q * z) + pen)

    def expanded(z: np.ndarray) -> float:
        full = layout.embed(z)
        return float(np.sum(W * full**2) + np.sum(G * full))

    z1, z2 = RNG.normal(size=(H, nz)), RNG.normal(size=(H, nz))
    assert np.isclose(direct(z1) - expanded(z1), direct(z2) - expanded(z2))


def test_dual_update_is_17() -> None:
    layout = admm.ConsensusLayout.from_parts(PARTS)
    q, zi = RNG.normal(size=(4, 6)), RNG.normal(size=(4, 6))
    zj = [RNG.normal(size=(4, 6)), RNG.normal(size=(4, 6))]
    expected = q + layout.rho * ((zi - zj[0]) + (zi - zj[1]))
    np.testing.assert_allclose(admm.dual_update(layout, q, zi, zj), expected)


def test_shift_nodes() -> None:
    v = np.arange(10.0).reshape(5, 2)
    np.testing.assert_allclose(admm.shift_nodes(v, 1.0), np.vstack([v[1:], v[-1:]]))
    np.testing.assert_allclose(admm.shift_nodes(v, 0.5)[0], 0.5 * (v[0] + v[1]))
    np.testing.assert_allclose(admm.shift_nodes(v, 0.0), v)
