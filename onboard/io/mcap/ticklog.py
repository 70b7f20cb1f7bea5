"""Onboard MCAP tick log: rotating, bounded on disk, readable after a crash.

Every record is a JSON object on an MCAP channel named by its topic (schema
encoding ``jsonschema``, message encoding ``json``), so the files open in
Foxglove or the ``mcap`` CLI and replay offline with :func:`read_records`.
Topics used by the onboard service (the schemas in :mod:`onboard.io.mcap.schemas` say
what each carries; unknown topics get a permissive object schema):

``tick``          one control tick: inputs (measurements, reference), outputs
                  (setpoint, plan summary) and timings — enough to replay it;
``consensus/tx``  consensus messages sent, ``consensus/rx`` received;
``status``        the status publication;
``events``        commands, mode changes, faults.

Files are ``<prefix>-<UTC timestamp>-<seq>.mcap`` in the log directory.

Bounded disk use
    A file is finished cleanly (summary and footer) and the next one begun once
    it holds ``max_bytes_per_file``; before a file is begun, the oldest files
    of this prefix are deleted so that at most ``max_files`` remain. Disk use
    is therefore at most ``max_files × (max_bytes_per_file + chunk_size)`` plus
    one summary per file. "Oldest" is by ``<seq>``, which continues across
    restarts (the largest sequence number in the directory + 1), so a
    companion computer whose clock jumps (no RTC before NTP sync) still
    deletes the right files. The first file is only opened by the first record:
    a service stuck in a crash loop before it logs anything does not push the
    previous flight's logs out.

Crash safety (SIGKILL, power cut)
    MCAP is written in compressed chunks of at most ``chunk_size`` bytes; at
    most ``flush_interval_s`` after a record is logged, the chunk in progress is
    closed, written and the file ``fsync``-ed (``fsync=True``). After a SIGKILL
    or a power cut, a file therefore lacks its summary and footer and at most
    the last ``flush_interval_s`` (plus one fsync) of records; earlier chunks
    are intact and CRC-checked. :func:`read_records` reads such a file
    sequentially and stops cleanly at the torn tail.

Never in the caller's way
    :meth:`TickLog.log` encodes the record to JSON on the caller's thread
    (numpy arrays and scalars become lists and numbers, non-finite floats
    ``null``, bytes base64) and hands it to a bounded queue; one background
    thread does all file IO, compression and fsync, so the asyncio loop never
    waits on a disk. Nothing is raised into the caller: a full queue, an
    unserialisable record, a full disk or an unwritable directory drop
    records, count them (:meth:`TickLog.stats`) and log once per episode; after
    an IO error the writer retries a new file every ``retry_s``.
"""

from __future__ import annotations

import atexit
import base64
import dataclasses
import enum
import json
import logging
import math
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path, PurePath
from typing import IO, Any, cast

import numpy as np
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from onboard.io.mcap.schemas import (
    JSON_ENCODING,
    SCHEMA_ENCODING,
    TICK_GENERIC_SCHEMA,
    TICK_TOPIC_SCHEMAS,
)

log = logging.getLogger(__name__)

MIB = 1024 * 1024
DEFAULT_MAX_BYTES_PER_FILE = 64 * MIB
DEFAULT_MAX_FILES = 8
#: Small chunks: a chunk is the unit of loss if a crash tears a write.
DEFAULT_CHUNK_SIZE = 256 * 1024
#: Records reach the disk at most this long after :meth:`TickLog.log`.
DEFAULT_FLUSH_INTERVAL_S = 0.5
DEFAULT_QUEUE_SIZE = 8192
DEFAULT_RETRY_S = 5.0
#: A persisting condition (queue full) is logged at most this often.
_REPEAT_WARNING_S = 10.0

LIBRARY = "flycrane-ticklog"

_FILE_RE = r"^{prefix}-(\d{{8}}T\d{{6}}Z)-(\d+)\.mcap$"


# --- JSON encoding ----------------------------------------------------------------------


