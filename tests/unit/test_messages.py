"""Tests of onboard.protocol.messages: Zenoh keys and the JSON messages of docs/design.md §6."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from onboard.core.reference import TrajectorySpec
from onboard.protocol import messages as m
from onboard.protocol.messages import (
    MAX_MESSAGE_BYTES,
    AgentPlan,
    AgentStatus,
    Command,
    CommandReply,
    MessageError,
    PoseSample,
    ReferenceAnnouncement,
)

T0 = 1_718_000_000.25
LINE = TrajectorySpec("line", {"start_m": [0.0, 0.0, 0.675], "end_m": [0.0, 5.0, 1.0]})


def _unit(q: list[float]) -> list[float]:
    a = np.asarray(q, dtype=float)
    return (a / np.linalg.norm(a)).tolist()


def _plan_rows(n: int = 21) -> dict[str, Any]:
    rng = np.random.default_rng(3)
    q = rng.normal(size=(n, 4))
    return {
        "robot_p": rng.normal(size=(n, 3)).tolist(),
        "load_p": rng.normal(size=(n, 3)).tolist(),
        "load_q": (q / np.linalg.norm(q, axis=1, keepdims=True)).tolist(),
    }


#: A valid JSON object (as parsed) for every message class.
VALID: dict[type, dict[str, Any]] = {
    PoseSample: {"t": T0, "p": [0.1, -2.0, 1.5], "q": _unit([0.9, 0.1, -0.2, 0.3])},
    AgentStatus: {
        "agent_id": 2,
        "mode": "TRACKING",
        "t_s": T0,
        "tick": 4711,
        "deadline_policy": "reuse_last",
        "health": {"autopilot": True, "mocap_fresh": False},
        "alerts": ["layout mismatch from agent 1"],
        "solve_ms": 4.25,
        "admm_iterations": 3,
        "deadline_misses": 12,
        "consensus_residual_m": 0.0031,
        "rejected_messages": {"stale": 4, "layout_mismatch": 1},
        "robot_p": [0.5, 0.2, 2.1],
        "robot_v": [0.0, 0.9, 0.01],
        "alpha_rad": 1.31,
        "load_p": [0.0, 0.3, 1.0],
        "load_q": [1.0, 0.0, 0.0, 0.0],
        "armed": True,
        "reason": "start command: line at 1700000002.000",
        "command": "start",
        "command_id": "gs-42",
        "nearest_robot_m": 0.87,
        "mode_since_s": T0 - 3.0,
        "descent": LINE.to_dict(),
        "descent_start_s": T0 + 1.0,
        "autopilot_texts": [[T0 - 1.0, "CRITICAL Preflight Fail: ekf2 missing data"]],
    },
    AgentPlan: {"agent_id": 0, "tick": 10, "t0_s": T0, "dt_s": 0.05, **_plan_rows()},
    Command: {
        "name": "start",
        "request_id": "gs-42",
        "trajectory": LINE.to_dict(),
        "start_time_s": T0 + 2.0,
        "force": False,
    },
    CommandReply: {
        "ok": False,
        "reason": "failed: EKF2_HGT_REF",
        "mode": "IDLE",
        "request_id": "gs-42",
        "checks": [
            ["EKF2_HGT_REF", "= 3 (Vision)", "1", False],
            ["battery", ">= 30 %", "98 %", True],
        ],
    },
    ReferenceAnnouncement: {"trajectory": LINE.to_dict(), "start_time_s": T0},
}
CLASSES = list(VALID)


def _dump(obj: Any) -> bytes:
    return json.dumps(obj).encode()


def _decode(cls: type, obj: Any) -> Any:
    return cls.from_json(_dump(obj))  # type: ignore[attr-defined]


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_round_trip(cls: type) -> None:
    msg = _decode(cls, VALID[cls])
    data = msg.to_json()
    assert isinstance(data, bytes) and len(data) <= MAX_MESSAGE_BYTES
    again = cls.from_json(data)  # type: ignore[attr-defined]
    assert again == msg and hash(again) == hash(msg)
    assert again.to_json() == data  # bit-exact, floats included
    assert json.loads(data) == VALID[cls]  # the documented keys, in order, nothing else
    assert list(json.loads(data)) == list(VALID[cls])
    assert data == json.dumps(VALID[cls], separators=(",", ":")).encode()  # compact
    assert cls.from_json(data.decode()) == msg  # type: ignore[attr-defined]
    assert cls.from_json(memoryview(data)) == msg  # type: ignore[attr-defined]


def test_pose_sample_wire_format() -> None:
    """The exact format the SITL MoCap emulator writes (sitl/mocap.py docstring)."""
    raw = b'{"t":1718000000.123456,"p":[1,2.5,-3],"q":[1,0,0,0]}'
    pose = PoseSample.from_json(raw)
    assert pose.t_s == 1718000000.123456
    np.testing.assert_array_equal(pose.p, [1.0, 2.5, -3.0])
    np.testing.assert_array_equal(pose.q, [1.0, 0.0, 0.0, 0.0])
    assert pose.p.dtype == np.float64 and not pose.p.flags.writeable
    assert pose.to_json() == b'{"t":1718000000.123456,"p":[1.0,2.5,-3.0],"q":[1.0,0.0,0.0,0.0]}'


def test_quaternions_are_normalised_within_tolerance() -> None:
    q = np.array([1.0, 0.0, 0.0, 0.0]) * (1.0 + 9e-4)
    pose = PoseSample(T0, np.zeros(3), q)
    assert abs(np.linalg.norm(pose.q) - 1.0) < 1e-15
    np.testing.assert_allclose(pose.q, [1.0, 0.0, 0.0, 0.0])
    for scale in (1.0 + 1.1e-3, 1.0 - 1.1e-3, 0.0, 2.0):
        with pytest.raises(MessageError, match=r"pose\.q"):
            PoseSample(T0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]) * scale)
    plan = dict(VALID[AgentPlan])
    plan["load_q"] = [[x * 1.0005 for x in row] for row in plan["load_q"]]
    decoded = _decode(AgentPlan, plan)
    np.testing.assert_allclose(np.linalg.norm(decoded.load_q, axis=1), 1.0, atol=1e-15)
    plan["load_q"][5] = [1.0, 0.1, 0.0, 0.0]
    with pytest.raises(MessageError, match=r"plan\.load_q"):
        _decode(AgentPlan, plan)


def test_status_optional_state_and_defaults() -> None:
    st = AgentStatus(agent_id=0, mode="CONNECTING", t_s=T0, tick=0, deadline_policy="wait")
    obj = json.loads(st.to_json())
    assert obj["robot_p"] is None and obj["load_q"] is None and obj["alpha_rad"] is None
    assert obj["health"] == {} and obj["alerts"] == [] and obj["rejected_messages"] == {}
    assert AgentStatus.from_json(st.to_json()) == st
    with pytest.raises((TypeError, AttributeError)):
        st.health["x"] = True  # type: ignore[index]
    with pytest.raises(AttributeError):
        st.tick = 3  # type: ignore[misc]


def test_every_mode_and_command_name() -> None:
    assert m.MODES == (
        "CONNECTING",
        "IDLE",
        "ARMED",
        "TAKEOFF",
        "HOVER",
        "TRACKING",
        "HOLD",
        "LANDING",
        "ABORT",
    )
    for mode in m.MODES:
        reply = CommandReply(ok=True, reason="", mode=mode, request_id="r")
        assert CommandReply.from_json(reply.to_json()) == reply
    for name in m.COMMANDS:
        extra: dict[str, Any] = {}
        if name == "start":
            extra = {"trajectory": LINE, "start_time_s": T0}
        cmd = Command(name=name, request_id="r", **extra)  # type: ignore[arg-type]
        assert Command.from_json(cmd.to_json()) == cmd
    descent = Command(name="land", request_id="r", trajectory=LINE, start_time_s=T0)
    assert Command.from_json(descent.to_json()) == descent  # the coordinated landing
    assert set(m.COMMANDS) == {
        "arm", "takeoff", "start", "hold", "land", "abort", "kill", "preflight"
    }  # fmt: skip
    forced = Command(name="arm", request_id="r", force=True)
    assert Command.from_json(forced.to_json()) == forced


def test_command_carries_the_trajectory_spec() -> None:
    cmd = _decode(Command, VALID[Command])
    assert isinstance(cmd.trajectory, TrajectorySpec) and cmd.trajectory == LINE
    hover = TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]})
    ann = ReferenceAnnouncement(trajectory=hover, start_time_s=T0)
    assert ReferenceAnnouncement.from_json(ann.to_json()).trajectory == hover


def test_to_json_refuses_oversized_messages() -> None:
    big = AgentPlan(0, 0, T0, 0.05, **{k: np.asarray(v) for k, v in _plan_rows(1000).items()})
    with pytest.raises(MessageError, match="exceeds"):
        big.to_json()


# --------------------------------------------------------------------------
# Malformed input
# --------------------------------------------------------------------------

NON_FINITE = [float("nan"), float("inf"), float("-inf")]


#: Keys whose value may be ``null``.
NULLABLE = {
    (AgentStatus, k)
    for k in (
        "robot_p",
        "robot_v",
        "alpha_rad",
        "load_p",
        "load_q",
        "armed",
        "nearest_robot_m",
        "mode_since_s",
    )
}


def _bad_values(cls: type, key: str, value: Any) -> list[Any]:
    """Wrong-typed, non-finite and mis-sized replacements for ``value``."""
    if isinstance(value, dict):
        return ["text", None, [1], 1.0, {"x": "y"}, {"x": None}]
    if isinstance(value, list) and value and isinstance(value[0], str):
        return [{"x": 1}, None, "text", [1], [None], [["a"]]]
    if key == "autopilot_texts":  # [t_s, text] pairs, any number of them (none too)
        t, text = value[0]
        return [{"x": 1}, None, "text", [[t]], [[text, t]], [[t, text, 1]], [[None, text]]]
    if key == "checks":  # [name, expected, actual, ok] rows, any number of them
        name, expected, actual, ok = value[0]
        return [{"x": 1}, None, "text", [[name, expected, actual]], [[name, expected, actual, 1]],
                [[name, None, actual, ok]], [[name, expected, actual, ok, ok]]]  # fmt: skip
    bad: list[Any] = [{"x": 1}, ["x"]]
    if (cls, key) not in NULLABLE:
        bad.append(None)
    if isinstance(value, str):
        bad += [1, True, 1.5]
    elif isinstance(value, bool):
        bad += [1, 0, "true"]
    elif isinstance(value, int):
        bad += [float(value), -1, True, "1", 2**64]
    elif isinstance(value, float):
        bad += [True, "1.0", [value]]
    elif isinstance(value, list) and value and isinstance(value[0], float):
        bad += [value[:-1], [*value, 0.0], [True, *value[1:]], [None, *value[1:]], value[0], []]
        bad += ["text", [str(x) for x in value]]
    elif isinstance(value, list) and value and isinstance(value[0], list):
        bad += [value[:1], [row[:-1] for row in value], [value[0], "x", *value[2:]], []]
        bad += [[[None, *row[1:]] for row in value], [value[0][0], *value[1:]], "text"]
    return bad


def _malformed() -> list[tuple[type, Any, str]]:
    """(class, payload object, case name) for systematic field-level damage."""
    cases: list[tuple[type, Any, str]] = []
    for cls, valid in VALID.items():
        for key, value in valid.items():
            missing = {k: v for k, v in valid.items() if k != key}
            cases.append((cls, missing, f"{key}-missing"))
            for i, bad in enumerate(_bad_values(cls, key, value)):
                cases.append((cls, {**valid, key: bad}, f"{key}-bad{i}"))
        cases.append((cls, {**valid, "extra": 1}, "unknown-key"))
        cases += [(cls, [valid], "list"), (cls, "text", "string"), (cls, None, "null")]
    return cases


@pytest.mark.parametrize(
    ("cls", "obj"),
    [(c, o) for c, o, _ in _malformed()],
    ids=[f"{c.__name__}-{n}" for c, _, n in _malformed()],
)
def test_malformed_fields_raise_message_error(cls: type, obj: Any) -> None:
    with pytest.raises(MessageError) as info:
        _decode(cls, obj)
    assert info.value.reason == str(info.value) and info.value.reason


def _with_number(cls: type, key: str, literal: str) -> bytes:
    """VALID[cls] with ``key``'s (first) number replaced by a raw JSON literal."""
    value = VALID[cls][key]
    text = json.dumps({**VALID[cls], key: "@@"})
    if isinstance(value, list):
        replacement = json.dumps(value).replace(repr(value[0]), literal, 1)
        if isinstance(value[0], list):
            replacement = json.dumps(value).replace(repr(value[0][0]), literal, 1)
    else:
        replacement = literal
    return text.replace('"@@"', replacement).encode()


