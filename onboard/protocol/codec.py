"""Consensus wire format (docs/design.md §6, version 1): the ADMM hot path between peers.

Robot i publishes its consensus vector z_i on ``flycrane/<team>/agent/<i>/consensus``
once per ADMM iteration (K times per control tick). The payload is a fixed
40-byte header followed by the array, **all little-endian**:

======  =========  ==========================================================
offset  size [B]   field
======  =========  ==========================================================
0       4          magic ``b"FCZ1"`` (ASCII)
4       1          format version, ``1``
5       1          flags: bit 0 (``0x01``) = last ADMM iteration of the tick;
                   bits 1–7 must be 0
6       2          agent id, u16 (the sender, 0..N−1)
8       8          team hash, u64 (see below)
16      8          tick, u64 (tick k starts at t0 + k·T_ctrl on the shared clock)
24      2          ADMM iteration within the tick, u16
26      2          H, u16: number of nodes
28      2          n_z, u16: numbers per node
30      2          reserved, must be 0
32      8          send time, f64, UNIX seconds
40      8·H·n_z    z, f64, node-major: node 0's n_z numbers (the consensus parts
                   in the configured order, e.g. p_L then ω_L), then node 1, …
======  =========  ==========================================================

The header is ``struct.Struct("<4sBBHQQHHHHd")`` (:data:`HEADER`); z is the
C-order (row-major) bytes of the (H, n_z) ``<f8`` array.

Team hash
---------
:func:`team_hash` is the first 8 bytes of SHA-256 over :func:`team_layout_bytes`,
read as a **little-endian** u64. Because the header stores it little-endian as
well, bytes 8..16 of every message are exactly the first 8 digest bytes, so
another implementation can compare raw bytes without caring about integer
conversion. The canonical layout is UTF-8 text, one ``key=value`` line each,
every line (the last too) ending in ``"\\n"``, no spaces::

    flycrane-team-layout-v1
    N=3
    edges=0-1,0-2,1-2
    parts=position:4034000000000000,angular_velocity:4024000000000000
    H=20

- ``N``: number of robots, decimal.
- ``edges``: the undirected edges ``i-j`` with i < j in ascending order
  (:func:`onboard.config.graph.graph_edges`), comma-separated (empty if none). The
  edge list, not the graph kind, is hashed: ``complete`` and ``ring`` give the
  same hash for N = 3, where they are the same graph.
- ``parts``: the consensus parts **in configured order** (the order fixes the
  columns of z), each ``name:rho`` with ρ written as the 16 lower-case hex
  digits of its IEEE-754 binary64 bit pattern (big-endian digit order, i.e.
  ``struct.pack(">d", rho).hex()``), which is exact and language-neutral.
- ``H``: horizon nodes (``controller.horizon_steps``), decimal.

ρ **is** included. It does not change the shape of z, but partition-based ADMM
converges to the centralised optimum only if both ends of an edge use the same
ρ: the dual update q_i ← q_i + ρ_i Σ_j (z_i − z_j) keeps Σ_i q_i = 0 only when
ρ_i = ρ_j, and the fixed point satisfies Σ_i ∇J_i = −Σ_i q_i. Peers with
different ρ therefore agree on a *biased* trajectory without any visible error:
exactly the kind of silent misconfiguration the hash exists to catch.
Everything else (team name, masses, geometry, weights, rates) is outside the
hash, as docs/design.md §6 fixes its contents to N, edges, consensus parts and H.

Decoding
--------
:class:`ConsensusDecoder` never raises on bad input: it returns ``None``,
increments ``counters[reason]`` and records :attr:`ConsensusDecoder.last_rejection`.
Reasons, in the order they are checked (``size`` twice: the header length
first, the total length against the header's own H and n_z after ``reserved``,
so that a peer with another H is reported as a ``layout_mismatch``):

==================  ===========================================================
``type``            payload is not bytes / bytearray / memoryview
``size``            shorter than the header, or not 40 + 8·H·n_z of its own header
``magic``           not ``FCZ1``
``version``         not 1
``flags``           a flag bit other than bit 0 is set
``reserved``        reserved field is not 0
``layout_mismatch`` team hash differs: a misconfigured peer (alert upstream;
                    :attr:`ConsensusDecoder.last_layout_mismatch` names it)
``agent_id``        sender id ≥ N
``sender``          sender id not among the allowed senders (the neighbours)
``shape``           H or n_z differ from the expected ones (hash equal)
``send_time``       send time not finite
``non_finite``      a z entry is NaN or ±inf
``magnitude``       a z entry exceeds the magnitude bound (default 1e6)
``stale``           (tick, iteration) older than the newest accepted from that sender
``duplicate``       (tick, iteration) equal to the newest accepted from that sender
==================  ===========================================================

``counters["accepted"]`` counts the messages returned.
"""

