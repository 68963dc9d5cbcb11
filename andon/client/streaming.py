"""The HMD client's streaming loop, with the paper's split: capture and undistortion in one
thread, tracking and the network in another, so capture never waits for the network.

- The **capture thread** takes the newest stereo pair from a `StereoSource`, undistorts it
  (maps built once), encodes both JPEGs and leaves the result in a one-slot mailbox (newest
  wins; what the network did not take is counted as skipped).
- The **network thread** runs an asyncio loop: it connects (with back-off on failure), says
  hello, and sends the newest captured frame whenever fewer than `max_in_flight` frames are
  unanswered, each with the pose sampled at the frame's capture time from the pose source
  (interpolated between tracker samples). Replies are decoded and handed to a `FrameSink`
  (a full-screen display, a video recorder, or a callback).

Statistics (frames per second, round-trip latency p50/p95, drops) are kept in `Stats` and
printed by `andon client` every second.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from andon import protocol as p
from andon.client.capture import StereoFrame
from andon.client.tracking import PoseSource
from andon.engine.geometry import Pose

log = logging.getLogger(__name__)

BACKOFF_INITIAL_S = 0.2
BACKOFF_MAX_S = 5.0


class StereoFrameSource(Protocol):
    """What the capture thread reads: the newest stereo pair, waiting up to `timeout`."""

    def latest(self, timeout: float | None = None) -> StereoFrame: ...


class FrameSink(Protocol):
    """Where relit frames go (a display, a recorder, a test)."""

    def show(self, relit: RelitFrame) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class CapturedFrame:
    """A captured, undistorted, encoded stereo frame ready to send."""

    capture_time: float
    jpegs: tuple[bytes, ...]


@dataclass(frozen=True)
class RelitFrame:
    """A relit frame as it came back.

    images : one (h, w, 3) uint8 RGB per view, in the rig's order. poses : what was sent.
    rtt_ms : from sending the frame to decoding the reply.
    """

    seq: int
    capture_time: float
    state_version: int
    names: tuple[str, ...]
    images: tuple[NDArray[np.uint8], ...]
    poses: tuple[Pose, ...]
    rtt_ms: float
    timings: p.Timings


@dataclass
class Stats:
    """Counters of a streaming session; safe to read from any thread."""

    sent: int = 0
    relit: int = 0
    dropped: int = 0
    errors: int = 0
    skipped: int = 0
    reconnects: int = 0
    rtt_ms: deque[float] = field(default_factory=lambda: deque(maxlen=600))
    relit_times: deque[float] = field(default_factory=lambda: deque(maxlen=600))
    last_error: str | None = None

    def fps(self, window_s: float = 2.0) -> float:
        """Relit frames per second over the last `window_s` seconds."""
        now = time.monotonic()
        recent = [t for t in list(self.relit_times) if now - t <= window_s]
        return len(recent) / window_s

    def latency(self, q: float) -> float:
        """The q-th percentile of the round-trip latency (ms), NaN before any reply."""
        data = list(self.rtt_ms)
        return float(np.percentile(data, q)) if data else float("nan")

    def line(self) -> str:
        return (
            f"{self.fps():5.1f} fps  rtt p50 {self.latency(50):6.1f} ms  "
            f"p95 {self.latency(95):6.1f} ms  sent {self.sent}  relit {self.relit}  "
            f"dropped {self.dropped}  errors {self.errors}  skipped {self.skipped}"
        )


class _Mailbox:
    """One slot holding the newest captured frame; a newer one replaces an untaken one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: CapturedFrame | None = None
        self.replaced = 0

    def put(self, item: CapturedFrame) -> None:
        with self._cond:
            if self._item is not None:
                self.replaced += 1
            self._item = item
            self._cond.notify_all()

    def take(self, timeout: float) -> CapturedFrame | None:
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item


