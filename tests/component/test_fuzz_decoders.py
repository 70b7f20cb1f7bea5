"""Property-based fuzzing of every decoder of network input.

docs/design.md §6/§8: a malformed message is dropped and counted, never raised into the
control loop. For each decoder the properties feed arbitrary bytes and
structure-aware mutations of valid messages (fields replaced, removed, added,
truncated, extended, NaN/inf, huge numbers, wrong types, deep nesting,
invalid UTF-8) and require either a valid object or the decoder's declared
error. The per-input oracles are the checks of :mod:`sitl.testbed.fuzz` (shared with
the coverage-guided fuzzer ``flycrane-sitl fuzz``); on top of them:

- at the service level, bad payloads reach a running :class:`OnboardService`
  through the in-memory bus (subscriptions and the command queryable): its
  drop counters grow by exactly the number of bad inputs, no handler raises,
  and it keeps ticking and publishing a valid status;
- one regression test per bug the fuzzing found (bottom of the file).

Bounded: ``FLYCRANE_FUZZ_EXAMPLES`` examples per property (default 200),
no deadline, derandomised under CI. The cases run are printed at the end
(``pytest -s``).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import struct
import subprocess
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from groundstation.recorder import Recorder
from groundstation.report import read_recording
from onboard.core.estimator import COUNTER_KEYS, LoadEstimator
from onboard.core.reference import TrajectorySpec, make_trajectory
from onboard.io.bus.memory import MemoryNetwork
from onboard.io.mcap.schemas import TEAM_METADATA
from onboard.protocol import codec, keys, messages
from onboard.protocol.truth import decode_truth
from onboard.service import OnboardService
from sitl.testbed import fuzz
from tests.component.test_service import KinematicVehicle, ManualClock
from tests.helpers import fuzz_settings, team

pytestmark = pytest.mark.timeout(300)

REPO = Path(__file__).resolve().parents[2]

FUZZ = fuzz_settings(HealthCheck.too_slow, HealthCheck.data_too_large)
#: Inputs tried per property (printed at the end of the module).
CASES: Counter[str] = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report_cases() -> Iterator[None]:
    yield
    if CASES:
        width = max(map(len, CASES))
        lines = [f"  {k:<{width}} {v:>7}" for k, v in sorted(CASES.items())]
        print(f"\nfuzz cases run (bad or odd inputs), {sum(CASES.values())} in total:")
        print("\n".join(lines))


# --------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------

HUGE_INT = "1" + "0" * 400
#: Numbers that break naive decoders (the text form is spliced into JSON).
ODD_NUMBERS = (
    "NaN", "Infinity", "-Infinity", "1e400", "-1e400", HUGE_INT, "-1", "0", "-0.0",
    "1e308", "5e-324", "18446744073709551616", "4294967296", "65536", "0.5", "1e-320",
)  # fmt: skip

json_leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.integers(min_value=2**63 - 2, max_value=2**65),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
)
json_values = st.recursive(
    json_leaves,
    lambda kids: (
        st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=5)
    ),
    max_leaves=20,
)

_SENTINEL = "\x00ODD\x00"


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:8]):
            out += _paths(v, (*prefix, i))
    return out


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    obj[path[0]] = _set(obj[path[0]], path[1:], value)
    return obj


@st.composite
def json_mutation(draw: st.DrawFn, valid: bytes) -> bytes:
    """A valid JSON message with one node replaced, removed, added to, or re-typed."""
    try:
        obj = json.loads(valid)
    except (ValueError, RecursionError):  # an earlier mutation broke it: mutate the bytes
        return draw(byte_mutation(valid))
    path = draw(st.sampled_from(_paths(obj)))
    op = draw(st.sampled_from(["value", "odd", "delete", "add", "deep", "retype", "dup"]))
    odd = None
    if op == "value":
        obj = _set(obj, path, draw(json_values))
    elif op == "odd":
        odd = draw(st.sampled_from(ODD_NUMBERS))
        obj = _set(obj, path, _SENTINEL)
    elif op == "delete" and path:
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        del parent[path[-1]]
    elif op == "add":
        target: Any = obj
        for k in path:
            target = target[k]
        if isinstance(target, dict):
            target[draw(st.text(max_size=8))] = draw(json_values)
        elif isinstance(target, list):
            target.append(draw(json_values))
    elif op == "deep":
        depth = draw(st.integers(min_value=1, max_value=3000))
        value: Any = 1.0
        for _ in range(min(depth, 50)):
            value = [value]
        obj = _set(obj, path, value)
    elif op == "retype":
        node: Any = obj
        for k in path:
            node = node[k]
        swapped = {"a": node} if isinstance(node, list) else [node]
        obj = _set(obj, path, swapped)
    text = json.dumps(obj, allow_nan=True, separators=(",", ":"))
    if odd is not None:
        text = text.replace(json.dumps(_SENTINEL), odd)
    if op == "dup" and text.startswith("{") and len(text) > 2:
        first = text[1 : text.find(",") if "," in text else -1]
        text = "{" + first + "," + text[1:]
    if op == "deep" and draw(st.booleans()):  # far deeper than the recursion limit
        depth = draw(st.integers(min_value=1000, max_value=30000))
        text = text[:-1] + ',"x":' + "[" * depth + "]" * depth + "}"
    return text.encode("utf-8", "surrogatepass")


@st.composite
def byte_mutation(draw: st.DrawFn, valid: bytes) -> bytes:
    """``valid`` truncated, extended, with bytes flipped or invalid UTF-8 spliced in."""
    op = draw(st.sampled_from(["truncate", "extend", "flip", "utf8", "splice"]))
    n = len(valid)
    i = draw(st.integers(min_value=0, max_value=n))
    if op == "truncate":
        return valid[:i]
    if op == "extend":
        return valid + draw(st.binary(min_size=1, max_size=64))
    if op == "flip" and n:
        j = min(i, n - 1)
        bit = draw(st.integers(min_value=0, max_value=7))
        return valid[:j] + bytes([valid[j] ^ (1 << bit)]) + valid[j + 1 :]
    if op == "utf8":
        bad = draw(st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\xf4\x90\x80\x80"]))
        return valid[:i] + bad + valid[i:]
    return valid[:i] + draw(st.binary(max_size=16)) + valid[i + 4 :]


SPECIAL_PAYLOADS = (
    b"", b"null", b"NaN", b"[]", b"{}", b"1e400", b'"x"', b"\xff\xfe", b"\x00" * 64,
    HUGE_INT.encode(), b"[" * 100_000, b"{" * 5000, b" " * 70_000, b"{}" + b" " * 65_536,
    b'{"a":1,"a":2}', b"\xef\xbb\xbf{}",
)  # fmt: skip


def payloads(valid: list[bytes], json_based: bool = True) -> st.SearchStrategy[bytes]:
    """Arbitrary bytes, arbitrary JSON, mutations of ``valid`` and known troublemakers."""
    base = st.sampled_from(valid)
    options = [
        st.binary(max_size=512),
        st.sampled_from(SPECIAL_PAYLOADS),
        base.flatmap(byte_mutation),
        base.flatmap(byte_mutation).flatmap(byte_mutation),
    ]
    if json_based:
        options += [
            json_values.map(lambda v: json.dumps(v, allow_nan=True).encode()),
            base.flatmap(json_mutation),
            base.flatmap(json_mutation).flatmap(json_mutation),
        ]
    return st.one_of(*options)


SEEDS = {name: fuzz.seeds(name) for name in fuzz.TARGETS if name != "selftest"}


# --------------------------------------------------------------------------------------
# Every decoder on its own
# --------------------------------------------------------------------------------------


def _fuzz_target(name: str, strategy: st.SearchStrategy[bytes]) -> Callable[[], None]:
    check = fuzz.check_for(name)

    @FUZZ
    @given(data=strategy)
    def run(data: bytes) -> None:
        CASES[name] += 1
        check(data)

    return run


JSON_TARGETS = ("pose", "status", "plan", "command", "reply", "reference")


@pytest.mark.parametrize("name", JSON_TARGETS)
def test_json_decoder_gives_a_valid_message_or_message_error(name: str) -> None:
    _fuzz_target(name, payloads(SEEDS[name]))()


@pytest.mark.parametrize("name", JSON_TARGETS)
def test_json_decoder_refuses_non_bytes_payloads(name: str) -> None:
    cls = getattr(messages, {"pose": "PoseSample", "status": "AgentStatus", "plan": "AgentPlan",
                             "command": "Command", "reply": "CommandReply",
                             "reference": "ReferenceAnnouncement"}[name])  # fmt: skip
    for payload in (None, 3, 1.5, [], {}, object(), "\ud800", "[" * 70_000):
        CASES[f"{name} (types)"] += 1
        with pytest.raises(messages.MessageError, match=f"^{cls._KIND}"):
            cls.from_json(payload)
    valid = SEEDS[name][0]
    for wrapped in (bytearray(valid), memoryview(valid), valid.decode()):
        CASES[f"{name} (types)"] += 1
        assert cls.from_json(wrapped) == cls.from_json(valid)


_HEADER_FIELDS = {
    "magic": (0, "4s"), "version": (4, "B"), "flags": (5, "B"), "agent": (6, "H"),
    "hash": (8, "Q"), "tick": (16, "Q"), "iteration": (24, "H"), "H": (26, "H"),
    "n_z": (28, "H"), "reserved": (30, "H"), "send": (32, "d"),
}  # fmt: skip


@st.composite
def consensus_field_mutation(draw: st.DrawFn, valid: bytes) -> bytes:
    """A valid consensus message with one header field or z entry set to any value."""
    buf = bytearray(valid)
    name = draw(st.sampled_from([*_HEADER_FIELDS, "z"]))
    if name == "z":
        k = draw(st.integers(min_value=0, max_value=(len(buf) - 40) // 8 - 1))
        x = draw(
            st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([1e6, 1.0000001e6])
        )
        struct.pack_into("<d", buf, 40 + 8 * k, x)
        return bytes(buf)
    offset, fmt = _HEADER_FIELDS[name]
    if fmt == "4s":
        value: Any = draw(st.binary(min_size=4, max_size=4))
    elif fmt == "d":
        value = draw(st.floats(allow_nan=True, allow_infinity=True))
    else:
        bits = 8 * struct.calcsize(fmt)
        value = draw(
            st.integers(min_value=0, max_value=2**bits - 1) | st.sampled_from([0, 1, 2, 3])
        )
    struct.pack_into("<" + fmt, buf, offset, value)
    return bytes(buf)


def test_consensus_decoder_never_raises_and_counts_every_input() -> None:
    valid = SEEDS["consensus"]
    strategy = st.one_of(
        payloads(valid, json_based=False),
        st.sampled_from(valid).flatmap(consensus_field_mutation),
        st.sampled_from(valid).flatmap(consensus_field_mutation).flatmap(consensus_field_mutation),
    )
    _fuzz_target("consensus", strategy)()


@FUZZ
@given(st.lists(st.sampled_from(SEEDS["consensus"]).flatmap(consensus_field_mutation), max_size=20))
def test_consensus_decoder_counts_each_of_a_stream_once(stream: list[bytes]) -> None:
    """Stateful: stale and duplicate (tick, iteration) are counted too, each input once."""
    decoder = codec.ConsensusDecoder.for_agent(team(3), 0)
    for k, payload in enumerate(stream, start=1):
        CASES["consensus (stream)"] += 1
        decoder.decode(payload)
        assert decoder.rejected + decoder.counters["accepted"] == k
    for odd in (None, 3, "FCZ1", [1, 2]):
        decoder.decode(odd)  # type: ignore[arg-type]
    assert decoder.counters["type"] == 4


def test_trajectory_spec_and_builder() -> None:
    _fuzz_target("trajectory", payloads(SEEDS["trajectory"]))()


any_float = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [1e-300, 5e-324, 1e-3, 1e6, 1.000001e6, 1e200, -1e200, 0.0]
)


#: Every parameter of every kind (from the complete specs the builder fills in).
PARAMS = {s.kind: sorted(s.params) for s in (make_trajectory(x).spec for x in fuzz._spec_seeds())}


def _params(kind: str) -> st.SearchStrategy[dict[str, Any]]:
    """Any subset of ``kind``'s parameters, each any float (or 3 of them)."""
    value = any_float | st.lists(any_float, min_size=3, max_size=3)
    return st.dictionaries(st.sampled_from(PARAMS[kind]), value)


