"""Consensus inbox (onboard.exchange): fresh slots, late vectors dropped, the policies."""

from __future__ import annotations

import numpy as np

from onboard.codec import ConsensusDecoder, ConsensusMessage, encode_consensus
from onboard.exchange import ConsensusExchange, apply_policy

H, NZ, HASH = 4, 3, 0xABC


def _exchange() -> ConsensusExchange:
    return ConsensusExchange(ConsensusDecoder(HASH, H, NZ, 3, allowed_senders=(1, 2)), (1, 2))


def _z(value: float) -> np.ndarray:
    return np.arange(H * NZ, dtype=float).reshape(H, NZ) + value


def _send(ex: ConsensusExchange, j: int, tick: int, it: int, value: float) -> None:
    msg = ConsensusMessage(j, HASH, tick, it, it == 2, 0.0, _z(value))
    ex.on_payload(encode_consensus(msg))


def test_fresh_is_only_the_current_slot() -> None:
    ex = _exchange()
    ex.begin(10, 1)
    _send(ex, 1, 10, 1, 100.0)
    _send(ex, 2, 10, 2, 200.0)  # a faster neighbour: kept for its slot
    assert set(ex.fresh()) == {1}
    assert ex.missing() == (2,)
    ex.begin(10, 2)
    assert set(ex.fresh()) == {2}
    np.testing.assert_array_equal(ex.fresh()[2], _z(200.0))


def test_older_slots_are_dropped_and_the_sender_still_heard() -> None:
    ex = _exchange()
    ex.begin(10, 1)
    _send(ex, 1, 10, 0, 1.0)  # late: its iteration is over
    assert ex.fresh() == {}
    assert ex.missing() == (1, 2)
    assert ex.record_misses() == (1, 2)
    assert ex.stats.deadline_misses == 1 and ex.stats.by_peer_misses == {1: 1, 2: 1}


def test_policies_on_top_of_fresh_and_late() -> None:
    known = {1: _z(0.0), 2: _z(0.0)}
    fresh = {2: _z(2.0)}
    kept = apply_policy("reuse_last", fresh, (1,), known)
    np.testing.assert_array_equal(kept[1], _z(0.0))
    np.testing.assert_array_equal(kept[2], _z(2.0))
    assert set(apply_policy("drop", fresh, (1,), known)) == {2}