NUMERIC_KEYS = [
    (PoseSample, "t"),
    (PoseSample, "p"),
    (PoseSample, "q"),
    (AgentStatus, "t_s"),
    (AgentStatus, "solve_ms"),
    (AgentStatus, "consensus_residual_m"),
    (AgentStatus, "robot_p"),
    (AgentStatus, "robot_v"),
    (AgentStatus, "alpha_rad"),
    (AgentStatus, "load_p"),
    (AgentStatus, "load_q"),
    (AgentPlan, "t0_s"),
    (AgentPlan, "dt_s"),
    (AgentPlan, "robot_p"),
    (AgentPlan, "load_p"),
    (AgentPlan, "load_q"),
    (Command, "start_time_s"),
    (ReferenceAnnouncement, "start_time_s"),
]


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400", "-1e999"])
@pytest.mark.parametrize(("cls", "key"), NUMERIC_KEYS, ids=lambda x: getattr(x, "__name__", x))
def test_non_finite_numbers_raise(cls: type, key: str, literal: str) -> None:
    payload = _with_number(cls, key, literal)
    assert literal.encode() in payload
    with pytest.raises(MessageError, match="finite"):
        cls.from_json(payload)  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"{",
        b'{"t": 1,}',
        b"\xff\xfe{}",
        b"\xef\xbb\xbf{}",
        b'{"t": 1} trailing',
        b"[" * 10_000 + b"]" * 10_000,
        b"1" * 5000,
        b'{"t": ' + b"9" * 5000 + b', "p": [0,0,0], "q": [1,0,0,0]}',
        b'{"t": 1, "t": 2, "p": [0,0,0], "q": [1,0,0,0]}',
        b'{"t": 1, "p": [0,0,0], "q": [1,0,0,0], "p": [0,0,0]}',
        b'{"t": 1, "p": [0,0,0], "q": [1,0,0,0]' + b" " * MAX_MESSAGE_BYTES + b"}",
    ],
)
def test_malformed_json_raises(payload: bytes) -> None:
    with pytest.raises(MessageError):
        PoseSample.from_json(payload)


