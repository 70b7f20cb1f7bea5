"""Onboard MCAP tick log: round trip, rotation bounds, crash safety, IO errors."""

from __future__ import annotations

import enum
import errno
import io
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

import onboard.io.mcap.ticklog as ticklog
from onboard.io.mcap.ticklog import LogRecord, TickLog, encode_record, log_files, read_records

REPO = Path(__file__).resolve().parents[2]
T0 = 1_760_000_000.0  # a UNIX time [s]


class Mode(enum.Enum):
    HOVER = "HOVER"


def tick_record(k: int) -> dict[str, Any]:
    return {
        "tick": k,
        "measurements": {"load_p": np.array([0.1, 0.2, k * 1e-3]), "alpha": np.float64(1.3)},
        "setpoint": {"p": [0.0, 0.0, 1.0], "v": np.zeros(3)},
        "z": np.arange(6.0).reshape(2, 3) + k,
        "timings": {"solve_ms": 4.5},
        "mode": Mode.HOVER,
        "iterations": np.int64(3),
    }


def wait_for(predicate: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.01)


# --- encoding ---------------------------------------------------------------------------


def test_encoding_of_numpy_enums_bytes_and_non_finite() -> None:
    rec = {
        "a": np.array([1.0, np.nan, np.inf]),
        "b": np.int32(7),
        "c": float("-inf"),
        "d": b"\x00\xff",
        "e": Mode.HOVER,
        "f": (1, 2),
        "g": np.array([[1, 2], [3, 4]], dtype=np.int16),
        "h": np.bool_(True),
    }
    out = json.loads(encode_record(rec))  # strict JSON: no NaN / Infinity tokens
    assert out == {
        "a": [1.0, None, None],
        "b": 7,
        "c": None,
        "d": "AP8=",
        "e": "HOVER",
        "f": [1, 2],
        "g": [[1, 2], [3, 4]],
        "h": True,
    }
    assert b"NaN" not in encode_record(rec)


def test_unencodable_values_raise_in_encode_record() -> None:
    with pytest.raises(TypeError):
        encode_record({"x": object()})
    circular: dict[str, Any] = {}
    circular["self"] = circular
    with pytest.raises(ValueError):
        encode_record(circular)


# --- round trip -------------------------------------------------------------------------


def test_round_trip(tmp_path: Path) -> None:
    n = 300
    with TickLog(tmp_path, prefix="agent0", metadata={"team": "paper3", "agent": "0"}) as tl:
        for k in range(n):
            t = T0 + k / 30
            tl.log("tick", t, tick_record(k))
            tl.log("consensus/tx", t, {"tick": k, "iteration": 0, "z": np.ones(4) * k})
        tl.log("events", T0, {"event": "command", "command": "arm", "ok": True})
    stats = tl.stats()
    assert stats.written == 2 * n + 1
    assert stats.dropped == 0
    assert stats.io_errors == 0

    files = log_files(tmp_path)
    assert len(files) == 1
    assert files[0].name.startswith("agent0-")
    assert files[0].name.endswith("-000000.mcap")

    records = list(read_records(files[0]))
    assert len(records) == 2 * n + 1
    ticks = [r for r in records if r.topic == "tick"]
    assert [r.record["tick"] for r in ticks] == list(range(n))
    for k, r in enumerate(ticks):
        assert r.t_s == pytest.approx(T0 + k / 30, abs=1e-6)
        assert r.record["z"] == (np.arange(6.0).reshape(2, 3) + k).tolist()
        assert r.record["measurements"]["alpha"] == 1.3
        assert r.record["mode"] == "HOVER"
    assert [r.sequence for r in records] == list(range(2 * n + 1))  # no gap: nothing lost
    [event] = read_records(tmp_path, topics=["events"])
    assert event.record["command"] == "arm"

    # A cleanly closed file is a complete MCAP for standard tools (summary, indexes).
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics is not None
        assert summary.statistics.message_count == 2 * n + 1
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"tick", "consensus/tx", "events"}
        for channel in topics.values():
            assert channel.message_encoding == "json"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata["flycrane"]["team"] == "paper3"
        assert metadata["flycrane"]["seq"] == "0"
        n_ticks = sum(1 for _ in reader.iter_messages(topics=["tick"]))
        assert n_ticks == n


def test_nothing_logged_creates_no_file(tmp_path: Path) -> None:
    """A service that dies before logging (crash loop) does not rotate old logs out."""
    TickLog(tmp_path / "logs", prefix="agent0").close()
    assert not (tmp_path / "logs").exists()


