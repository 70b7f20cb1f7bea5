"""Ground station: ``live``, a Foxglove WebSocket view of the team.

The live server runs in-process on a free loopback port, fed through an
in-memory bus; a WebSocket client speaking ``foxglove.websocket.v1`` checks
the advertised channels (same layout as ``record``, plus the frame transforms)
and that a pose message arrives as ``foxglove.PoseInFrame`` JSON.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets

from groundstation.live import TF_TOPIC, LiveView, live, live_main
from onboard.config import TEAMS_DIR, load_team
from onboard.io.bus.memory import MemoryNetwork
from onboard.io.mcap import schemas
from onboard.io.zenoh_config import free_tcp_endpoint
from onboard.protocol import keys, messages

pytestmark = pytest.mark.timeout(60)

TEAM_FILE = TEAMS_DIR / "paper3.toml"
#: What Foxglove offers; foxglove-sdk 0.30 accepts only the newer ``foxglove.sdk.v1``.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA_OPCODE = 0x01
P_LOAD = np.array([0.5, -0.2, 1.0])


async def _until(ws: Any, want: Any, timeout_s: float) -> Any:
    """Receive from ``ws`` until ``want(msg)`` returns a value that is not ``None``."""
    async with asyncio.timeout(timeout_s):
        while True:
            result = want(await ws.recv())
            if result is not None:
                return result


async def _scenario() -> None:
    team = load_team(TEAM_FILE)
    name = team.name
    network = MemoryNetwork()
    gs_bus = network.bus("gs")
    pub_bus = network.bus("team")
    view = LiveView(team, host="127.0.0.1", port=0)
    stop = asyncio.Event()
    task = asyncio.create_task(live(gs_bus, view, duration_s=30.0, stop=stop))

    def publish_poses() -> None:
        t = time.time()
        pub_bus.publish(
            keys.mocap_key(name, "load"),
            messages.PoseSample(t, P_LOAD, np.array([1.0, 0, 0, 0])).to_json(),
        )
        pub_bus.publish(
            keys.mocap_key(name, "uav0"),
            messages.PoseSample(
                t, P_LOAD + np.array([0.0, 0.0, 1.0]), np.array([1.0, 0, 0, 0])
            ).to_json(),
        )

    try:
        await asyncio.sleep(0.05)  # subscription in place
        publish_poses()
        status = messages.AgentStatus(
            agent_id=0, mode="HOVER", t_s=time.time(), tick=1, deadline_policy="wait"
        )
        pub_bus.publish(keys.status_key(name, 0), status.to_json())
        pub_bus.publish(keys.status_key(name, 1), b"{not json")  # malformed: counted
        await asyncio.sleep(0.1)
        stats = view.recorder.stats
        assert stats.undecodable == 1
        assert not task.done()

        load_topic = keys.mocap_key(name, "load")
        expected = {
            load_topic: schemas.POSE_SCHEMA_NAME,
            keys.mocap_key(name, "uav0"): schemas.POSE_SCHEMA_NAME,
            keys.status_key(name, 0): "flycrane.AgentStatus",
            keys.status_key(name, 1) + schemas.RAW_SUFFIX: "",
            TF_TOPIC: "foxglove.FrameTransform",
        }
        url = f"ws://127.0.0.1:{view.port}"
        offered = [websockets.Subprotocol(p) for p in SUBPROTOCOLS]
        async with websockets.connect(url, subprotocols=offered) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            channels: dict[str, dict[str, Any]] = {}

            def advertised(raw: str | bytes) -> bool | None:
                if isinstance(raw, str):
                    msg = json.loads(raw)
                    if msg.get("op") == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
                return True if expected.keys() <= channels.keys() else None

            await _until(ws, advertised, 10.0)
            for topic, schema_name in expected.items():
                assert channels[topic]["schemaName"] == schema_name, topic
            assert channels[load_topic]["encoding"] == "json"
            assert json.loads(channels[load_topic]["schema"])["title"] == "foxglove.PoseInFrame"
            assert channels[keys.status_key(name, 1) + schemas.RAW_SUFFIX]["encoding"] == (
                schemas.RAW_ENCODING
            )

            sub_id = 7
            await ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [{"id": sub_id, "channelId": channels[load_topic]["id"]}],
                    }
                )
            )

            def pose(raw: str | bytes) -> dict[str, Any] | None:
                if isinstance(raw, bytes) and raw[0] == MESSAGE_DATA_OPCODE:
                    (got_sub,) = struct.unpack_from("<I", raw, 1)
                    if got_sub == sub_id:
                        return dict(json.loads(raw[13:]))
                return None

            async def keep_publishing() -> None:
                while True:
                    publish_poses()
                    await asyncio.sleep(0.05)

            feeder = asyncio.create_task(keep_publishing())
            try:
                msg = await _until(ws, pose, 10.0)
            finally:
                feeder.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await feeder
            assert msg["frame_id"] == schemas.WORLD_FRAME
            t, p, q = schemas.pose_from_foxglove(msg)
            np.testing.assert_allclose(p, P_LOAD)
            np.testing.assert_allclose(q, [1.0, 0, 0, 0])
            assert abs(t - time.time()) < 10.0

        stop.set()
        final = await asyncio.wait_for(task, 5.0)
        assert final.by_topic[load_topic] >= 2
        assert final.undecodable == 1
        assert view.recorder.publish_errors == 0
    finally:
        stop.set()
        if not task.done():
            task.cancel()
        with contextlib.suppress(BaseException):
            await task
        view.close()
        await pub_bus.close()
        await gs_bus.close()


def test_live_serves_team_channels_to_a_foxglove_client() -> None:
    asyncio.run(_scenario())


def test_live_main_stops_after_duration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = free_tcp_endpoint()  # an isolated Zenoh peer: no scouting, nobody to meet
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    conf = tmp_path / "zenoh.json5"
    conf.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [endpoint]},
                "connect": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}},
            }
        ),
        encoding="utf-8",
    )
    argv = ["--team", str(TEAM_FILE), "--zenoh-config", str(conf)]
    assert live_main([*argv, "--port", str(port), "--duration", "0.3"]) == 0
    out = capsys.readouterr().out
    assert f"ws://127.0.0.1:{port}" in out
    # nobody else on this peer: at most live's own ground-station heartbeat was recorded
    assert re.search(r"live: [01] messages on [01] topics", out), out