@FUZZ
@given(
    spec=st.sampled_from(sorted(PARAMS)).flatmap(
        lambda k: _params(k).map(lambda p, k=k: TrajectorySpec(k, p))
    ),
    t=st.floats(allow_nan=False, allow_infinity=False),
)
def test_any_trajectory_the_builder_accepts_samples_finite(spec: TrajectorySpec, t: float) -> None:
    """Specs with extreme numbers: ValueError, or a trajectory finite at every time."""
    CASES["trajectory (params)"] += 1
    try:
        traj = make_trajectory(spec)
    except ValueError:
        return
    fuzz._check_trajectory_finite(traj)
    s = traj.sample(t)
    assert all(np.all(np.isfinite(getattr(s, f))) for f in ("p", "q", "v", "omega", "a"))


def test_ground_truth_decoder() -> None:
    _fuzz_target("truth", payloads(SEEDS["truth"]))()


def test_estimator_counts_every_mocap_sample() -> None:
    """Lines of MoCap payloads (bad ones counted by the service, good ones by the estimator)."""
    line = payloads(SEEDS["pose"]) | st.sampled_from(SEEDS["pose"])
    lines = st.lists(line.filter(lambda b: b"\n" not in b), min_size=1, max_size=12)
    _fuzz_target("estimator", lines.map(b"\n".join))()