class StreamClient:
    """Streams stereo frames to the service and hands relit frames to a sink.

    url : the stream endpoint, e.g. ``ws://127.0.0.1:8000/ws/stream``.
    source : the stereo capture (its frames are (h, w, 3) uint8 RGB, undistorted by
        `undistort` if given). poses : camera poses by capture time, one camera per view name.
    hello : what to say (rig name or inline views, codec, frames in flight, token).
    Use as a context manager: `with StreamClient(...) as c: c.wait(frames=100)`.
    """

    def __init__(
        self,
        url: str,
        source: StereoFrameSource,
        poses: PoseSource,
        hello: p.Hello,
        sink: FrameSink,
        view_names: Sequence[str] = ("left", "right"),
        undistort: Sequence[Callable[[NDArray[np.uint8]], NDArray[np.uint8]]] | None = None,
        jpeg_quality: int = 90,
        max_frames: int | None = None,
    ) -> None:
        self.url = url
        self.source = source
        self.poses = poses
        self.hello = hello
        self.sink = sink
        self.view_names = tuple(view_names)
        self.undistort = list(undistort) if undistort else None
        self.jpeg_quality = jpeg_quality
        self.max_frames = max_frames
        self.stats = Stats()
        self._mailbox = _Mailbox()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._threads: list[threading.Thread] = []
        self._capture_error: BaseException | None = None
        self.welcome: p.Welcome | None = None

    # -- life cycle ------------------------------------------------------------------------

    def start(self) -> None:
        for target, name in (
            (self._capture_loop, "andon-capture"),
            (self._network_loop, "andon-net"),
        ):
            t = threading.Thread(target=target, name=name)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=10)
        self._threads.clear()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until `max_frames` relit frames arrived (or the client stopped); True if so."""
        return self._done.wait(timeout)

    def __enter__(self) -> StreamClient:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- capture thread --------------------------------------------------------------------

    def _capture_loop(self) -> None:
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        try:
            while not self._stop.is_set():
                try:
                    pair = self.source.latest(timeout=0.5)
                except TimeoutError:
                    continue
                images = [pair.left.image, pair.right.image]
                if self.undistort is not None:
                    images = [u(im) for u, im in zip(self.undistort, images, strict=True)]
                jpegs = []
                for im in images:
                    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(im, cv2.COLOR_RGB2BGR), params)
                    if not ok:
                        raise RuntimeError("JPEG encoding failed")
                    jpegs.append(buf.tobytes())
                self._mailbox.put(CapturedFrame(pair.capture_time, tuple(jpegs)))
        except BaseException as exc:  # surfaced by the network thread and `andon client`
            self._capture_error = exc
            self.stats.last_error = f"capture: {exc}"
            self._stop.set()
            self._done.set()

    # -- network thread --------------------------------------------------------------------

    def _network_loop(self) -> None:
        asyncio.run(self._run())

    async def _run(self) -> None:
        import websockets

        backoff = BACKOFF_INITIAL_S
        while not self._stop.is_set():
            try:
                # JPEGs do not deflate: offering per-message compression would only cost CPU
                async with websockets.connect(
                    self.url, max_size=64 * 2**20, compression=None
                ) as ws:
                    backoff = BACKOFF_INITIAL_S
                    await self._session(ws)
            except (OSError, websockets.WebSocketException, p.ProtocolError) as exc:
                self.stats.last_error = f"{type(exc).__name__}: {exc}"
                log.warning("stream: %s; reconnecting in %.1f s", exc, backoff)
            if self._stop.is_set() or self._done.is_set():
                break
            self.stats.reconnects += 1
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, BACKOFF_MAX_S)

    async def _session(self, ws: Any) -> None:
        await ws.send(p.encode(self.hello))
        welcome = p.decode(await asyncio.wait_for(ws.recv(), timeout=30))
        if isinstance(welcome, p.Error):
            raise p.ProtocolError(welcome.code, welcome.message, welcome.field)
        if not isinstance(welcome, p.Welcome):
            raise p.ProtocolError(p.BAD_MESSAGE, f"expected welcome, got {welcome.TYPE}")
        self.welcome = welcome
        in_flight: dict[int, tuple[float, tuple[Pose, ...]]] = {}
        window = asyncio.Semaphore(welcome.max_in_flight)
        seq = 0

        async def sender() -> None:
            nonlocal seq
            loop = asyncio.get_running_loop()
            while not self._stop.is_set():
                await window.acquire()
                frame = None
                while frame is None and not self._stop.is_set():
                    frame = await loop.run_in_executor(None, self._mailbox.take, 0.2)
                if frame is None:
                    window.release()
                    return
                poses = tuple(self.poses.pose_at(frame.capture_time, n) for n in self.view_names)
                views = tuple(
                    p.FrameView(n, pose, jpeg)
                    for n, pose, jpeg in zip(self.view_names, poses, frame.jpegs, strict=True)
                )
                in_flight[seq] = (time.monotonic(), poses)
                await ws.send(p.encode(p.Frame(seq, frame.capture_time, views)))
                self.stats.sent += 1
                seq += 1

        async def receiver() -> None:
            loop = asyncio.get_running_loop()
            async for raw in ws:
                msg = p.decode(raw)
                if isinstance(msg, p.Relit):
                    sent = in_flight.pop(msg.seq, None)
                    window.release()
                    if sent is None:
                        continue
                    images = await loop.run_in_executor(None, _decode_all, msg.views)
                    rtt = (time.monotonic() - sent[0]) * 1e3
                    self.stats.rtt_ms.append(rtt)
                    self.stats.relit += 1
                    self.stats.relit_times.append(time.monotonic())
                    relit = RelitFrame(
                        msg.seq,
                        msg.capture_time,
                        msg.state_version,
                        tuple(v.name for v in msg.views),
                        images,
                        sent[1],
                        rtt,
                        msg.timings,
                    )
                    await loop.run_in_executor(None, self.sink.show, relit)
                    if self.max_frames is not None and self.stats.relit >= self.max_frames:
                        self._done.set()
                        self._stop.set()
                        return
                elif isinstance(msg, p.Dropped):
                    if in_flight.pop(msg.seq, None) is not None:
                        window.release()
                    self.stats.dropped += 1
                elif isinstance(msg, p.Error):
                    self.stats.errors += 1
                    self.stats.last_error = f"{msg.code}: {msg.message}"
                    if msg.seq is not None and in_flight.pop(msg.seq, None) is not None:
                        window.release()
                if self._stop.is_set():
                    return

        tasks = [asyncio.create_task(sender()), asyncio.create_task(receiver())]
        stop_watch = asyncio.create_task(self._watch_stop())
        done, pending = await asyncio.wait(
            [*tasks, stop_watch], return_when=asyncio.FIRST_COMPLETED
        )
        for t in pending:
            t.cancel()
        await asyncio.gather(*pending, return_exceptions=True)
        for t in done:
            if t is not stop_watch and t.exception() is not None:
                raise t.exception()  # type: ignore[misc]
        self.stats.skipped = self._mailbox.replaced

    async def _watch_stop(self) -> None:
        while not self._stop.is_set():
            await asyncio.sleep(0.05)


def _decode_all(views: Sequence[p.RelitImage]) -> tuple[NDArray[np.uint8], ...]:
    out = []
    for v in views:
        img = cv2.imdecode(np.frombuffer(v.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise p.ProtocolError(p.BAD_JPEG, "the relit JPEG does not decode", v.name)
        out.append(np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8))
    return tuple(out)


class CallbackSink:
    """Hands each relit frame to a function (tests, custom displays)."""

    def __init__(self, fn: Callable[[RelitFrame], None]) -> None:
        self.fn = fn

    def show(self, relit: RelitFrame) -> None:
        self.fn(relit)

    def close(self) -> None:
        pass


class VideoSink:
    """Records the relit views side by side to a video file (OpenCV's writer)."""

    def __init__(self, path: str, fps: float = 30.0) -> None:
        self.path = path
        self.fps = fps
        self._writer: Any = None

    def show(self, relit: RelitFrame) -> None:
        frame = cv2.cvtColor(np.concatenate(relit.images, axis=1), cv2.COLOR_RGB2BGR)
        if self._writer is None:
            h, w = frame.shape[:2]
            self._writer = cv2.VideoWriter(
                self.path, cv2.VideoWriter.fourcc(*"MJPG"), self.fps, (w, h)
            )
            if not self._writer.isOpened():
                raise OSError(f"{self.path}: cannot open a video writer")
        self._writer.write(np.ascontiguousarray(frame))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


class PygameSink:
    """Shows the relit views side by side, full screen on `display` (pygame/SDL; runs with
    SDL_VIDEODRIVER=dummy where there is no screen). Call `show` from one thread only."""

    def __init__(
        self, display: int = 0, fullscreen: bool = True, stats: Stats | None = None
    ) -> None:
        self.display = display
        self.fullscreen = fullscreen
        self.stats = stats
        self._screen: Any = None
        self.frames_shown = 0

    def show(self, relit: RelitFrame) -> None:
        import pygame

        frame = np.concatenate(relit.images, axis=1)
        h, w = frame.shape[:2]
        if self._screen is None:
            pygame.display.init()
            flags = pygame.FULLSCREEN if self.fullscreen else 0
            self._screen = pygame.display.set_mode((w, h), flags, display=self.display)
            pygame.display.set_caption("andon")
        pygame.event.pump()
        surf = pygame.image.frombuffer(np.ascontiguousarray(frame).tobytes(), (w, h), "RGB")
        if surf.get_size() != self._screen.get_size():
            surf = pygame.transform.smoothscale(surf, self._screen.get_size())
        self._screen.blit(surf, (0, 0))
        pygame.display.flip()
        self.frames_shown += 1

    def close(self) -> None:
        if self._screen is not None:
            import pygame

            pygame.display.quit()
            self._screen = None
