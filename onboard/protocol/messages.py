"""The JSON messages of docs/design.md §6 (everything but the consensus hot path).

The binary consensus message is in :mod:`onboard.protocol.codec`. This module is pure:
no Zenoh, no asyncio; the bus adapter moves the bytes.

Common rules for every JSON message
-----------------------------------
- UTF-8 JSON **object**, at most :data:`MAX_MESSAGE_BYTES` (64 KiB) long;
  written compactly (``separators=(",", ":")``) in field order.
- **Every key listed below is required** (optional values are ``null``) and no
  other key is allowed; duplicate keys are refused.
- Numbers are finite (``NaN``/``Infinity`` literals and overflowing values
  such as ``1e400`` are refused); integers must be JSON integers (``3``, not
  ``3.0``); booleans are not numbers.
- Vectors are lists; ``pos`` entries are world ENU metres with
  ``|x| ≤ 1e4`` (:data:`MAX_ABS_POSITION_M`); ``quat`` is ``[w, x, y, z]``
  body→world, normalised on decode when its norm is within 1e-3
  (:data:`QUATERNION_NORM_TOLERANCE`) of 1, refused otherwise (a norm already
  within 1e-12 of 1 is left as is, so round trips are bit-exact). Times ``t*_s``
  are UNIX seconds ≥ 0.
- ``from_json`` raises :class:`MessageError` (a ``ValueError``) whose
  ``reason`` starts with ``<message>.<key>`` for every malformed input;
  constructing a message in code runs the same checks.

:class:`PoseSample` — ``mocap/<body>`` (the SITL MoCap emulator writes the same)

==========  ===========  ==================================================
key         type         meaning
==========  ===========  ==================================================
``t``       number ≥ 0   capture time, UNIX s
``p``       pos [3]      body origin, world ENU [m]
``q``       quat [4]     orientation [w, x, y, z], body (FLU) → world (ENU)
==========  ===========  ==================================================

:class:`AgentStatus` — ``agent/<i>/status``, 10 Hz

========================  ================  ============================================
key                       type              meaning
========================  ================  ============================================
``agent_id``              int 0..65535      robot index i
``mode``                  string            mission state (:data:`MODES`, docs/design.md §7)
``t_s``                   number ≥ 0        time of the status, UNIX s
``tick``                  int ≥ 0           last control tick
``deadline_policy``       string            ``wait`` / ``reuse_last`` / ``drop`` (docs/design.md §6)
``health``                {string: bool}    named health flags (≤ 64)
``alerts``                [string]          active alerts, human readable (≤ 64)
``solve_ms``              number ≥ 0        last tick's solve time [ms]
``admm_iterations``       int ≥ 0           ADMM iterations done in the last tick
``deadline_misses``       int ≥ 0           total per-iteration deadline misses
``consensus_residual_m``  number ≥ 0        last tick's max |z_i − z_j| over neighbours
                                            (:func:`onboard.core.admm.disagreement`)
``rejected_messages``     {string: int}     dropped peer messages by reason, counts ≥ 0 (≤ 64)
``robot_p``               pos [3] | null    robot position at ``t_s`` (null: no telemetry in 0.5 s)
``robot_v``               [3] | null        robot velocity, world [m/s]
``alpha_rad``             number | null     cable-circle angle α_i [rad]
``load_p``                pos [3] | null    estimated load position
``load_q``                quat [4] | null   estimated load orientation
``armed``                 bool | null       the autopilot reports armed
``reason``                string            why the current mode began
``command``               string            last team command accepted ('' or a command
                                            name): the agents agree on a team command
                                            through it (:mod:`onboard.control.agreement`)
``command_id``            string            its request id ('' when withdrawn)
``nearest_robot_m``       number ≥ 0 | null distance to the closest other robot [m]
``mode_since_s``          number ≥ 0 | null when the current mode began, UNIX s (the
                                            agent's clock; the monitor's "HOLD entered …")
``descent``               spec | null       the coordinated landing's descent the agent
                                            takes part in (LANDING, ABORT), validated
                                            like Command's trajectory; the others follow it
``descent_start_s``       number ≥ 0 | null its start, UNIX s; with ``descent`` only
========================  ================  ============================================

:class:`AgentPlan` — ``agent/<i>/plan``, ≈5 Hz; n = H + 1 ≥ 2 rows in every array

============  ==============  ==========================================
key           type            meaning
============  ==============  ==========================================
``agent_id``  int 0..65535    robot index i
``tick``      int ≥ 0         control tick the plan was computed in
``t0_s``      number ≥ 0      time of node 0, UNIX s
``dt_s``      number > 0      node spacing [s]
``robot_p``   pos [n][3]      predicted robot positions
``load_p``    pos [n][3]      robot i's predicted load positions
``load_q``    quat [n][4]     robot i's predicted load orientations
============  ==============  ==========================================

:class:`Command` — query payload on ``agent/<i>/cmd``

================  ===============  ====================================================
key               type             meaning
================  ===============  ====================================================
``name``          string           ``arm``, ``takeoff``, ``start``, ``hold``, ``land``, ``abort``,
                                   ``kill``
``request_id``    string 1..128    echoed in the reply
``trajectory``    spec | null      ``{"kind": ..., "params": {...}}``
                                   (:class:`onboard.core.reference.TrajectorySpec`);
                                   required for ``start``, optional for ``land`` and
                                   ``abort`` (the coordinated landing's descent, with
                                   its start time), ``null`` otherwise; must pass
                                   :func:`onboard.core.reference.make_trajectory`
``start_time_s``  number ≥ 0|null  when the trajectory's t = 0 is, UNIX s; with
                                   ``trajectory`` (``start``, ``land``, ``abort``), else
                                   ``null``
================  ===============  ====================================================

:class:`CommandReply` — reply to a :class:`Command`

==============  ==============  ==============================================
key             type            meaning
==============  ==============  ==============================================
``ok``          bool            ack (true) or nack (false)
``reason``      string ≤ 1024   why (non-empty for a nack)
``mode``        string          the agent's mode after handling the command
``request_id``  string ≤ 128    the command's id (``""`` if it was unreadable)
==============  ==============  ==============================================

:class:`GsHeartbeat` — ``gs/heartbeat``, 2 Hz from every running ground-station
process (``flycrane-gs monitor``, ``live``; docs/design.md §8 watchdogs)

==========  ==============  ==========================================
key         type            meaning
==========  ==============  ==========================================
``t_s``     number ≥ 0      send time, UNIX s
``source``  string 1..128   who beats, e.g. ``monitor@host:pid``
==========  ==============  ==========================================

:class:`ReferenceAnnouncement` — ``reference``, on change

================  ============  ====================================================
key               type          meaning
================  ============  ====================================================
``trajectory``    spec          active trajectory (validated like Command's)
``start_time_s``  number ≥ 0    when its t = 0 is, UNIX s
================  ============  ====================================================
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar, Final, Literal, Self, TypeVar, cast, get_args

import numpy as np
from numpy.typing import NDArray

from onboard.config import DeadlinePolicy
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.protocol.modes import MODE_NAMES

FloatArray = NDArray[np.float64]
T = TypeVar("T")

CommandName = Literal["arm", "takeoff", "start", "hold", "land", "abort", "kill", "preflight"]
#: Mission states of docs/design.md §7, by wire name (:class:`onboard.protocol.modes.Mode`).
MODES: Final[tuple[str, ...]] = MODE_NAMES
#: Command names accepted on ``agent/<i>/cmd``.
COMMANDS: Final[tuple[str, ...]] = get_args(CommandName)
DEADLINE_POLICIES: Final[tuple[str, ...]] = get_args(DeadlinePolicy)

#: Largest JSON payload accepted or produced [bytes].
MAX_MESSAGE_BYTES: Final = 64 * 1024
#: Quaternion norms outside 1 ± this are refused (inside, they are normalised).
QUATERNION_NORM_TOLERANCE: Final = 1e-3
#: Position components beyond this are refused [m].
MAX_ABS_POSITION_M: Final = 1e4
#: Longest free text (alerts, reasons) [characters].
MAX_TEXT_CHARS: Final = 1024
#: Longest identifier (request ids, health flag and counter names) [characters].
MAX_ID_CHARS: Final = 128
#: Most entries in ``health``, ``alerts`` and ``rejected_messages``.
MAX_ENTRIES: Final = 64

_U16_MAX = 0xFFFF
_UNIT_EXACT = 1e-12
_U64_MAX = 0xFFFF_FFFF_FFFF_FFFF


class MessageError(ValueError):
    """A JSON message is malformed; ``reason`` says what and where (``status.tick: ...``)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# --------------------------------------------------------------------------