from __future__ import annotations

import hashlib
import math
import operator
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from onboard.config import TeamConfig

FloatArray = NDArray[np.float64]

#: First four bytes of every consensus message.
MAGIC: Final = b"FCZ1"
#: Wire format version.
VERSION: Final = 1
#: Flag bit 0: this is the last ADMM iteration of the tick.
FLAG_LAST_ITERATION: Final = 0x01
#: Flag bits a version-1 decoder accepts.
KNOWN_FLAGS: Final = FLAG_LAST_ITERATION
#: magic, version, flags, agent id, team hash, tick, iteration, H, n_z, reserved, send time.
HEADER: Final = struct.Struct("<4sBBHQQHHHHd")
#: Header size [bytes] (40).
HEADER_SIZE: Final = HEADER.size
#: Default bound on |z| entries accepted by the decoder.
DEFAULT_MAX_ABS_Z: Final = 1e6
#: First line of :func:`team_layout_bytes`.
LAYOUT_TAG: Final = "flycrane-team-layout-v1"

#: Rejection reasons, in the order the decoder checks them.
REJECT_REASONS: Final = (
    "type",
    "size",
    "magic",
    "version",
    "flags",
    "reserved",
    "layout_mismatch",
    "agent_id",
    "sender",
    "shape",
    "send_time",
    "non_finite",
    "magnitude",
    "stale",
    "duplicate",
)

_U16_MAX = 0xFFFF
_U64_MAX = 0xFFFF_FFFF_FFFF_FFFF
_LE_F64 = np.dtype("<f8")

assert HEADER_SIZE == 40


def _uint(value: Any, name: str, maximum: int) -> int:
    """``value`` as an int in 0..maximum (bools refused); ValueError otherwise."""
    if isinstance(value, bool | np.bool_):
        raise ValueError(f"{name}: must be an integer, got {value!r}")
    try:
        x = operator.index(value)
    except TypeError:
        raise ValueError(f"{name}: must be an integer, got {value!r}") from None
    if not 0 <= x <= maximum:
        raise ValueError(f"{name}: must be in 0..{maximum}, got {x}")
    return x


@dataclass(frozen=True, eq=False)
class ConsensusMessage:
    """One consensus message: robot ``agent_id``'s z_i at (``tick``, ``iteration``).

    Construction validates the fields (``ValueError`` naming the field): u16
    agent id and iteration, u64 team hash and tick, finite ``send_time_s``, and
    ``z`` a 2-D (H, n_z) array of finite numbers with 1 ≤ H, n_z ≤ 65535. ``z``
    is stored as a read-only float64 array. Equality compares every field
    (z element-wise).
    """

    agent_id: int
    team_hash: int
    tick: int
    iteration: int
    last_iteration: bool
    send_time_s: float
    z: FloatArray

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "agent_id", _uint(self.agent_id, "agent_id", _U16_MAX))
        set_(self, "team_hash", _uint(self.team_hash, "team_hash", _U64_MAX))
        set_(self, "tick", _uint(self.tick, "tick", _U64_MAX))
        set_(self, "iteration", _uint(self.iteration, "iteration", _U16_MAX))
        if not isinstance(self.last_iteration, bool | np.bool_):
            raise ValueError(f"last_iteration: must be a bool, got {self.last_iteration!r}")
        set_(self, "last_iteration", bool(self.last_iteration))
        if isinstance(self.send_time_s, bool) or not isinstance(
            self.send_time_s, int | float | np.integer | np.floating
        ):
            raise ValueError(f"send_time_s: must be a number, got {self.send_time_s!r}")
        send_time = float(self.send_time_s)
        if not math.isfinite(send_time):
            raise ValueError(f"send_time_s: must be finite, got {send_time!r}")
        set_(self, "send_time_s", send_time)
        set_(self, "z", _frozen_z(self.z))

    @property
    def horizon_steps(self) -> int:
        """H, the number of nodes."""
        return int(self.z.shape[0])

    @property
    def n_z(self) -> int:
        """Numbers per node."""
        return int(self.z.shape[1])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ConsensusMessage):
            return NotImplemented
        return (
            self.agent_id == other.agent_id
            and self.team_hash == other.team_hash
            and self.tick == other.tick
            and self.iteration == other.iteration
            and self.last_iteration == other.last_iteration
            and self.send_time_s == other.send_time_s
            and self.z.shape == other.z.shape
            and bool(np.array_equal(self.z, other.z))
        )

    __hash__ = None  # type: ignore[assignment]  # holds an array