odd_objects = st.one_of(
    any_float,
    st.integers(),
    st.just(10**400),
    st.text(max_size=4),
    st.none(),
    st.lists(any_float | st.just(10**400) | st.text(max_size=2), max_size=5),
)


@FUZZ
@given(samples=st.lists(st.tuples(odd_objects, odd_objects, odd_objects, any_float), max_size=10))
def test_estimator_add_never_raises_on_any_python_values(
    samples: list[tuple[Any, Any, Any, float]],
) -> None:
    est = LoadEstimator()
    counted = [k for k in COUNTER_KEYS if k not in ("reordered", "sign_flip")]
    for k, (t, p, q, now) in enumerate(samples, start=1):
        CASES["estimator (values)"] += 1
        assert est.add(t, p, q, now) in (True, False)
        assert sum(est.counters[c] for c in counted) == k
        if math.isfinite(now):
            e = est.estimate(now)
            assert e is None or all(np.all(np.isfinite(v)) for v in (e.p, e.q, e.v))


def test_gs_monitor_counts_every_dropped_payload() -> None:
    valid = SEEDS["gs-monitor"]
    mutated = st.sampled_from(valid).flatmap(
        lambda v: payloads([v[1:]]).map(lambda p, sel=v[:1]: sel + p)
    )
    _fuzz_target("gs-monitor", st.one_of(mutated, st.binary(max_size=64)))()


