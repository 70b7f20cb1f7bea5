"""``flycrane-gs record``: every team topic into one MCAP file.

Subscribes to ``flycrane/<team>/**`` (or, with ``--topics``, to the listed key
expressions under ``flycrane/<team>/`` only) and writes each sample as it arrives; the
channel layout, schemas and metadata are in :mod:`onboard.io.mcap.schemas`. Load
and drone poses use Foxglove's ``foxglove.PoseInFrame`` schema, so Foxglove's
3D and plot panels open the file without configuration.

Nothing is dropped silently: a sample its topic's decoder refuses is stored raw
on ``<key>#raw`` and counted (:class:`RecorderStats`, also written as the
``flycrane.recorder`` metadata on close and logged).

Readable after a crash: the file is written in small chunks (64 KiB), and at
least every ``flush_interval_s`` (0.5 s) the chunk in progress is closed, the
file flushed and ``fsync``-ed (like :mod:`onboard.io.mcap`), so a SIGKILL or
a power cut loses at most that much; :func:`groundstation.report.read_recording`
reads such a torn file up to its last intact chunk. SIGINT / SIGTERM and
``--duration`` finish the file cleanly (summary and footer).

Times: MCAP stores u64 nanoseconds. A sample's own time that is not a valid
UNIX time in that range (negative, non-finite, past year 2554) is replaced by
the receive time, so no payload can make a write fail.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import signal
import stat
import time
from collections.abc import AsyncIterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from onboard.config import TeamConfig, load_team
from onboard.io.bus.common import validate_key_expr
from onboard.io.mcap import flush_writer, schemas
from onboard.io.ports import Bus, Subscription
from onboard.protocol import keys, messages

log = logging.getLogger(__name__)

LIBRARY = "flycrane-gs-record"
DEFAULT_CHUNK_SIZE = 64 * 1024
DEFAULT_FLUSH_INTERVAL_S = 0.5


@dataclass
class RecorderStats:
    """What the recorder wrote."""

    #: Messages written, every channel.
    written: int = 0
    #: Samples their decoder refused, stored raw on ``<key>#raw``.
    undecodable: int = 0
    #: Samples outside ``flycrane/<team>/`` (stored raw too).
    foreign: int = 0
    #: Per topic (the Zenoh key) count of messages written.
    by_topic: dict[str, int] = field(default_factory=dict)


_JSON_SCHEMAS: dict[str, tuple[dict[str, Any], type[messages._JsonMessage] | None]] = {
    "status": (schemas.STATUS_SCHEMA, messages.AgentStatus),
    "plan": (schemas.PLAN_SCHEMA, messages.AgentPlan),
}


class Recorder:
    """Writes Zenoh samples into an MCAP file (no Zenoh here: feed it with :meth:`write`).

    ``team`` names the key prefix and is stored in the file's metadata
    (``team_toml``: the team file's text, for reports without the file).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        team: TeamConfig,
        *,
        team_toml: str | None = None,
        team_source: str = "",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self.team = team
        self.flush_interval_s = flush_interval_s
        self.stats = RecorderStats()
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        #: ``fsync`` at each flush, so that a power cut too loses at most one interval
        #: (only for a regular file: ``/dev/null`` and pipes cannot be synced).
        self.fsync = fsync and stat.S_ISREG(os.fstat(self._file.fileno()).st_mode)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=_compression())
        self._writer.start(profile="", library=LIBRARY)
        self._writer.add_metadata(
            schemas.TEAM_METADATA,
            {"name": team.name, "toml": team_toml or "", "source": team_source},
        )
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._closed = False
        self._last_flush = time.monotonic()
        self._file.flush()

    # -- writing ------------------------------------------------------------------
    def write(self, key: str, payload: bytes, receive_s: float | None = None) -> None:
        """Store one sample of ``key`` (never raises for a bad payload)."""
        if self._closed:
            return
        now_s = time.time() if receive_s is None else receive_s
        data = bytes(payload)
        split = schemas.split_key(key)
        if split is None or split[0] != self.team.name:
            self.stats.foreign += 1
            self._raw(key, data, now_s)
            return
        rest = split[1]
        try:
            self._dispatch(key, rest, data, now_s)
        except _UNDECODABLE as exc:
            self.stats.undecodable += 1
            if self.stats.undecodable <= 10:
                log.warning("record: %s: undecodable sample stored raw (%s)", key, exc)
            self._raw(key, data, now_s)
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def _dispatch(self, key: str, rest: str, data: bytes, now_s: float) -> None:
        parts = rest.split("/")
        if parts[0] == "mocap" and len(parts) == 2:
            sample = messages.PoseSample.from_json(data)
            msg = schemas.pose_sample_to_foxglove(sample.t_s, sample.p, sample.q)
            body = json.dumps(msg, separators=(",", ":")).encode()
            self._add(key, schemas.JSON_ENCODING, "pose", body, now_s, sample.t_s)
        elif parts[0] == "agent" and len(parts) == 3 and parts[2] == "consensus":
            self._add(key, schemas.CONSENSUS_ENCODING, None, data, now_s, now_s)
        elif parts[0] == "agent" and len(parts) == 3 and parts[2] in _JSON_SCHEMAS:
            _, cls = _JSON_SCHEMAS[parts[2]]
            assert cls is not None
            decoded = cls.from_json(data)
            t = getattr(decoded, "t_s", getattr(decoded, "t0_s", now_s))
            self._add(key, schemas.JSON_ENCODING, parts[2], data, now_s, float(t))
        elif rest == keys.REFERENCE:
            messages.ReferenceAnnouncement.from_json(data)
            self._add(key, schemas.JSON_ENCODING, "reference", data, now_s, now_s)
        elif rest == keys.MOCAP_STATUS:
            status = messages.MocapStatus.from_json(data)
            self._add(key, schemas.JSON_ENCODING, "mocap_status", data, now_s, status.t_s)
        elif rest == keys.TRUTH:
            obj = json.loads(data)
            t = float(obj["t"])
            if not isinstance(obj["bodies"], dict):
                raise ValueError("sim/truth.bodies: must be an object")
            self._add(key, schemas.JSON_ENCODING, "truth", data, now_s, t)
        else:
            obj = json.loads(data)
            if not isinstance(obj, dict):
                raise ValueError("not a JSON object")
            self._add(key, schemas.JSON_ENCODING, "generic", data, now_s, now_s)

    def _raw(self, key: str, data: bytes, now_s: float) -> None:
        self._add(key + schemas.RAW_SUFFIX, schemas.RAW_ENCODING, None, data, now_s, now_s)

    def _schema_id(self, kind: str | None) -> int:
        if kind is None:
            return 0
        sid = self._schemas.get(kind)
        if sid is None:
            schema, name = {
                "pose": (schemas.POSE_IN_FRAME_SCHEMA, schemas.POSE_SCHEMA_NAME),
                "status": (schemas.STATUS_SCHEMA, "flycrane.AgentStatus"),
                "plan": (schemas.PLAN_SCHEMA, "flycrane.AgentPlan"),
                "reference": (schemas.REFERENCE_SCHEMA, "flycrane.ReferenceAnnouncement"),
                "truth": (schemas.TRUTH_SCHEMA, "flycrane.Truth"),
                "mocap_status": (schemas.MOCAP_STATUS_SCHEMA, "flycrane.MocapStatus"),
                "generic": (schemas.GENERIC_SCHEMA, "flycrane.json"),
            }[kind]
            sid = self._writer.register_schema(
                name=name, encoding=schemas.SCHEMA_ENCODING, data=json.dumps(schema).encode()
            )
            self._schemas[kind] = sid
        return sid

    def _add(
        self, topic: str, encoding: str, kind: str | None, data: bytes, now_s: float, t_s: float
    ) -> None:
        channel = self._channels.get((topic, encoding))
        if channel is None:
            channel = self._writer.register_channel(
                topic=topic, message_encoding=encoding, schema_id=self._schema_id(kind)
            )
            self._channels[(topic, encoding)] = channel
        log_ns = _ns(now_s)
        if log_ns is None:  # a bad receive time from the caller: the wall clock
            log_ns = _ns(time.time()) or 0
        pub_ns = _ns(t_s)
        if pub_ns is None:
            pub_ns = log_ns
        self._writer.add_message(
            channel_id=channel,
            log_time=log_ns,
            publish_time=pub_ns,
            data=data,
            sequence=self.stats.written & 0xFFFFFFFF,
        )
        self.stats.written += 1
        self.stats.by_topic[topic] = self.stats.by_topic.get(topic, 0) + 1

    # -- flushing and closing ---------------------------------------------------------
    def flush(self) -> None:
        """Close the chunk in progress and flush the file (readable up to here)."""
        if self._closed:
            return
        flush_writer(self._writer, self._file)
        if self.fsync:
            os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the statistics metadata, summary and footer; close the file. Idempotent."""
        if self._closed:
            return
        self._writer.add_metadata(
            schemas.RECORDER_METADATA,
            {k: str(v) for k, v in asdict(self.stats).items() if k != "by_topic"}
            | {f"topic:{k}": str(v) for k, v in self.stats.by_topic.items()},
        )
        self._writer.finish()
        self._closed = True
        self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: What a topic's decoder may raise for a bad payload (json.loads: RecursionError
#: for deep nesting; float(): OverflowError for huge integers).
_UNDECODABLE = (
    ValueError,
    KeyError,
    TypeError,
    IndexError,
    AttributeError,
    OverflowError,
    RecursionError,
)
_U64_MAX = 0xFFFF_FFFF_FFFF_FFFF


def _ns(t_s: float) -> int | None:
    """``t_s`` [UNIX s] as MCAP u64 nanoseconds; ``None`` if it has no such value."""
    if not (isinstance(t_s, int | float) and math.isfinite(t_s) and t_s >= 0.0):
        return None
    ns = t_s * 1e9
    return round(ns) if ns <= _U64_MAX else None  # inf > _U64_MAX too


def _compression() -> CompressionType:
    """zstd when the ``zstandard`` module is there, else lz4, else none."""
    for module, kind in (("zstandard", CompressionType.ZSTD), ("lz4", CompressionType.LZ4)):
        try:
            __import__(module)
        except ImportError:
            continue
        return kind
    return CompressionType.NONE


#: What ``record`` subscribes to under ``flycrane/<team>/`` by default: everything.
ALL_TOPICS: tuple[str, ...] = ("**",)


def topic_list(text: str) -> tuple[str, ...]:
    """``--topics``: comma-separated key expressions under ``flycrane/<team>/``; ValueError
    naming the bad one."""
    topics = tuple(t.strip() for t in text.split(","))
    for topic in topics:
        try:
            validate_key_expr(topic)
        except ValueError as exc:
            raise ValueError(f"--topics: {exc}") from None
    return topics


def attach(
    bus: Bus, recorder: Recorder, team_name: str, topics: Sequence[str] = ALL_TOPICS
) -> list[Subscription]:
    """Subscribe ``recorder`` to ``flycrane/<team_name>/<topic>`` for each of ``topics``
    (key expressions, default every topic) on ``bus``; close them to stop."""
    return [
        bus.subscribe(keys.key(team_name, topic), lambda key, payload: recorder.write(key, payload))
        for topic in topics
    ]


async def record(
    bus: Bus,
    recorder: Recorder,
    duration_s: float | None = None,
    stop: asyncio.Event | None = None,
    topics: Sequence[str] = ALL_TOPICS,
) -> RecorderStats:
    """Record ``topics`` (default all) from ``bus`` until ``duration_s`` has passed or ``stop``
    is set; closes the file."""
    stop = stop or asyncio.Event()
    subscriptions = attach(bus, recorder, recorder.team.name, topics)
    try:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not stop.is_set():
            timeout = recorder.flush_interval_s
            if deadline is not None:
                timeout = min(timeout, deadline - time.monotonic())
                if timeout <= 0:
                    break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout)
            recorder.flush()
    finally:
        for subscription in subscriptions:
            with contextlib.suppress(Exception):
                subscription.close()
        recorder.close()
    return recorder.stats


def record_main(argv: Sequence[str]) -> int:
    """``flycrane-gs record -o FILE.mcap [--duration S] [--topics K,...] --team FILE
    [--zenoh-config FILE]``."""
    ap = argparse.ArgumentParser(prog="flycrane-gs record", description=__doc__.split("\n")[0])
    ap.add_argument("-o", "--output", required=True, help="MCAP file to write")
    ap.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    ap.add_argument(
        "--topics",
        default=",".join(ALL_TOPICS),
        help="comma-separated key expressions under flycrane/<team>/ to record, e.g. "
        "'sim/truth,reference,agent/*/status' (default: every topic)",
    )
    ap.add_argument("--team", required=True, help="team TOML file")
    ap.add_argument(
        "--zenoh-config",
        help="Zenoh JSON5 config (default: loopback, the simulator's tcp/127.0.0.1:7447)",
    )
    args = ap.parse_args(list(argv))
    try:
        topics = topic_list(args.topics)
    except ValueError as exc:
        ap.error(str(exc))
    team = load_team(args.team)
    toml_text = Path(args.team).read_text(encoding="utf-8")
    stats = asyncio.run(_record_cli(args, team, toml_text, topics))
    print(
        f"{args.output}: {stats.written} messages on {len(stats.by_topic)} topics, "
        f"{stats.undecodable} undecodable (stored raw), {stats.foreign} foreign"
    )
    return 0


async def _record_cli(
    args: argparse.Namespace, team: TeamConfig, toml_text: str, topics: Sequence[str]
) -> RecorderStats:
    async with team_bus(args.zenoh_config) as (bus, stop):
        recorder = Recorder(args.output, team, team_toml=toml_text, team_source=args.team)
        return await record(bus, recorder, args.duration, stop, topics)


@contextlib.asynccontextmanager
async def team_bus(zenoh_config: str | None) -> AsyncIterator[tuple[Bus, asyncio.Event]]:
    """A Zenoh session for a listening CLI, and an event set by SIGINT / SIGTERM."""
    from onboard.io.bus.zenoh import ZenohBus
    from onboard.io.zenoh_config import config_or_local

    config = config_or_local(zenoh_config)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        async with ZenohBus.open(config) as bus:
            yield bus, stop
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
