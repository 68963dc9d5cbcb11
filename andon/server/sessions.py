"""Stream sessions: one per connected HMD or observer camera.

A session reads its client's messages in order, decodes JPEGs in the thread pool, and
admits frames under its in-flight limit (accepted but not yet answered). Latest frame
wins: when the limit is reached, the session's oldest frame still waiting in the engine
queue is withdrawn ("dropped: superseded") to make room; when every frame in flight is
already rendering, the new frame waits in a one-frame slot, where a newer one replaces
it. Replies go through the session's own bounded outbox and sender task. Every bad
message gets an error reply and the session goes on; more than `max_bad_messages` within
`bad_window_s` closes this session only (close code 1008).
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from starlette.websockets import WebSocket, WebSocketDisconnect

from andon import protocol as p
from andon.engine.reference import View
from andon.server.metrics import Metrics
from andon.server.outbox import Outbox, OutItem
from andon.server.settings import Settings
from andon.server.worker import EngineWorker, FrameJob, NoScene, RenderResult, SceneChanged

log = logging.getLogger("andon.server")

CLOSE_FLOOD = 1008
CLOSE_SCENE_CHANGED = 4001
CLOSE_SHUTDOWN = 1001


def decode_jpeg(data: bytes, spec: p.ViewSpec, where: str) -> NDArray[np.uint8]:
    """(h, w, 3) uint8 RGB of a JPEG, checked against the view's size (thread pool)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise p.ProtocolError(
            p.BAD_JPEG,
            f"expected a decodable JPEG, got {len(data)} bytes that do not decode",
            where,
        )
    h, w = img.shape[:2]
    if (w, h) != (spec.width, spec.height):
        raise p.ProtocolError(
            p.BAD_JPEG,
            f"expected a {spec.width}x{spec.height} image for view {spec.name!r}, got {w}x{h}",
            where,
        )
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def encode_jpeg(image: NDArray[np.uint8], quality: int) -> bytes:
    """JPEG bytes of an (h, w, 3) uint8 RGB image (thread pool)."""
    import cv2

    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf.tobytes())


@dataclass
class LastFrame:
    """The newest captured and relit frame of a session (previews, read-outs)."""

    seq: int
    views: list[View]
    exposures: list[float | None]
    relit: dict[str, bytes]
    state_version: int


def _release(done: asyncio.Future[None]) -> None:
    if not done.done():
        done.set_result(None)


