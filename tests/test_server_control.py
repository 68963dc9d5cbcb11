"""The control endpoint and the state/preset REST: edits bump the version by one and reach
every subscriber, the stale-edit rule, presets with fades."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import websockets
from test_server_harness import (
    Running,
    running_service,
    serving,
    settings_for,
    tiny_scene,
)
from websockets.asyncio.client import ClientConnection


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


@pytest.fixture
def service(tmp_path: Path, tiny: Path) -> Iterator[Running]:
    yield from serving(tmp_path, tiny)


_BACKLOG: dict[int, list[dict[str, Any]]] = {}


async def subscribe(running: Running, query: str = "") -> ClientConnection:
    ws = await websockets.connect(running.ws + "/ws/control" + query, open_timeout=10)
    return ws


async def next_of(
    ws: ClientConnection, kind: str, timeout: float = 10.0, **match: Any
) -> dict[str, Any]:
    """The first message of `kind` (matching `match`) not yet taken; later messages read
    past it stay in a backlog for the next call."""
    backlog = _BACKLOG.setdefault(id(ws), [])

    def fits(msg: dict[str, Any]) -> bool:
        return msg.get("type") == kind and all(msg.get(k) == v for k, v in match.items())

    for i, msg in enumerate(backlog):
        if fits(msg):
            return backlog.pop(i)
    deadline = time.monotonic() + timeout
    while True:
        raw = await asyncio.wait_for(ws.recv(), max(0.05, deadline - time.monotonic()))
        msg = dict(json.loads(raw))
        if fits(msg):
            return msg
        backlog.append(msg)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_subscribers_get_the_state_first_then_every_edit(service: Running) -> None:
    async def go() -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], dict[str, Any]]:
        a, b = await subscribe(service), await subscribe(service)
        first = await next_of(a, "state")
        await next_of(b, "state")
        await a.send(
            json.dumps(
                {
                    "type": "edit",
                    "id": "e1",
                    "base_version": first["version"],
                    "ops": [{"op": "update_light", "id": "key", "set": {"color": [1, 0.5, 0.2]}}],
                }
            )
        )
        ack = await next_of(a, "ack", id="e1")
        seen_a = await next_of(a, "state", version=first["version"] + 1)
        seen_b = await next_of(b, "state", version=first["version"] + 1)
        await a.close()
        await b.close()
        return first, ack, seen_a, seen_b

    first, ack, seen_a, seen_b = run(go())
    assert first["scene_id"] == "bundle" and first["state"]["lights"][0]["id"] == "key"
    assert ack["version"] == first["version"] + 1
    assert seen_a == seen_b
    assert seen_b["state"]["lights"][0]["color"] == [1.0, 0.5, 0.2]
    assert seen_b["state"]["version"] == ack["version"]


def test_rest_edits_are_broadcast_and_each_bumps_the_version_by_one(service: Running) -> None:
    async def go() -> list[int]:
        ws = await subscribe(service)
        start = (await next_of(ws, "state"))["version"]
        versions = []
        with service.client() as c:
            for ops in (
                [{"op": "set_tone", "tone": [0.2, 0.2, 0.3]}],
                [{"op": "set_glare", "sigma": 2.0, "strength": 0.5}],
                [
                    {
                        "op": "add_light",
                        "light": {"kind": "spot", "id": "s", "position": [0, 0, 2]},
                    },
                    {"op": "update_light", "id": "s", "set": {"inner_angle": 5, "outer_angle": 9}},
                ],
                [{"op": "remove_light", "id": "s"}],
                [{"op": "mute", "id": "key"}],
            ):
                r = await asyncio.to_thread(c.patch, "/api/state", json={"ops": ops})
                assert r.status_code == 200, r.text
                versions.append(r.json()["version"])
                seen = await next_of(ws, "state", version=versions[-1])
                assert seen["version"] == versions[-1]
        await ws.close()
        return [start, *versions]

    versions = run(go())
    assert versions == list(range(versions[0], versions[0] + 6))
    with service.client() as c:
        doc = c.get("/api/state").json()
    assert doc["state"]["tone"] == [0.2, 0.2, 0.3]
    assert doc["state"]["glare"] == {"sigma": 2.0, "strength": 0.5}
    assert [x["id"] for x in doc["state"]["lights"]] == ["key"]
    assert doc["mute"] == ["key"]
    # muted: the engine renders the light disabled, the document keeps it enabled
    assert doc["state"]["lights"][0]["enabled"] is True
    assert service.services.live.render_state.lights[0].enabled is False


def test_stale_edit_of_the_same_field_is_refused_others_merge(service: Running) -> None:
    with (
        service.client(headers={"X-Andon-Client": "alice"}) as alice,
        service.client(headers={"X-Andon-Client": "bob"}) as bob,
    ):
        base = alice.get("/api/state").json()["version"]
        r = alice.patch(
            "/api/state",
            json={
                "base_version": base,
                "ops": [{"op": "update_light", "id": "key", "set": {"intensity": 10}}],
            },
        )
        assert r.status_code == 200
        # bob, still on `base`, sets the same field: refused, nothing applied
        r = bob.patch(
            "/api/state",
            json={
                "base_version": base,
                "ops": [
                    {"op": "set_tone", "tone": [0.9, 0.9, 0.9]},
                    {"op": "update_light", "id": "key", "set": {"intensity": 99}},
                ],
            },
        )
        assert r.status_code == 409
        body = r.json()
        assert body["code"] == "stale"
        assert body["field"] == "lights.key.intensity"
        assert f"version {base + 1}" in body["detail"]
        assert body["current_version"] == base + 1
        # bob's edit of another field of the same light, on the same old base: merged
        r = bob.patch(
            "/api/state",
            json={
                "base_version": base,
                "ops": [{"op": "update_light", "id": "key", "set": {"radius": 0.05}}],
            },
        )
        assert r.status_code == 200, r.text
        # alice again on her old base, same field she changed herself: accepted
        r = alice.patch(
            "/api/state",
            json={
                "base_version": base,
                "ops": [{"op": "update_light", "id": "key", "set": {"intensity": 12}}],
            },
        )
        assert r.status_code == 200, r.text
        # removing a light another operator changed since: refused
        r = bob.patch(
            "/api/state", json={"base_version": base, "ops": [{"op": "remove_light", "id": "key"}]}
        )
        assert r.status_code == 409 and r.json()["field"] == "lights.key"
        state = alice.get("/api/state").json()
    light = state["state"]["lights"][0]
    assert (light["intensity"], light["radius"]) == (12.0, 0.05)
    assert state["state"]["tone"] == [0.5, 0.5, 0.5]  # the refused edit left no trace
    assert state["version"] == base + 3


@pytest.mark.parametrize(
    ("ops", "status", "code", "field", "words"),
    [
        (
            [{"op": "update_light", "id": "nope", "set": {"intensity": 1}}],
            404,
            "unknown",
            "ops[0].id",
            "unknown light 'nope'",
        ),
        (
            [{"op": "update_light", "id": "key", "set": {"intensity": -5}}],
            422,
            "invalid",
            "state.lights[0].point.intensity",
            "greater than or equal to 0",
        ),
        ([{"op": "set_tone", "tone": [1, 2]}], 422, "invalid", "ops[0].tone", "expected [r, g, b]"),
        ([{"op": "warp"}], 422, "invalid", "ops[0].op", "expected op one of"),
        (
            [{"op": "add_light", "light": {"kind": "point", "id": "key", "position": [0, 0, 1]}}],
            409,
            "conflict",
            "ops[0].light.id",
            "exists already",
        ),
        (
            [{"op": "set_baked", "id": "lantern", "scale": 2}],
            404,
            "unknown",
            "ops[0].id",
            "unknown baked light",
        ),
        (
            [{"op": "update_light", "id": "key", "set": {"position": [0, float("inf"), 1]}}],
            422,
            "invalid",
            None,
            "",
        ),
        # files a light names must be the bundle's own and load: refused at the edit, not
        # failing every frame after it (a path out of the bundle was read from the disk)
        (
            [{"op": "update_light", "id": "key", "set": {"ies": "../../etc/passwd"}}],
            422,
            "invalid",
            "state.lights[0].point.ies",
            "path escapes the scene folder",
        ),
        (
            [{"op": "update_light", "id": "key", "set": {"ies": "nope.ies"}}],
            422,
            "invalid",
            "state: lights[0].ies",
            "'nope.ies': file not found",
        ),
        (
            [
                {
                    "op": "add_light",
                    "light": {
                        "kind": "emitter",
                        "id": "glow",
                        "position": [0, 0, 1],
                        "shell_mesh": "floor.ply.missing.ply",
                        "shell_material": "m",
                    },
                }
            ],
            422,
            "invalid",
            "state: lights[1].shell_mesh",
            "mesh file not found",
        ),
    ],
)
def test_bad_edits_are_refused_naming_the_field(
    service: Running,
    ops: list[dict[str, Any]],
    status: int,
    code: str,
    field: str | None,
    words: str,
) -> None:
    with service.client() as c:
        before = c.get("/api/state").json()
        if any(v == float("inf") for op in ops for v in op.get("set", {}).get("position", [])):
            r = c.patch(
                "/api/state",
                content=json.dumps({"ops": ops}).replace("Infinity", "1e999"),
                headers={"content-type": "application/json"},
            )
        else:
            r = c.patch("/api/state", json={"ops": ops})
        after = c.get("/api/state").json()
    assert r.status_code == status, r.text
    body = r.json()
    assert body["code"] == code
    if field is not None:
        assert body["field"] == field
    assert words in body["detail"]
    assert after == before


def test_control_edit_errors_carry_the_request_id(service: Running) -> None:
    async def go() -> list[dict[str, Any]]:
        ws = await subscribe(service)
        await ws.send("not json")
        e1 = await next_of(ws, "error")
        await ws.send(json.dumps({"type": "edit", "id": 5, "ops": []}))
        e2 = await next_of(ws, "error", id=5)
        await ws.send(json.dumps({"type": "ping", "id": "p"}))
        pong = await next_of(ws, "pong", id="p")
        await ws.close()
        return [e1, e2, pong]

    e1, e2, pong = run(go())
    assert "expected JSON" in e1["message"]
    assert e2["field"] == "ops" and "non-empty list" in e2["message"]
    assert pong["version"] == service.services.live.version


def test_presets_save_list_recall_with_fade_and_delete(service: Running) -> None:
    async def go() -> tuple[list[dict[str, Any]], dict[str, Any]]:
        ws = await subscribe(service)
        await next_of(ws, "state")
        assert (await next_of(ws, "presets"))["presets"] == []
        with service.client() as c:
            assert (await asyncio.to_thread(c.put, "/api/presets/bright")).status_code == 200
            presets = await next_of(ws, "presets")
            assert [x["name"] for x in presets["presets"]] == ["bright"]
            r = await asyncio.to_thread(
                c.patch,
                "/api/state",
                json={"ops": [{"op": "update_light", "id": "key", "set": {"intensity": 0.0}}]},
            )
            assert r.status_code == 200
            await next_of(ws, "state", version=r.json()["version"])
            r = await asyncio.to_thread(c.post, "/api/presets/bright/recall", json={"fade": 0.4})
            assert r.status_code == 200, r.text
            steps = []
            while True:
                msg = await next_of(ws, "state")
                steps.append(msg)
                if msg["fading"] is None:
                    break
        await ws.close()
        return steps, presets

    steps, _ = run(go())
    intensities = [s["state"]["lights"][0]["intensity"] for s in steps]
    versions = [s["version"] for s in steps]
    assert versions == list(range(versions[0], versions[0] + len(versions)))
    assert len(steps) >= 3, "a fade goes through intermediate states"
    assert intensities == sorted(intensities) and intensities[-1] == 40.0
    assert 0.0 < intensities[1] < 40.0
    with service.client() as c:
        listed = c.get("/api/presets").json()["presets"]
        assert [x["name"] for x in listed] == ["bright"]
        got = c.get("/api/presets/bright").json()
        assert got["state"]["lights"][0]["intensity"] == 40.0
        assert c.delete("/api/presets/bright").status_code == 200
        assert c.get("/api/presets").json()["presets"] == []
        r = c.post("/api/presets/bright/recall", json={"fade": 0})
        assert r.status_code == 404 and "unknown preset 'bright'" in r.json()["detail"]
        r = c.put("/api/presets/a%2Fb")
        assert r.status_code in (404, 422)


def test_an_edit_during_a_fade_stops_the_fade(service: Running) -> None:
    with service.client() as c:
        c.put("/api/presets/cue")
        c.patch(
            "/api/state",
            json={"ops": [{"op": "update_light", "id": "key", "set": {"intensity": 0.0}}]},
        )
        c.post("/api/presets/cue/recall", json={"fade": 30})
        r = c.patch("/api/state", json={"ops": [{"op": "set_tone", "tone": [1, 1, 1]}]})
        assert r.status_code == 200
        v = r.json()["version"]
        time.sleep(0.3)
        doc = c.get("/api/state").json()
    assert doc["version"] == v, "no fade step after the edit"
    assert doc["fading"] is None
    assert doc["state"]["lights"][0]["intensity"] < 5.0


def test_preset_recall_over_websocket_and_solo(service: Running) -> None:
    async def go() -> dict[str, Any]:
        ws = await subscribe(service)
        await next_of(ws, "state")
        await ws.send(
            json.dumps(
                {
                    "type": "edit",
                    "id": 1,
                    "ops": [
                        {
                            "op": "add_light",
                            "light": {"kind": "point", "id": "fill", "position": [0, 0, 1]},
                        },
                        {"op": "solo", "id": "fill"},
                    ],
                }
            )
        )
        await next_of(ws, "ack", id=1)
        await ws.send(json.dumps({"type": "preset.save", "id": 2, "name": "solo fill"}))
        await next_of(ws, "ack", id=2)
        await ws.send(
            json.dumps(
                {"type": "edit", "id": 3, "ops": [{"op": "solo", "id": "fill", "on": False}]}
            )
        )
        await next_of(ws, "ack", id=3)
        await ws.send(json.dumps({"type": "preset.recall", "id": 4, "name": "solo fill"}))
        ack = await next_of(ws, "ack", id=4)
        state = await next_of(ws, "state", version=ack["version"])
        await ws.close()
        return state

    state = run(go())
    assert state["solo"] == ["fill"]
    rendered = {x.id: x.enabled for x in service.services.live.render_state.lights}
    assert rendered == {"key": False, "fill": True}


def test_viewer_token_may_subscribe_but_not_edit(tmp_path: Path, tiny: Path) -> None:
    settings = settings_for(tmp_path, tiny, operator_token="op", viewer_token="view")

    async def go() -> tuple[dict[str, Any], dict[str, Any], int | None]:
        ws = await websockets.connect(running.ws + "/ws/control?token=view", open_timeout=10)
        await next_of(ws, "state")
        await ws.send(
            json.dumps({"type": "edit", "id": 1, "ops": [{"op": "set_tone", "tone": [1, 1, 1]}]})
        )
        refused = await next_of(ws, "error", id=1)
        await ws.close()
        op = await websockets.connect(running.ws + "/ws/control?token=op", open_timeout=10)
        await op.send(
            json.dumps({"type": "edit", "id": 1, "ops": [{"op": "set_tone", "tone": [1, 1, 1]}]})
        )
        ack = await next_of(op, "ack", id=1)
        await op.close()
        try:
            bad = await websockets.connect(running.ws + "/ws/control?token=wrong", open_timeout=10)
            await bad.recv()
            code = None
        except (websockets.InvalidStatus, websockets.ConnectionClosed) as exc:
            code = getattr(getattr(exc, "response", None), "status_code", None) or 1008
        return refused, ack, code

    with running_service(settings) as running:
        refused, ack, code = run(go())
    assert refused["code"] == "forbidden"
    assert ack["version"] > 0
    assert code in (403, 1008)
