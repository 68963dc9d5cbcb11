"""The stream endpoint, ``/ws/stream``: binary msgpack messages of `andon.protocol`.

The first message must be a hello; the answer is a welcome, then the session runs (see
`sessions.py`). A token (viewer or operator) comes in the URL, a header, or the hello.
"""

from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter
from starlette.websockets import WebSocket, WebSocketDisconnect

from andon import protocol as p
from andon.engine.errors import InputError
from andon.server.security import origin_refusal, token_refusal
from andon.server.services import Services, services_of
from andon.server.sessions import CLOSE_FLOOD, StreamSession

router = APIRouter()

CLOSE_UNAUTHORIZED = 4401
CLOSE_NOT_READY = 1013


def resolve_views(svc: Services, hello: p.Hello) -> tuple[p.ViewSpec, ...]:
    """The session's cameras: the named rig of the active scene, or the inline views."""
    if hello.rig is not None:
        scene = svc.live.scene
        if scene is None:
            raise p.ProtocolError(p.NOT_READY, "no scene is active yet", "rig")
        try:
            rig = scene.rig(hello.rig)
        except InputError as exc:
            raise p.ProtocolError(p.UNKNOWN_RIG, exc.message, "rig") from None
        views = tuple(
            p.ViewSpec(
                v.name,
                v.intrinsics.fx,
                v.intrinsics.fy,
                v.intrinsics.cx,
                v.intrinsics.cy,
                v.intrinsics.width,
                v.intrinsics.height,
            )
            for v in rig.views
        )
    else:
        views = hello.views
    if len(views) > svc.settings.max_views:
        raise p.ProtocolError(
            p.TOO_LARGE,
            f"expected at most {svc.settings.max_views} views, got {len(views)}",
            "views",
        )
    for i, v in enumerate(views):
        try:
            v.intrinsics()
        except InputError as exc:
            raise p.ProtocolError(p.BAD_FIELD, exc.message, f"views[{i}].intrinsics") from None
    return views


async def _send(ws: WebSocket, message: p.Message) -> None:
    await ws.send_bytes(p.encode(message))


async def _read_hello(
    ws: WebSocket, svc: Services
) -> tuple[p.Hello, tuple[p.ViewSpec, ...]] | None:
    """Wait (bounded) for a valid hello; errors for bad ones; None if the client left,
    flooded or timed out."""
    settings = svc.settings
    deadline = time.monotonic() + settings.hello_timeout_s
    bad = 0
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            await _send(
                ws,
                p.Error(
                    p.BAD_MESSAGE,
                    f"expected a hello within {settings.hello_timeout_s:g} s, got none",
                ),
            )
            await ws.close(CLOSE_FLOOD, "no hello")
            return None
        try:
            msg = await asyncio.wait_for(ws.receive(), remaining)
        except TimeoutError:
            continue
        except (WebSocketDisconnect, RuntimeError):
            return None
        if msg["type"] == "websocket.disconnect":
            return None
        data = msg.get("bytes")
        try:
            if data is None:
                raise p.ProtocolError(p.BAD_MESSAGE, "expected a binary msgpack message, got text")
            if len(data) > settings.max_frame_bytes:
                raise p.ProtocolError(
                    p.TOO_LARGE,
                    f"expected a message of at most {settings.max_frame_bytes} bytes, "
                    f"got {len(data)}",
                )
            message = p.decode(data)
            if not isinstance(message, p.Hello):
                raise p.ProtocolError(
                    p.BAD_MESSAGE, f"expected a hello first, got {message.TYPE}", "type"
                )
            return message, resolve_views(svc, message)
        except p.ProtocolError as exc:
            svc.metrics.bad_messages.labels(exc.code).inc()
            await _send(ws, p.Error.of(exc))
            bad += 1
            if exc.code == p.UNSUPPORTED_VERSION or bad > settings.max_bad_messages:
                await ws.close(CLOSE_FLOOD, exc.code)
                return None


@router.websocket("/ws/stream")
async def stream(websocket: WebSocket) -> None:
    """One HMD or observer session (see docs/protocol.md)."""
    svc = services_of(websocket)
    if (why := origin_refusal(websocket)) is not None:
        await websocket.close(1008, why[:120])
        return
    await websocket.accept()
    got = await _read_hello(websocket, svc)
    if got is None:
        return
    hello, views = got
    refusal = token_refusal(websocket, "viewer", hello.token)
    if refusal is not None:
        await _send(websocket, p.Error(p.UNAUTHORIZED, refusal + " (viewer or operator)", "token"))
        await websocket.close(CLOSE_UNAUTHORIZED, "unauthorized")
        return
    scene_id = svc.live.scene_id
    if scene_id is None:
        await _send(websocket, p.Error(p.NOT_READY, "no scene is active yet"))
        await websocket.close(CLOSE_NOT_READY, "no scene")
        return
    session = StreamSession(
        websocket,
        hello,
        views,
        settings=svc.settings,
        worker=svc.worker,
        pool=svc.pool,
        metrics=svc.metrics,
        scene_id=scene_id,
    )
    svc.sessions.add(session)
    try:
        session.send(
            p.Welcome(
                session.id,
                scene_id,
                svc.live.version,
                views,
                session.max_in_flight,
                {
                    "max_frame_bytes": svc.settings.max_frame_bytes,
                    "max_views": svc.settings.max_views,
                    "max_bad_messages": svc.settings.max_bad_messages,
                    "bad_window_s": svc.settings.bad_window_s,
                },
            )
        )
        await session.run()
    finally:
        svc.sessions.remove(session)
        await session.close()
