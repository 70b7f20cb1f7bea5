"""No data lost: MCAP logs stay readable after SIGKILL or a power cut.

Both writers close the chunk in progress, flush and ``fsync`` at least every
0.5 s (:mod:`onboard.io.mcap` from its background thread,
:class:`groundstation.recorder.Recorder` from ``write`` / the record loop);
both readers (:func:`onboard.io.mcap.read_records`,
:func:`groundstation.report.read_recording`) read a file without summary or
footer sequentially and stop cleanly at a torn tail.

- SIGKILL: a subprocess writes through the real writer class at 100 Hz with
  wall-clock timestamps and is killed; the project's reader must give every
  message up to less than 1 s before the kill, each intact and none missing.
- Power cut: the file is cut at an arbitrary byte offset (what reached the disk),
  optionally followed by zeros (blocks allocated but never written) or garbage;
  the reader returns a prefix of what was written — at least every chunk that
  was complete before the cut — and never raises.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import strategies as st

from groundstation.recorder import Recorder
from groundstation.report import read_recording
from onboard.config import regular_team
from onboard.io.mcap import TickLog, log_files, read_records
from onboard.protocol import keys, messages
from tests.helpers import fuzz_settings

pytestmark = pytest.mark.timeout(180)

REPO = Path(__file__).resolve().parents[2]
RATE_HZ = 100.0
T0 = 1_760_000_000.0
CUTS = fuzz_settings(HealthCheck.function_scoped_fixture, HealthCheck.too_slow)

# The writers, as a crash-prone process uses them: real classes, default crash settings.
TICKLOG_WRITER = textwrap.dedent(
    """
    import sys, time
    from onboard.io.mcap import TickLog
    log = TickLog(sys.argv[1], prefix="agent0")  # defaults: 0.5 s flush, fsync
    k = 0
    while True:
        log.log("tick", time.time(), {"tick": k, "z": [float(k)] * 60})
        if k == 0:
            print("ready", flush=True)
        k += 1
        time.sleep(1 / RATE)
    """
).replace("RATE", repr(RATE_HZ))

RECORDER_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from groundstation.recorder import Recorder
    from onboard.protocol import keys, messages
    from pathlib import Path
    from onboard.config import load_team
    toml = Path("onboard/config/teams/paper3.toml")
    team = load_team(toml)
    # defaults: 64 KiB chunks, 0.5 s flush, fsync
    rec = Recorder(sys.argv[1], team, team_toml=toml.read_text(), team_source=str(toml))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    k = 0
    while True:
        now = time.time()
        pose = messages.PoseSample(now, np.array([k * 1e-3, 0.0, 1.0]), q)
        rec.write(keys.mocap_key(team.name, "load"), pose.to_json(), now)
        if k % 10 == 0:
            status = messages.AgentStatus(0, "HOVER", now, k, "wait")
            rec.write(keys.status_key(team.name, 0), status.to_json(), now)
        if k == 0:
            print("ready", flush=True)
        k += 1
        time.sleep(1 / RATE)
    """
).replace("RATE", repr(RATE_HZ))


def _run_and_kill(script: str, target: Path, run_s: float = 3.0) -> float:
    """Start ``script`` writing to ``target``, SIGKILL it after ``run_s``; the kill time."""
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(target)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # blocks until the first record is written
        assert line == b"ready\n", (line, proc.stderr.read() if proc.stderr else b"")
        time.sleep(run_s)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else b""
        kill_time = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        assert proc.returncode == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
    return kill_time


def test_tick_log_after_sigkill_holds_everything_up_to_the_last_second(tmp_path: Path) -> None:
    kill_time = _run_and_kill(TICKLOG_WRITER, tmp_path)
    [path] = log_files(tmp_path)
    assert not path.read_bytes().endswith(b"\x89MCAP0\r\n")  # no footer: a torn file
    ticks = [r for r in read_records(path) if r.topic == "tick"]
    assert len(ticks) >= 0.5 * RATE_HZ * 3.0  # most of the run (the machine may be busy)
    assert [r.record["tick"] for r in ticks] == list(range(len(ticks)))  # none missing
    assert all(r.record["z"] == [float(r.record["tick"])] * 60 for r in ticks)  # intact
    assert all(b.t_s > a.t_s for a, b in itertools.pairwise(ticks))
    lost_s = kill_time - ticks[-1].t_s
    assert lost_s < 1.0, f"the last {lost_s:.2f} s before the kill were lost"


