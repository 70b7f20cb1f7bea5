"""``flycrane-sitl fuzz``: coverage-guided fuzzing of every decoder of network input.

docs/design.md §6: "every decoder validates size, version, finiteness and ranges; a
bad message is dropped and counted, never raised into the control loop". This
module turns that sentence into executable checks, one :class:`Target` per
place where bytes from the network enter:

=================  ==========================================================  ============
target             code under test (what the bytes are)                        may raise
=================  ==========================================================  ============
``consensus``      :class:`onboard.protocol.codec.ConsensusDecoder` (binary, hot path)  nothing
``pose``           :class:`onboard.protocol.messages.PoseSample` (``mocap/<body>``)     MessageError
``status``         :class:`onboard.protocol.messages.AgentStatus`                       MessageError
``plan``           :class:`onboard.protocol.messages.AgentPlan`                         MessageError
``command``        :class:`onboard.protocol.messages.Command` (the cmd queryable)       MessageError
``reply``          :class:`onboard.protocol.messages.CommandReply`                      MessageError
``reference``      :class:`onboard.protocol.messages.ReferenceAnnouncement`             MessageError
``trajectory``     ``TrajectorySpec.from_json``, ``make_trajectory``, sampling   ValueError
``truth``          :func:`sitl.mocap.decode_truth` (``sim/truth``)             ValueError
``estimator``      MoCap lines → :class:`onboard.core.estimator.LoadEstimator`        nothing
``recorder``       :meth:`groundstation.recorder.Recorder.write` (any key)     nothing
``gs-monitor``     :class:`groundstation.monitor.TeamView` updates + render    nothing
``gs-reply``       :func:`groundstation.commands.decode_reply`                 nothing
=================  ==========================================================  ============

Each check also asserts what "counted" means there: the consensus decoder
counts every input exactly once (accepted or one rejection reason), the
estimator counts every sample, the recorder writes every sample exactly once
and a refused one on ``<key>#raw`` with its counter, the monitor counts every
payload it drops. A decoded message must be valid: it re-encodes and decodes to
itself, and a trajectory it carries samples finite values. Anything else — an
undeclared exception or a failed invariant — is a **crash**.

The same checks serve the property-based tests (``tests/component/test_fuzz_decoders.py``,
hypothesis) and this coverage-guided fuzzer: libFuzzer via `atheris
<https://github.com/google/atheris>`_, on the instrumented ``onboard``,
``groundstation`` and ``sitl.mocap`` modules. Seed corpora are valid messages of
each kind (:func:`seeds`). atheris ends its process when it stops, so each
target runs in a worker subprocess (``python -m sitl.testbed.fuzz --worker NAME``) for
``--seconds`` S; the parent collects per target the cases run, the coverage
(libFuzzer's ``cov`` edges and ``ft`` features) and the crashes, copies any
crashing input to ``--crash-dir`` and exits 1 if there was one.

Usage::

    flycrane-sitl fuzz [--seconds S] [--target NAME|all] [--json PATH] [--crash-dir DIR]

``S`` is per target (``all``: 13 targets, so about 13·S seconds in total).
The module imports only the standard library at load time: the code under
test is imported inside the worker, after atheris has started instrumenting.
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

Check = Callable[[bytes], None]

#: Packages whose bytecode atheris instruments for coverage.
INSTRUMENTED = ("onboard", "groundstation", "sitl.mocap")
#: The team every target decodes for (N = 3, complete graph, H = 20, n_z = 6).
TEAM_SIZE = 3
#: Agent whose decoders are fuzzed (its neighbours are 1 and 2).
AGENT = 0
#: A UNIX time for seeds and receive times [s].
T0 = 1_800_000_000.0
#: Environment variable naming a worker's scratch directory.
TMP_ENV = "FLYCRANE_FUZZ_TMP"


class FuzzFailureError(AssertionError):
    """A decoder broke its contract (undeclared exception or failed invariant)."""


# --------------------------------------------------------------------------------------
# Checks (import the code under test lazily)
# --------------------------------------------------------------------------------------


def _team() -> Any:
    from onboard.config import regular_team

    return regular_team(TEAM_SIZE)


def _check_consensus() -> Check:
    import numpy as np

    from onboard.protocol import codec

    decoder = codec.ConsensusDecoder.for_agent(_team(), AGENT)

    def check(data: bytes) -> None:
        decoder.reset()  # judge each input alone: deterministic for the fuzzer
        before = decoder.rejected + decoder.counters["accepted"]
        msg = decoder.decode(data)
        after = decoder.rejected + decoder.counters["accepted"]
        if after != before + 1:
            raise FuzzFailureError(f"consensus: input counted {after - before} times")
        if msg is None:
            if decoder.last_rejection not in codec.REJECT_REASONS:
                raise FuzzFailureError(f"consensus: bad rejection {decoder.last_rejection!r}")
            return
        z = msg.z
        if z.shape != (decoder.horizon_steps, decoder.n_z):
            raise FuzzFailureError(f"consensus: accepted shape {z.shape}")
        if not (np.all(np.isfinite(z)) and float(np.max(np.abs(z))) <= decoder.max_abs_z):
            raise FuzzFailureError("consensus: accepted a non-finite or too large z")
        if msg.agent_id not in (decoder.allowed_senders or ()):
            raise FuzzFailureError(f"consensus: accepted sender {msg.agent_id}")
        if codec.encode_consensus(msg) != bytes(data):
            raise FuzzFailureError("consensus: accepted message does not re-encode to its bytes")

    return check


def _json_check(cls_name: str) -> Callable[[], Check]:
    def make() -> Check:
        from onboard.core.reference import make_trajectory
        from onboard.protocol import messages

        cls = getattr(messages, cls_name)

        def check(data: bytes) -> None:
            try:
                msg = cls.from_json(data)
            except messages.MessageError as exc:
                if not exc.reason.startswith(cls._KIND):
                    raise FuzzFailureError(
                        f"{cls_name}: reason {exc.reason!r} names no field"
                    ) from exc
                return
            try:
                again = cls.from_json(msg.to_json())
            except messages.MessageError as exc:
                # Re-encoding writes floats in full ("1" → "1.0"): a payload close to
                # the size limit may not fit once re-encoded; anything else is a bug.
                if "exceeds" not in exc.reason:
                    raise FuzzFailureError(
                        f"{cls_name}: accepted, but not re-decodable: {exc}"
                    ) from exc
                return
            if again != msg:
                raise FuzzFailureError(f"{cls_name}: round trip changed the message")
            spec = getattr(msg, "trajectory", None)
            if spec is not None:
                _check_trajectory_finite(make_trajectory(spec))

        return check

    return make


def _check_trajectory_finite(traj: Any) -> None:
    """Every sample of ``traj`` on a grid around [0, duration] (and far out) is finite."""
    import numpy as np

    end = traj.duration_s if math.isfinite(traj.duration_s) else 100.0
    t = np.concatenate([np.linspace(-1.0, end + 1.0, 64), [1e9, 1e17, 1e300, -1e300]])
    s = traj.sample(t)
    for name in ("p", "q", "v", "omega", "a"):
        if not np.all(np.isfinite(getattr(s, name))):
            raise FuzzFailureError(f"trajectory {traj.spec.to_json()[:200]}: non-finite {name}")
    if not np.allclose(np.linalg.norm(s.q, axis=1), 1.0, atol=1e-9):
        raise FuzzFailureError("trajectory: non-unit quaternion")


def _check_trajectory() -> Check:
    from onboard.core.reference import TrajectorySpec, make_trajectory

    def check(data: bytes) -> None:
        try:
            traj = make_trajectory(TrajectorySpec.from_json(data))
        except ValueError:
            return
        _check_trajectory_finite(traj)
        again = make_trajectory(TrajectorySpec.from_json(traj.spec.to_json()))
        if again.spec != traj.spec:
            raise FuzzFailureError("trajectory: spec round trip changed it")

    return check


def _check_truth() -> Check:
    import numpy as np

    from onboard.protocol.truth import decode_truth

    def check(data: bytes) -> None:
        try:
            t, sim_t, bodies = decode_truth(data)
        except ValueError:
            return
        if not (math.isfinite(t) and math.isfinite(sim_t)):
            raise FuzzFailureError("truth: non-finite time accepted")
        for name, b in bodies.items():
            for k, n in (("p", 3), ("q", 4), ("v", 3), ("w", 3)):
                v = getattr(b, k)
                if v.shape != (n,) or not np.all(np.isfinite(v)):
                    raise FuzzFailureError(f"truth: {name}.{k} accepted as {v!r}")

    return check


def _check_estimator() -> Check:
    import numpy as np

    from onboard.core.estimator import COUNTER_KEYS, LoadEstimator
    from onboard.protocol import messages

    # every outcome of add() but the two corrections (reordered, sign_flip)
    counted = [k for k in COUNTER_KEYS if k not in ("reordered", "sign_flip")]

    def check(data: bytes) -> None:
        """Each line is one MoCap payload, received at its own time + 10 ms."""
        est = LoadEstimator()
        bad = 0
        lines = data.split(b"\n")[:64]
        for line in lines:
            try:
                sample = messages.PoseSample.from_json(line)
            except messages.MessageError:
                bad += 1  # the service counts it as bad_messages["mocap"]
                continue
            est.add(sample.t_s, sample.p, sample.q, sample.t_s + 0.01)
            newest = est.newest_time_s
            if newest is not None:
                e = est.estimate(newest + 0.02)
                if e is not None:
                    for v in (e.p, e.q, e.v, e.omega_body):
                        if not np.all(np.isfinite(v)):
                            raise FuzzFailureError(f"estimator: non-finite estimate {e}")
        seen = sum(est.counters[k] for k in counted)
        if seen + bad != len(lines):
            raise FuzzFailureError(f"estimator: {len(lines)} samples, {seen + bad} counted")

    return check


#: Keys a recorder input may go to (the first byte picks one).
RECORDER_KEYS = (
    "mocap/load",
    "mocap/uav0",
    "agent/0/status",
    "agent/1/plan",
    "agent/2/consensus",
    "reference",
    "sim/truth",
    "agent/0/other",
    "elsewhere",
)


def _check_recorder() -> Check:
    from groundstation.recorder import Recorder

    team = _team()
    state: dict[str, Any] = {"n": 0}
    # In a worker, the parent's temporary directory (it removes it: libFuzzer ends the
    # process without running atexit); in process, one removed at exit.
    tmp = Path(tempfile.mkdtemp(prefix="recorder-", dir=os.environ.get(TMP_ENV)))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)

    def fresh() -> Any:
        old = state.get("recorder")
        if old is not None:
            old.close()
        return Recorder(tmp / "fuzz.mcap", team, fsync=False)

    state["recorder"] = fresh()

    def check(data: bytes) -> None:
        state["n"] += 1
        if state["n"] % 20_000 == 0:  # keep the file small
            state["recorder"] = fresh()
        rec = state["recorder"]
        key, payload = _recorder_split(team.name, data)
        before = (rec.stats.written, rec.stats.undecodable + rec.stats.foreign)
        raw_before = rec.stats.by_topic.get(key + "#raw", 0)
        rec.write(key, payload, T0)
        written = rec.stats.written - before[0]
        refused = rec.stats.undecodable + rec.stats.foreign - before[1]
        raw = rec.stats.by_topic.get(key + "#raw", 0) - raw_before
        if written != 1 or refused != raw or refused not in (0, 1):
            raise FuzzFailureError(f"recorder: written {written}, counted {refused}, raw {raw}")

    return check


def _recorder_split(team_name: str, data: bytes) -> tuple[str, bytes]:
    """(key, payload) of a recorder input: byte 0 picks the key, the rest is the payload."""
    if not data:
        return f"flycrane/{team_name}/{RECORDER_KEYS[0]}", b""
    rest = RECORDER_KEYS[data[0] % len(RECORDER_KEYS)]
    key = "flycrane/other/x" if rest == "elsewhere" else f"flycrane/{team_name}/{rest}"
    return key, data[1:]


def _check_gs_monitor() -> Check:
    from groundstation.monitor import TeamView, render

    team = _team()

    def check(data: bytes) -> None:
        view = TeamView(team)
        payload = data[1:]
        kind = data[0] % 3 if data else 0
        topic = ("status", "mocap", "reference")[kind]
        if kind == 0:
            view.on_status(f"flycrane/{team.name}/agent/0/status", payload, T0)
            ok = view.agents[0].status is not None
        elif kind == 1:
            view.on_load_pose(payload, T0)
            ok = view.load_pose is not None
        else:
            view.on_reference(payload, T0)
            ok = view.reference is not None
        dropped = view.malformed[topic].count if topic in view.malformed else 0
        if dropped + int(ok) != 1:
            raise FuzzFailureError(f"gs-monitor: {topic} payload counted {dropped + int(ok)} times")
        render(view, T0 + 0.05)
        view.alerts(T0 + 0.05)

    return check


def _check_gs_reply() -> Check:
    from groundstation.commands import decode_reply

    def check(data: bytes) -> None:
        answer = decode_reply(AGENT, "arm", "req-1", data)
        if (answer.reply is None) == (answer.problem is None):
            raise FuzzFailureError(f"gs-reply: neither or both of reply/problem: {answer}")

    return check


def _check_selftest() -> Check:
    """Deliberately broken: proves that the harness reports a crash (tests use it)."""

    def check(data: bytes) -> None:
        if data.startswith(b"BUG"):
            raise RuntimeError("selftest: planted bug reached")

    return check


# --------------------------------------------------------------------------------------
# Seeds: valid messages of every kind
# --------------------------------------------------------------------------------------


def _spec_seeds() -> list[Any]:
    from onboard.core.reference import TrajectorySpec, make_trajectory

    minimal = [
        TrajectorySpec("hover", {"position_m": [0.0, 0.0, 1.0]}),
        TrajectorySpec("line", {}),
        TrajectorySpec("spiral", {}),
        TrajectorySpec("circle", {}),
        TrajectorySpec("yaw_rotation", {}),
    ]
    return minimal + [make_trajectory(s).spec for s in minimal]


def _message_seeds() -> dict[str, list[bytes]]:
    import numpy as np

    from onboard.protocol import codec, messages
    from onboard.protocol.truth import BodyState, encode_truth

    team = _team()
    h, n_z = team.controller.horizon_steps, team.controller.n_z
    th = codec.team_hash(team)
    rng = np.random.default_rng(7)
    consensus = [
        codec.encode_consensus(
            codec.ConsensusMessage(j, th, 100 + k, k % 3, k % 3 == 2, T0, rng.normal(size=(h, n_z)))
        )
        for k, j in enumerate((1, 2, 1, 2))
    ]
    q = np.array([1.0, 0.0, 0.0, 0.0])
    poses = [
        messages.PoseSample(T0 + k / 120, np.array([0.1 * k, 0.0, 0.7]), q).to_json()
        for k in range(3)
    ]
    statuses = [
        messages.AgentStatus(0, "IDLE", T0, 0, "wait").to_json(),
        messages.AgentStatus(
            agent_id=1,
            mode="TRACKING",
            t_s=T0,
            tick=123,
            deadline_policy="reuse_last",
            health={"mocap_fresh": True, "solver_ok": False},
            alerts=("peer 2 silent",),
            solve_ms=1.5,
            admm_iterations=3,
            deadline_misses=2,
            consensus_residual_m=0.01,
            rejected_messages={"stale": 3},
            robot_p=np.array([1.0, 0.0, 2.0]),
            robot_v=np.zeros(3),
            alpha_rad=1.2,
            load_p=np.array([0.0, 0.0, 1.0]),
            load_q=q,
        ).to_json(),
    ]
    n = h + 1
    plans = [
        messages.AgentPlan(
            2, 7, T0, 0.1, np.zeros((n, 3)), np.ones((n, 3)), np.tile(q, (n, 1))
        ).to_json()
    ]
    specs = _spec_seeds()
    others = [c for c in messages.COMMANDS if c != "start"]
    commands = [messages.Command(cast(Any, c), f"r{c}").to_json() for c in others]
    commands += [messages.Command("start", "r", s, T0 + 2.0).to_json() for s in specs]
    replies = [
        messages.CommandReply(True, "ok", "IDLE", "r1").to_json(),
        messages.CommandReply(False, "not armed", "IDLE", "").to_json(),
    ]
    references = [messages.ReferenceAnnouncement(s, T0).to_json() for s in specs]
    bodies = {
        name: BodyState(np.array([0.0, 0.0, 1.0]), q, np.zeros(3), np.zeros(3))
        for name in ("load", "uav0", "uav1", "uav2")
    }
    truth = [encode_truth(T0, 1.0, bodies, {"cable_taut": [True, True]})]
    return {
        "consensus": consensus,
        "pose": poses,
        "status": statuses,
        "plan": plans,
        "command": commands,
        "reply": replies,
        "reference": references,
        "trajectory": [s.to_json().encode() for s in specs],
        "truth": truth,
    }


def seeds(name: str) -> list[bytes]:
    """The seed corpus of target ``name``: valid inputs (and, for a few, near misses)."""
    from onboard.io.bus.common import error_payload

    m = _message_seeds()
    if name in m:
        return m[name]
    if name == "estimator":
        return [b"\n".join(m["pose"]), m["pose"][0]]
    if name == "recorder":
        topic = {
            "mocap/load": "pose",
            "mocap/uav0": "pose",
            "agent/0/status": "status",
            "agent/1/plan": "plan",
            "agent/2/consensus": "consensus",
            "reference": "reference",
            "sim/truth": "truth",
        }
        out = []
        for i, rest in enumerate(RECORDER_KEYS):
            payloads = m[topic[rest]] if rest in topic else [b'{"a":1}']
            out += [bytes([i]) + p for p in payloads[:2]]
        return out
    if name == "gs-monitor":
        return (
            [b"\x00" + p for p in m["status"]]
            + [b"\x01" + p for p in m["pose"][:1]]
            + [b"\x02" + p for p in m["reference"][:3]]
        )
    if name == "gs-reply":
        return [*m["reply"], error_payload("flycrane/team/agent/0/cmd", "busy")]
    if name == "selftest":
        return [b"BUG!"]
    raise KeyError(name)


# --------------------------------------------------------------------------------------
# Targets
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """One decoder under test."""

    name: str
    make: Callable[[], Check]
    #: Longest input the fuzzer generates [bytes] (64 KiB is the JSON limit).
    max_len: int = 8192


TARGETS: dict[str, Target] = {
    t.name: t
    for t in (
        Target("consensus", _check_consensus, 2048),
        Target("pose", _json_check("PoseSample"), 1024),
        Target("status", _json_check("AgentStatus")),
        Target("plan", _json_check("AgentPlan")),
        Target("command", _json_check("Command"), 4096),
        Target("reply", _json_check("CommandReply"), 2048),
        Target("reference", _json_check("ReferenceAnnouncement"), 4096),
        Target("trajectory", _check_trajectory, 4096),
        Target("truth", _check_truth, 4096),
        Target("estimator", _check_estimator, 4096),
        Target("recorder", _check_recorder),
        Target("gs-monitor", _check_gs_monitor, 4096),
        Target("gs-reply", _check_gs_reply, 2048),
        Target("selftest", _check_selftest, 64),
    )
}
#: What ``--target all`` runs (``selftest`` only on request).
ALL = tuple(n for n in TARGETS if n != "selftest")


def check_for(name: str) -> Check:
    """The check of target ``name`` (a fresh instance, with its own state)."""
    return TARGETS[name].make()


# --------------------------------------------------------------------------------------
# Worker (one atheris run) and parent (one subprocess per target)
# --------------------------------------------------------------------------------------


def _worker(name: str, seconds: float, corpus: Path, artifacts: Path) -> None:
    """Run atheris on target ``name``; never returns (libFuzzer exits the process)."""
    import atheris

    with atheris.instrument_imports(include=list(INSTRUMENTED)):
        check = check_for(name)
    target = TARGETS[name]
    libfuzzer_args = [
        sys.argv[0],
        str(corpus),
        f"-max_total_time={max(1, round(seconds))}",
        f"-max_len={target.max_len}",
        f"-artifact_prefix={artifacts}{os.sep}",
        "-print_final_stats=1",
        "-timeout=30",
        "-rss_limit_mb=3072",
    ]
    atheris.Setup(libfuzzer_args, check)
    atheris.Fuzz()


@dataclass
class TargetResult:
    """What one target's run gave."""

    target: str
    runs: int = 0
    #: libFuzzer's coverage: edges (``cov``) and features (``ft``) of the instrumented code.
    coverage: int = 0
    features: int = 0
    corpus: int = 0
    crashes: int = 0
    seconds: float = 0.0
    exit_code: int = 0
    crash_inputs: list[str] = field(default_factory=list)
    #: Last lines of the worker's output when it crashed (the traceback).
    detail: str = ""


