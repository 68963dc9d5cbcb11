"""Shared helpers of the server tests: a service on a free loopback port in a thread, a tiny
scene, stream-client helpers. Imported by the other test_server_* modules; its own tests
check the harness itself."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import uvicorn
import websockets
from conftest import box, linear_material, plane
from websockets.asyncio.client import ClientConnection

from andon import protocol as p
from andon.engine.geometry import Pose, look_at
from andon.server.app import create_app, websocket_options
from andon.server.settings import Settings
from andon.server.worker import RendererFactory

W, H = 48, 36
VIEW = p.ViewSpec("left", 40.0, 40.0, (W - 1) / 2, (H - 1) / 2, W, H)
VIEW_R = p.ViewSpec("right", 40.0, 40.0, (W - 1) / 2, (H - 1) / 2, W, H)
POSE = look_at((0.0, -2.0, 1.5), (0.0, 0.0, 0.0))
CAPTURED = 60  # code value of the uniform captured frame: E = 60 − 10 = 50 lux

# The state every tiny scene starts with: one point light above the floor, in front of the box.
LIGHT = {"kind": "point", "id": "key", "position": [0.6, -0.6, 0.8], "intensity": 40.0}
STATE = {"lights": [LIGHT], "tone": [0.5, 0.5, 0.5]}


def tiny_scene(make_bundle: Callable[..., Path], folder: str = "bundle", **extra: Any) -> Path:
    """A 4 m floor and a small box, linear materials c = 10 + E; a state.json beside it;
    one rig `stereo` of two 48×36 views. Returns the bundle folder."""
    fields: dict[str, Any] = {
        "materials": [linear_material("m", 1.0, 10.0), linear_material("bg", 1.0, 10.0)],
        "rigs": [
            {
                "name": "stereo",
                "views": [
                    {
                        "name": v.name,
                        "intrinsics": {
                            "fx": v.fx,
                            "fy": v.fy,
                            "cx": v.cx,
                            "cy": v.cy,
                            "width": v.width,
                            "height": v.height,
                        },
                        "offset": {"position": [dx, 0.0, 0.0]},
                    }
                    for v, dx in ((VIEW, -0.03), (VIEW_R, 0.03))
                ],
            }
        ],
    }
    fields.update(extra)
    path = make_bundle(
        surface={"floor.ply": plane(4.0), "box.ply": box((-0.3, 0.2, 0.0), (0.3, 0.8, 0.5))},
        folder=folder,
        **fields,
    )
    (path.parent / "state.json").write_text(json.dumps(STATE))
    return path.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class Running:
    """A service running in a thread of the test process."""

    server: uvicorn.Server
    thread: threading.Thread
    sock: socket.socket
    settings: Settings
    app: Any

    @property
    def port(self) -> int:
        port: int = self.sock.getsockname()[1]
        return port

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    @property
    def services(self) -> Any:
        return self.app.state.services

    def client(self, **kw: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kw)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        assert not self.thread.is_alive(), "server did not stop within 30 s"
        self.sock.close()


def start_server(settings: Settings, renderer_factory: RendererFactory | None = None) -> Running:
    """Start the service on a free 127.0.0.1 port; returns once it answers /api/health."""
    app = create_app(settings, renderer_factory=renderer_factory)
    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=0,
        log_level="warning",
        lifespan="on",
        **websocket_options(settings),
    )
    server = uvicorn.Server(config)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    running = Running(server, thread, sock, settings, app)
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            sock.close()
            raise RuntimeError("the service did not start")
        time.sleep(0.02)
    return running


def settings_for(tmp_path: Path, scene: Path | None, **kw: Any) -> Settings:
    base: dict[str, Any] = {
        "data_dir": tmp_path / "data",
        "scene": scene,
        "renderer": "reference",
        "jpeg_threads": 2,
        "hello_timeout_s": 5.0,
        "fade_step_s": 0.05,
    }
    base.update(kw)
    return Settings(**base)


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


def serving(tmp_path: Path, scene: Path, **kw: Any) -> Iterator[Running]:
    """The service on `scene` (reference renderer, loopback, no tokens) for a fixture."""
    running = start_server(settings_for(tmp_path, scene, **kw))
    try:
        yield running
    finally:
        running.stop()


@pytest.fixture
def service(tmp_path: Path, tiny: Path) -> Iterator[Running]:
    yield from serving(tmp_path, tiny)


# -- stream helpers ------------------------------------------------------------------------


def jpeg(value: int | np.ndarray = CAPTURED, w: int = W, h: int = H, quality: int = 95) -> bytes:
    img = np.full((h, w, 3), value, np.uint8) if isinstance(value, int) else value
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return bytes(buf.tobytes())


def decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return np.ascontiguousarray(img[..., ::-1])


def frame(
    seq: int, names: tuple[str, ...] = ("left",), pose: Pose = POSE, image: bytes | None = None
) -> bytes:
    data = image if image is not None else jpeg()
    views = tuple(p.FrameView(n, pose, data) for n in names)
    return p.encode(p.Frame(seq, time.monotonic(), views))


def hello(views: tuple[p.ViewSpec, ...] = (VIEW,), **kw: Any) -> bytes:
    return p.encode(p.Hello(views=views, **kw))


async def open_stream(
    running: Running, hello_msg: bytes | None = None, **connect: Any
) -> tuple[ClientConnection, p.Welcome]:
    ws = await websockets.connect(
        running.ws + "/ws/stream", max_size=None, open_timeout=10, **connect
    )
    await ws.send(hello_msg or hello())
    welcome = p.decode(await asyncio.wait_for(ws.recv(), 10))
    assert isinstance(welcome, p.Welcome), welcome
    return ws, welcome


async def recv(ws: ClientConnection, timeout: float = 20.0) -> p.Message:
    data = await asyncio.wait_for(ws.recv(), timeout)
    assert isinstance(data, bytes)
    return p.decode(data)


async def recv_until(
    ws: ClientConnection, kind: type, timeout: float = 20.0
) -> tuple[Any, list[p.Message]]:
    """Messages until one of `kind`; returns it and those before it."""
    before: list[p.Message] = []
    deadline = time.monotonic() + timeout
    while True:
        m = await recv(ws, max(0.1, deadline - time.monotonic()))
        if isinstance(m, kind):
            return m, before
        before.append(m)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


@contextlib.contextmanager
def running_service(settings: Settings, **kw: Any) -> Iterator[Running]:
    r = start_server(settings, **kw)
    try:
        yield r
    finally:
        r.stop()


# -- the harness's own tests ---------------------------------------------------------------


def test_service_starts_on_loopback_and_answers_health(service: Running) -> None:
    with service.client() as c:
        health = c.get("/api/health").json()
    assert health["status"] == "ok"
    assert health["scene_id"] == "bundle"
    assert health["renderer"] == "reference"
    assert health["auth"] == "none (loopback only)"


def test_stream_round_trip_returns_a_relit_frame(service: Running) -> None:
    async def go() -> p.Relit:
        ws, welcome = await open_stream(service)
        assert welcome.scene_id == "bundle"
        await ws.send(frame(7))
        relit, before = await recv_until(ws, p.Relit)
        await ws.close()
        assert before == []
        return relit

    relit = run(go())
    assert relit.seq == 7
    img = decode(relit.views[0].jpeg)
    assert img.shape == (H, W, 3)


def get_text(running: Running, path: str) -> str:
    """GET `path` and return the body (the client is closed again)."""
    with running.client() as c:
        r = c.get(path)
    assert r.status_code == 200, r.text
    return r.text