def test_gs_command_reply_decoder() -> None:
    _fuzz_target("gs-reply", payloads(SEEDS["gs-reply"]))()


def _recorder_inputs() -> st.SearchStrategy[bytes]:
    valid = SEEDS["recorder"]
    mutated = st.sampled_from(valid).flatmap(
        lambda v: payloads([v[1:]], json_based=v[1:2] == b"{").map(lambda p, sel=v[:1]: sel + p)
    )
    return st.one_of(mutated, st.binary(max_size=256))


@pytest.fixture(scope="module")
def recorder_check() -> Callable[[bytes], None]:
    return fuzz.check_for("recorder")


@FUZZ
@given(inputs=st.lists(_recorder_inputs(), min_size=1, max_size=12))
def test_recorder_stores_every_sample_once_and_the_file_reads_back(
    inputs: list[bytes],
    tmp_path_factory: pytest.TempPathFactory,
    recorder_check: Callable[[bytes], None],
) -> None:
    """Every sample is written once (refused ones raw and counted); the file reads back whole."""
    path = tmp_path_factory.mktemp("rec") / "fuzz.mcap"
    check = recorder_check
    cfg = team(3)
    rec = Recorder(path, cfg, fsync=False)
    for data in inputs:
        CASES["recorder"] += 1
        check(data)  # the shared oracle, on its own recorder
        key, payload = fuzz._recorder_split(cfg.name, data)
        rec.write(key, payload, fuzz.T0)
    rec.close()
    assert rec.stats.written == len(inputs)
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n == len(inputs)
    back = read_recording(path)
    assert back.complete
    assert back.raw_messages == rec.stats.undecodable + rec.stats.foreign


