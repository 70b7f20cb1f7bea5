"""Consensus inbox (onboard.control.exchange): fresh slots, slow links, in time, the policies."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.control.exchange import SLOW_LINK_TICKS, ConsensusExchange, apply_policy
from onboard.protocol.codec import ConsensusDecoder, ConsensusMessage, encode_consensus

H, NZ, HASH = 4, 3, 0xABC


def _exchange() -> ConsensusExchange:
    return ConsensusExchange(ConsensusDecoder(HASH, H, NZ, 3, allowed_senders=(1, 2)), (1, 2), 3)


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


def test_the_previous_ticks_last_vector_is_pipelined_other_late_ones_dropped() -> None:
    ex = _exchange()
    ex.begin(10, 1)
    _send(ex, 1, 10, 0, 1.0)  # late within the tick: dropped
    _send(ex, 2, 9, 2, 2.0)  # tick 9's last iteration: used in tick 10
    assert ex.fresh() == {}
    assert ex.missing() == (1, 2)
    assert ex.record_misses() == (1, 2)  # both still missed this iteration
    assert ex.stats.deadline_misses == 1 and ex.stats.by_peer_misses == {1: 1, 2: 1}
    late = ex.take_late()
    assert set(late) == {2} and (late[2].tick, late[2].iteration) == (9, 2)
    np.testing.assert_array_equal(late[2].z, _z(2.0))
    assert ex.in_time() == (1, 2)  # both heard within the last tick
    assert ex.take_late() == {}  # handed out once


def test_a_neighbour_fresh_in_a_tick_keeps_its_copy_from_then() -> None:
    ex = _exchange()
    ex.begin(9, 1)
    _send(ex, 1, 9, 1, 1.0)  # in time for its iteration
    assert set(ex.fresh()) == {1}
    assert ex.take_late() == {}
    ex.begin(9, 2)
    ex.begin(10, 0)
    _send(ex, 1, 9, 2, 2.0)  # tick 9's last one, late: not pipelined ...
    assert ex.take_late() == {}
    assert ex.in_time() == (1,)  # ... but agent 1 is in time


def test_a_link_is_pipelined_after_slow_link_ticks_without_a_fresh_vector() -> None:
    ex = _exchange()
    ex.begin(9, 0)
    _send(ex, 1, 9, 0, 0.0)
    ex.take_late()  # agent 1 fresh in tick 9
    handed = {}
    for tick in range(10, 10 + SLOW_LINK_TICKS + 1):
        ex.begin(tick, 0)
        _send(ex, 1, tick - 1, 2, float(tick))  # every later vector late
        handed[tick] = set(ex.take_late())
    assert all(handed[t] == set() for t in range(10, 10 + SLOW_LINK_TICKS))
    assert handed[10 + SLOW_LINK_TICKS] == {1}


def test_only_the_newest_late_vector_counts() -> None:
    ex = _exchange()
    ex.begin(10, 2)
    _send(ex, 1, 9, 2, 2.0)
    _send(ex, 1, 9, 1, 1.0)  # reordered on the wire: older than the one held
    assert ex.take_late()[1].iteration == 2
    _send(ex, 1, 9, 0, 0.0)  # older than the one handed out
    assert ex.take_late() == {}


def test_a_fresh_vector_supersedes_late_ones() -> None:
    ex = _exchange()
    ex.begin(10, 1)
    _send(ex, 2, 10, 0, 1.0)
    _send(ex, 2, 10, 1, 5.0)
    assert ex.take_late() == {}
    assert ex.in_time() == (2,)
    _send(ex, 2, 10, 0, 1.0)  # a duplicate of an older slot, after the fresh one
    assert ex.take_late() == {}


def test_skipped_slots_become_late_vectors() -> None:
    ex = _exchange()
    ex.begin(10, 0)
    _send(ex, 1, 11, 2, 3.0)  # a faster neighbour
    ex.begin(12, 0)  # we skipped tick 11
    late = ex.take_late()
    assert (late[1].tick, late[1].iteration) == (11, 2)


def test_vectors_older_than_the_last_tick_are_not_used_nor_in_time() -> None:
    ex = _exchange()
    ex.begin(10, 0)
    _send(ex, 1, 9, 1, 1.0)  # older than tick 9's last iteration
    _send(ex, 2, 9, 2, 2.0)  # tick 9's last iteration: still usable
    assert set(ex.take_late()) == {2}
    assert ex.in_time() == (2,)
    ex.begin(11, 0)  # a tick later, tick 9's vector is too old as well
    assert ex.take_late() == {} and ex.in_time() == ()


def test_exchange_needs_an_iteration() -> None:
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        ConsensusExchange(ConsensusDecoder(HASH, H, NZ, 3), (1,), 0)


def test_policies_on_top_of_fresh_and_late() -> None:
    known = {1: _z(0.0), 2: _z(0.0)}
    fresh = {2: _z(2.0)}
    late = {1: _z(1.0)}
    kept = apply_policy("reuse_last", fresh, {}, (1,), known)
    np.testing.assert_array_equal(kept[1], _z(0.0))
    np.testing.assert_array_equal(kept[2], _z(2.0))
    newest = apply_policy("wait", fresh, late, (1,), known)
    np.testing.assert_array_equal(newest[1], _z(1.0))
    assert set(apply_policy("drop", fresh, late, (1,), known)) == {2}