def _default(obj: Any) -> Any:
    """``json.dumps`` hook for the types the service logs."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return obj.value
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, bytes | bytearray | memoryview):
        return base64.b64encode(bytes(obj)).decode("ascii")
    if isinstance(obj, set | frozenset):
        return list(obj)
    if isinstance(obj, PurePath):
        return str(obj)
    raise TypeError(f"cannot log a {type(obj).__name__}")


def _finite_only(obj: Any, depth: int = 0) -> Any:
    """A copy of ``obj`` with non-finite floats replaced by None (strict JSON)."""
    if depth > 64:
        raise ValueError("record nested too deeply (or circular)")
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _finite_only(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_only(v, depth + 1) for v in obj]
    if isinstance(obj, str | int | bool) or obj is None:
        return obj
    return _finite_only(_default(obj), depth + 1)


def encode_record(record: Mapping[str, Any]) -> bytes:
    """``record`` as compact, strict JSON (UTF-8).

    numpy arrays and scalars become lists and numbers, enums their value,
    dataclasses objects, bytes base64 strings; NaN and ±inf become ``null``
    (JSON has no spelling for them).

    Raises:
        TypeError: a value of a type not listed above.
        ValueError: a circular or absurdly deep record.
    """
    try:
        text = json.dumps(record, allow_nan=False, separators=(",", ":"), default=_default)
    except ValueError:  # non-finite floats somewhere: take the slow path
        text = json.dumps(
            _finite_only(record), allow_nan=False, separators=(",", ":"), default=_default
        )
    return text.encode("utf-8")


def _to_ns(t_s: float) -> int | None:
    if not math.isfinite(t_s) or t_s < 0.0 or t_s >= 9.2e9:
        return None
    return round(t_s * 1e9)


# --- the writer -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TickLogStats:
    """Counters of a :class:`TickLog` (a snapshot)."""

    #: Records handed to the writer thread.
    queued: int
    #: Records written to a file.
    written: int
    #: Records dropped because the queue was full (the disk is too slow).
    dropped_queue_full: int
    #: Records dropped because no file could be written (IO errors).
    dropped_io: int
    #: Records dropped because they could not be encoded as JSON.
    dropped_unserialisable: int
    #: IO errors met (open, write, flush, fsync, delete).
    io_errors: int
    #: Files opened so far.
    files_opened: int
    #: The file being written, if any.
    path: str | None

    @property
    def dropped(self) -> int:
        """All records dropped, whatever the reason."""
        return self.dropped_queue_full + self.dropped_io + self.dropped_unserialisable


@dataclasses.dataclass
class _Flush:
    done: threading.Event = dataclasses.field(default_factory=threading.Event)
    ok: bool = False


_STOP = object()
_Item = tuple[str, int, int, bytes]


class TickLog:
    """A rotating MCAP log of JSON records, written by a background thread.

    Args:
        directory: where the files go (created if missing).
        prefix: file-name prefix, e.g. ``agent0``; files of other prefixes in
            the same directory are never touched.
        max_bytes_per_file: rotate once a file holds this many bytes.
        max_files: keep at most this many files of this prefix (the one being
            written included).
        chunk_size: close an MCAP chunk once it holds this many bytes.
        flush_interval_s: write and fsync pending records at most this long
            after they were logged.
        fsync: ``fsync`` at each flush (survives a power cut, not only a crash).
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        queue_size: records buffered between the caller and the writer thread.
        metadata: written as an MCAP metadata record ``flycrane`` at the start
            of every file (team, agent id, software version, …).
        schemas: JSON schemas for topics, added to the tick log's (:mod:`~onboard.io.mcap.schemas`).
        clock: wall clock [UNIX s] for file names and publish times.
        retry_s: after an IO error, wait this long before trying a new file.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        prefix: str = "flycrane",
        max_bytes_per_file: int = DEFAULT_MAX_BYTES_PER_FILE,
        max_files: int = DEFAULT_MAX_FILES,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        fsync: bool = True,
        compression: str = "zstd",
        queue_size: int = DEFAULT_QUEUE_SIZE,
        metadata: Mapping[str, str] | None = None,
        schemas: Mapping[str, Mapping[str, Any]] | None = None,
        clock: Callable[[], float] = time.time,
        retry_s: float = DEFAULT_RETRY_S,
    ) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_.]+(?:-[A-Za-z0-9_.]+)*", prefix):
            raise ValueError(f"prefix: letters, digits, '_', '.', '-' only, got {prefix!r}")
        if max_bytes_per_file < 4096:
            raise ValueError(f"max_bytes_per_file: must be >= 4096, got {max_bytes_per_file}")
        if max_files < 1:
            raise ValueError(f"max_files: must be >= 1, got {max_files}")
        if chunk_size < 1:
            raise ValueError(f"chunk_size: must be >= 1, got {chunk_size}")
        if not flush_interval_s > 0.0:
            raise ValueError(f"flush_interval_s: must be > 0, got {flush_interval_s}")
        try:
            self._compression = {
                "zstd": CompressionType.ZSTD,
                "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE,
            }[compression]
        except KeyError:
            raise ValueError(f"compression: one of zstd, lz4, none, got {compression!r}") from None
        self.directory = Path(directory)
        self.prefix = prefix
        self.max_bytes_per_file = max_bytes_per_file
        self.max_files = max_files
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.retry_s = retry_s
        self._clock = clock
        self._metadata = dict(metadata or {})
        self._schemas: dict[str, Mapping[str, Any]] = {**TICK_TOPIC_SCHEMAS, **(schemas or {})}
        self._file_re = re.compile(_FILE_RE.format(prefix=re.escape(prefix)))
        self._queue: queue.Queue[object] = queue.Queue(maxsize=queue_size)
        self._closed = False
        self._close_lock = threading.Lock()
        # Caller-side counters (touched only by the logging thread(s)).
        self._queued = 0
        self._dropped_queue_full = 0
        self._dropped_unserialisable = 0
        self._next_queue_full_log = 0.0
        self._unserialisable_logged: set[str] = set()
        # Writer-side state (touched only by the writer thread).
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._path: Path | None = None
        self._channels: dict[str, int] = {}
        self._next_seq: int | None = None
        self._sequence = 0
        self._dirty = False
        self._retry_at = 0.0
        self._in_outage = False
        self._written = 0
        self._dropped_io = 0
        self._io_errors = 0
        self._files_opened = 0
        self._thread = threading.Thread(target=self._run, name=f"ticklog-{prefix}", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    # -- caller side -------------------------------------------------------------------
    def log(self, topic: str, t_s: float, record: Mapping[str, Any]) -> None:
        """Queue ``record`` on channel ``topic`` at time ``t_s`` [UNIX s]. Never raises.

        ``t_s`` (the shared clock of the tick or message) becomes the MCAP log
        time; the wall clock at this call the publish time. Non-blocking: the
        record is encoded here and written by the background thread.
        """
        try:
            if self._closed:
                return
            try:
                data = encode_record(record)
            except (TypeError, ValueError, RecursionError) as exc:
                self._dropped_unserialisable += 1
                if topic not in self._unserialisable_logged:
                    self._unserialisable_logged.add(topic)
                    log.error("tick log: dropping a %r record that is not JSON: %s", topic, exc)
                return
            now_ns = _to_ns(self._clock()) or 0
            log_ns = _to_ns(float(t_s))
            item: _Item = (str(topic), now_ns if log_ns is None else log_ns, now_ns, data)
            try:
                self._queue.put_nowait(item)
            except queue.Full:
                self._dropped_queue_full += 1
                now = time.monotonic()
                if now >= self._next_queue_full_log:
                    self._next_queue_full_log = now + _REPEAT_WARNING_S
                    log.warning(
                        "tick log: writer is behind (disk too slow), %d records dropped so far",
                        self._dropped_queue_full,
                    )
                return
            self._queued += 1
        except Exception:  # logging must never break the control loop
            log.exception("tick log: unexpected error in log(); record dropped")

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Write everything logged so far to the file (and fsync it); wait for it.

        Returns False if the writer did not confirm within ``timeout_s`` or
        could not write. For tests and before risky operations; the writer
        flushes on its own every ``flush_interval_s``.
        """
        if self._closed:
            return False
        marker = _Flush()
        try:
            self._queue.put(marker, timeout=timeout_s)
        except queue.Full:
            return False
        return marker.done.wait(timeout_s) and marker.ok

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the file (summary, footer) and stop. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        atexit.unregister(self.close)
        try:
            self._queue.put(_STOP, timeout=timeout_s)
        except queue.Full:
            log.error("tick log: writer thread stuck; the last file is left unfinished")
            return
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("tick log: writer thread did not finish within %.0f s", timeout_s)

    def __enter__(self) -> TickLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> TickLogStats:
        """The counters so far."""
        return TickLogStats(
            queued=self._queued,
            written=self._written,
            dropped_queue_full=self._dropped_queue_full,
            dropped_io=self._dropped_io,
            dropped_unserialisable=self._dropped_unserialisable,
            io_errors=self._io_errors,
            files_opened=self._files_opened,
            path=None if self._path is None else str(self._path),
        )

    def files(self) -> list[Path]:
        """This log's files in the directory, oldest first."""
        return [p for _, p in self._list_files()]

    # -- writer thread -----------------------------------------------------------------
    def _run(self) -> None:
        next_sync: float | None = None
        while True:
            timeout = None if next_sync is None else max(0.0, next_sync - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            try:
                if item is _STOP:
                    break
                if isinstance(item, _Flush):
                    item.ok = self._sync()
                    item.done.set()
                    next_sync = None
                elif isinstance(item, tuple):
                    self._write(cast(_Item, item))
                    if self._dirty and next_sync is None:
                        next_sync = time.monotonic() + self.flush_interval_s
                if next_sync is not None and time.monotonic() >= next_sync:
                    self._sync()
                    next_sync = None
            except Exception as exc:  # keep the thread alive whatever happens
                self._io_failed(exc)
        self._finish_file()

    def _write(self, item: _Item) -> None:
        topic, log_ns, publish_ns, data = item
        if self._writer is None and not self._open():
            self._dropped_io += 1
            return
        writer = self._writer
        assert writer is not None and self._file is not None
        try:
            channel = self._channels.get(topic)
            if channel is None:
                schema = self._schemas.get(topic, TICK_GENERIC_SCHEMA)
                schema_id = writer.register_schema(
                    name=str(schema.get("title", topic)),
                    encoding=SCHEMA_ENCODING,
                    data=json.dumps(schema).encode("utf-8"),
                )
                channel = writer.register_channel(
                    topic=topic, message_encoding=JSON_ENCODING, schema_id=schema_id
                )
                self._channels[topic] = channel
            writer.add_message(
                channel_id=channel,
                log_time=log_ns,
                data=data,
                publish_time=publish_ns,
                sequence=self._sequence,
            )
            self._sequence = (self._sequence + 1) & 0xFFFFFFFF
            self._written += 1
            self._dirty = True
            if self._file.tell() >= self.max_bytes_per_file:
                self._finish_file()  # the next record opens the next file
        except Exception as exc:
            self._dropped_io += 1
            self._io_failed(exc)

    def _sync(self) -> bool:
        """Close the chunk in progress, flush the file and fsync it."""
        if self._writer is None or self._file is None:
            return not self._in_outage
        if not self._dirty:
            return True
        try:
            flush_writer(self._writer, self._file)
            if self.fsync:
                os.fsync(self._file.fileno())
        except Exception as exc:
            self._io_failed(exc)
            return False
        self._dirty = False
        return True

    def _open(self) -> bool:
        if self._in_outage and time.monotonic() < self._retry_at:
            return False
        f: IO[bytes] | None = None
        path: Path | None = None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            existing = self._list_files()
            last_seq = max((seq for seq, _ in existing), default=-1)
            seq = max(last_seq + 1, self._next_seq or 0)
            self._prune(existing, keep=self.max_files - 1)
            stamp = datetime.fromtimestamp(self._clock(), UTC).strftime("%Y%m%dT%H%M%SZ")
            path = self.directory / f"{self.prefix}-{stamp}-{seq:06d}.mcap"
            f = open(path, "xb")  # noqa: SIM115 (closed in _finish_file)
            writer = Writer(f, chunk_size=self.chunk_size, compression=self._compression)
            writer.start(profile="", library=LIBRARY)
            meta = {"prefix": self.prefix, "seq": str(seq), "created_utc": stamp}
            writer.add_metadata("flycrane", {**meta, **self._metadata})
            f.flush()
        except Exception as exc:
            if f is not None:
                _close_quietly(f)
                # Not even a header: remove it, so that retries during a long outage
                # (disk full) do not fill the directory with empty files.
                _unlink_quietly(path)
            self._io_failed(exc)
            return False
        assert path is not None
        self._file, self._writer, self._path = f, writer, path
        self._channels = {}
        self._next_seq = seq + 1
        self._dirty = True
        self._files_opened += 1
        if self._in_outage:
            log.warning(
                "tick log: writing again to %s (%d records dropped so far)",
                path,
                self._dropped_io,
            )
            self._in_outage = False
        else:
            log.info("tick log: writing %s", path)
        return True

    def _finish_file(self) -> None:
        """Write the summary and footer, fsync and close the current file."""
        writer, f = self._writer, self._file
        self._writer, self._file = None, None
        if writer is None or f is None:
            return
        try:
            writer.finish()
            f.flush()
            if self.fsync:
                os.fsync(f.fileno())
            f.close()
        except Exception as exc:
            _close_quietly(f)
            self._io_failed(exc, abandon=False)
        self._dirty = False

    def _io_failed(self, exc: BaseException, *, abandon: bool = True) -> None:
        """Count an IO error, log it once per outage, abandon the current file."""
        self._io_errors += 1
        if not self._in_outage:
            log.error(
                "tick log: %s: %s; dropping records, retrying every %.1f s",
                self._path or self.directory,
                exc,
                self.retry_s,
            )
        else:
            log.debug("tick log: %s", exc)
        self._in_outage = True
        self._retry_at = time.monotonic() + self.retry_s
        if abandon and self._file is not None:
            _close_quietly(self._file)  # torn tail: read_records copes with it
        if abandon:
            self._writer, self._file = None, None
            self._dirty = False

    def _list_files(self) -> list[tuple[int, Path]]:
        try:
            names = os.listdir(self.directory)
        except OSError:
            return []
        found = []
        for name in names:
            m = self._file_re.match(name)
            if m:
                found.append((int(m.group(2)), self.directory / name))
        return sorted(found)

    def _prune(self, existing: list[tuple[int, Path]], keep: int) -> None:
        for _, path in existing[: max(0, len(existing) - keep)]:
            try:
                path.unlink()
                log.info("tick log: deleted %s (keeping %d files)", path, self.max_files)
            except FileNotFoundError:
                pass
            except OSError as exc:
                self._io_errors += 1
                log.warning("tick log: cannot delete %s: %s", path, exc)


def flush_writer(writer: Writer, f: IO[bytes]) -> None:
    """Close the MCAP chunk in progress and flush ``f`` (mcap ≥ 1.6 has ``Writer.flush``).

    What makes a recording crash-safe: every complete chunk is on disk. The tick
    log and the ground station's recorder call it on their flush interval.
    """
    flush = getattr(writer, "flush", None)
    if callable(flush):
        flush()
    else:  # older mcap: the same step under its private name, if present
        finalize = getattr(writer, "_Writer__finalize_chunk", None)
        if callable(finalize):
            finalize()
    f.flush()


def _unlink_quietly(path: Path | None) -> None:
    if path is None:
        return
    try:
        path.unlink()
    except OSError as exc:
        log.debug("tick log: removing %s after an error: %s", path, exc)


def _close_quietly(f: IO[bytes]) -> None:
    try:
        f.close()
    except Exception as exc:
        log.debug("tick log: closing after an error: %s", exc)


# --- reading ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LogRecord:
    """One record read back from a tick log."""

    topic: str
    #: The ``t_s`` given to :meth:`TickLog.log` (MCAP log time) [UNIX s].
    t_s: float
    record: dict[str, Any]
    #: Wall clock when it was logged (MCAP publish time) [UNIX s].
    logged_s: float
    #: Per-process sequence number: gaps mean dropped records.
    sequence: int
    path: str


def log_files(directory: str | os.PathLike[str], prefix: str | None = None) -> list[Path]:
    """The tick-log files in ``directory`` (of ``prefix``, or all), oldest first."""
    pattern = re.compile(_FILE_RE.format(prefix=re.escape(prefix) if prefix else r"(?:.+)"))
    found = []
    for entry in Path(directory).iterdir():
        m = pattern.match(entry.name)
        if m:
            found.append((entry.name.rsplit("-", 2)[0], int(m.group(2)), entry))
    return [p for _, _, p in sorted(found)]


def read_records(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> Iterator[LogRecord]:
    """Records of a tick-log file (or of every tick-log file in a directory), in file order.

    Reads sequentially, so a file cut short by a crash or power cut (no
    summary, no footer, a torn last chunk) yields every record of its intact
    chunks and then stops; the reason is logged. Chunk CRCs are checked.
    Records whose JSON does not parse are skipped (logged).
    """
    p = Path(path)
    wanted = None if topics is None else set(topics)
    files = log_files(p) if p.is_dir() else [p]
    for file in files:
        yield from _read_file(file, wanted)


def _read_file(path: Path, topics: set[str] | None) -> Iterator[LogRecord]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    count = 0
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
        records = reader.records
        complete = False
        while True:
            try:
                rec = next(records)
            except StopIteration:
                complete = True
                break
            except Exception as exc:  # torn tail: EndOfFile, bad CRC, bad zstd frame, …
                log.info("%s: stops after %d records (%s)", path, count, exc or type(exc).__name__)
                break
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                channel = channels.get(rec.channel_id)
                if channel is None:
                    log.warning("%s: message on unknown channel %d", path, rec.channel_id)
                    continue
                if topics is not None and channel.topic not in topics:
                    continue
                try:
                    record = json.loads(rec.data)
                except ValueError as exc:
                    log.warning("%s: skipping a %r record: %s", path, channel.topic, exc)
                    continue
                count += 1
                yield LogRecord(
                    topic=channel.topic,
                    t_s=rec.log_time / 1e9,
                    record=record,
                    logged_s=rec.publish_time / 1e9,
                    sequence=rec.sequence,
                    path=str(path),
                )
        if complete:
            log.debug("%s: %d records, complete", path, count)