def _frozen_z(z: ArrayLike) -> FloatArray:
    """A read-only float64 copy of ``z``, checked 2-D and finite (ValueError otherwise)."""
    try:
        raw = np.asarray(z)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"z: must be a 2-D array of numbers: {exc}") from None
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"z: must hold numbers, got dtype {raw.dtype}")
    if raw.ndim != 2:
        raise ValueError(f"z: must be 2-D (H, n_z), got shape {raw.shape}")
    h, n_z = raw.shape
    if not (1 <= h <= _U16_MAX and 1 <= n_z <= _U16_MAX):
        raise ValueError(f"z: H and n_z must be in 1..{_U16_MAX}, got shape {raw.shape}")
    arr = raw.astype(np.float64)  # always a copy: the message owns its array
    if not np.all(np.isfinite(arr)):
        raise ValueError("z: must be finite")
    arr.flags.writeable = False
    return arr


def encode_consensus(msg: ConsensusMessage) -> bytes:
    """The version-1 wire bytes of ``msg`` (layout in the module docstring)."""
    h, n_z = msg.z.shape
    header = HEADER.pack(
        MAGIC,
        VERSION,
        FLAG_LAST_ITERATION if msg.last_iteration else 0,
        msg.agent_id,
        msg.team_hash,
        msg.tick,
        msg.iteration,
        h,
        n_z,
        0,
        msg.send_time_s,
    )
    return header + np.ascontiguousarray(msg.z, dtype=_LE_F64).tobytes()


# --------------------------------------------------------------------------
# Team hash
# --------------------------------------------------------------------------


def team_layout_bytes(team: TeamConfig) -> bytes:
    """Canonical serialisation of the team layout that :func:`team_hash` digests.

    UTF-8 lines ``flycrane-team-layout-v1``, ``N=<n>``, ``edges=<i-j,...>``,
    ``parts=<name:rho_bits,...>``, ``H=<h>``, each ending in ``\\n`` (details
    and the reason ρ is included: module docstring).
    """
    edges = ",".join(f"{i}-{j}" for i, j in team.edges())
    parts = ",".join(
        f"{p.name}:{struct.pack('>d', float(p.rho)).hex()}" for p in team.controller.consensus
    )
    lines = (
        LAYOUT_TAG,
        f"N={team.n_robots}",
        f"edges={edges}",
        f"parts={parts}",
        f"H={team.controller.horizon_steps}",
    )
    return "".join(line + "\n" for line in lines).encode("utf-8")


def team_hash(team: TeamConfig) -> int:
    """First 8 bytes of SHA-256(:func:`team_layout_bytes`) as a little-endian u64."""
    digest = hashlib.sha256(team_layout_bytes(team)).digest()
    return int.from_bytes(digest[:8], "little")


# --------------------------------------------------------------------------
# Decoder
# --------------------------------------------------------------------------