# --------------------------------------------------------------------------------------
# The service: bad payloads through the bus, counted exactly, the loop keeps going
# --------------------------------------------------------------------------------------


class ServiceHarness:
    """Agent 0 of a 3-agent team on the memory bus, stepped by hand; ``peer`` sends."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.cfg = team(3)
        self.clock = ManualClock(fuzz.T0)
        self.vehicle = KinematicVehicle(np.zeros(3), self.clock)
        self.twin = codec.ConsensusDecoder.for_agent(self.cfg, 0)
        self.tick = round(self.clock.time() * self.cfg.controller.rate_hz)
        self.loop.run_until_complete(self._start())

    async def _start(self) -> None:
        self.net = MemoryNetwork()
        self.bus = self.net.bus("agent0")
        self.peer = self.net.bus("peer")
        self.service = OnboardService(self.cfg, 0, self.vehicle, self.bus, self.clock)
        self.service.start_io()

    def close(self) -> None:
        self.service.stop_io()

        async def stop() -> None:
            await self.peer.close()
            await self.bus.close()

        self.loop.run_until_complete(stop())
        self.loop.close()

    def run(self, coro: Any) -> Any:
        return self.loop.run_until_complete(coro)

    async def deliver(self, key: str, payload: bytes) -> None:
        """Publish and wait until the service's handler has had it (keeps the order)."""
        before = self.bus.stats().delivered
        self.peer.publish(key, payload)
        for _ in range(100):
            if self.bus.stats().delivered > before:
                return
            await asyncio.sleep(0)
        raise AssertionError(f"{key}: not delivered")


@pytest.fixture(scope="module")
def harness() -> Iterator[ServiceHarness]:
    h = ServiceHarness()
    try:
        yield h
    finally:
        h.close()


def _is_bad(cls: type[messages._JsonMessage], payload: bytes) -> bool:
    try:
        cls.from_json(payload)
    except messages.MessageError:
        return True
    return False


wild_p = st.lists(st.floats(-1e4, 1e4), min_size=3, max_size=3)


def _recent_pose(age_s: float, p: list[float]) -> bytes:
    """A valid pose sample ``age_s`` before the service's clock (made in :func:`_feed`)."""
    return json.dumps({"age_s": age_s, "p": p}).encode()


service_inputs = st.lists(
    st.one_of(
        st.tuples(st.just("mocap"), payloads(SEEDS["pose"])),
        st.tuples(st.just("mocap-now"), st.builds(_recent_pose, st.floats(0.0, 0.05), wild_p)),
        st.tuples(
            st.sampled_from(["consensus/1", "consensus/2"]),
            st.one_of(
                payloads(SEEDS["consensus"], json_based=False),
                st.sampled_from(SEEDS["consensus"]).flatmap(consensus_field_mutation),
            ),
        ),
        st.tuples(st.sampled_from(["status/1", "status/2"]), payloads(SEEDS["status"])),
        st.tuples(st.just("command"), payloads(SEEDS["command"])),
    ),
    min_size=1,
    max_size=25,
)


def test_service_counts_each_bad_payload_and_keeps_running(harness: ServiceHarness) -> None:
    h = harness

    @FUZZ
    @given(inputs=service_inputs)
    def run(inputs: list[tuple[str, bytes]]) -> None:
        h.run(_feed(h, inputs))

    run()


