"""The engine owner thread: the one thread that holds the renderer (and with it, once the GL
back end lands, the GL context).

Frames of every session go through one bounded queue; a full queue refuses a frame (the
session tells its client "dropped: busy") instead of growing. Scene activations and calls
(illuminance probes, previews) go through a second small queue; activations run before
anything else, and calls alternate with frames so an operator's page is never starved by
streaming HMDs. Each frame is rendered against one immutable lighting-state snapshot taken
when its render starts; the result names that snapshot's version. A frame that fails
inside the renderer (not on its own input) has the scene's renderer opened afresh, at most
once in REOPEN_MIN_S, so that what the engine keeps between frames starts clean.

Nothing here is called on the event loop except the non-blocking `submit_*` methods, which
return `concurrent.futures.Future` objects to be awaited with `asyncio.wrap_future`.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import SceneBundle, load_bundle
from andon.engine.errors import InputError
from andon.engine.lighting import LightingState
from andon.engine.reference import ReferenceRelighter, View
from andon.engine.renderer import Renderer, RendererKind, open_renderer

log = logging.getLogger("andon.server")

T = TypeVar("T")
RendererFactory = Callable[[SceneBundle], Renderer]

# After an internal error in the renderer (not one of the frame's input) the active scene's
# renderer is opened afresh, at most once in this many seconds: what it keeps between
# frames may hold a half-made update, and a state it cannot render at all must not make
# every frame pay for opening another.
REOPEN_MIN_S = 10.0


class SceneChanged(Exception):
    """The frame was queued for a scene that is no longer active."""


class NoScene(Exception):
    """No scene is active yet."""


@dataclass
class EngineScene:
    """The active scene as the worker thread holds it (use only on that thread)."""

    scene_id: str
    bundle: SceneBundle
    renderer: Renderer
    generation: int
    cache: dict[Any, Any] = field(default_factory=dict)
    _reference: ReferenceRelighter | None = None

    def reference(self) -> ReferenceRelighter:
        """The float64 reference relighter of this scene (made on first use): the
        photometric read-outs use it whatever the renderer is."""
        if self._reference is None:
            self._reference = ReferenceRelighter(self.bundle)
        return self._reference


@dataclass(frozen=True)
class RenderResult:
    """images : relit (h, w, 3) uint8 RGB per view; state_version : the snapshot's version;
    queue_ms, render_ms : time waited in the queue and spent rendering."""

    images: list[NDArray[np.uint8]]
    state_version: int
    queue_ms: float
    render_ms: float


@dataclass
class FrameJob:
    """One frame to relight. exposures : per view, relative to the calibration exposure;
    capture_time : the client's, seconds; names : the views' names."""

    session_id: str
    seq: int
    views: Sequence[View]
    exposures: Sequence[float | None]
    generation: int
    capture_time: float = 0.0
    names: Sequence[str] = ()
    future: Future[RenderResult] = field(default_factory=Future)
    enqueued: float = field(default_factory=time.perf_counter)


@dataclass
class _Call:
    fn: Callable[[EngineScene], Any]
    future: Future[Any]
    needs_scene: bool = True


class EngineWorker:
    """The engine owner thread. Use as a context manager (or start()/stop())."""

    def __init__(
        self,
        state_source: Callable[[], LightingState],
        renderer_kind: RendererKind = "auto",
        renderer_factory: RendererFactory | None = None,
        frame_queue_size: int = 8,
    ) -> None:
        self._state_source = state_source
        self._factory = renderer_factory or (lambda b: open_renderer(b, renderer_kind))
        self._frames: deque[FrameJob] = deque()
        self._frame_limit = frame_queue_size
        self._control: deque[_Call] = deque()
        self._calls: deque[_Call] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._scene: EngineScene | None = None
        self._generation = 0
        self._prefer_call = False
        self.renderer_name = "none"
        self.scene_id: str | None = None
        self.frames_rendered = 0
        self.renderers_reopened = 0
        self._reopened_at = -REOPEN_MIN_S

    # -- life --------------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="andon-engine", daemon=False)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """Finish the job in hand, fail the queued ones, close the renderer and join."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> EngineWorker:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def generation(self) -> int:
        """Bumped by every activation; frames carry the one they were accepted under."""
        return self._generation

    @property
    def queued_frames(self) -> int:
        """Frames waiting for the engine (withdrawn ones not counted)."""
        return sum(1 for j in list(self._frames) if not j.future.cancelled())

    # -- submitting (any thread, never blocks) -----------------------------------------------

    def submit_frame(self, job: FrameJob) -> bool:
        """Queue a frame; False (nothing queued) when the shared frame queue is full."""
        with self._cond:
            if len(self._frames) >= self._frame_limit:  # withdrawn frames hold no place
                live = [j for j in self._frames if not j.future.cancelled()]
                self._frames = deque(live)
            if self._stopping or len(self._frames) >= self._frame_limit:
                return False
            self._frames.append(job)
            self._cond.notify()
        return True

    def call(self, fn: Callable[[EngineScene], T]) -> Future[T]:
        """Run `fn(active scene)` on the engine thread (probes, previews)."""
        return self._push(self._calls, _Call(fn, Future()))

    def activate(self, scene_id: str, path: Path) -> Future[EngineScene]:
        """Load the bundle at `path`, open a renderer for it on the engine thread and make it
        the active scene (the previous renderer is closed). Fails with the bundle's
        InputError, leaving the previous scene active."""

        def run(_: EngineScene | None) -> EngineScene:
            bundle = load_bundle(path)
            renderer = self._factory(bundle)
            old = self._scene
            self._generation += 1
            self._scene = EngineScene(scene_id, bundle, renderer, self._generation)
            self.renderer_name = renderer.name
            self.scene_id = scene_id
            if old is not None:
                old.renderer.close()
            log.info("scene %s active, renderer %s", scene_id, renderer.name)
            return self._scene

        return self._push(self._control, _Call(run, Future(), needs_scene=False))

    def _push(self, q: deque[_Call], call: _Call) -> Future[Any]:
        with self._cond:
            if self._stopping:
                call.future.set_exception(RuntimeError("the engine is stopping"))
                return call.future
            q.append(call)
            self._cond.notify()
        return call.future

    # -- the thread --------------------------------------------------------------------------

    def _next(self) -> FrameJob | _Call | None:
        with self._cond:
            while not (self._stopping or self._frames or self._control or self._calls):
                self._cond.wait()
            if self._stopping:
                return None
            if self._control:
                return self._control.popleft()
            if self._calls and (self._prefer_call or not self._frames):
                self._prefer_call = False
                return self._calls.popleft()
            self._prefer_call = True
            return self._frames.popleft()

    def _run(self) -> None:
        try:
            while (job := self._next()) is not None:
                if isinstance(job, FrameJob):
                    self._render(job)
                else:
                    self._call(job)
        finally:
            with self._cond:
                pending: list[FrameJob | _Call] = [*self._frames, *self._control, *self._calls]
                self._frames.clear()
                self._control.clear()
                self._calls.clear()
            for p in pending:
                if p.future.set_running_or_notify_cancel():
                    p.future.set_exception(RuntimeError("the engine stopped"))
            if self._scene is not None:
                self._scene.renderer.close()
                self._scene = None

    def _call(self, call: _Call) -> None:
        if not call.future.set_running_or_notify_cancel():
            return
        try:
            if call.needs_scene and self._scene is None:
                raise NoScene("no scene is active")
            call.future.set_result(call.fn(self._scene))  # type: ignore[arg-type]
        except BaseException as exc:
            call.future.set_exception(exc)

    def _render(self, job: FrameJob) -> None:
        if not job.future.set_running_or_notify_cancel():
            return  # superseded while queued; the session already said so
        started = time.perf_counter()
        try:
            scene = self._scene
            if scene is None:
                raise NoScene("no scene is active")
            if job.generation != scene.generation:
                raise SceneChanged(f"scene changed to {scene.scene_id}")
            state = self._state_source()
            # the engine reads each view's pixels back at that view's exposure (View.exposure)
            views = [
                dataclasses.replace(v, exposure=e) if e not in (None, 1.0) else v
                for v, e in zip(job.views, job.exposures, strict=True)
            ]
            images = scene.renderer.relight(views, state)
            done = time.perf_counter()
            self.frames_rendered += 1
            job.future.set_result(
                RenderResult(
                    list(images),
                    state.version,
                    (started - job.enqueued) * 1e3,
                    (done - started) * 1e3,
                )
            )
        except BaseException as exc:
            job.future.set_exception(exc)
            if isinstance(exc, Exception) and not isinstance(
                exc, InputError | NoScene | SceneChanged
            ):
                self._reopen(exc)

    def _reopen(self, exc: Exception) -> None:
        """Replace the active scene's renderer by a fresh one after the internal error `exc`
        (REOPEN_MIN_S); the old one is closed. Where opening fails the old one stays."""
        scene = self._scene
        now = time.monotonic()
        if scene is None or now - self._reopened_at < REOPEN_MIN_S:
            return
        self._reopened_at = now
        try:
            renderer = self._factory(scene.bundle)
        except Exception:
            log.exception("reopening the renderer of scene %s failed", scene.scene_id)
            return
        old, scene.renderer = scene.renderer, renderer
        self.renderers_reopened += 1
        log.warning(
            "renderer of scene %s reopened after an internal error: %r", scene.scene_id, exc
        )
        try:
            old.close()
        except Exception:
            log.exception("closing the failed renderer of scene %s", scene.scene_id)
