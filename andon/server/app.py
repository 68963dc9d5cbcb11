"""The app factory: `create_app(settings)` assembles the routers; its lifespan opens the
store, starts the engine thread and the JPEG thread pool, activates the scene, follows a
shared store's change feed (cluster.py), and on exit closes every session and stops them in
reverse order.

Start-up scene: ``settings.scene`` when given (imported into the store as the scene id
named after its folder, replacing an older import unless its files are the same, and
activated with the state it had); else the store's active scene (with a shared store: the
one the other nodes serve, joined as it is); else the embedded demo, built into
``<data_dir>/demo`` once (with a shared store, in a private folder first).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Receive, Scope, Send

from andon.engine.errors import InputError
from andon.server import (
    control,
    routes_health,
    routes_presets,
    routes_preview,
    routes_scenes,
    routes_state,
    stream,
)
from andon.server.bundles import UploadError, UploadLimits
from andon.server.cluster import Follower, StoreHealth
from andon.server.control import ControlHub
from andon.server.live import LiveState
from andon.server.metrics import Metrics
from andon.server.scenes import import_folder_sync, slug
from andon.server.security import Guard
from andon.server.services import Services
from andon.server.sessions import CLOSE_SCENE_CHANGED, CLOSE_SHUTDOWN, SessionManager
from andon.server.settings import Settings
from andon.server.state import EditError
from andon.server.store import Store, StoreError, StoreUnavailable, open_store
from andon.server.worker import EngineWorker, RendererFactory

log = logging.getLogger("andon.server")
STATIC = Path(__file__).with_name("static")
UPLOAD_PATHS = ("/api/scenes",)


class BodyLimit:
    """Refuse request bodies declared larger than the limit (413) before reading them:
    uploads get `max_upload_bytes`, everything else `max_control_bytes`. Uploads without a
    length are counted as they stream (scenes.py)."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in ("POST", "PUT", "PATCH"):
            path: str = scope["path"]
            limit = (
                self.settings.max_upload_bytes
                if path.startswith(UPLOAD_PATHS)
                else self.settings.max_control_bytes
            )
            headers = dict(scope["headers"])
            length = headers.get(b"content-length")
            if length is not None and length.isdigit() and int(length) > limit:
                response = JSONResponse(
                    {
                        "detail": f"expected a request body of at most {limit} bytes, got "
                        f"{int(length)}",
                        "code": "too_large",
                        "field": None,
                    },
                    status_code=413,
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _error(status: int, code: str, message: str, field: str | None, **extra: Any) -> JSONResponse:
    return JSONResponse(
        {"detail": message, "code": code, "field": field, **extra}, status_code=status
    )


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(EditError)
    async def edit_error(_: Request, exc: EditError) -> JSONResponse:
        return _error(
            exc.status, exc.code, exc.message, exc.field, current_version=exc.current_version
        )

    @app.exception_handler(UploadError)
    async def upload_error(_: Request, exc: UploadError) -> JSONResponse:
        return _error(exc.status, "upload_refused", exc.message, exc.field)

    @app.exception_handler(InputError)
    async def input_error(_: Request, exc: InputError) -> JSONResponse:
        return _error(422, "invalid", exc.message, exc.where)

    @app.exception_handler(StoreError)
    async def store_error(_: Request, exc: StoreError) -> JSONResponse:
        return _error(409, "conflict", str(exc), None)

    @app.exception_handler(StoreUnavailable)
    async def store_unavailable(request: Request, exc: StoreUnavailable) -> JSONResponse:
        svc = getattr(request.app.state, "services", None)
        if svc is not None:
            svc.live.health.fail(exc.reason)
        message = f"{exc}: nothing was changed; try again once the store answers"
        if exc.unsure:
            message = f"{exc}: the store may or may not have applied this change"
        return _error(503, "store_unavailable", message, "store")

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {}
        loc = ".".join(str(x) for x in first.get("loc", ()) if x != "body")
        msgs = "; ".join(
            f"{'.'.join(str(x) for x in e.get('loc', ()) if x != 'body')}: {e.get('msg')}"
            for e in errors
        )
        return _error(422, "invalid", msgs, loc or None)


async def _startup_scene(svc: Services) -> None:
    s = svc.settings
    store, live = svc.store, svc.live
    if s.scene is not None:
        path = s.scene.parent if s.scene.is_file() else s.scene
        scene_id = slug(path.name)
        before = await asyncio.to_thread(store.get_scene, scene_id)
        record = await asyncio.to_thread(import_folder_sync, store, s.scene, scene_id, svc.limits)
        # other nodes must reload a scene whose files this import replaced: a new version
        replaced = before is not None and record.created_at != before.created_at
        await live.activate(scene_id, restore=not (store.shared and replaced))
        return
    active = await asyncio.to_thread(store.active_scene)
    if active is not None and await asyncio.to_thread(store.get_scene, active) is not None:
        try:
            await live.activate(active, restore=True)
            return
        except InputError as exc:
            log.error("the stored active scene %s does not load (%s); using the demo", active, exc)
    await asyncio.to_thread(_import_demo, store, s.data_dir, svc.limits)
    await live.activate("demo", restore=True)


def _import_demo(store: Store, data_dir: Path, limits: UploadLimits) -> None:
    """Put the embedded demo scene into the store unless it is there. With a shared store
    the demo is built in a private folder (nodes starting together never write one folder)."""
    import shutil

    from andon.engine.demo import build_demo

    if store.get_scene("demo") is not None:
        return
    if not store.shared:
        demo = data_dir / "demo"
        if not (demo / "scene.json").is_file():
            build_demo(demo)
        import_folder_sync(store, demo, "demo", limits)
        return
    private = store.staging_dir()
    try:
        build_demo(private / "demo")
        if store.get_scene("demo") is None:
            import_folder_sync(store, private / "demo", "demo", limits)
    finally:
        shutil.rmtree(private, ignore_errors=True)


def websocket_options(settings: Settings) -> dict[str, Any]:
    """The WebSocket options of every uvicorn that serves the app (`uvicorn.Config`
    keywords): the sans-I/O implementation, messages up to two frames of the configured
    size, and no per-message compression — the frames are JPEGs, which deflate shrinks by
    ≈ 4 % for ≈ 5 ms of CPU each (≈ 7 % of an end-to-end run's CPU: docs/benchmarks.md)."""
    return {
        "ws": "websockets-sansio",
        "ws_max_size": 2 * settings.max_frame_bytes + (1 << 20),
        "ws_per_message_deflate": False,
    }


def create_app(settings: Settings, *, renderer_factory: RendererFactory | None = None) -> FastAPI:
    """The service's ASGI app. Nothing starts until its lifespan runs. `renderer_factory`
    replaces `open_renderer` (tests: a renderer with controlled timing)."""
    guard = Guard(settings)
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        note = settings.binding_note()
        if note:
            log.warning(note)
        store = await asyncio.to_thread(open_store, settings)
        health = StoreHealth(metrics, store.describe())
        pool = ThreadPoolExecutor(settings.jpeg_threads, thread_name_prefix="andon-jpeg")
        holder: dict[str, LiveState] = {}
        worker = EngineWorker(
            lambda: holder["live"].render_state,
            settings.renderer,  # type: ignore[arg-type]
            renderer_factory,
            settings.frame_queue_size,
        )
        live = LiveState(store, worker, metrics, settings.fade_step_s, health)
        follower = Follower(
            store, live, health, settings.store_ping_s, settings.store_backoff_max_s
        )
        holder["live"] = live
        hub = ControlHub()
        sessions = SessionManager(metrics, hub.publish)
        limits = UploadLimits(
            settings.max_upload_bytes,
            settings.max_unpacked_bytes,
            settings.max_upload_files,
            settings.max_compression_ratio,
        )
        svc = Services(settings, store, worker, live, hub, sessions, metrics, pool, guard, limits)
        hub.services = svc
        svc.loop = asyncio.get_running_loop()
        app.state.services = svc
        closing: set[asyncio.Task[None]] = set()

        def on_event(event: dict[str, Any]) -> None:
            hub.publish(event)
            if event.get("type") == "scene":
                svc.observer = None
                task = asyncio.create_task(
                    sessions.close_all(CLOSE_SCENE_CHANGED, "scene changed: reconnect")
                )
                closing.add(task)
                task.add_done_callback(closing.discard)

        live.listen(on_event)
        worker.start()
        try:
            await _startup_scene(svc)
            if store.shared:
                follower.start()
            log.info(
                "andon serving scene %s with the %s renderer (store %s)",
                live.scene_id,
                worker.renderer_name,
                store.describe(),
            )
            yield
        finally:
            await follower.stop()
            async with live._lock:
                live._stop_fade()
            await sessions.close_all(CLOSE_SHUTDOWN, "server shutting down")
            await hub.close_all()
            await asyncio.gather(*closing, return_exceptions=True)
            await asyncio.to_thread(worker.stop)
            await asyncio.to_thread(pool.shutdown, True)
            await asyncio.to_thread(store.close)

    app = FastAPI(
        title="andon relighting service",
        version="1",
        description="Real-time relighting for video see-through MR: stream, control, scenes.",
        lifespan=lifespan,
    )
    app.state.guard = guard
    app.state.settings = settings
    _install_error_handlers(app)
    for module in (routes_health, routes_state, routes_presets, routes_scenes, routes_preview):
        app.include_router(module.router)
    app.include_router(stream.router)
    app.include_router(control.router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["Authorization", "X-Andon-Token", "X-Andon-Client", "Content-Type"],
        )
    app.add_middleware(BodyLimit, settings=settings)
    return app
