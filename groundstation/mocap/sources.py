"""Where the bridge's frames come from (:class:`~groundstation.mocap.bridge.Frame`).

- :class:`LibMotionCaptureSource` — a live system through libmotioncapture (the
  PyPI package ``motioncapture``, extra ``flycrane[mocap]``): ``vicon``,
  ``optitrack``, ``qualisys``, ``vrpn``, and its ``mock`` backend (static bodies
  from its ``rigid_bodies`` option, paced at about 100 Hz). Its
  ``waitForNextFrame`` blocks (and releases the GIL): a reader thread calls it
  and stamps each frame with the receive time the moment it returns. The
  binding (1.1) reports no latency, so the bridge's ``--latency-ms`` is used.
- :class:`ReplaySource` — the ``mocap/*`` samples of a recording
  (``flycrane-gs record``) replayed at their original pace, one frame per
  capture instant, with the receive time of now. Its poses are already in the
  world frame (z-up, metres).

Both hand frames to an asyncio loop through a bounded queue: if the loop falls
behind, the oldest frame is dropped and counted (:attr:`dropped`), never the
newest.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import AsyncIterator, Callable, Mapping
from pathlib import Path
from typing import Any

from groundstation.mocap.bridge import Frame, RawPose
from groundstation.mocap.frames import SystemFrame
from onboard.config import TeamConfig
from onboard.control.mission import takeoff_targets
from onboard.core import quaternion as quat

#: libmotioncapture's backend names, as ``motioncapture.connect`` takes them.
LIBMOTIONCAPTURE_SYSTEMS = ("vicon", "optitrack", "qualisys", "vrpn", "mock")
#: Frames waiting for the loop; past this the oldest is dropped.
QUEUE_FRAMES = 64
#: Capture times closer than this are one frame of a replay [s].
REPLAY_FRAME_S = 0.001


class SourceError(RuntimeError):
    """A source that cannot start; the message says why and what to do."""


class _FrameQueue:
    """Frames from a reader thread to the loop; drops (and counts) the oldest when full."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._queue: asyncio.Queue[Frame | None] = asyncio.Queue(QUEUE_FRAMES)
        self.dropped = 0

    def put_threadsafe(self, item: Frame | None) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody listens
            self._loop.call_soon_threadsafe(self._put, item)

    def _put(self, item: Frame | None) -> None:
        if self._queue.full():
            self._queue.get_nowait()
            self.dropped += 1
        self._queue.put_nowait(item)

    async def get(self) -> Frame | None:
        return await self._queue.get()