_STATUS_RE = re.compile(r"^#(\d+)\s+\w+\s+cov: (\d+) ft: (\d+) corp: (\d+)/", re.M)
_RUNS_RE = re.compile(r"stat::number_of_executed_units: (\d+)")
_DONE_RE = re.compile(r"^Done (\d+) runs", re.M)
_ARTIFACT_RE = re.compile(r"Test unit written to (\S+)")
_EXCEPTION_RE = re.compile(r"=== Uncaught Python exception: ===\n(.*?)\n==\d+== ERROR", re.S)


def parse_output(name: str, text: str, exit_code: int) -> TargetResult:
    """A :class:`TargetResult` from a worker's libFuzzer output."""
    r = TargetResult(name, exit_code=exit_code)
    status = _STATUS_RE.findall(text)
    if status:
        last = status[-1]
        r.runs, r.coverage, r.features, r.corpus = (int(x) for x in last)
    for rx in (_DONE_RE, _RUNS_RE):
        m = rx.search(text)
        if m:
            r.runs = max(r.runs, int(m.group(1)))
    r.crash_inputs = _ARTIFACT_RE.findall(text)
    if exit_code != 0 or r.crash_inputs:
        r.crashes = max(1, len(r.crash_inputs))
        m = _EXCEPTION_RE.search(text)
        r.detail = m.group(1).strip() if m else "\n".join(text.strip().splitlines()[-40:])
    return r