def test_payload_type_and_size_limits() -> None:
    for bad in (None, 12, ["x"], {"t": 1}):
        with pytest.raises(MessageError, match="bytes or str"):
            PoseSample.from_json(bad)  # type: ignore[arg-type]
    with pytest.raises(MessageError, match="too large"):
        PoseSample.from_json("x" * (MAX_MESSAGE_BYTES + 1))
    with pytest.raises(MessageError, match="Unicode"):
        PoseSample.from_json('{"t": "\ud800"}')
    # Exactly at the limit is allowed (then refused for its content, not its size).
    at_limit = b'{"t":1,"p":[0,0,0],"q":[1,0,0,0]}'
    at_limit = at_limit[:-1] + b" " * (MAX_MESSAGE_BYTES - len(at_limit)) + b"}"
    assert len(at_limit) == MAX_MESSAGE_BYTES
    assert PoseSample.from_json(at_limit).t_s == 1.0


@pytest.mark.parametrize(
    ("cls", "changes", "match"),
    [
        (PoseSample, {"t": -1.0}, r"pose\.t: must be >= 0"),
        (PoseSample, {"p": [0.0, 0.0, 2e4]}, r"pose\.p"),
        (AgentStatus, {"mode": "FLYING"}, r"status\.mode"),
        (AgentStatus, {"mode": "idle"}, r"status\.mode"),
        (AgentStatus, {"deadline_policy": "panic"}, r"status\.deadline_policy"),
        (AgentStatus, {"agent_id": 65536}, r"status\.agent_id"),
        (AgentStatus, {"solve_ms": -0.1}, r"status\.solve_ms"),
        (AgentStatus, {"consensus_residual_m": -1.0}, r"status\.consensus_residual_m"),
        (AgentStatus, {"health": {"ok": 1}}, r"status\.health\.ok"),
        (AgentStatus, {"health": {"": True}}, r"status\.health"),
        (AgentStatus, {"health": {f"f{i}": True for i in range(65)}}, r"status\.health"),
        (AgentStatus, {"alerts": [1]}, r"status\.alerts"),
        (AgentStatus, {"alerts": "one alert"}, r"status\.alerts"),
        (AgentStatus, {"alerts": ["x" * 1025]}, r"status\.alerts"),
        (AgentStatus, {"alerts": ["a"] * 65}, r"status\.alerts"),
        (AgentStatus, {"rejected_messages": {"stale": -1}}, r"status\.rejected_messages"),
        (AgentStatus, {"rejected_messages": {"stale": 1.5}}, r"status\.rejected_messages"),
        (AgentPlan, {"dt_s": 0.0}, r"plan\.dt_s"),
        (AgentPlan, {"t0_s": -5.0}, r"plan\.t0_s"),
        (AgentPlan, {"load_p": _plan_rows(20)["load_p"]}, r"plan\.load_p: has 20 nodes"),
        (AgentPlan, {"load_q": _plan_rows(22)["load_q"]}, r"plan\.load_q: has 22 nodes"),
        (AgentPlan, _plan_rows(1), r"plan\.robot_p: need at least 2"),
        (Command, {"name": "fly"}, r"command\.name"),
        (Command, {"request_id": ""}, r"command\.request_id"),
        (Command, {"request_id": "r" * 129}, r"command\.request_id"),
        (Command, {"trajectory": None}, r"command\.trajectory: required"),
        (Command, {"start_time_s": None}, r"command\.start_time_s: required"),
        (Command, {"name": "hold"}, r"command\.trajectory: only allowed"),
        (Command, {"name": "arm", "trajectory": None}, r"command\.start_time_s: only allowed"),
        (Command, {"name": "land", "start_time_s": None}, r"land' takes a trajectory with a st"),
        (Command, {"name": "land", "trajectory": None}, r"land' takes a trajectory with a st"),
        (Command, {"trajectory": {"kind": "warp"}}, r"command\.trajectory: kind"),
        (Command, {"trajectory": {"kind": "hover"}}, r"hover\.position_m: missing"),
        (Command, {"trajectory": {"kind": "line", "x": 1}}, r"command\.trajectory: x"),
        (Command, {"trajectory": {"kind": "line", "params": {"end_m": "far"}}}, "end_m"),
        (Command, {"trajectory": {"kind": "line", "params": {"bogus": 1}}}, r"line\.bogus"),
        (Command, {"trajectory": ["line"]}, r"command\.trajectory"),
        (CommandReply, {"reason": ""}, r"reply\.reason"),
        (CommandReply, {"mode": "NOPE"}, r"reply\.mode"),
        (CommandReply, {"ok": "yes"}, r"reply\.ok"),
        (CommandReply, {"checks": "all fine"}, r"reply\.checks: must be a list"),
        (CommandReply, {"checks": [["EKF2_HGT_REF", "3", "1"]]}, r"reply\.checks\[0\]"),
        (CommandReply, {"checks": [["a", "b", "c", "yes"]]}, r"reply\.checks\[0\]"),
        (CommandReply, {"checks": [["a", 3, "c", True]]}, r"reply\.checks\[0\]"),
        (
            Command,
            {"name": "hold", "trajectory": None, "start_time_s": None, "force": True},
            r"command\.force: only allowed with the 'arm'",
        ),
        (Command, {"force": 1}, r"command\.force"),
        (ReferenceAnnouncement, {"trajectory": None}, r"reference\.trajectory"),
        (ReferenceAnnouncement, {"start_time_s": -1.0}, r"reference\.start_time_s"),
    ],
)
def test_semantic_errors_name_the_key(cls: type, changes: dict[str, Any], match: str) -> None:
    with pytest.raises(MessageError, match=match):
        _decode(cls, {**VALID[cls], **changes})