def test_log_never_raises(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    tl = TickLog(tmp_path, prefix="agent0")
    with caplog.at_level(logging.ERROR, logger="onboard.io.mcap"):
        for _ in range(5):
            tl.log("tick", T0, {"bad": object()})
    tl.log("tick", float("nan"), {"ok": 1})  # no valid time: the wall clock is used
    tl.log("tick", T0, {"ok": 2})
    tl.close()
    tl.log("tick", T0, {"after": "close"})  # ignored
    tl.close()  # idempotent
    stats = tl.stats()
    assert stats.dropped_unserialisable == 5
    assert stats.written == 2
    assert sum("not JSON" in r.getMessage() for r in caplog.records) == 1  # logged once
    assert [r.record for r in read_records(tmp_path)] == [{"ok": 1}, {"ok": 2}]


# --- rotation ---------------------------------------------------------------------------


def test_rotation_bounds_files_and_bytes(tmp_path: Path) -> None:
    max_bytes, chunk, max_files = 16 * 1024, 2048, 3
    rng = np.random.default_rng(0)  # incompressible payload: files fill up fast
    tl = TickLog(
        tmp_path,
        prefix="agent1",
        max_bytes_per_file=max_bytes,
        max_files=max_files,
        chunk_size=chunk,
        fsync=False,
    )
    n = 3000
    for k in range(n):
        tl.log("tick", T0 + k / 30, {"tick": k, "noise": rng.standard_normal(8)})
    tl.close()
    assert tl.stats().files_opened > max_files  # it did rotate, several times

    files = log_files(tmp_path)
    assert len(files) == max_files
    seqs = [int(p.stem.rsplit("-", 1)[1]) for p in files]
    assert seqs == list(range(seqs[0], seqs[0] + max_files))  # the newest ones are kept
    slack = chunk + 8 * 1024  # one chunk past the threshold, plus the summary
    sizes = [p.stat().st_size for p in files]
    assert all(s <= max_bytes + slack for s in sizes), sizes
    assert sum(sizes) <= max_files * (max_bytes + slack)

    # Every kept file is complete, and together they hold the most recent records.
    for p in files:
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None
    ticks = [r.record["tick"] for r in read_records(tmp_path)]
    assert ticks == list(range(ticks[0], n))
    assert ticks[0] > 0


def test_sequence_continues_across_restarts(tmp_path: Path) -> None:
    for run in range(4):
        with TickLog(tmp_path, prefix="agent2", max_files=2) as tl:
            tl.log("events", T0 + run, {"run": run})
    other = tmp_path / "other-20250101T000000Z-000000.mcap"
    other.write_bytes(b"not ours")
    with TickLog(tmp_path, prefix="agent2", max_files=2) as tl:
        tl.log("events", T0 + 4, {"run": 4})
    names = [p.name for p in log_files(tmp_path, prefix="agent2")]
    assert [n.rsplit("-", 1)[1] for n in names] == ["000003.mcap", "000004.mcap"]
    assert [r.record["run"] for r in read_records(tmp_path / names[0])] == [3]
    assert other.exists()  # files of another prefix are never touched


# --- crash safety -----------------------------------------------------------------------

WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from onboard.io.mcap import TickLog

    tl = TickLog(sys.argv[1], prefix="agent0")
    k = 0
    while True:
        now = time.time()
        tl.log("tick", now, {"tick": k, "z": np.full(60, float(k)), "t": now})
        if k % 3 == 0:
            tl.log("consensus/rx", now, {"tick": k, "agent": 1, "z": np.zeros(60)})
        k += 1
        time.sleep(1 / 100)
    """
)


def test_sigkill_loses_at_most_the_last_second(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(tmp_path)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for(lambda: bool(log_files(tmp_path)) or proc.poll() is not None, timeout_s=60)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(2.5)
        kill_time = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr:
            proc.stderr.close()

    files = log_files(tmp_path)
    assert len(files) == 1
    with open(files[0], "rb") as f:  # no summary or footer was written: a torn file
        assert b"MCAP0" not in f.read()[-8:]

    records = list(read_records(files[0]))
    ticks = [r for r in records if r.topic == "tick"]
    assert len(ticks) > 100
    assert [r.record["tick"] for r in ticks] == list(range(len(ticks)))  # no hole
    assert ticks[-1].t_s >= kill_time - 1.0, kill_time - ticks[-1].t_s
    assert ticks[-1].record["z"] == [float(ticks[-1].record["tick"])] * 60


def _complete_file(tmp_path: Path) -> Path:
    with TickLog(tmp_path, prefix="agent0", chunk_size=1024, fsync=False) as tl:
        for k in range(400):
            tl.log("tick", T0 + k / 30, {"tick": k, "z": np.arange(10.0) + k})
    [path] = log_files(tmp_path)
    return path


def test_torn_tail_yields_a_prefix(tmp_path: Path) -> None:
    """Cut anywhere (a crash mid-write) or followed by garbage (a power cut)."""
    data = _complete_file(tmp_path).read_bytes()
    torn = tmp_path / "torn.mcap"
    previous = -1
    for cut in [0, 5, 8, 40, *range(100, len(data), max(1, len(data) // 37)), len(data) - 3]:
        counts = []
        for tail in (b"", b"\0" * 4096, os.urandom(300)):
            torn.write_bytes(data[:cut] + tail)
            ticks = [r.record["tick"] for r in read_records(torn)]
            assert ticks == list(range(len(ticks)))
            counts.append(len(ticks))
        assert counts[0] >= previous  # a longer prefix never yields fewer records
        previous = counts[0]
    assert previous >= 390  # a cut just before the end loses only the summary


# --- IO errors --------------------------------------------------------------------------


def test_unwritable_directory_never_raises(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.ERROR, logger="onboard.io.mcap"):
        tl = TickLog(blocker / "logs", prefix="agent0", retry_s=60.0)
        for k in range(200):
            tl.log("tick", T0 + k, {"tick": k})
        assert tl.flush() is False
        tl.close()
    stats = tl.stats()
    assert stats.written == 0
    assert stats.dropped_io == 200
    assert stats.io_errors >= 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1  # logged once, then only counted


class _SmallDisk:
    """A fake ``open`` whose files fail with ENOSPC once ``budget`` bytes are used."""

    def __init__(self, budget: int) -> None:
        self.budget = budget
        self.used = 0

    def __call__(self, path: Path, mode: str) -> io.BufferedWriter:
        disk = self

        class File(io.FileIO):
            def write(self, b: Any) -> int:
                n = len(memoryview(b))
                if disk.used + n > disk.budget:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                disk.used += n
                return super().write(b)

        return io.BufferedWriter(File(path, mode.replace("b", "")))


def test_disk_full_drops_counts_and_recovers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    disk = _SmallDisk(budget=20_000)
    monkeypatch.setattr(ticklog, "open", disk, raising=False)
    tl = TickLog(tmp_path, prefix="agent0", chunk_size=1024, retry_s=0.2, fsync=False)
    rng = np.random.default_rng(1)
    with caplog.at_level(logging.ERROR, logger="onboard.io.mcap"):
        k = 0
        while tl.stats().io_errors == 0:
            tl.log("tick", T0 + k, {"tick": k, "noise": rng.standard_normal(16)})
            k += 1
            tl.flush()
            assert k < 10_000
        for _ in range(20):  # the disk is still full: dropped, counted, not logged again
            tl.log("tick", T0 + k, {"tick": k})
            k += 1
        disk.budget = 10**9  # space freed: the next record after retry_s opens a new file
        deadline = time.monotonic() + 10
        while tl.stats().files_opened < 2:
            assert time.monotonic() < deadline
            tl.log("tick", T0 + k, {"tick": k})
            k += 1
            tl.flush()
            time.sleep(0.02)
        for _ in range(10):
            tl.log("tick", T0 + k, {"tick": k})
            k += 1
        tl.close()
    monkeypatch.undo()
    stats = tl.stats()
    assert stats.dropped_io > 0
    assert stats.files_opened >= 2
    assert stats.written + stats.dropped == k
    assert len([r for r in caplog.records if r.levelno >= logging.ERROR]) == 1

    first, *rest = log_files(tmp_path)
    torn: list[LogRecord] = list(read_records(first))  # the file cut by ENOSPC
    assert torn, "records before the disk filled up are readable"
    after = [r.record["tick"] for p in rest for r in read_records(p)]
    assert after[-10:] == list(range(k - 10, k))  # writing resumed after space was freed


def test_slow_disk_drops_instead_of_blocking(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    write_s = 0.02
    original = TickLog._write

    def slow_write(self: TickLog, item: Any) -> None:
        time.sleep(write_s)
        original(self, item)

    monkeypatch.setattr(TickLog, "_write", slow_write)
    queue_size, n = 16, 200
    tl = TickLog(tmp_path, prefix="agent0", queue_size=queue_size, fsync=False)
    start = time.perf_counter()
    with caplog.at_level(logging.WARNING, logger="onboard.io.mcap"):
        for k in range(n):
            tl.log("tick", T0 + k, {"tick": k, "z": np.zeros(30)})
    elapsed = time.perf_counter() - start
    tl.close()
    assert sum("writer is behind" in r.getMessage() for r in caplog.records) == 1
    # Waiting for the disk would take (n - queue_size) * write_s ≈ 3.7 s.
    assert elapsed < 0.25 * (n - queue_size) * write_s
    stats = tl.stats()
    assert stats.dropped_queue_full > 0
    assert stats.queued + stats.dropped_queue_full == n
    assert stats.written == stats.queued