async def _feed(h: ServiceHarness, inputs: list[tuple[str, bytes]]) -> None:
    svc, name = h.service, h.cfg.name
    bad_before = dict(svc.bad_messages)
    verdicts = [k for k in COUNTER_KEYS if k not in ("reordered", "sign_flip")]  # one each
    est_before = sum(svc.estimator.counters[k] for k in verdicts)
    ticks_before = svc.stats.ticks
    expected: Counter[str] = Counter()
    good_mocap = 0
    for topic, payload in inputs:
        CASES[f"service {topic.split('/')[0]}"] += 1
        if topic == "mocap-now":  # valid samples, but jumping anywhere in the workspace
            spec = json.loads(payload)
            t = h.clock.t_s - spec["age_s"]
            sample = messages.PoseSample(t, np.array(spec["p"]), np.array([1.0, 0, 0, 0]))
            topic, payload = "mocap", sample.to_json()
        if topic == "mocap":
            bad = _is_bad(messages.PoseSample, payload)
            expected["mocap"] += bad
            good_mocap += not bad
            await h.deliver(keys.mocap_key(name, "load"), payload)
        elif topic.startswith("consensus"):
            h.twin.decode(payload)
            await h.deliver(keys.consensus_key(name, int(topic[-1])), payload)
        elif topic.startswith("status"):
            expected["status"] += _is_bad(messages.AgentStatus, payload)
            await h.deliver(keys.status_key(name, int(topic[-1])), payload)
        else:
            bad = _is_bad(messages.Command, payload)
            expected["command"] += bad
            replies = await h.peer.query(keys.cmd_key(name, 0), payload, timeout_s=5.0)
            assert len(replies) == 1
            reply = messages.CommandReply.from_json(replies[0])  # a reply, not an error
            assert not (bad and reply.ok)
    for reason in ("mocap", "status", "command"):
        got = svc.bad_messages.get(reason, 0) - bad_before.get(reason, 0)
        assert got == expected[reason], (reason, got, expected[reason])
    assert svc.exchange.decoder.counters == h.twin.counters
    est_after = sum(svc.estimator.counters[k] for k in verdicts)
    assert est_after - est_before == good_mocap
    stats = h.bus.stats()
    assert stats.handler_errors == 0 and stats.query_errors == 0
    # the loop keeps going: a tick runs, and the status (with the counters) is valid
    h.tick += 1
    h.clock.t_s = h.tick / h.cfg.controller.rate_hz
    await svc.tick(h.tick, h.clock.t_s)
    assert svc.stats.ticks == ticks_before + 1
    status = messages.AgentStatus.from_json(svc.status(h.clock.t_s))
    for reason in ("mocap", "status", "command"):
        assert status.rejected_messages.get(reason, 0) == svc.bad_messages.get(reason, 0)


# --------------------------------------------------------------------------------------
# Regressions: one per bug the fuzzing found
# --------------------------------------------------------------------------------------


def test_regression_spec_from_json_raises_only_value_error() -> None:
    """Was OverflowError (huge integer), RecursionError (deep nesting), TypeError (None)."""
    huge = '{"kind":"hover","params":{"position_m":[' + HUGE_INT + ",0,0]}}"
    for payload in (huge, "[" * 100_000, None, 3):
        with pytest.raises(ValueError):
            TrajectorySpec.from_json(payload)  # type: ignore[arg-type]


def test_regression_builder_refuses_overflowing_and_degenerate_specs() -> None:
    """Was OverflowError (speed 1e200) and accepted specs whose samples were inf / NaN."""
    for params, field in (
        ({"speed_mps": 1e200, "radius_m": 1.0}, r"circle\.speed_mps"),
        ({"radius_m": 1e-300}, r"circle\.radius_m"),
        ({"duration_s": 1e-300}, r"circle\.duration_s"),
        ({"center_m": [1e300, 0.0, 0.0]}, r"circle\.center_m"),
    ):
        with pytest.raises(ValueError, match=rf"^{field}"):
            make_trajectory(TrajectorySpec("circle", params))
    with pytest.raises(ValueError, match=r"^line\.duration_s"):
        make_trajectory(TrajectorySpec("line", {"duration_s": 1e-300}))
    with pytest.raises(ValueError, match=r"^yaw_rotation\.yaw_period_s"):
        make_trajectory(TrajectorySpec("yaw_rotation", {"yaw_period_s": 1e-320}))
    with pytest.raises(messages.MessageError, match=r"^reference\.trajectory: circle\.speed_mps"):
        messages.ReferenceAnnouncement(TrajectorySpec("circle", {"speed_mps": 1e200}), 1.0)