def test_recording_after_sigkill_holds_everything_up_to_the_last_second(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    kill_time = _run_and_kill(RECORDER_WRITER, path)
    rec = read_recording(path)
    assert not rec.complete and rec.unreadable == 0
    assert rec.team is not None and rec.team.name == "paper3"  # metadata survived
    poses = rec.mocap["load"]
    assert len(poses) >= 0.5 * RATE_HZ * 3.0
    assert [round(p[0] * 1e3) for _, p, _ in poses] == list(range(len(poses)))  # none missing
    assert all(np.array_equal(q, [1.0, 0.0, 0.0, 0.0]) for _, _, q in poses)  # intact
    assert all(b[0] > a[0] for a, b in itertools.pairwise(poses))
    ticks = [s.tick for s in rec.statuses]
    assert ticks == list(range(0, 10 * len(ticks), 10))
    lost_s = kill_time - poses[-1][0]
    assert lost_s < 1.0, f"the last {lost_s:.2f} s before the kill were lost"


# --- power cut: the file cut anywhere -------------------------------------------------


@dataclass(frozen=True)
class Written:
    """A finished log file and what its writer guaranteed on disk along the way."""

    data: bytes
    #: What was written, in order (ticks for the tick log, pose x for the recorder).
    items: list[int]
    #: (file size after a flush, items written by then): a cut at or past the size
    #: keeps at least that many items.
    flushes: list[tuple[int, int]]

    def at_least(self, cut: int) -> int:
        return max((n for size, n in self.flushes if size <= cut), default=0)


@pytest.fixture(scope="module")
def tick_log_file(tmp_path_factory: pytest.TempPathFactory) -> Written:
    directory = tmp_path_factory.mktemp("ticklog")
    flushes = []
    with TickLog(directory, prefix="agent0", fsync=False) as tl:
        for k in range(600):
            tl.log("tick", T0 + k / RATE_HZ, {"tick": k, "z": np.arange(20.0) + k})
            if k % 40 == 39:
                assert tl.flush()
                flushes.append((os.path.getsize(tl.stats().path or ""), k + 1))
    [path] = log_files(directory)
    return Written(path.read_bytes(), list(range(600)), flushes)


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory: pytest.TempPathFactory) -> Written:
    path = tmp_path_factory.mktemp("rec") / "rec.mcap"
    team = regular_team(3)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    flushes = []
    rec = Recorder(path, team, fsync=False, flush_interval_s=1e9)  # flushes below only
    for k in range(600):
        pose = messages.PoseSample(T0 + k / RATE_HZ, np.array([float(k), 0.0, 1.0]), q)
        rec.write(keys.mocap_key(team.name, "load"), pose.to_json(), T0 + k / RATE_HZ)
        if k % 40 == 39:
            rec.flush()
            flushes.append((path.stat().st_size, k + 1))
    rec.close()
    return Written(path.read_bytes(), list(range(600)), flushes)


def _tails(garbage: st.SearchStrategy[bytes]) -> st.SearchStrategy[tuple[str, bytes]]:
    """Nothing after the cut, zeros (allocated, never written) or garbage."""
    return st.one_of(
        st.just(("none", b"")),
        st.integers(1, 8192).map(lambda n: ("zeros", b"\0" * n)),
        garbage.map(lambda b: ("garbage", b)),
    )


def _torn(tmp: Path, w: Written, cut: int, tail: bytes) -> Path:
    path = tmp / f"torn-{cut}-{len(tail)}.mcap"
    path.write_bytes(w.data[:cut] + tail)
    return path


def _check_prefix(w: Written, cut: int, kind: str, got: list[int]) -> None:
    n = w.at_least(min(cut, len(w.data)))
    assert len(got) >= n, f"cut at {cut}: {len(got)} items, at least {n} were on disk"
    if kind == "garbage":  # garbage could in principle parse: the intact prefix is there
        assert got[:n] == w.items[:n]
    else:
        assert got == w.items[: len(got)], f"cut at {cut}: not a prefix"


def test_both_files_were_flushed_often(tick_log_file: Written, recording_file: Written) -> None:
    """The fixtures below cut files with many flush points (else the bound is empty)."""
    for w in (tick_log_file, recording_file):
        assert len(w.flushes) == 15 and w.flushes[-1][1] == 600
        assert len({size for size, _ in w.flushes}) == 15  # each flush wrote a chunk


@CUTS
@given(cut=st.integers(min_value=0), tail=_tails(st.binary(min_size=1, max_size=512)))
def test_tick_log_cut_anywhere_reads_a_prefix(
    tick_log_file: Written, tmp_path: Path, cut: int, tail: tuple[str, bytes]
) -> None:
    w = tick_log_file
    cut %= len(w.data) + 1
    path = _torn(tmp_path, w, cut, tail[1])
    got = [r.record["tick"] for r in read_records(path) if r.topic == "tick"]
    _check_prefix(w, cut, tail[0], got)
    path.unlink()


@CUTS
@given(cut=st.integers(min_value=0), tail=_tails(st.binary(min_size=1, max_size=512)))
def test_recording_cut_anywhere_reads_a_prefix(
    recording_file: Written, tmp_path: Path, cut: int, tail: tuple[str, bytes]
) -> None:
    w = recording_file
    cut %= len(w.data) + 1
    path = _torn(tmp_path, w, cut, tail[1])
    rec = read_recording(path)
    got = [round(p[0]) for _, p, _ in rec.mocap.get("load", [])]
    _check_prefix(w, cut, tail[0], got)
    if cut < len(w.data):
        assert not rec.complete
    elif not tail[1]:
        assert rec.complete
    path.unlink()


def test_every_cut_of_the_recording_reads(recording_file: Written, tmp_path: Path) -> None:
    """Over the last chunk and the summary (every 13th offset, every one of the footer)."""
    w = recording_file
    n = len(w.data)
    previous = -1
    for cut in sorted({*range(w.flushes[-1][0] - 64, n, 13), *range(n - 48, n + 1)}):
        path = _torn(tmp_path, w, cut, b"")
        got = [round(p[0]) for _, p, _ in read_recording(path).mocap.get("load", [])]
        assert got == w.items[: len(got)] and len(got) >= previous
        previous = len(got)
        path.unlink()
    assert previous == 600


def _iter_cuts(n: int, step: int) -> Iterator[int]:
    yield from range(0, n + 1, step)
    yield n


def test_every_cut_of_the_tick_log_reads(tick_log_file: Written, tmp_path: Path) -> None:
    """Every 97th byte offset over the whole file: a growing prefix, no exception."""
    w = tick_log_file
    previous = -1
    for cut in _iter_cuts(len(w.data), 97):
        path = _torn(tmp_path, w, cut, b"")
        got = [r.record["tick"] for r in read_records(path) if r.topic == "tick"]
        assert got == w.items[: len(got)] and len(got) >= previous >= -1
        assert len(got) >= w.at_least(cut)
        previous = len(got)
        path.unlink()
    assert previous == 600