class ConsensusDecoder:
    """Validating decoder for one receiver's expected consensus layout.

    ``decode`` returns a :class:`ConsensusMessage` or ``None`` and never raises
    on any input; each rejection increments ``counters[reason]`` (reasons:
    :data:`REJECT_REASONS`, checked in that order) and sets
    :attr:`last_rejection`. Accepted messages increment ``counters["accepted"]``
    and become the sender's :meth:`newest`; a later message from the same
    sender with an older (tick, iteration) is ``stale``, an equal one a
    ``duplicate``.

    Parameters are the receiver's own layout: ``team_hash``, ``horizon_steps``
    (H), ``n_z``, ``n_agents`` (N), optionally ``allowed_senders`` (normally
    the receiver's neighbours N_i; ``None`` accepts every id in 0..N−1) and
    ``max_abs_z`` (bound on |z| entries). Invalid parameters raise
    ``ValueError`` (configuration time, not the hot path).
    """

    def __init__(
        self,
        team_hash: int,
        horizon_steps: int,
        n_z: int,
        n_agents: int,
        allowed_senders: Iterable[int] | None = None,
        max_abs_z: float = DEFAULT_MAX_ABS_Z,
    ) -> None:
        self.team_hash = _uint(team_hash, "team_hash", _U64_MAX)
        self.horizon_steps = _uint(horizon_steps, "horizon_steps", _U16_MAX)
        self.n_z = _uint(n_z, "n_z", _U16_MAX)
        self.n_agents = _uint(n_agents, "n_agents", _U16_MAX + 1)
        if self.horizon_steps < 1 or self.n_z < 1 or self.n_agents < 1:
            raise ValueError("horizon_steps, n_z and n_agents must be >= 1")
        self.allowed_senders: frozenset[int] | None = None
        if allowed_senders is not None:
            allowed = frozenset(
                _uint(j, "allowed_senders", self.n_agents - 1) for j in allowed_senders
            )
            self.allowed_senders = allowed
        if not (isinstance(max_abs_z, int | float) and max_abs_z > 0.0):
            raise ValueError(f"max_abs_z: must be a number > 0, got {max_abs_z!r}")
        self.max_abs_z = float(max_abs_z)
        self.expected_size = HEADER_SIZE + 8 * self.horizon_steps * self.n_z
        self.counters: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.counters["accepted"] = 0
        #: Reason of the most recent rejection (``None`` until one happens).
        self.last_rejection: str | None = None
        #: (sender id, its team hash) of the most recent ``layout_mismatch``.
        self.last_layout_mismatch: tuple[int, int] | None = None
        self._newest: dict[int, tuple[int, int]] = {}

    @classmethod
    def for_agent(
        cls, team: TeamConfig, agent_id: int, max_abs_z: float = DEFAULT_MAX_ABS_Z
    ) -> ConsensusDecoder:
        """Decoder for robot ``agent_id`` of ``team``, accepting only its neighbours."""
        return cls(
            team_hash=team_hash(team),
            horizon_steps=team.controller.horizon_steps,
            n_z=team.controller.n_z,
            n_agents=team.n_robots,
            allowed_senders=team.neighbours(agent_id),
            max_abs_z=max_abs_z,
        )

    @property
    def rejected(self) -> int:
        """Total rejections over all reasons."""
        return sum(self.counters[r] for r in REJECT_REASONS)

    def newest(self, agent_id: int) -> tuple[int, int] | None:
        """(tick, iteration) of the newest message accepted from ``agent_id``, if any."""
        return self._newest.get(agent_id)

    def reset(self, agent_id: int | None = None) -> None:
        """Forget the newest (tick, iteration) of ``agent_id`` (of every sender if None).

        Counters are kept. Use it when a peer is known to have restarted with
        an earlier clock, or when a new mission epoch resets tick numbering.
        """
        if agent_id is None:
            self._newest.clear()
        else:
            self._newest.pop(agent_id, None)

    def _reject(self, reason: str) -> None:
        self.counters[reason] += 1
        self.last_rejection = reason

    def decode(self, payload: bytes | bytearray | memoryview) -> ConsensusMessage | None:
        """Validate and decode ``payload``; ``None`` (counted) if it is rejected.

        Accepts ``bytes``, ``bytearray`` or ``memoryview`` (convert a Zenoh
        ``ZBytes`` with ``to_bytes()`` first); anything else is a ``type``
        rejection. Never raises.
        """
        if isinstance(payload, memoryview):
            payload = payload.tobytes()
        elif not isinstance(payload, bytes | bytearray):
            self._reject("type")
            return None
        if len(payload) < HEADER_SIZE:
            self._reject("size")
            return None
        (magic, version, flags, agent_id, hash_, tick, iteration, h, n_z, reserved, sent) = (
            HEADER.unpack_from(payload)
        )
        if magic != MAGIC:
            reason = "magic"
        elif version != VERSION:
            reason = "version"
        elif flags & ~KNOWN_FLAGS:
            reason = "flags"
        elif reserved != 0:
            reason = "reserved"
        elif len(payload) != HEADER_SIZE + 8 * h * n_z:
            reason = "size"
        elif hash_ != self.team_hash:
            self.last_layout_mismatch = (agent_id, hash_)
            reason = "layout_mismatch"
        elif agent_id >= self.n_agents:
            reason = "agent_id"
        elif self.allowed_senders is not None and agent_id not in self.allowed_senders:
            reason = "sender"
        elif h != self.horizon_steps or n_z != self.n_z:
            reason = "shape"
        elif not math.isfinite(sent):
            reason = "send_time"
        else:
            return self._decode_body(payload, agent_id, hash_, tick, iteration, flags, sent)
        self._reject(reason)
        return None

    def _decode_body(
        self,
        payload: bytes | bytearray,
        agent_id: int,
        hash_: int,
        tick: int,
        iteration: int,
        flags: int,
        sent: float,
    ) -> ConsensusMessage | None:
        """Second half of :meth:`decode`: the array, then ordering against the newest."""
        z = np.frombuffer(payload, dtype=_LE_F64, offset=HEADER_SIZE)
        z = z.reshape(self.horizon_steps, self.n_z)  # copied by ConsensusMessage
        if not np.all(np.isfinite(z)):
            self._reject("non_finite")
            return None
        if float(np.max(np.abs(z))) > self.max_abs_z:
            self._reject("magnitude")
            return None
        newest = self._newest.get(agent_id)
        if newest is not None and (tick, iteration) <= newest:
            self._reject("stale" if (tick, iteration) < newest else "duplicate")
            return None
        self._newest[agent_id] = (tick, iteration)
        self.counters["accepted"] += 1
        return ConsensusMessage(
            agent_id=agent_id,
            team_hash=hash_,
            tick=tick,
            iteration=iteration,
            last_iteration=bool(flags & FLAG_LAST_ITERATION),
            send_time_s=sent,
            z=z,
        )