def run_target(
    name: str, seconds: float, crash_dir: Path, corpus_dir: Path | None = None
) -> TargetResult:
    """Fuzz ``name`` for ``seconds`` in a worker subprocess; crashing inputs go to ``crash_dir``."""
    import time

    with tempfile.TemporaryDirectory(prefix=f"flycrane-fuzz-{name}-") as tmp:
        corpus = corpus_dir / name if corpus_dir is not None else Path(tmp) / "corpus"
        corpus.mkdir(parents=True, exist_ok=True)
        for i, seed in enumerate(seeds(name)):
            (corpus / f"seed-{i:03d}").write_bytes(seed)
        artifacts = Path(tmp) / "artifacts"
        artifacts.mkdir()
        cmd = [
            sys.executable,
            "-m",
            "sitl.testbed.fuzz",
            "--worker",
            name,
            "--seconds",
            str(seconds),
        ]
        cmd += ["--corpus", str(corpus), "--artifacts", str(artifacts)]
        t0 = time.monotonic()
        proc = subprocess.run(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            timeout=seconds + 300,
            check=False,
            env={**os.environ, "PYTHONHASHSEED": "0", TMP_ENV: tmp},
        )
        result = parse_output(name, proc.stdout.decode("utf-8", "replace"), proc.returncode)
        result.seconds = time.monotonic() - t0
        saved = []
        for f in sorted(artifacts.iterdir()):
            crash_dir.mkdir(parents=True, exist_ok=True)
            dest = crash_dir / f"{name}-{f.name}"
            shutil.copyfile(f, dest)
            saved.append(str(dest))
        if saved:
            result.crash_inputs = saved
            result.crashes = max(result.crashes, len(saved))
        return result


