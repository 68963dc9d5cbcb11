"""The control endpoint, ``/ws/control``: JSON text messages for operator pages and tools.

On connect (and on ``{"type": "subscribe"}``) the server sends the current ``state``,
``presets``, ``sessions`` and ``scene`` events; afterwards every change is broadcast to
every subscriber. Each subscriber has its own bounded outbox and sender task, and full
documents coalesce (a slow page gets only the newest state), so no subscriber waits for
another. Requests carry an ``id`` that the reply (``ack``, ``error``, ``pong``) repeats:

    {"type": "edit", "id": "7", "base_version": 41, "ops": [...]}   → ack {version}
    {"type": "preset.save" | "preset.recall" | "preset.delete", "id", "name", "fade"}
    {"type": "ping", "id"}                                           → pong

Edits need the operator token; a viewer token may subscribe. See docs/operator-guide.md.
With a shared store, a node that cannot reach it answers edits with an error of code
``store_unavailable`` naming the store and the reason (docs/cluster.md).
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from collections import deque
from typing import Any

from fastapi import APIRouter
from starlette.websockets import WebSocket, WebSocketDisconnect

from andon.server.live import check_preset_name
from andon.server.outbox import Outbox, OutItem
from andon.server.security import Guard, origin_refusal, token_of, token_refusal
from andon.server.services import Services, services_of
from andon.server.state import EditError

log = logging.getLogger("andon.server")
router = APIRouter()

COALESCE = {"state", "presets", "sessions", "scene"}
# refusals that say nothing bad about the client (not counted towards closing it)
QUIET_ERRORS = {"stale", "store_unavailable", "busy"}
CLOSE_SLOW = 1008


class Subscriber:
    """One control WebSocket."""

    def __init__(self, ws: WebSocket, role: str, capacity: int) -> None:
        self.id = uuid.uuid4().hex[:12]
        self.ws = ws
        self.role = role
        self.outbox = Outbox(capacity)
        self.sender: asyncio.Task[None] | None = None
        self.bad: deque[float] = deque()

    def send(self, event: dict[str, Any], key: str | None = None) -> None:
        self.outbox.put(OutItem(json.dumps(event), key=key))

    async def send_loop(self) -> None:
        try:
            while True:
                item = await self.outbox.get()
                assert isinstance(item.data, str)
                await self.ws.send_text(item.data)
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass


class ControlHub:
    """Every control subscriber; `publish` is the LiveState and SessionManager listener."""

    def __init__(self, services: Services | None = None) -> None:
        self.subscribers: dict[str, Subscriber] = {}
        self.services = services
        self._closing: set[asyncio.Task[None]] = set()

    def add(self, sub: Subscriber) -> None:
        self.subscribers[sub.id] = sub
        sub.sender = asyncio.create_task(sub.send_loop(), name=f"control-{sub.id}")
        if self.services is not None:
            self.services.metrics.control_subscribers.set(len(self.subscribers))

    async def remove(self, sub: Subscriber) -> None:
        self.subscribers.pop(sub.id, None)
        if sub.sender is not None:
            sub.sender.cancel()
            await asyncio.gather(sub.sender, return_exceptions=True)
        sub.outbox.close()
        if self.services is not None:
            self.services.metrics.control_subscribers.set(len(self.subscribers))

    def publish(self, event: dict[str, Any]) -> None:
        """Queue `event` for every subscriber (never waits)."""
        data = json.dumps(event)
        key = event.get("type") if event.get("type") in COALESCE else None
        for sub in list(self.subscribers.values()):
            sub.outbox.put(OutItem(data, key=key))
            if sub.outbox.overflowed:
                self._close_slow(sub)

    def _close_slow(self, sub: Subscriber) -> None:
        async def close() -> None:
            try:
                await asyncio.wait_for(sub.ws.close(CLOSE_SLOW, "too slow: reconnect"), 2.0)
            except Exception:
                pass

        self.subscribers.pop(sub.id, None)
        task = asyncio.create_task(close())
        self._closing.add(task)
        task.add_done_callback(self._closing.discard)

    async def close_all(self) -> None:
        for sub in list(self.subscribers.values()):
            try:
                await asyncio.wait_for(sub.ws.close(1001, "server shutting down"), 2.0)
            except Exception:
                pass


def snapshot_events(svc: Services) -> list[dict[str, Any]]:
    """What a new subscriber is sent first."""
    live = svc.live
    events: list[dict[str, Any]] = []
    if live.doc is not None:
        events.append(
            {
                "type": "scene",
                "scene_id": live.scene_id,
                "name": live.scene.name if live.scene else None,
                "plan": live.plan,
            }
        )
        events.append(live.state_event())
    events.append({"type": "sessions", "sessions": svc.sessions.list()})
    return events


async def handle(svc: Services, sub: Subscriber, msg: dict[str, Any]) -> dict[str, Any] | None:
    """The reply to one request (None: nothing but the broadcasts)."""
    kind = msg.get("type")
    rid = msg.get("id")
    author = str(msg.get("client") or sub.id)[:64]
    live = svc.live
    if kind == "ping":
        return {"type": "pong", "id": rid, "version": live.version}
    if kind == "subscribe":
        for e in snapshot_events(svc):
            sub.send(e, key=e["type"])
        await live.send_presets(lambda e: sub.send(e, key="presets"))
        return {"type": "subscribed", "id": rid, "you": sub.id, "role": sub.role}
    if kind in ("edit", "preset.save", "preset.recall", "preset.delete") and sub.role != "operator":
        return {
            "type": "error",
            "id": rid,
            "code": "forbidden",
            "message": "expected the operator token for edits, got the viewer token",
            "field": "token",
        }
    if kind == "edit":
        base = msg.get("base_version")
        if base is not None and (not isinstance(base, int) or isinstance(base, bool)):
            raise EditError("invalid", f"expected an integer or null, got {base!r}", "base_version")
        doc = await live.edit(msg.get("ops"), author=author, base_version=base)
        return {"type": "ack", "id": rid, "version": doc.version}
    if kind in ("preset.save", "preset.recall", "preset.delete"):
        name = msg.get("name")
        if not isinstance(name, str):
            raise EditError("invalid", f"expected a preset name, got {name!r}", "name")
        check_preset_name(name)
        if kind == "preset.save":
            await live.save_preset(name)
            return {"type": "ack", "id": rid, "version": live.version}
        if kind == "preset.delete":
            await live.delete_preset(name)
            return {"type": "ack", "id": rid, "version": live.version}
        fade = msg.get("fade", 0.0)
        doc = await live.recall(name, fade if fade is not None else 0.0, author=author)
        return {"type": "ack", "id": rid, "version": doc.version}
    raise EditError(
        "invalid",
        "expected type one of subscribe, edit, preset.save, preset.recall, preset.delete, "
        f"ping; got {kind!r}",
        "type",
    )


@router.websocket("/ws/control")
async def control(websocket: WebSocket) -> None:
    """A control subscriber (operator page, tools)."""
    svc = services_of(websocket)
    if (why := origin_refusal(websocket)) is not None or (
        why := token_refusal(websocket, "viewer")
    ) is not None:
        await websocket.close(1008, why[:120])
        return
    guard: Guard = svc.guard
    role = guard.role_of(token_of(websocket.headers, websocket.query_params)) or "viewer"
    await websocket.accept()
    sub = Subscriber(websocket, role, svc.settings.control_outbox_size)
    svc.hub.add(sub)
    for e in snapshot_events(svc):
        sub.send(e, key=e["type"])
    await svc.live.send_presets(lambda e: sub.send(e, key="presets"))
    settings = svc.settings
    try:
        while True:
            try:
                raw = await websocket.receive()
            except (WebSocketDisconnect, RuntimeError):
                return
            if raw["type"] == "websocket.disconnect":
                return
            text = raw.get("text")
            if text is None and raw.get("bytes") is not None:
                text = raw["bytes"].decode("utf-8", "replace")
            reply: dict[str, Any] | None
            rid = None
            try:
                if text is None or len(text) > settings.max_control_bytes:
                    size = 0 if text is None else len(text)
                    raise EditError(
                        "invalid",
                        f"expected a JSON message of at most {settings.max_control_bytes} bytes, "
                        f"got {size}",
                    )
                try:
                    msg = json.loads(text)
                except json.JSONDecodeError as exc:
                    raise EditError("invalid", f"expected JSON, got invalid text ({exc})") from None
                if not isinstance(msg, dict):
                    raise EditError("invalid", f"expected a JSON object, got {type(msg).__name__}")
                rid = msg.get("id")
                reply = await handle(svc, sub, msg)
            except EditError as exc:
                reply = {"type": "error", "id": rid, **exc.to_json()}
                if exc.code in QUIET_ERRORS:  # contention or the store, not a bad client
                    sub.send(reply)
                    continue
                now = time.monotonic()
                sub.bad.append(now)
                while sub.bad and now - sub.bad[0] > settings.bad_window_s:
                    sub.bad.popleft()
                if len(sub.bad) > settings.max_bad_messages * 5:
                    sub.send(reply)
                    await websocket.close(1008, "too many bad messages")
                    return
            if reply is not None:
                sub.send(reply)
    finally:
        await svc.hub.remove(sub)
