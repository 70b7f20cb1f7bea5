"""onboard.protocol.codec: the binary consensus message of docs/design.md §6 (version 1)."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from onboard.config import (
    ConsensusPart,
    ControllerConfig,
    GraphConfig,
    TeamConfig,
    regular_team,
)
from onboard.protocol import codec
from onboard.protocol.codec import (
    HEADER_SIZE,
    REJECT_REASONS,
    ConsensusDecoder,
    ConsensusMessage,
    encode_consensus,
    team_hash,
    team_layout_bytes,
)

#: team_hash(regular_team(3)): the paper's team (complete graph, p + ω parts, H = 20).
#: A change here breaks the wire contract with every deployed peer: bump LAYOUT_TAG.
PAPER3_TEAM_HASH = 0x3E75F4D177E913C5

H, NZ = 20, 6


@pytest.fixture(scope="module")
def team() -> TeamConfig:
    return regular_team(3)


@pytest.fixture(scope="module")
def thash(team: TeamConfig) -> int:
    return team_hash(team)


def _z(seed: int = 0, h: int = H, n_z: int = NZ) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(h, n_z))


def _msg(thash: int, **kw: object) -> ConsensusMessage:
    fields: dict[str, object] = {
        "agent_id": 1,
        "team_hash": thash,
        "tick": 1234,
        "iteration": 2,
        "last_iteration": False,
        "send_time_s": 1.7e9 + 0.125,
        "z": _z(),
    }
    fields.update(kw)
    return ConsensusMessage(**fields)  # type: ignore[arg-type]


def _decoder(thash: int, **kw: object) -> ConsensusDecoder:
    args: dict[str, object] = {"team_hash": thash, "horizon_steps": H, "n_z": NZ, "n_agents": 3}
    args.update(kw)
    return ConsensusDecoder(**args)  # type: ignore[arg-type]


def _raw(
    *,
    magic: bytes = b"FCZ1",
    version: int = 1,
    flags: int = 0,
    agent_id: int = 1,
    thash: int,
    tick: int = 7,
    iteration: int = 0,
    h: int = H,
    n_z: int = NZ,
    reserved: int = 0,
    send_time: float = 1.7e9,
    z: np.ndarray | None = None,
) -> bytes:
    """A message built by hand, field by field at its docs/design.md §6 offset."""
    body = (_z(h=h, n_z=n_z) if z is None else z).astype("<f8").tobytes()
    out = bytearray(HEADER_SIZE)
    out[0:4] = magic
    out[4] = version
    out[5] = flags
    out[6:8] = agent_id.to_bytes(2, "little")
    out[8:16] = thash.to_bytes(8, "little")
    out[16:24] = tick.to_bytes(8, "little")
    out[24:26] = iteration.to_bytes(2, "little")
    out[26:28] = h.to_bytes(2, "little")
    out[28:30] = n_z.to_bytes(2, "little")
    out[30:32] = reserved.to_bytes(2, "little")
    out[32:40] = struct.pack("<d", send_time)
    return bytes(out) + body


# --------------------------------------------------------------------------
# Layout and round trip
# --------------------------------------------------------------------------


def test_header_is_byte_exact(thash: int) -> None:
    z = np.arange(H * NZ, dtype=float).reshape(H, NZ) * 0.5 - 3.0
    msg = _msg(thash, agent_id=2, tick=2**40 + 5, iteration=513, last_iteration=True, z=z)
    data = encode_consensus(msg)
    expected_header = struct.pack(
        "<4sBBHQQHHHHd", b"FCZ1", 1, 1, 2, thash, 2**40 + 5, 513, H, NZ, 0, 1.7e9 + 0.125
    )
    assert HEADER_SIZE == 40
    assert data[:40] == expected_header
    assert data == _raw(
        flags=1,
        agent_id=2,
        thash=thash,
        tick=2**40 + 5,
        iteration=513,
        send_time=1.7e9 + 0.125,
        z=z,
    )
    assert len(data) == 40 + 8 * H * NZ
    # Node-major: node 0's n_z numbers, then node 1's, ...; each little-endian f64.
    for h in (0, 1, H - 1):
        for k in range(NZ):
            off = 40 + 8 * (h * NZ + k)
            assert struct.unpack_from("<d", data, off)[0] == z[h, k]
    # The team hash bytes are the SHA-256 digest's first 8 bytes, verbatim.
    assert data[8:16] == hashlib.sha256(team_layout_bytes(regular_team(3))).digest()[:8]


@pytest.mark.parametrize("last", [False, True])
def test_round_trip(thash: int, last: bool) -> None:
    msg = _msg(thash, last_iteration=last, z=_z(3) * 1e5)
    dec = _decoder(thash)
    out = dec.decode(encode_consensus(msg))
    assert out == msg
    assert out is not None and out.last_iteration is last
    assert out.z.dtype == np.float64 and out.z.shape == (H, NZ)
    assert not out.z.flags.writeable
    assert (out.horizon_steps, out.n_z) == (H, NZ)
    assert dec.counters["accepted"] == 1 and dec.rejected == 0
    assert dec.last_rejection is None


def test_decode_accepts_bytearray_and_memoryview(thash: int) -> None:
    data = encode_consensus(_msg(thash))
    dec = _decoder(thash)
    assert dec.decode(bytearray(data)) is not None
    assert dec.decode(memoryview(encode_consensus(_msg(thash, tick=9999)))) is not None
    assert dec.counters["accepted"] == 2


def test_decoded_message_owns_its_array(thash: int) -> None:
    buf = bytearray(encode_consensus(_msg(thash)))
    out = _decoder(thash).decode(buf)
    assert out is not None
    before = out.z.copy()
    buf[40:48] = struct.pack("<d", 42.0)
    np.testing.assert_array_equal(out.z, before)


def test_message_validates_fields(thash: int) -> None:
    good = _msg(thash)
    for name, bad in [
        ("agent_id", -1),
        ("agent_id", 2**16),
        ("agent_id", True),
        ("agent_id", 1.0),
        ("team_hash", 2**64),
        ("tick", -1),
        ("tick", 2**64),
        ("iteration", 2**16),
        ("last_iteration", 1),
        ("send_time_s", float("nan")),
        ("send_time_s", "now"),
        ("z", np.zeros(6)),
        ("z", np.zeros((0, 6))),
        ("z", np.full((H, NZ), np.inf)),
        ("z", np.array([["a"] * NZ] * H)),
        ("z", [[1.0, 2.0], [3.0]]),
    ]:
        changes: dict[str, Any] = {name: bad}
        with pytest.raises(ValueError, match=name):
            dataclasses.replace(good, **changes)
    # The message copies and freezes what it is given.
    z = _z()
    msg = _msg(thash, z=z)
    z[0, 0] = 99.0
    assert msg.z[0, 0] != 99.0
    with pytest.raises(ValueError):
        msg.z[0, 0] = 1.0
    assert msg != _msg(thash, tick=1) and msg == _msg(thash)


# --------------------------------------------------------------------------
# Team hash
# --------------------------------------------------------------------------


def test_team_hash_paper_team_is_pinned(team: TeamConfig) -> None:
    assert team_layout_bytes(team) == (
        b"flycrane-team-layout-v1\n"
        b"N=3\n"
        b"edges=0-1,0-2,1-2\n"
        b"parts=position:4034000000000000,angular_velocity:4024000000000000\n"
        b"H=20\n"
    )
    digest = hashlib.sha256(team_layout_bytes(team)).digest()
    assert team_hash(team) == int.from_bytes(digest[:8], "little") == PAPER3_TEAM_HASH


def test_team_hash_is_stable_across_processes(team: TeamConfig) -> None:
    code = "from onboard.config import regular_team; from onboard.protocol.codec import team_hash; "
    code += "print(team_hash(regular_team(3)))"
    root = Path(__file__).resolve().parents[2]
    outs = set()
    for seed in ("0", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": seed}
        res = subprocess.run(
            [sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True
        )
        assert res.returncode == 0, res.stderr
        outs.add(int(res.stdout))
    assert outs == {team_hash(team)}


def _with(team: TeamConfig, **controller: Any) -> TeamConfig:
    return dataclasses.replace(team, controller=dataclasses.replace(team.controller, **controller))


def test_team_hash_covers_the_layout(team: TeamConfig) -> None:
    base = team_hash(team)
    pos, omega = ConsensusPart("position", 20.0), ConsensusPart("angular_velocity", 10.0)
    vel = ConsensusPart("velocity", 20.0)
    variants = {
        "N": regular_team(4),
        "edges": dataclasses.replace(team, graph=GraphConfig("line")),
        "edges2": dataclasses.replace(team, graph=GraphConfig("edges", ((0, 1), (0, 2)))),
        "parts": _with(team, consensus=(vel, omega)),
        "order": _with(team, consensus=(omega, pos)),
        "extra part": _with(team, consensus=(pos, vel, omega)),
        "rho": _with(team, consensus=(ConsensusPart("position", 20.000001), omega)),
        "H": _with(team, horizon_steps=21),
    }
    hashes = {name: team_hash(t) for name, t in variants.items()}
    assert base not in hashes.values(), hashes
    assert len(set(hashes.values())) == len(hashes)
    # Ring and complete are the same graph for N = 3 (the edge list is hashed) ...
    assert team_hash(dataclasses.replace(team, graph=GraphConfig("ring"))) == base
    # ... but not for N = 4.
    four = regular_team(4)
    assert team_hash(dataclasses.replace(four, graph=GraphConfig("ring"))) != team_hash(four)
    # Edge order and direction in an explicit list do not matter.
    a = dataclasses.replace(team, graph=GraphConfig("edges", ((0, 1), (1, 2))))
    b = dataclasses.replace(team, graph=GraphConfig("edges", ((2, 1), (1, 0))))
    assert team_hash(a) == team_hash(b)
    # What is not layout is not hashed: name, masses, weights, rates, horizon length in s.
    same = [
        regular_team(3, name="other", robot_mass_kg=2.0, load_mass_kg=1.0),
        _with(team, rate_hz=50.0, admm_iterations=5, horizon_s=2.0),
        dataclasses.replace(team, controller=ControllerConfig()),
    ]
    assert {team_hash(t) for t in same} == {base}


def test_team_hash_fits_u64() -> None:
    for n in (3, 4, 5, 6):
        assert 0 <= team_hash(regular_team(n)) < 2**64


# --------------------------------------------------------------------------
# Rejections
# --------------------------------------------------------------------------


def _rejections(thash: int) -> dict[str, object]:
    """One payload for every rejection reason, checked on a fresh decoder."""
    return {
        "type": "not bytes",
        "size": _raw(thash=thash)[:39],
        "magic": _raw(thash=thash, magic=b"FCZ2"),
        "version": _raw(thash=thash, version=2),
        "flags": _raw(thash=thash, flags=0x02),
        "reserved": _raw(thash=thash, reserved=1),
        "layout_mismatch": _raw(thash=thash ^ 1),
        "agent_id": _raw(thash=thash, agent_id=3),
        "sender": _raw(thash=thash, agent_id=0),
        "shape": _raw(thash=thash, h=NZ, n_z=H),
        "send_time": _raw(thash=thash, send_time=float("inf")),
        "non_finite": _raw(thash=thash, z=np.full((H, NZ), np.nan)),
        "magnitude": _raw(thash=thash, z=np.full((H, NZ), 2e6)),
    }


def test_every_rejection_reason_is_reachable_and_counted(thash: int) -> None:
    cases = _rejections(thash)
    assert set(cases) | {"stale", "duplicate"} == set(REJECT_REASONS)
    for reason, payload in cases.items():
        dec = _decoder(thash, allowed_senders=(1, 2))
        assert dec.decode(payload) is None, reason  # type: ignore[arg-type]
        assert dec.last_rejection == reason
        assert dec.counters[reason] == 1
        assert dec.rejected == 1 and dec.counters["accepted"] == 0
        assert dec.newest(1) is None


def test_size_rejections(thash: int) -> None:
    good = _raw(thash=thash)
    dec = _decoder(thash)
    for payload in (b"", good[:40], good[:-1], good + b"\0", good[:-8]):
        assert dec.decode(payload) is None
    assert dec.counters["size"] == 5 and dec.rejected == 5


def test_layout_mismatch_names_the_peer(thash: int) -> None:
    other = team_hash(regular_team(4))
    dec = _decoder(thash)
    # A peer with another layout (here H = 10) is a layout mismatch, not a size error.
    assert dec.decode(_raw(thash=other, agent_id=2, h=10)) is None
    assert dec.counters["layout_mismatch"] == 1 and dec.counters["size"] == 0
    assert dec.last_layout_mismatch == (2, other)


def test_unknown_flags_refused_known_flag_accepted(thash: int) -> None:
    for bit in range(1, 8):
        dec = _decoder(thash)
        assert dec.decode(_raw(thash=thash, flags=1 | (1 << bit))) is None
        assert dec.last_rejection == "flags"
    out = _decoder(thash).decode(_raw(thash=thash, flags=1))
    assert out is not None and out.last_iteration


def test_magnitude_bound_is_configurable(thash: int) -> None:
    z = np.full((H, NZ), 5.0)
    z[3, 4] = -11.0
    payload = _raw(thash=thash, z=z)
    assert _decoder(thash).decode(payload) is not None
    strict = _decoder(thash, max_abs_z=10.0)
    assert strict.decode(payload) is None and strict.last_rejection == "magnitude"
    z[3, 4] = -10.0  # the bound itself is allowed
    assert strict.decode(_raw(thash=thash, z=z)) is not None
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError):
            _decoder(thash, max_abs_z=bad)


def test_stale_out_of_order_and_duplicates(thash: int) -> None:
    dec = _decoder(thash)
    assert dec.newest(1) is None
    assert dec.decode(_raw(thash=thash, tick=10, iteration=1)) is not None
    assert dec.newest(1) == (10, 1)
    assert dec.decode(_raw(thash=thash, tick=10, iteration=0)) is None  # older iteration
    assert dec.last_rejection == "stale"
    assert dec.decode(_raw(thash=thash, tick=9, iteration=5)) is None  # older tick
    assert dec.decode(_raw(thash=thash, tick=10, iteration=1)) is None
    assert dec.last_rejection == "duplicate"
    assert dec.counters["stale"] == 2 and dec.counters["duplicate"] == 1
    assert dec.decode(_raw(thash=thash, tick=10, iteration=2)) is not None
    assert dec.decode(_raw(thash=thash, tick=11, iteration=0)) is not None
    assert dec.newest(1) == (11, 0)
    # Senders are tracked separately.
    assert dec.decode(_raw(thash=thash, agent_id=2, tick=3)) is not None
    assert dec.newest(2) == (3, 0) and dec.newest(1) == (11, 0)
    # A rejected message never moves the newest.
    assert dec.decode(_raw(thash=thash, tick=50, z=np.full((H, NZ), np.nan))) is None
    assert dec.newest(1) == (11, 0)
    # reset() forgets the ordering (restarted peer), not the counters.
    dec.reset(1)
    assert dec.newest(1) is None and dec.newest(2) == (3, 0)
    assert dec.decode(_raw(thash=thash, tick=1)) is not None
    dec.reset()
    assert dec.newest(1) is None and dec.newest(2) is None
    assert dec.counters["accepted"] == 5 and dec.counters["stale"] == 2


def test_for_agent_accepts_only_neighbours() -> None:
    line = regular_team(3, graph=GraphConfig("line"))  # 0 - 1 - 2
    dec = ConsensusDecoder.for_agent(line, 0)
    thash = team_hash(line)
    assert dec.allowed_senders == frozenset({1})
    assert (dec.horizon_steps, dec.n_z, dec.n_agents) == (H, NZ, 3)
    assert dec.expected_size == 40 + 8 * H * NZ
    assert dec.decode(_raw(thash=thash, agent_id=1)) is not None
    assert dec.decode(_raw(thash=thash, agent_id=2)) is None
    assert dec.last_rejection == "sender"
    assert dec.decode(_raw(thash=thash, agent_id=0)) is None  # itself
    # Without allowed senders every id in range is accepted.
    everyone = _decoder(thash)
    assert all(everyone.decode(_raw(thash=thash, agent_id=j)) is not None for j in range(3))


def test_decoder_rejects_bad_parameters(thash: int) -> None:
    for kw in (
        {"horizon_steps": 0},
        {"n_z": 0},
        {"n_agents": 0},
        {"team_hash": -1},
        {"allowed_senders": (3,)},
        {"horizon_steps": 2**16},
    ):
        with pytest.raises(ValueError):
            _decoder(thash, **kw)


def test_counters_start_at_zero(thash: int) -> None:
    dec = _decoder(thash)
    assert dec.counters == dict.fromkeys((*REJECT_REASONS, "accepted"), 0)
    assert codec.REJECT_REASONS == REJECT_REASONS


# --------------------------------------------------------------------------
# Fuzzing: nothing ever raises
# --------------------------------------------------------------------------


def _check_never_raises(dec: ConsensusDecoder, payloads: list[bytes]) -> int:
    accepted = 0
    for payload in payloads:
        out = dec.decode(payload)
        assert out is None or isinstance(out, ConsensusMessage)
        if out is not None:
            accepted += 1
            assert np.all(np.isfinite(out.z)) and np.max(np.abs(out.z)) <= dec.max_abs_z
    assert sum(dec.counters.values()) == len(payloads)
    assert dec.counters["accepted"] == accepted
    return accepted


def test_random_garbage_never_raises(thash: int) -> None:
    rng = np.random.default_rng(20240601)
    payloads = []
    for _ in range(2000):
        sizes = (int(rng.integers(0, 64)), 40 + 8 * H * NZ, int(rng.integers(0, 2000)))
        n = sizes[int(rng.integers(3))]
        payloads.append(rng.bytes(n))
    # Garbage behind a valid magic and version gets further into the checks.
    for _ in range(1000):
        body = rng.bytes(int(rng.integers(0, 1200)))
        payloads.append(b"FCZ1\x01" + body)
    dec = _decoder(thash, allowed_senders=(1, 2))
    assert _check_never_raises(dec, payloads) == 0


def test_truncations_and_bit_flips_never_raise(thash: int) -> None:
    rng = np.random.default_rng(7)
    valid = [
        encode_consensus(_msg(thash, tick=t, iteration=k, z=_z(t) * 10.0 ** (t % 9)))
        for t in range(20)
        for k in range(3)
    ]
    payloads: list[bytes] = []
    for _ in range(1500):
        data = valid[int(rng.integers(len(valid)))]
        payloads.append(data[: int(rng.integers(0, len(data)))])
    for _ in range(3000):
        buf = bytearray(valid[int(rng.integers(len(valid)))])
        for _ in range(int(rng.integers(1, 4))):
            bit = int(rng.integers(8 * len(buf)))
            buf[bit // 8] ^= 1 << (bit % 8)
        payloads.append(bytes(buf))
    for _ in range(500):  # flips confined to the header
        buf = bytearray(valid[int(rng.integers(len(valid)))])
        bit = int(rng.integers(8 * HEADER_SIZE))
        buf[bit // 8] ^= 1 << (bit % 8)
        payloads.append(bytes(buf))
    dec = _decoder(thash, allowed_senders=(1, 2))
    _check_never_raises(dec, payloads)
    assert dec.counters["size"] > 0 and dec.counters["magic"] > 0
    assert dec.counters["layout_mismatch"] > 0 and dec.counters["stale"] > 0