def main(argv: Sequence[str]) -> int:
    """``flycrane-sitl fuzz``: 0 without a crash, 1 with one, 2 on bad usage."""
    ap = argparse.ArgumentParser(
        prog="flycrane-sitl fuzz", description=(__doc__ or "").split("\n")[0]
    )
    ap.add_argument("--seconds", type=float, default=10.0, help="per target (default 10)")
    ap.add_argument("--target", default="all", help=f"all or one of: {', '.join(TARGETS)}")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON here")
    ap.add_argument("--crash-dir", default="fuzz-crashes", help="where crashing inputs go")
    ap.add_argument("--corpus-dir", help="keep the corpora here (default: temporary)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--corpus", help=argparse.SUPPRESS)
    ap.add_argument("--artifacts", help=argparse.SUPPRESS)
    args = ap.parse_args(list(argv))
    if args.worker:
        _worker(args.worker, args.seconds, Path(args.corpus), Path(args.artifacts))
        return 0  # not reached: libFuzzer exits
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        ap.error(f"--seconds: must be > 0, got {args.seconds}")
    if args.target != "all" and args.target not in TARGETS:
        ap.error(f"--target: unknown target {args.target!r} (all, {', '.join(TARGETS)})")
    try:
        import atheris  # noqa: F401
    except ImportError:
        print("flycrane-sitl fuzz needs atheris: pip install '.[test]'", file=sys.stderr)
        return 2
    names = ALL if args.target == "all" else (args.target,)
    corpus_dir = Path(args.corpus_dir) if args.corpus_dir else None
    results = []
    print(f"{'target':<12} {'runs':>10} {'cov':>6} {'ft':>6} {'corpus':>6} {'crashes':>7}")
    for name in names:
        r = run_target(name, args.seconds, Path(args.crash_dir), corpus_dir)
        results.append(r)
        print(
            f"{r.target:<12} {r.runs:>10} {r.coverage:>6} {r.features:>6} {r.corpus:>6} "
            f"{r.crashes:>7}",
            flush=True,
        )
        if r.crashes:
            print(f"  crash (exit {r.exit_code}), input saved: {', '.join(r.crash_inputs)}")
            print("  " + r.detail.replace("\n", "\n  "))
    total_runs = sum(r.runs for r in results)
    crashes = sum(r.crashes for r in results)
    print(f"{'total':<12} {total_runs:>10} {'':>6} {'':>6} {'':>6} {crashes:>7}")
    if args.json:
        doc = {
            "seconds_per_target": args.seconds,
            "total_runs": total_runs,
            "crashes": crashes,
            "targets": {r.target: asdict(r) for r in results},
        }
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    return 1 if crashes else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