class StreamSession:
    """One stream client (see the module docstring)."""

    def __init__(
        self,
        websocket: WebSocket,
        hello: p.Hello,
        views: tuple[p.ViewSpec, ...],
        *,
        settings: Settings,
        worker: EngineWorker,
        pool: Executor,
        metrics: Metrics,
        scene_id: str,
    ) -> None:
        self.id = uuid.uuid4().hex[:12]
        self.ws = websocket
        self.role = hello.role
        self.views = views
        self.spec = {v.name: v for v in views}
        self.intrinsics = {v.name: v.intrinsics() for v in views}
        self.quality = hello.codec.jpeg_quality
        self.max_in_flight = min(hello.max_in_flight, settings.max_in_flight)
        self.settings = settings
        self.worker = worker
        self.pool = pool
        self.metrics = metrics
        self.scene_id = scene_id
        self.started = time.time()
        self.in_flight: dict[int, FrameJob] = {}
        self._reply_tail: asyncio.Future[None] | None = None  # set when the last reply is out
        self.waiting: tuple[FrameJob, float] | None = None
        self.outbox = Outbox(settings.outbox_size, self._shrink)
        self._tasks: set[asyncio.Task[None]] = set()
        self._bad: deque[float] = deque()
        self._sender: asyncio.Task[None] | None = None
        self.last: LastFrame | None = None
        self.frames_in = 0
        self.frames_out = 0
        self.dropped = 0
        self.closed = False
        self.close_reason = "normal"

    def info(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "role": self.role,
            "views": [v.name for v in self.views],
            "sizes": {v.name: [v.width, v.height] for v in self.views},
            "since": self.started,
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "dropped": self.dropped,
            "last_seq": None if self.last is None else self.last.seq,
        }

    # -- sending -----------------------------------------------------------------------------

    def _shrink(self, item: OutItem) -> OutItem:
        assert item.seq is not None
        self.dropped += 1
        self.metrics.frames_dropped.labels(p.SLOW_CLIENT).inc()
        return OutItem(p.encode(p.Dropped(item.seq, p.SLOW_CLIENT)), "dropped", seq=item.seq)

    def send(self, message: p.Message, kind: str = "message", seq: int | None = None) -> None:
        self.outbox.put(OutItem(p.encode(message), kind, seq=seq))

    async def _send_loop(self) -> None:
        try:
            while True:
                item = await self.outbox.get()
                if isinstance(item.data, bytes):
                    await self.ws.send_bytes(item.data)
                else:
                    await self.ws.send_text(item.data)
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass  # the client went away; the receive loop notices and ends the session
        except asyncio.CancelledError:
            raise

    def start(self) -> None:
        self._sender = asyncio.create_task(self._send_loop(), name=f"send-{self.id}")

    def drop(self, seq: int, reason: str) -> None:
        self.dropped += 1
        self.metrics.frames_dropped.labels(reason).inc()
        self.send(p.Dropped(seq, reason), "dropped", seq)

    # -- bad messages ------------------------------------------------------------------------

    def bad(self, exc: p.ProtocolError, seq: int | None = None) -> bool:
        """Answer a bad message; True when the flood limit is passed (close the session)."""
        self.metrics.bad_messages.labels(exc.code).inc()
        self.send(p.Error.of(exc, seq))
        now = time.monotonic()
        self._bad.append(now)
        while self._bad and now - self._bad[0] > self.settings.bad_window_s:
            self._bad.popleft()
        return len(self._bad) > self.settings.max_bad_messages

    # -- frames ------------------------------------------------------------------------------

    def _decode_all(self, frame: p.Frame) -> list[View]:
        out = []
        for i, fv in enumerate(frame.views):
            spec = self.spec[fv.name]
            img = decode_jpeg(fv.jpeg, spec, f"views[{i}].jpeg")
            out.append(View(img, self.intrinsics[fv.name], fv.pose))
        return out

    async def on_frame(self, frame: p.Frame) -> None:
        """Validate against the rig, decode, admit (raises ProtocolError for bad frames)."""
        self.frames_in += 1
        self.metrics.frames_received.labels(self.role).inc()
        names = [v.name for v in frame.views]
        if sorted(names) != sorted(self.spec):
            raise p.ProtocolError(
                p.VIEW_MISMATCH,
                f"expected {len(self.spec)} views named {sorted(self.spec)}, "
                f"got {len(names)}: {names}",
                "views",
            )
        t0 = time.perf_counter()
        loop = asyncio.get_running_loop()
        views = await loop.run_in_executor(self.pool, self._decode_all, frame)
        decode_ms = (time.perf_counter() - t0) * 1e3
        self.metrics.observe_ms("decode", decode_ms)
        job = FrameJob(
            self.id,
            frame.seq,
            views,
            [fv.exposure for fv in frame.views],
            self.worker.generation,
            capture_time=frame.capture_time,
            names=tuple(names),
        )
        self._admit(job, decode_ms)

    def _admit(self, job: FrameJob, decode_ms: float) -> None:
        if len(self.in_flight) >= self.max_in_flight:
            for seq, old in list(self.in_flight.items()):  # oldest first
                if old.future.cancel():
                    del self.in_flight[seq]
                    self.drop(seq, p.SUPERSEDED)
                    break
            else:  # every frame in flight is rendering: wait in the one-frame slot
                if self.waiting is not None:
                    self.drop(self.waiting[0].seq, p.SUPERSEDED)
                self.waiting = (job, decode_ms)
                return
        self._submit(job, decode_ms)

    def _submit(self, job: FrameJob, decode_ms: float) -> None:
        job.generation = self.worker.generation
        if not self.worker.submit_frame(job):
            self.drop(job.seq, p.BUSY)
            return
        self.metrics.frame_queue_depth.set(self.worker.queued_frames)
        self.in_flight[job.seq] = job
        # replies leave in the order the frames were submitted: each waits for the one before
        # (encodes run side by side in the pool and may finish out of order)
        previous, done = self._reply_tail, asyncio.get_running_loop().create_future()
        self._reply_tail = done
        task = asyncio.create_task(
            self._finish(job, decode_ms, previous, done), name=f"frame-{self.id}-{job.seq}"
        )
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        # a task cancelled before it ran never reaches its `finally`: release the next reply
        task.add_done_callback(lambda _t: _release(done))

    async def _finish(
        self,
        job: FrameJob,
        decode_ms: float,
        previous: asyncio.Future[None] | None,
        done: asyncio.Future[None],
    ) -> None:
        try:
            try:
                result: RenderResult = await asyncio.wrap_future(job.future)
            except asyncio.CancelledError:
                if job.future.cancelled():
                    return  # superseded: already answered with a dropped notice
                raise
            except SceneChanged:
                self.drop(job.seq, p.SCENE_CHANGED)
                return
            except NoScene as exc:
                self.send(p.Error(p.NOT_READY, str(exc), None, job.seq))
                return
            except Exception as exc:
                log.warning("render of %s/%d failed: %s", self.id, job.seq, exc)
                self.metrics.bad_messages.labels(p.RENDER_FAILED).inc()
                self.send(p.Error(p.RENDER_FAILED, f"rendering failed: {exc}", None, job.seq))
                return
            t0 = time.perf_counter()
            loop = asyncio.get_running_loop()
            jpegs = await loop.run_in_executor(
                self.pool, lambda: [encode_jpeg(im, self.quality) for im in result.images]
            )
            encode_ms = (time.perf_counter() - t0) * 1e3
            names = job.names
            timings = p.Timings(decode_ms, result.queue_ms, result.render_ms, encode_ms)
            relit = p.Relit(
                job.seq,
                job.capture_time,
                result.state_version,
                tuple(p.RelitImage(n, j) for n, j in zip(names, jpegs, strict=True)),
                timings,
            )
            for stage, ms in (
                ("queue", result.queue_ms),
                ("render", result.render_ms),
                ("encode", encode_ms),
                ("total", decode_ms + result.queue_ms + result.render_ms + encode_ms),
            ):
                self.metrics.observe_ms(stage, ms)
            self.frames_out += 1
            self.metrics.frames_relit.labels(self.role).inc()
            self.last = LastFrame(
                job.seq,
                list(job.views),
                list(job.exposures),
                dict(zip(names, jpegs, strict=True)),
                result.state_version,
            )
            if previous is not None:
                await asyncio.shield(previous)
            self.send(relit, "relit", job.seq)
        finally:
            _release(done)
            self.in_flight.pop(job.seq, None)
            self.metrics.frame_queue_depth.set(self.worker.queued_frames)
            if (
                self.waiting is not None
                and len(self.in_flight) < self.max_in_flight
                and not self.closed
            ):
                waiting, ms = self.waiting
                self.waiting = None
                self._submit(waiting, ms)

    # -- the receive loop --------------------------------------------------------------------

    async def run(self) -> None:
        """Read messages until the client leaves or floods."""
        self.start()
        while True:
            try:
                msg = await self.ws.receive()
            except (WebSocketDisconnect, RuntimeError):
                return
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            if data is None:
                flood = self.bad(
                    p.ProtocolError(p.BAD_MESSAGE, "expected a binary msgpack message, got text")
                )
            elif len(data) > self.settings.max_frame_bytes:
                flood = self.bad(
                    p.ProtocolError(
                        p.TOO_LARGE,
                        f"expected a message of at most {self.settings.max_frame_bytes} bytes, "
                        f"got {len(data)}",
                    )
                )
            else:
                flood = await self._handle(data)
            if flood:
                self.close_reason = "flood"
                self.send(
                    p.Error(
                        p.BAD_MESSAGE,
                        f"more than {self.settings.max_bad_messages} bad messages within "
                        f"{self.settings.bad_window_s:g} s: closing this session",
                    )
                )
                await self.flush(1.0)
                await self.ws.close(CLOSE_FLOOD, "too many bad messages")
                return

    async def _handle(self, data: bytes) -> bool:
        try:
            message = p.decode(data)
        except p.ProtocolError as exc:
            return self.bad(exc, p.peek_seq(data))
        if not isinstance(message, p.Frame):
            return self.bad(
                p.ProtocolError(p.BAD_MESSAGE, f"expected a frame, got {message.TYPE}", "type")
            )
        try:
            await self.on_frame(message)
        except p.ProtocolError as exc:
            return self.bad(exc, message.seq)
        return False

    async def flush(self, timeout_s: float) -> None:
        """Wait (bounded) for the outbox to drain."""
        deadline = time.monotonic() + timeout_s
        while len(self.outbox) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)

    async def close(self) -> None:
        """Withdraw this session's queued frames and stop its tasks."""
        self.closed = True
        for job in list(self.in_flight.values()):
            job.future.cancel()
        self.waiting = None
        tasks = list(self._tasks)
        if self._sender is not None:
            tasks.append(self._sender)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self.outbox.close()


class SessionManager:
    """The open stream sessions; tells listeners when the list changes."""

    def __init__(self, metrics: Metrics, on_change: Callable[[dict[str, Any]], None]) -> None:
        self.metrics = metrics
        self.sessions: dict[str, StreamSession] = {}
        self._on_change = on_change

    def add(self, s: StreamSession) -> None:
        self.sessions[s.id] = s
        self.metrics.sessions.labels(s.role).inc()
        self._publish()

    def remove(self, s: StreamSession) -> None:
        if self.sessions.pop(s.id, None) is not None:
            self.metrics.sessions.labels(s.role).dec()
            self.metrics.sessions_closed.labels(s.close_reason).inc()
            self._publish()

    def list(self) -> list[dict[str, Any]]:
        return [s.info() for s in self.sessions.values()]

    def _publish(self) -> None:
        self._on_change({"type": "sessions", "sessions": self.list()})

    async def close_all(self, code: int, reason: str) -> None:
        for s in list(self.sessions.values()):
            s.close_reason = reason
            try:
                await asyncio.wait_for(s.ws.close(code, reason), 2.0)
            except Exception:
                pass