def test_regression_far_times_hold_the_final_state() -> None:
    """Was: the spiral and circle lost their final position to rounding at t ≳ 1e16 s."""
    for kind in ("spiral", "circle", "line", "yaw_rotation"):
        traj = make_trajectory(TrajectorySpec(kind, {}))
        end = traj.sample(traj.duration_s)
        for t in (1e17, 1e300):
            far = traj.sample(t)
            np.testing.assert_allclose(far.p, end.p, atol=1e-9)
            np.testing.assert_allclose(far.v, 0.0, atol=1e-9)


def test_regression_decode_truth_raises_only_value_error() -> None:
    """Was AttributeError, TypeError, KeyError, OverflowError and RecursionError."""
    body = '{"p":[0,0,0],"q":[1,0,0,0],"v":[0,0,0],"w":[0,0,0]}'
    for payload in (
        '{"t":1,"sim_time_s":0,"bodies":[]}',
        '{"t":1,"sim_time_s":0,"bodies":{"load":3}}',
        '{"t":1,"sim_time_s":0}',
        '{"t":' + HUGE_INT + ',"sim_time_s":0,"bodies":{}}',
        '{"t":NaN,"sim_time_s":0,"bodies":{}}',
        '{"t":1,"sim_time_s":0,"bodies":{"load":{"p":[0,0],"q":[1,0,0,0],"v":[0,0,0],"w":[0,0,0]}}}',
        '{"t":1,"sim_time_s":0,"bodies":{"load":' + body.replace("[0,0,0]", '"x"', 1) + "}}",
        "[" * 100_000,
        b"\xff",
        "[1]",
    ):
        with pytest.raises(ValueError):
            decode_truth(payload)
    t, _, bodies = decode_truth('{"t":1,"sim_time_s":2,"bodies":{"load":' + body + "}}")
    assert t == 1.0 and bodies["load"].q.tolist() == [1.0, 0.0, 0.0, 0.0]


def test_regression_recorder_survives_out_of_range_times_and_deep_json(tmp_path: Path) -> None:
    """Was: struct.error / OverflowError out of ``write`` (and a torn chunk) for a sample
    time past 2554 or infinite, RecursionError for deeply nested JSON."""
    cfg = team(3)
    path = tmp_path / "r.mcap"
    rec = Recorder(path, cfg)
    far = messages.AgentStatus(0, "IDLE", 1e12, 0, "wait").to_json()
    very_far = messages.AgentStatus(0, "IDLE", 1e300, 0, "wait").to_json()
    pose = messages.PoseSample(1e300, np.zeros(3), np.array([1.0, 0, 0, 0])).to_json()
    k = f"flycrane/{cfg.name}/"
    rec.write(k + "agent/0/status", far, 100.0)
    rec.write(k + "agent/0/status", very_far, 100.0)
    rec.write(k + "mocap/load", pose, 100.0)
    rec.write(k + "sim/truth", b'{"t":1e12,"bodies":{}}', 100.0)
    rec.write(k + "sim/truth", b'{"t":%s,"bodies":{}}' % HUGE_INT.encode(), 100.0)
    rec.write(k + "sim/truth", b'{"t":Infinity,"bodies":{}}', 100.0)
    rec.write(k + "x", b"[" * 5000 + b"]" * 5000, 100.0)
    rec.write(k + "x", b"{}", float("nan"))  # a bad receive time: the wall clock
    rec.close()
    assert rec.stats.written == 8 and rec.stats.undecodable == 2  # huge int, deep
    back = read_recording(path)
    # the two truths with a time but no sim_time_s are stored, and skipped by the reader
    assert back.complete and len(back.statuses) == 2 and back.unreadable == 2
    assert [s.t_s for s in back.statuses] == [1e12, 1e300]
    with open(path, "rb") as f:
        times = [(m.log_time, m.publish_time) for _, _, m in make_reader(f).iter_messages()]
    assert times[0] == (100_000_000_000, 100_000_000_000)  # publish time: receive time