def test_reply_ack_may_have_empty_reason_and_request_id() -> None:
    reply = CommandReply(ok=True, reason="", mode="ARMED", request_id="")
    assert CommandReply.from_json(reply.to_json()) == reply


def test_constructing_in_code_runs_the_same_checks() -> None:
    with pytest.raises(MessageError, match=r"pose\.p"):
        PoseSample(T0, np.zeros(2), np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(MessageError, match=r"pose\.p"):
        PoseSample(T0, np.array(["a", "b", "c"]), np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(MessageError, match=r"status\.tick"):
        AgentStatus(0, "IDLE", T0, -1, "wait")
    # Arrays handed in are copied and frozen.
    p = np.array([1.0, 2.0, 3.0])
    pose = PoseSample(T0, p, np.array([1.0, 0.0, 0.0, 0.0]))
    p[0] = 9.0
    assert pose.p[0] == 1.0
    with pytest.raises(ValueError):
        pose.p[0] = 5.0


# --------------------------------------------------------------------------
# Fuzzing: only MessageError ever comes out
# --------------------------------------------------------------------------


def _mutations(rng: np.random.Generator, data: bytes, n: int) -> list[bytes]:
    out = []
    for _ in range(n):
        op = int(rng.integers(4))
        buf = bytearray(data)
        if op == 0:  # truncate
            buf = buf[: int(rng.integers(len(buf)))]
        elif op == 1:  # flip bits
            for _ in range(int(rng.integers(1, 4))):
                bit = int(rng.integers(8 * len(buf)))
                buf[bit // 8] ^= 1 << (bit % 8)
        elif op == 2:  # replace a byte with a JSON-significant one
            buf[int(rng.integers(len(buf)))] = int(rng.choice(list(b'{}[],:"-.0e9tfn ')))
        else:  # random garbage
            buf = bytearray(rng.bytes(int(rng.integers(0, 200))))
        out.append(bytes(buf))
    return out


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_fuzzed_payloads_only_raise_message_error(cls: type) -> None:
    rng = np.random.default_rng(CLASSES.index(cls))
    data = _decode(cls, VALID[cls]).to_json()
    accepted = 0
    for payload in _mutations(rng, data, 1500):
        try:
            msg = cls.from_json(payload)  # type: ignore[attr-defined]
        except MessageError:
            continue
        accepted += 1
        assert cls.from_json(msg.to_json()) == msg  # type: ignore[attr-defined]
    assert accepted < 1500


def test_pose_sample_encode_writes_what_to_json_writes() -> None:
    """The MoCap bridge's fast encoder: the same bytes as the message class, and it
    refuses what the constructor refuses."""
    from onboard.core import quaternion as quat

    rng = np.random.default_rng(3)
    for _ in range(200):
        t = float(1.8e9 + rng.uniform(0, 1e5))
        p = tuple(float(v) for v in rng.uniform(-50, 50, 3))
        q = tuple(float(v) for v in quat.normalize(rng.normal(size=4)))
        payload = m.PoseSample.encode(t, p, q)
        assert payload == m.PoseSample(t_s=t, p=np.array(p), q=np.array(q)).to_json()
        back = m.PoseSample.from_json(payload)
        assert back.t_s == t and tuple(back.p) == p and tuple(back.q) == q
    for t, p, q in [
        (1.0, (0.0, 0.0, math.nan), (1.0, 0.0, 0.0, 0.0)),
        (-1.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        (1.0, (0.0, 0.0, 0.0), (0.9, 0.0, 0.0, 0.0)),
        (1.0, (0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        (1.0, (0, 0, 0), (1.0, 0.0, 0.0, 0.0)),
    ]:
        with pytest.raises(m.MessageError):
            m.PoseSample.encode(t, p, q)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "bad", [[[T0, 3]], [[T0]], [["x", "text"]], "text", [[-1.0, "t"]], [[T0, "t"]] * 100]
)
def test_malformed_autopilot_texts_are_refused_naming_the_key(bad: Any) -> None:
    obj = {**VALID[AgentStatus], "autopilot_texts": bad}
    with pytest.raises(m.MessageError, match=r"status\.autopilot_texts"):
        AgentStatus.from_json(json.dumps(obj))