# Value checks (each raises MessageError naming ``where``)
# --------------------------------------------------------------------------


def _kind(value: Any) -> str:
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


def _is_number(x: Any) -> bool:
    t = type(x)
    if t is float or t is int:  # the common case, first (bool is not int here)
        return True
    return not isinstance(x, bool | np.bool_) and isinstance(
        x, int | float | np.integer | np.floating
    )


def _float(value: Any, where: str, low: float | None = None, strict: bool = False) -> float:
    """A finite float, ``>= low`` (``> low`` if ``strict``)."""
    if not _is_number(value):
        raise MessageError(f"{where}: must be a number, got {_kind(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise MessageError(f"{where}: must be finite, got {value!r}")
    if low is not None and (x <= low if strict else x < low):
        raise MessageError(f"{where}: must be {'>' if strict else '>='} {low:g}, got {x!r}")
    return x


def _optional_float(value: Any, where: str) -> float | None:
    return None if value is None else _float(value, where)


def _int(value: Any, where: str, high: int = _U64_MAX) -> int:
    """An integer in 0..high (floats and bools refused)."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise MessageError(f"{where}: must be an integer, got {_kind(value)}")
    x = int(value)
    if not 0 <= x <= high:
        raise MessageError(f"{where}: must be in 0..{high}, got {x}")
    return x


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise MessageError(f"{where}: must be a boolean, got {_kind(value)}")
    return bool(value)


def _text(value: Any, where: str, max_chars: int, min_chars: int = 0) -> str:
    if not isinstance(value, str):
        raise MessageError(f"{where}: must be a string, got {_kind(value)}")
    if not min_chars <= len(value) <= max_chars:
        raise MessageError(f"{where}: length must be in {min_chars}..{max_chars}, got {len(value)}")
    return value


def _choice(value: Any, where: str, options: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in options:
        raise MessageError(f"{where}: must be one of {list(options)}, got {_kind(value)}")
    return value


def _nested_numbers(value: Any, shape: tuple[int | None, ...], where: str) -> None:
    """Check that ``value`` is nested lists (or tuples) of numbers of ``shape``."""
    if not shape:
        if not _is_number(value):
            raise MessageError(f"{where}: entries must be numbers, got {_kind(value)}")
        return
    if not isinstance(value, list | tuple):
        raise MessageError(f"{where}: must be a list, got {_kind(value)}")
    n = shape[0]
    if n is not None and len(value) != n:
        raise MessageError(f"{where}: must have {n} entries, got {len(value)}")
    for item in value:
        _nested_numbers(item, shape[1:], where)


def _small_vector(
    value: Any, where: str, n: int, max_abs: float | None = None
) -> list[float] | None:
    """``value`` as n finite Python floats, checked without numpy (small-array numpy
    calls cost microseconds each, and a pose sample arrives 120 times a second);
    None when ``value`` is not a flat list, tuple or array of n numbers (the
    general path then says exactly what is wrong)."""
    if isinstance(value, np.ndarray):
        if value.shape != (n,) or value.dtype.kind not in "iuf":
            return None
        items = value.tolist()
    elif isinstance(value, list | tuple) and len(value) == n:
        if not all(map(_is_number, value)):
            return None
        items = value
    else:
        return None
    # map() over builtins, not generator expressions: every MoCap sample (120 Hz per
    # body, decoded by each agent, the recorder and the monitor) comes through here
    try:
        out = list(map(float, items))
    except OverflowError:
        raise MessageError(f"{where}: must be finite") from None
    if not all(map(math.isfinite, out)):
        raise MessageError(f"{where}: must be finite")
    if max_abs is not None and max(map(abs, out)) > max_abs:
        raise MessageError(f"{where}: entries must be within ±{max_abs:g}")
    return out


def _readonly(values: list[float]) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    arr.flags.writeable = False
    return arr


def _array(
    value: Any, where: str, shape: tuple[int | None, ...], max_abs: float | None = None
) -> FloatArray:
    """A read-only float64 copy of ``value`` (a list or array) of ``shape``, finite.

    ``None`` in ``shape`` is any length ≥ 1 (only the first axis may be free).
    """
    if len(shape) == 1 and shape[0] is not None and shape[0] <= 8:
        small = _small_vector(value, where, shape[0], max_abs)
        if small is not None:
            return _readonly(small)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise MessageError(f"{where}: must hold numbers, got dtype {value.dtype}")
        if value.ndim != len(shape) or any(
            n is not None and n != m for n, m in zip(shape, value.shape, strict=True)
        ):
            raise MessageError(f"{where}: must have shape {shape}, got {value.shape}")
        arr = value.astype(np.float64)
    else:
        _nested_numbers(value, shape, where)
        try:
            arr = np.array(value, dtype=np.float64)
        except OverflowError:
            raise MessageError(f"{where}: must be finite") from None
        if arr.ndim != len(shape):  # an empty first axis collapses the shape
            raise MessageError(f"{where}: must have shape {shape}, got {arr.shape}")
    if arr.size == 0:
        raise MessageError(f"{where}: must not be empty")
    if not np.all(np.isfinite(arr)):
        raise MessageError(f"{where}: must be finite")
    if max_abs is not None and float(np.max(np.abs(arr))) > max_abs:
        raise MessageError(f"{where}: entries must be within ±{max_abs:g}")
    arr.flags.writeable = False
    return arr


def _positions(value: Any, where: str, shape: tuple[int | None, ...] = (3,)) -> FloatArray:
    return _array(value, where, shape, max_abs=MAX_ABS_POSITION_M)


def _quaternions(value: Any, where: str, shape: tuple[int | None, ...] = (4,)) -> FloatArray:
    """Unit quaternions (last axis), normalised if within the tolerance of unit norm."""
    if shape == (4,) and (small := _small_vector(value, where, 4)) is not None:
        norm1 = math.hypot(*small)
        if not abs(norm1 - 1.0) <= QUATERNION_NORM_TOLERANCE:
            raise MessageError(
                f"{where}: not a unit quaternion (norm off by up to {abs(norm1 - 1.0):.3g})"
            )
        if abs(norm1 - 1.0) <= _UNIT_EXACT:
            return _readonly(small)
        return _readonly([x / norm1 for x in small])
    q = _array(value, where, shape)
    with np.errstate(over="ignore"):  # huge finite entries: inf norm, refused below
        norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE):
        worst = float(np.max(np.abs(norm - 1.0))) + 1.0
        raise MessageError(f"{where}: not a unit quaternion (norm off by up to {worst - 1:.3g})")
    # Rows already unit to 1e-12 stay bit-exact, so encode → decode round trips are exact.
    norm[np.abs(norm - 1.0) <= _UNIT_EXACT] = 1.0
    out: FloatArray = q / norm
    out.flags.writeable = False
    return out


def _optional(check: Callable[..., T], value: Any, where: str, *args: Any) -> T | None:
    """``None`` stays ``None``; anything else goes through ``check(value, where, *args)``."""
    return None if value is None else check(value, where, *args)


def _trajectory(value: Any, where: str) -> TrajectorySpec:
    """A TrajectorySpec (or its dict) that :func:`make_trajectory` accepts."""
    try:
        spec = value if isinstance(value, TrajectorySpec) else TrajectorySpec.from_dict(value)
        make_trajectory(spec)
        spec.to_json()  # refuses non-finite values the builder does not look at
    except (ValueError, TypeError) as exc:
        raise MessageError(f"{where}: {exc}") from None
    return spec


def _str_mapping(value: Any, where: str, check_value: Callable[[Any, str], T]) -> Mapping[str, T]:
    """A read-only string-keyed mapping whose values pass ``check_value``."""
    if not isinstance(value, Mapping):
        raise MessageError(f"{where}: must be an object, got {_kind(value)}")
    if len(value) > MAX_ENTRIES:
        raise MessageError(f"{where}: at most {MAX_ENTRIES} entries, got {len(value)}")
    out: dict[str, T] = {}
    for k, v in value.items():
        name = _text(k, f"{where} key", MAX_ID_CHARS, min_chars=1)
        out[name] = check_value(v, f"{where}.{name}")
    return MappingProxyType(out)


# --------------------------------------------------------------------------
# JSON plumbing
# --------------------------------------------------------------------------


class _JsonRefusedError(ValueError):
    """Raised by the JSON hooks; turned into a MessageError."""


def _refuse_constant(name: str) -> Any:
    raise _JsonRefusedError(f"non-finite number {name}")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        for k, _ in pairs:
            if k in seen:
                raise _JsonRefusedError(f"duplicate key {k!r}")
            seen.add(k)
    return out


#: One decoder for every message (``json.loads`` with hooks builds a new one per call).
_DECODER = json.JSONDecoder(parse_constant=_refuse_constant, object_pairs_hook=_unique_keys)


def _load_object(payload: Any, kind: str) -> dict[str, Any]:
    """Parse ``payload`` (bytes or str) into a JSON object, refusing anything odd."""
    if isinstance(payload, str):
        if len(payload) > MAX_MESSAGE_BYTES:
            raise MessageError(f"{kind}: payload too large (> {MAX_MESSAGE_BYTES} bytes)")
        try:
            payload = payload.encode("utf-8")
        except UnicodeEncodeError:
            raise MessageError(f"{kind}: payload is not valid Unicode") from None
    elif isinstance(payload, memoryview):
        payload = payload.tobytes()
    if not isinstance(payload, bytes | bytearray):
        raise MessageError(f"{kind}: payload must be bytes or str, got {type(payload).__name__}")
    if len(payload) > MAX_MESSAGE_BYTES:
        raise MessageError(
            f"{kind}: payload too large ({len(payload)} > {MAX_MESSAGE_BYTES} bytes)"
        )
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError:
        raise MessageError(f"{kind}: payload is not UTF-8") from None
    try:
        obj = _DECODER.decode(text)
    except _JsonRefusedError as exc:
        raise MessageError(f"{kind}: {exc}") from None
    except (ValueError, RecursionError) as exc:
        raise MessageError(f"{kind}: not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise MessageError(f"{kind}: must be a JSON object, got {type(obj).__name__}")
    return obj


def _plain(value: Any) -> Any:
    """A JSON-ready copy of a field value."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, TrajectorySpec):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


class _JsonMessage:
    """Shared ``to_json`` / ``from_json`` / equality of the frozen message dataclasses.

    Subclasses set ``_KIND`` (name in error messages) and may rename fields on
    the wire with ``_JSON_KEYS`` (field name → JSON key).
    """

    _KIND: ClassVar[str] = "message"
    _JSON_KEYS: ClassVar[Mapping[str, str]] = {}
    _wire_keys_cache: ClassVar[dict[str, str]]

    @classmethod
    def _wire_keys(cls) -> dict[str, str]:
        """JSON key → field name, in field order (computed once per class)."""
        cached: dict[str, str] | None = cls.__dict__.get("_wire_keys_cache")
        if cached is None:
            names = [f.name for f in dataclasses.fields(cast(Any, cls))]
            cached = {cls._JSON_KEYS.get(n, n): n for n in names}
            cls._wire_keys_cache = cached
        return cached

    def _to_obj(self) -> dict[str, Any]:
        return {k: _plain(getattr(self, n)) for k, n in self._wire_keys().items()}

    def to_json(self) -> bytes:
        """Compact UTF-8 JSON (module docstring); MessageError if over the size limit."""
        data = json.dumps(self._to_obj(), separators=(",", ":"), allow_nan=False).encode()
        if len(data) > MAX_MESSAGE_BYTES:
            raise MessageError(
                f"{self._KIND}: encoded size {len(data)} exceeds {MAX_MESSAGE_BYTES} bytes"
            )
        return data

    @classmethod
    def from_json(cls, payload: bytes | bytearray | memoryview | str) -> Self:
        """Parse and validate ``payload``; :class:`MessageError` for anything malformed."""
        obj = _load_object(payload, cls._KIND)
        keys = cls._wire_keys()
        missing = [k for k in keys if k not in obj]
        if missing:
            raise MessageError(f"{cls._KIND}.{missing[0]}: missing")
        unknown = [k for k in obj if k not in keys]
        if unknown:
            raise MessageError(f"{cls._KIND}.{unknown[0][:MAX_ID_CHARS]}: unknown key")
        try:
            message: Self = cast(Any, cls)(**{keys[k]: v for k, v in obj.items()})
        except MessageError:
            raise
        except (ValueError, TypeError, OverflowError) as exc:  # defensive: one error type out
            raise MessageError(f"{cls._KIND}: {exc}") from None
        return message

    def _where(self, name: str) -> str:
        return f"{self._KIND}.{self._JSON_KEYS.get(name, name)}"

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self._to_obj() == cast(_JsonMessage, other)._to_obj()

    def __hash__(self) -> int:
        return hash(json.dumps(self._to_obj(), sort_keys=True))


# --------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PoseSample(_JsonMessage):
    """One MoCap measurement of one rigid body (``mocap/<body>``)."""

    _KIND: ClassVar[str] = "pose"
    _JSON_KEYS: ClassVar[Mapping[str, str]] = {"t_s": "t"}

    #: Capture time, UNIX s.
    t_s: float
    #: Body origin, world ENU [m], shape (3,).
    p: FloatArray
    #: Orientation [w, x, y, z] body→world, unit, shape (4,).
    q: FloatArray

    def __post_init__(self) -> None:
        self._set("t_s", _float(self.t_s, self._where("t_s"), low=0.0))
        self._set("p", _positions(self.p, self._where("p")))
        self._set("q", _quaternions(self.q, self._where("q")))

    @staticmethod
    def encode(t_s: float, p: Sequence[float], q: Sequence[float]) -> bytes:
        """``PoseSample(t_s, p, q).to_json()`` for Python floats, byte for byte, in a
        tenth of the time (3 against 30 µs: the MoCap bridge publishes thousands a
        second). ``q`` must be unit to within 1e-12 (else :meth:`to_json` would
        renormalise it); MessageError for what the constructor would refuse."""
        values = (t_s, *p, *q)
        if len(p) != 3 or len(q) != 4 or not all(type(v) is float for v in values):
            raise MessageError("pose: encode() takes Python floats, p of 3 and q of 4")
        if not all(map(math.isfinite, values)) or t_s < 0.0:
            raise MessageError("pose: non-finite value or negative time")
        if abs(math.hypot(*q) - 1.0) > _UNIT_EXACT:
            raise MessageError("pose.q: encode() takes a unit quaternion")
        return (
            f'{{"t":{t_s!r},"p":[{p[0]!r},{p[1]!r},{p[2]!r}],'
            f'"q":[{q[0]!r},{q[1]!r},{q[2]!r},{q[3]!r}]}}'
        ).encode()


def _rows(
    value: Any, where: str, shape: str, parse: Callable[[Sequence[Any], str], T]
) -> tuple[T, ...]:
    """At most :data:`MAX_ENTRIES` rows, each a list like ``shape`` (``[t_s, text]``),
    each made by ``parse(row, where)``."""
    if not isinstance(value, list | tuple):
        raise MessageError(f"{where}: must be a list, got {_kind(value)}")
    if len(value) > MAX_ENTRIES:
        raise MessageError(f"{where}: at most {MAX_ENTRIES} entries")
    n = shape.count(",") + 1
    out = []
    for k, item in enumerate(value):
        if not isinstance(item, list | tuple) or len(item) != n:
            raise MessageError(f"{where}[{k}]: must be {shape}")
        out.append(parse(item, f"{where}[{k}]"))
    return tuple(out)


def _checks(value: Any, where: str) -> tuple[tuple[str, str, str, bool], ...]:
    """Pre-flight rows ``[name, expected, actual, ok]``."""

    def row(item: Sequence[Any], at: str) -> tuple[str, str, str, bool]:
        name, expected, actual = (_text(x, at, MAX_TEXT_CHARS) for x in item[:3])
        return name, expected, actual, _bool(item[3], at)

    return _rows(value, where, "[name, expected, actual, ok]", row)


def _timed_texts(value: Any, where: str) -> tuple[tuple[float, str], ...]:
    """``[t_s, text]`` pairs."""

    def row(item: Sequence[Any], at: str) -> tuple[float, str]:
        return _float(item[0], at, low=0.0), _text(item[1], at, MAX_TEXT_CHARS)

    return _rows(value, where, "[t_s, text]", row)


@dataclass(frozen=True, eq=False)
class AgentStatus(_JsonMessage):
    """Robot i's periodic status (``agent/<i>/status``); state fields ``None`` if unknown."""

    _KIND: ClassVar[str] = "status"

    agent_id: int
    mode: str
    #: Time of the status, UNIX s.
    t_s: float
    #: Last control tick.
    tick: int
    #: Configured stale-message policy (docs/design.md §6 asks for it in status).
    deadline_policy: DeadlinePolicy
    #: Named health flags, e.g. ``{"mocap_fresh": True}``.
    health: Mapping[str, bool] = field(default_factory=dict)
    #: Active alerts, human readable.
    alerts: tuple[str, ...] = ()
    solve_ms: float = 0.0
    admm_iterations: int = 0
    deadline_misses: int = 0
    consensus_residual_m: float = 0.0
    #: Dropped peer messages by reason (e.g. the consensus decoder's counters).
    rejected_messages: Mapping[str, int] = field(default_factory=dict)
    robot_p: FloatArray | None = None
    robot_v: FloatArray | None = None
    alpha_rad: float | None = None
    load_p: FloatArray | None = None
    load_q: FloatArray | None = None
    #: Whether the autopilot reports armed (None: not known).
    armed: bool | None = None
    #: Why the current mode began.
    reason: str = ""
    #: The last team command this agent accepted (pending or carried out) and its
    #: request id; the others act on a team command once every status shows its id.
    command: str = ""
    command_id: str = ""
    #: Distance to the closest other robot of the team [m] (None: not known).
    nearest_robot_m: float | None = None
    #: When the current mode began, UNIX s on the agent's clock (None: not known).
    mode_since_s: float | None = None
    #: The coordinated landing's descent this agent takes part in (LANDING, ABORT) and
    #: its start time, UNIX s; both None otherwise. The other agents follow it.
    descent: TrajectorySpec | None = None
    descent_start_s: float | None = None
    #: The autopilot's last few messages (PX4's STATUSTEXT: why it refused an arm, a
    #: failsafe it took), oldest first: (time on the agent's clock, UNIX s; text).
    autopilot_texts: tuple[tuple[float, str], ...] = ()

    def __post_init__(self) -> None:
        w = self._where
        self._set("agent_id", _int(self.agent_id, w("agent_id"), _U16_MAX))
        self._set("autopilot_texts", _timed_texts(self.autopilot_texts, w("autopilot_texts")))
        self._set("descent", _optional(_trajectory, self.descent, w("descent")))
        if self.descent_start_s is not None:
            self._set(
                "descent_start_s", _float(self.descent_start_s, w("descent_start_s"), low=0.0)
            )
        if (self.descent is None) != (self.descent_start_s is None):
            raise MessageError(f"{w('descent_start_s')}: given with 'descent', and only then")
        if self.mode_since_s is not None:
            self._set("mode_since_s", _float(self.mode_since_s, w("mode_since_s"), low=0.0))
        self._set("mode", _choice(self.mode, w("mode"), MODES))
        if self.armed is not None:
            self._set("armed", _bool(self.armed, w("armed")))
        self._set("reason", _text(self.reason, w("reason"), MAX_TEXT_CHARS))
        if self.command not in ("", *COMMANDS):
            raise MessageError(f"{w('command')}: must be '' or one of {list(COMMANDS)}")
        self._set("command_id", _text(self.command_id, w("command_id"), MAX_ID_CHARS))
        if self.nearest_robot_m is not None:
            self._set(
                "nearest_robot_m", _float(self.nearest_robot_m, w("nearest_robot_m"), low=0.0)
            )
        self._set("t_s", _float(self.t_s, w("t_s"), low=0.0))
        self._set("tick", _int(self.tick, w("tick")))
        self._set(
            "deadline_policy",
            _choice(self.deadline_policy, w("deadline_policy"), DEADLINE_POLICIES),
        )
        self._set("health", _str_mapping(self.health, w("health"), _bool))
        if not isinstance(self.alerts, list | tuple):
            raise MessageError(f"{w('alerts')}: must be a list, got {_kind(self.alerts)}")
        if len(self.alerts) > MAX_ENTRIES:
            raise MessageError(f"{w('alerts')}: at most {MAX_ENTRIES} entries")
        self._set("alerts", tuple(_text(a, w("alerts"), MAX_TEXT_CHARS) for a in self.alerts))
        self._set("solve_ms", _float(self.solve_ms, w("solve_ms"), low=0.0))
        self._set("admm_iterations", _int(self.admm_iterations, w("admm_iterations")))
        self._set("deadline_misses", _int(self.deadline_misses, w("deadline_misses")))
        self._set(
            "consensus_residual_m",
            _float(self.consensus_residual_m, w("consensus_residual_m"), low=0.0),
        )
        self._set(
            "rejected_messages",
            _str_mapping(self.rejected_messages, w("rejected_messages"), _int),
        )
        self._set("robot_p", _optional(_positions, self.robot_p, w("robot_p")))
        self._set("robot_v", _optional(_array, self.robot_v, w("robot_v"), (3,)))
        self._set("alpha_rad", _optional_float(self.alpha_rad, w("alpha_rad")))
        self._set("load_p", _optional(_positions, self.load_p, w("load_p")))
        self._set("load_q", _optional(_quaternions, self.load_q, w("load_q")))


@dataclass(frozen=True, eq=False)
class AgentPlan(_JsonMessage):
    """Robot i's predicted trajectories (``agent/<i>/plan``): n = H + 1 nodes each."""

    _KIND: ClassVar[str] = "plan"

    agent_id: int
    tick: int
    #: Time of node 0, UNIX s.
    t0_s: float
    #: Node spacing [s].
    dt_s: float
    #: Robot positions, (n, 3) [m].
    robot_p: FloatArray
    #: Load positions of robot i's local load copy, (n, 3) [m].
    load_p: FloatArray
    #: Load orientations [w, x, y, z], (n, 4), unit rows.
    load_q: FloatArray

    def __post_init__(self) -> None:
        w = self._where
        self._set("agent_id", _int(self.agent_id, w("agent_id"), _U16_MAX))
        self._set("tick", _int(self.tick, w("tick")))
        self._set("t0_s", _float(self.t0_s, w("t0_s"), low=0.0))
        self._set("dt_s", _float(self.dt_s, w("dt_s"), low=0.0, strict=True))
        self._set("robot_p", _positions(self.robot_p, w("robot_p"), (None, 3)))
        self._set("load_p", _positions(self.load_p, w("load_p"), (None, 3)))
        self._set("load_q", _quaternions(self.load_q, w("load_q"), (None, 4)))
        n = self.robot_p.shape[0]
        if n < 2:
            raise MessageError(f"{w('robot_p')}: need at least 2 nodes, got {n}")
        for name in ("load_p", "load_q"):
            m = getattr(self, name).shape[0]
            if m != n:
                raise MessageError(f"{w(name)}: has {m} nodes, robot_p has {n}")

    @property
    def n_nodes(self) -> int:
        """n = H + 1."""
        return int(self.robot_p.shape[0])


@dataclass(frozen=True, eq=False)
class Command(_JsonMessage):
    """A ground-station command (query on ``agent/<i>/cmd``).

    ``start`` needs ``trajectory`` and ``start_time_s`` (every agent must start
    the same trajectory at the same instant, so neither is ever guessed);
    ``land`` may carry both: the descent of the coordinated landing (docs/design.md
    §7), else it is PX4's Land on each drone; every other command must leave both
    ``None``.
    """

    _KIND: ClassVar[str] = "command"

    name: CommandName
    request_id: str
    trajectory: TrajectorySpec | None = None
    start_time_s: float | None = None
    #: ``arm`` only: arm without a passed pre-flight (the agent logs it).
    force: bool = False

    def __post_init__(self) -> None:
        w = self._where
        self._set("name", _choice(self.name, w("name"), COMMANDS))
        self._set("request_id", _text(self.request_id, w("request_id"), MAX_ID_CHARS, 1))
        self._set("force", _bool(self.force, w("force")))
        if self.force and self.name != "arm":
            raise MessageError(f"{w('force')}: only allowed with the 'arm' command")
        self._set("trajectory", _optional(_trajectory, self.trajectory, w("trajectory")))
        if self.start_time_s is not None:
            self._set("start_time_s", _float(self.start_time_s, w("start_time_s"), low=0.0))
        given = {n: getattr(self, n) is not None for n in ("trajectory", "start_time_s")}
        for name, there in given.items():
            if self.name == "start" and not there:
                raise MessageError(f"{w(name)}: required for the 'start' command")
            if self.name not in ("start", "land", "abort") and there:
                raise MessageError(
                    f"{w(name)}: only allowed with the 'start', 'land' and 'abort' commands"
                )
        if self.name in ("land", "abort") and given["trajectory"] != given["start_time_s"]:
            raise MessageError(
                f"{w('start_time_s')}: '{self.name}' takes a trajectory with a start time"
            )


@dataclass(frozen=True, eq=False)
class CommandReply(_JsonMessage):
    """Ack (``ok``) or nack with ``reason``, plus the agent's mode after the command."""

    _KIND: ClassVar[str] = "reply"

    ok: bool
    reason: str
    mode: str
    request_id: str
    #: ``preflight`` only: every check as [name, expected, actual, ok]
    #: (:class:`onboard.control.preflight.Check`).
    checks: tuple[tuple[str, str, str, bool], ...] = ()

    def __post_init__(self) -> None:
        w = self._where
        self._set("ok", _bool(self.ok, w("ok")))
        self._set("checks", _checks(self.checks, w("checks")))
        min_chars = 0 if self.ok else 1
        self._set("reason", _text(self.reason, w("reason"), MAX_TEXT_CHARS, min_chars))
        self._set("mode", _choice(self.mode, w("mode"), MODES))
        self._set("request_id", _text(self.request_id, w("request_id"), MAX_ID_CHARS))


@dataclass(frozen=True, eq=False)
class ReferenceAnnouncement(_JsonMessage):
    """The active load trajectory and its start time (``reference``)."""

    _KIND: ClassVar[str] = "reference"

    trajectory: TrajectorySpec
    #: When the trajectory's t = 0 is, UNIX s.
    start_time_s: float

    def __post_init__(self) -> None:
        w = self._where
        self._set("trajectory", _trajectory(self.trajectory, w("trajectory")))
        self._set("start_time_s", _float(self.start_time_s, w("start_time_s"), low=0.0))


@dataclass(frozen=True, eq=False)
class GsHeartbeat(_JsonMessage):
    """A running ground station says it is watching (``gs/heartbeat``)."""

    _KIND: ClassVar[str] = "gs_heartbeat"

    #: Send time, UNIX s.
    t_s: float
    #: Who beats (``monitor@host:pid``).
    source: str

    def __post_init__(self) -> None:
        w = self._where
        self._set("t_s", _float(self.t_s, w("t_s"), low=0.0))
        self._set("source", _text(self.source, w("source"), MAX_ID_CHARS, min_chars=1))


def _body_counters(value: Any, where: str) -> Mapping[str, float]:
    return _str_mapping(value, where, lambda v, w: _float(v, w, low=0.0))


@dataclass(frozen=True, eq=False)
class MocapStatus(_JsonMessage):
    """The MoCap bridge's periodic status (``mocap_status``, :mod:`groundstation.mocap`).

    ``bodies`` maps each team body (``load``, ``uav<i>``) to its figures since the
    bridge started, or over the last status period where the name says so:
    ``rate_hz`` (poses published per second, last period), ``age_s`` (now minus
    the capture time of its newest published pose; absent before the first),
    ``published``, ``occluded`` (frames without the body), ``invalid`` (non-finite
    or not a rotation), ``rejected`` (jumped farther than it can move).
    """

    _KIND: ClassVar[str] = "mocap_status"

    #: Send time, UNIX s.
    t_s: float
    #: The source: ``vicon``, ``optitrack``, ``qualisys``, ``vrpn``, ``mock``, ``replay`` …
    system: str
    #: Receive time minus this is a pose's capture time [ms].
    latency_ms: float
    #: Frames received from the source.
    frames: int
    #: Frames the bridge fell too far behind to process (the oldest go first).
    dropped_frames: int
    #: Receive → publish of the last period's frames, 99th percentile [ms]; 0 when not
    #: measured (the simulator's bridge receives its frames in simulated time).
    bridge_ms_p99: float
    bodies: Mapping[str, Mapping[str, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        w = self._where
        self._set("t_s", _float(self.t_s, w("t_s"), low=0.0))
        self._set("system", _text(self.system, w("system"), MAX_ID_CHARS, min_chars=1))
        self._set("latency_ms", _float(self.latency_ms, w("latency_ms"), low=0.0))
        self._set("frames", _int(self.frames, w("frames")))
        self._set("dropped_frames", _int(self.dropped_frames, w("dropped_frames")))
        self._set("bridge_ms_p99", _float(self.bridge_ms_p99, w("bridge_ms_p99"), low=0.0))
        self._set("bodies", _str_mapping(self.bodies, w("bodies"), _body_counters))