def test_regression_estimator_counts_integers_beyond_float() -> None:
    """Was OverflowError out of ``add`` for a time or coordinate ≥ 2**1024."""
    est = LoadEstimator()
    assert not est.add(10**400, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    assert not est.add(1.0, [10**400, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    assert est.counters["malformed"] == 2


def test_regression_report_skips_any_undecodable_payload(tmp_path: Path) -> None:
    """Was OverflowError / RecursionError out of ``read_recording`` for a crafted file."""
    cfg = team(3)
    path = tmp_path / "crafted.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(TEAM_METADATA, {"name": cfg.name, "toml": "", "source": ""})
        sid = w.register_schema("s", "jsonschema", b"{}")
        ch = w.register_channel(f"flycrane/{cfg.name}/mocap/load", "json", sid)
        bad_pose = b'{"timestamp":{"sec":1e400,"nsec":0},"pose":{}}'
        for data in (bad_pose, b"[" * 50_000, b'{"timestamp":[]}'):
            w.add_message(ch, log_time=1, publish_time=1, data=data)
        w.finish()
    rec = read_recording(path, cfg)
    assert rec.complete and rec.unreadable == 3 and not rec.mocap


def test_regression_estimate_never_leaves_the_workspace() -> None:
    """Was: valid samples jumping −1e4 → 0 m in 20 ms gave a load estimate at 2.5e4 m,
    and the service's status (which carries it) raised MessageError, so the agent
    stopped publishing its status. (The jump gate would refuse these jumps; without it the
    workspace bound alone must hold.)"""
    est = LoadEstimator(gate=None)
    now = fuzz.T0
    for k, x in enumerate((-1e4, -5e3, 0.0)):
        assert est.add(now - 0.02 + 0.01 * k, [x, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], now)
    assert est.estimate(now) is not None  # at the newest sample: inside the box
    assert est.estimate(now + 0.05) is None  # propagated at 5e5 m/s: refused


# --------------------------------------------------------------------------------------
# The coverage-guided fuzzer, through its CLI
# --------------------------------------------------------------------------------------


def _fuzz_cli(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess[str], Any]:
    out = tmp_path / "fuzz.json"
    proc = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "fuzz", *args, "--json", str(out)],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    return proc, json.loads(out.read_text()) if out.exists() else None


def test_fuzz_cli_runs_a_target_for_a_bounded_time(tmp_path: Path) -> None:
    proc, doc = _fuzz_cli(tmp_path, "--seconds", "5", "--target", "consensus")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = doc["targets"]["consensus"]
    assert r["crashes"] == 0 and doc["crashes"] == 0
    assert r["runs"] > 1000 and r["coverage"] > 20 and r["corpus"] >= len(SEEDS["consensus"])
    assert "consensus" in proc.stdout and "total" in proc.stdout


def test_fuzz_cli_reports_a_crash_and_saves_its_input(tmp_path: Path) -> None:
    """The planted bug of the ``selftest`` target: exit 1, the input saved, the traceback."""
    crash_dir = tmp_path / "crashes"
    proc, doc = _fuzz_cli(
        tmp_path, "--seconds", "2", "--target", "selftest", "--crash-dir", str(crash_dir)
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    r = doc["targets"]["selftest"]
    assert r["crashes"] == 1 and "planted bug reached" in r["detail"]
    [saved] = r["crash_inputs"]
    assert Path(saved).parent == crash_dir and Path(saved).read_bytes().startswith(b"BUG")


def test_fuzz_cli_refuses_an_unknown_target(tmp_path: Path) -> None:
    proc, doc = _fuzz_cli(tmp_path, "--target", "nope")
    assert proc.returncode == 2 and "unknown target 'nope'" in proc.stderr and doc is None