class LibMotionCaptureSource:
    """A live MoCap system (module docstring)."""

    def __init__(
        self,
        system: str,
        options: Mapping[str, str],
        connect: Callable[[str, dict[str, str]], Any] | None = None,
    ) -> None:
        """``connect`` stands in for ``motioncapture.connect`` (a benchmark's synthetic
        system); by default the library is imported and its backend ``system`` used."""
        if connect is None:
            if system not in LIBMOTIONCAPTURE_SYSTEMS:
                raise SourceError(
                    f"--system: expected one of {', '.join(LIBMOTIONCAPTURE_SYSTEMS)}, "
                    f"got {system!r}"
                )
            try:
                import motioncapture
            except ImportError:
                raise SourceError(
                    "the Python package 'motioncapture' is not installed: "
                    "pip install 'flycrane[mocap]'"
                ) from None
            connect = motioncapture.connect
        self.system = system
        self._connect = connect
        self._options = dict(options)
        self._mc: Any = None
        self._stop = threading.Event()
        self._queue: _FrameQueue | None = None
        self._thread: threading.Thread | None = None

    @property
    def dropped(self) -> int:
        return 0 if self._queue is None else self._queue.dropped

    async def connect(self, timeout_s: float) -> None:
        """Connect to the system (in a thread: a network backend may block);
        SourceError when it refuses or does not answer within ``timeout_s``."""
        result: dict[str, Any] = {}

        def connect() -> None:
            try:
                result["mc"] = self._connect(self.system, self._options)
            except Exception as exc:  # the binding raises RuntimeError for most failures
                result["error"] = exc

        thread = threading.Thread(target=connect, name="mocap-connect", daemon=True)
        thread.start()
        deadline = time.monotonic() + timeout_s
        while thread.is_alive() and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        where = self._options.get("hostname", "")
        if thread.is_alive():
            raise SourceError(f"{self.system} at {where!r}: no connection within {timeout_s:g} s")
        if "error" in result:
            raise SourceError(f"{self.system} at {where!r}: {result['error']}")
        self._mc = result["mc"]

    async def frames(self) -> AsyncIterator[Frame]:
        """Frames as they arrive, until :meth:`close`."""
        if self._mc is None:
            raise SourceError("connect() first")
        queue = self._queue = _FrameQueue(asyncio.get_running_loop())
        thread = threading.Thread(target=self._read, args=(queue,), name="mocap-read", daemon=True)
        self._thread = thread
        thread.start()
        while True:
            frame = await queue.get()
            if frame is None:
                return
            yield frame

    def _read(self, queue: _FrameQueue) -> None:
        try:
            while not self._stop.is_set():
                self._mc.waitForNextFrame()
                t = time.time()
                bodies: dict[str, RawPose] = {}
                for name, body in self._mc.rigidBodies.items():
                    r = body.rotation
                    bodies[name] = (tuple(body.position), (r.w, r.x, r.y, r.z))
                queue.put_threadsafe(Frame(t, bodies))
        finally:
            queue.put_threadsafe(None)

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop reading; waits up to ``timeout_s`` for the reader thread, which returns
        after the frame it waits for (the library must not be torn down under it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)


class ReplaySource:
    """A recording's ``mocap/*`` at its original pace (module docstring)."""

    system = "replay"

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time) -> None:
        from groundstation.report import read_recording

        try:
            recording = read_recording(path)
        except (OSError, ValueError) as exc:
            raise SourceError(f"--file: {path}: {exc}") from None
        samples = sorted(
            (t, body, p, q) for body, rows in recording.mocap.items() for t, p, q in rows
        )
        if not samples:
            raise SourceError(f"--file: {path}: no mocap/* samples in this recording")
        self._frames: list[tuple[float, dict[str, RawPose]]] = []
        for t, body, p, q in samples:
            if not self._frames or t - self._frames[-1][0] > REPLAY_FRAME_S:
                self._frames.append((t, {}))
            self._frames[-1][1][body] = (p, q)
        self._clock = clock
        self._closed = False
        self.dropped = 0

    async def connect(self, timeout_s: float) -> None:
        """Nothing to connect to (the file was read when the source was made)."""

    @property
    def duration_s(self) -> float:
        return self._frames[-1][0] - self._frames[0][0]

    async def frames(self) -> AsyncIterator[Frame]:
        t0 = self._frames[0][0]
        start = self._clock()
        for t, bodies in self._frames:
            if self._closed:
                return
            delay = start + (t - t0) - self._clock()
            if delay > 0:
                await asyncio.sleep(delay)
            yield Frame(self._clock(), bodies)

    def close(self) -> None:
        self._closed = True


def mock_rigid_bodies(team: TeamConfig, bodies: Mapping[str, str], frame: SystemFrame) -> str:
    """libmotioncapture's ``mock`` option ``rigid_bodies`` for ``team`` at rest — the load
    at its initial position, each robot on the ground below its TAKEOFF target — written in
    ``frame``'s axes and units under the body map's names (a dry run of the bridge)."""
    poses = {"load": team.load.initial_position_m}
    for i, (x, y, _) in enumerate(takeoff_targets(team)):
        poses[f"uav{i}"] = (x, y, 0.0)
    out = []
    for body, name in bodies.items():
        p, q = frame.from_world(poses[body], quat.IDENTITY.tolist())
        numbers = ",".join(f"{v:.6g}" for v in (*p, *q))
        out.append(f"{name}({numbers})")
    return ";".join(out)
