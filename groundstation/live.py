"""``flycrane-gs live``: the team on a Foxglove WebSocket server.

An operator opens ``ws://<host>:<port>`` in Foxglove and watches the flight in
the 3D panel. The server publishes **the same channels as** ``record``
(:mod:`onboard.io.mcap.schemas`): one channel per Zenoh key, poses as Foxglove's
``foxglove.PoseInFrame`` (JSON, frame ``world``), status / plan / reference /
truth as JSON with their jsonschema, consensus messages raw, and samples that
do not decode on ``<key>#raw`` (counted, never raised). On top of those it
publishes a ``foxglove.FrameTransform`` ``world → <body>`` for every MoCap pose
(``load``, ``uav<i>``) on :data:`TF_TOPIC`, so the 3D panel draws the frames
without configuration.

The channel set is not duplicated here: :class:`LiveRecorder` *is* a
:class:`groundstation.recorder.Recorder` whose MCAP writer is replaced by
:class:`FoxgloveWriter`, which implements the part of ``mcap.writer.Writer``
the recorder uses (schemas, channels, messages, metadata) on Foxglove channels.
Every rule of the recorder (decoding, schemas, raw fallback, counters) thus
applies to the live view unchanged.

The server binds to loopback by default (``--host 0.0.0.0`` to watch from
another machine); SIGINT / SIGTERM or ``--duration`` stop it cleanly.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import logging
import os
from collections.abc import Sequence
from typing import Final

import foxglove
from foxglove.channels import FrameTransformChannel
from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3
from mcap.writer import Writer

from groundstation.heartbeat import heartbeat
from groundstation.recorder import Recorder, RecorderStats, record, team_bus
from onboard.config import TeamConfig, load_team
from onboard.io.mcap import schemas
from onboard.io.ports import Bus

log = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_PORT: Final = 8765
#: Topic of the ``foxglove.FrameTransform`` messages (``world`` → each MoCap body).
TF_TOPIC: Final = "/tf"
#: How often the live recorder "flushes" (nothing to flush; only paces :func:`record`).
_TICK_S: Final = 0.2


class FoxgloveWriter(Writer):
    """The ``mcap.writer.Writer`` calls of :class:`Recorder`, published on Foxglove channels.

    Schema and channel ids are this writer's own (schema id 0 = no schema, as in
    MCAP). Channels are created in ``context`` when the recorder first registers
    them, so a client sees a channel advertised when its first sample arrives.
    Publishing never raises: a failure is logged and counted in
    :attr:`publish_errors`. A pose channel (schema ``foxglove.PoseInFrame``) also
    yields a ``foxglove.FrameTransform`` ``<frame_id> → <last key chunk>`` on
    :data:`TF_TOPIC`.
    """

    def __init__(self, context: foxglove.Context) -> None:
        super().__init__(io.BytesIO())  # the base class's stream is never written
        self.context = context
        self.publish_errors = 0
        self.metadata: dict[str, dict[str, str]] = {}
        self._schemas: dict[int, foxglove.Schema] = {}
        self._channels: dict[int, tuple[foxglove.Channel | None, bool]] = {}
        self._tf: FrameTransformChannel | None = None

    # -- the Writer calls Recorder makes -------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        """Nothing to start (the server runs already)."""

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Keep the metadata (the recorder's counters arrive here on close)."""
        self.metadata[name] = dict(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Remember a schema; returns its id (≥ 1)."""
        sid = len(self._schemas) + 1
        self._schemas[sid] = foxglove.Schema(name=name, encoding=encoding, data=data)
        return sid

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Create (advertise) the Foxglove channel ``topic``; returns its id here.

        A channel without a schema (consensus, raw) is advertised with an empty
        schema name and encoding, as the Foxglove protocol has it for schemaless data.
        """
        schema = self._schemas.get(schema_id) or foxglove.Schema(name="", encoding="", data=b"")
        cid = len(self._channels) + 1
        try:
            channel: foxglove.Channel | None = foxglove.Channel(
                topic,
                schema=schema,
                message_encoding=message_encoding,
                context=self.context,
                metadata=dict(metadata or {}),
            )
        except Exception as exc:  # the SDK refused the channel: its messages are counted
            channel = None
            log.warning("live: %s: cannot create the channel (%s)", topic, exc)
        self._channels[cid] = (channel, schema.name == schemas.POSE_SCHEMA_NAME)
        return cid

    def add_message(
        self,
        channel_id: int,
        log_time: int,
        data: bytes,
        publish_time: int,
        sequence: int = 0,
    ) -> None:
        """Publish ``data`` on the channel (log time in ns); never raises."""
        channel, is_pose = self._channels[channel_id]
        if channel is None:
            self.publish_errors += 1
            return
        try:
            channel.log(bytes(data), log_time=log_time)
            if is_pose:
                self._log_transform(channel.topic(), data, log_time)
        except Exception as exc:
            self.publish_errors += 1
            if self.publish_errors <= 10:
                log.warning("live: %s: cannot publish (%s)", channel.topic(), exc)

    def flush(self) -> None:
        """Nothing to flush (messages go out as they are logged)."""

    def finish(self) -> None:
        """Close (unadvertise) every channel."""
        for channel, _ in self._channels.values():
            if channel is not None:
                channel.close()
        if self._tf is not None:
            self._tf.close()

    # -- frame transforms -------------------------------------------------------------
    def _log_transform(self, topic: str, data: bytes, log_time: int) -> None:
        msg = json.loads(data)
        pos, ori = msg["pose"]["position"], msg["pose"]["orientation"]
        ts = msg["timestamp"]
        tf = FrameTransform(
            timestamp=Timestamp(int(ts["sec"]), int(ts["nsec"])),
            parent_frame_id=str(msg["frame_id"]),
            child_frame_id=topic.rsplit("/", 1)[-1],
            translation=Vector3(x=pos["x"], y=pos["y"], z=pos["z"]),
            rotation=Quaternion(x=ori["x"], y=ori["y"], z=ori["z"], w=ori["w"]),
        )
        if self._tf is None:
            self._tf = FrameTransformChannel(TF_TOPIC, context=self.context)
        self._tf.log(tf, log_time=log_time)


class LiveRecorder(Recorder):
    """A :class:`Recorder` that publishes on Foxglove channels in ``context`` instead of a file.

    It keeps the recorder's decoding, channel layout and :class:`RecorderStats`;
    :meth:`write` is the sample handler and never raises.
    """

    def __init__(self, team: TeamConfig, context: foxglove.Context) -> None:
        super().__init__(os.devnull, team, flush_interval_s=_TICK_S)
        self.foxglove = FoxgloveWriter(context)
        self._writer = self.foxglove

    @property
    def publish_errors(self) -> int:
        """Messages the Foxglove SDK refused (logged)."""
        return self.foxglove.publish_errors


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` with the team's channels.

    ``port=0`` picks a free port (see :attr:`port`). Use as a context manager
    or call :meth:`close`; feed it with :func:`live` (or ``recorder.write``).
    """

    def __init__(
        self, team: TeamConfig, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT
    ) -> None:
        self.team = team
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"flycrane {team.name}", host=host, port=port, context=self.context
        )
        try:
            self.recorder = LiveRecorder(team, self.context)
        except BaseException:
            self.server.stop()
            raise
        self._closed = False

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self.server.port)

    def close(self) -> None:
        """Unadvertise every channel and stop the server. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.recorder.close()
        finally:
            self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


async def live(
    bus: Bus,
    view: LiveView,
    duration_s: float | None = None,
    stop: asyncio.Event | None = None,
) -> RecorderStats:
    """Publish ``flycrane/<team>/**`` from ``bus`` on ``view`` until ``duration_s`` or ``stop``.

    Closes ``view`` (channels and server) on return, also on error or cancellation.
    """
    try:  # an operator is watching: the agents' ground-station watchdog hears it
        async with heartbeat(bus, view.team, "live"):
            return await record(bus, view.recorder, duration_s, stop)
    finally:
        view.close()


def live_main(argv: Sequence[str]) -> int:
    """``flycrane-gs live --team FILE [--zenoh-config FILE] [--host H] [--port P] [--duration S]``.

    Returns 0 after a clean stop (signal or ``--duration``).
    """
    ap = argparse.ArgumentParser(prog="flycrane-gs live", description=__doc__.split("\n")[0])
    ap.add_argument("--team", required=True, help="team TOML file")
    ap.add_argument(
        "--zenoh-config",
        help="Zenoh JSON5 config (default: loopback, the simulator's tcp/127.0.0.1:7447)",
    )
    ap.add_argument("--host", default=DEFAULT_HOST, help=f"bind address (default {DEFAULT_HOST})")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"default {DEFAULT_PORT}")
    ap.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    args = ap.parse_args(list(argv))
    team = load_team(args.team)
    stats, errors = asyncio.run(_live_cli(args, team))
    print(
        f"live: {stats.written} messages on {len(stats.by_topic)} topics, "
        f"{stats.undecodable} undecodable (published raw), {errors} publish errors"
    )
    return 0


async def _live_cli(args: argparse.Namespace, team: TeamConfig) -> tuple[RecorderStats, int]:
    async with team_bus(args.zenoh_config) as (bus, stop):
        view = LiveView(team, args.host, args.port)
        print(f"live: Foxglove WebSocket server on ws://{args.host}:{view.port}", flush=True)
        stats = await live(bus, view, args.duration, stop)
        return stats, view.recorder.publish_errors
