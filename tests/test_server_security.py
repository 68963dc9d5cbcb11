"""Tokens, the loopback-only rule, closed CORS, cross-site refusals, size limits, and the
one-way settings (every flag also an ANDON_* variable)."""

from __future__ import annotations

import argparse
import asyncio
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import websockets
from test_server_harness import (
    Running,
    running_service,
    serving,
    settings_for,
    tiny_scene,
)

from andon.commands import serve
from andon.engine.errors import InputError
from andon.server.settings import Settings, load_settings


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


@pytest.fixture
def service(tmp_path: Path, tiny: Path) -> Iterator[Running]:
    yield from serving(tmp_path, tiny)


def test_every_serve_flag_is_also_an_environment_variable(tmp_path: Path) -> None:
    env = {
        "ANDON_HOST": "0.0.0.0",
        "ANDON_PORT": "9123",
        "ANDON_DATA_DIR": str(tmp_path),
        "ANDON_SCENE": str(tmp_path / "s"),
        "ANDON_RENDERER": "reference",
        "ANDON_OPERATOR_TOKEN": "op",
        "ANDON_VIEWER_TOKEN": "view",
        "ANDON_CORS_ORIGINS": "https://a.example, https://b.example",
        "ANDON_MAX_FRAME_BYTES": "1024",
    }
    s = load_settings(environ=env)
    assert (s.host, s.port, s.data_dir, s.scene) == ("0.0.0.0", 9123, tmp_path, tmp_path / "s")
    assert (s.renderer, s.operator_token, s.viewer_token) == ("reference", "op", "view")
    assert s.cors_origins == ("https://a.example", "https://b.example")
    assert s.max_frame_bytes == 1024
    parser = argparse.ArgumentParser()
    serve.configure(parser)
    args = parser.parse_args(["--port", "9000", "--renderer", "auto", "--host", "127.0.0.2"])
    s = load_settings(args, environ=env)
    assert (s.port, s.renderer, s.host, s.viewer_token) == (9000, "auto", "127.0.0.2", "view")
    flags = {a.dest for a in parser._actions if a.dest != "help"}
    assert {
        "scene",
        "host",
        "port",
        "data_dir",
        "renderer",
        "operator_token",
        "viewer_token",
    } <= flags


def test_bad_settings_are_named() -> None:
    with pytest.raises(InputError) as info:
        load_settings(environ={"ANDON_PORT": "eighty"})
    assert info.value.where == "ANDON_PORT" and "expected an integer" in info.value.message
    with pytest.raises(InputError) as info:
        load_settings(environ={"ANDON_RENDERER": "vulkan"})
    assert info.value.where == "renderer"


def test_without_tokens_only_loopback_is_bound() -> None:
    assert Settings(host="0.0.0.0").effective_host() == "127.0.0.1"
    note = Settings(host="0.0.0.0").binding_note()
    assert note is not None and "binding to 127.0.0.1 only" in note
    assert Settings(host="::1").effective_host() == "::1"
    assert Settings(host="0.0.0.0", operator_token="t").effective_host() == "0.0.0.0"
    assert Settings(host="0.0.0.0", operator_token="t").binding_note() is None


def test_tokens_guard_reads_and_writes(tmp_path: Path, tiny: Path) -> None:
    settings = settings_for(tmp_path, tiny, operator_token="op-secret", viewer_token="viewer")
    edit = {"ops": [{"op": "set_tone", "tone": [1, 1, 1]}]}
    with running_service(settings) as running, running.client() as c:
        r = c.get("/api/state")
        assert r.status_code == 401 and "got none" in r.json()["detail"]
        assert c.get("/api/state", headers={"Authorization": "Bearer nope"}).status_code == 401
        assert c.get("/api/state", headers={"X-Andon-Token": "viewer"}).status_code == 200
        assert c.get("/api/state?token=viewer").status_code == 200
        r = c.patch("/api/state", json=edit, headers={"Authorization": "Bearer viewer"})
        assert r.status_code == 403 and "operator token" in r.json()["detail"]
        r = c.patch("/api/state", json=edit, headers={"Authorization": "Bearer op-secret"})
        assert r.status_code == 200
        # probes and scrapers need no token
        assert c.get("/api/health").json()["auth"] == "tokens: operator, viewer"
        assert c.get("/metrics").status_code == 200
        assert c.get("/").status_code == 200  # the page itself; it asks for a token


def test_cors_is_closed_by_default(service: Running) -> None:
    with service.client() as c:
        r = c.options(
            "/api/state",
            headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "PATCH"},
        )
        assert "access-control-allow-origin" not in r.headers
        r = c.get("/api/state", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers
        r = c.patch(
            "/api/state",
            json={"ops": [{"op": "set_tone", "tone": [1, 1, 1]}]},
            headers={"Origin": "https://evil.example"},
        )
        assert r.status_code == 403 and "cross-site" in r.json()["detail"]
        same = c.patch(
            "/api/state",
            json={"ops": [{"op": "set_tone", "tone": [1, 1, 1]}]},
            headers={"Origin": service.url},
        )
        assert same.status_code == 200


def test_cors_opens_for_configured_origins(tmp_path: Path, tiny: Path) -> None:
    settings = settings_for(tmp_path, tiny, cors_origins=("https://console.example",))
    with running_service(settings) as running, running.client() as c:
        r = c.get("/api/state", headers={"Origin": "https://console.example"})
        assert r.headers["access-control-allow-origin"] == "https://console.example"
        r = c.get("/api/state", headers={"Origin": "https://other.example"})
        assert "access-control-allow-origin" not in r.headers


def test_websockets_from_a_foreign_origin_are_refused(service: Running) -> None:
    async def go(path: str) -> int | None:
        try:
            ws = await websockets.connect(
                service.ws + path,
                origin="https://evil.example",
                open_timeout=10,  # type: ignore[arg-type]
            )
        except websockets.InvalidStatus as exc:
            return exc.response.status_code
        await ws.close()
        return None

    assert asyncio.run(go("/ws/control")) == 403
    assert asyncio.run(go("/ws/stream")) == 403


def test_request_bodies_are_limited(tmp_path: Path, tiny: Path) -> None:
    settings = settings_for(tmp_path, tiny, max_control_bytes=2048)
    with running_service(settings) as running, running.client() as c:
        big = {"ops": [{"op": "set_tone", "tone": [1, 1, 1], "pad": "x" * 4000}]}
        r = c.patch("/api/state", json=big)
        assert r.status_code == 413 and "at most 2048 bytes" in r.json()["detail"]
