"""Three ``andon serve --store redis://...`` nodes on loopback against a real redis-server:
concurrent edits on two nodes, presets and scene activation everywhere, a node killed and
restarted, a node cut off from Redis (through a proxy the test cuts), Redis stalled,
crashed and restarted with its append-only file, and restarted empty.

Every wait is bounded; every process is stopped in a finally. Stream checks use a tiny
inline rig (32×24) so that the reference renderer stays quick.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets
from test_redis_harness import Node, Proxy, RedisServer, cluster, metric, wait_for
from test_server_harness import POSE, jpeg, tiny_scene
from websockets.asyncio.client import ClientConnection

from andon import protocol as p
from andon.server.bundles import zip_folder

pytest_plugins = ["test_redis_harness"]

SPEC = p.ViewSpec("v", 30.0, 30.0, 15.5, 11.5, 32, 24)


@pytest.fixture(scope="module")
def tiny_module(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny test scene of test_server_harness, built once for the module."""
    from andon.engine.meshes import write_ply

    root = tmp_path_factory.mktemp("scene") / "bundle"

    def make(surface: dict[str, Any], folder: str = "bundle", **fields: Any) -> Path:
        """conftest's make_bundle, for `tiny_scene` (which passes materials and rigs)."""
        root.mkdir(exist_ok=True)
        for name, (v, f) in surface.items():
            write_ply(root / name, v, f)
        doc = {
            "name": "test scene",
            "surface": [{"mesh": n, "material": "m"} for n in surface],
            "default_material": "bg",
            **fields,
        }
        (root / "scene.json").write_text(json.dumps(doc))
        return root / "scene.json"

    return tiny_scene(make)


@pytest.fixture(scope="module")
def three(
    redis_server: RedisServer, tmp_path_factory: pytest.TempPathFactory, tiny_module: Path
) -> Iterator[tuple[list[Node], Proxy]]:
    """Nodes a and b on the session's Redis, node c through a proxy the tests can cut."""
    folder = tmp_path_factory.mktemp("cluster")
    with Proxy(redis_server.port) as proxy:
        urls = [redis_server.url, redis_server.url, f"redis://127.0.0.1:{proxy.port}/0"]
        with cluster(urls, "three", folder / "shared", tiny_module, folder) as nodes:
            yield nodes, proxy


def converged(nodes: list[Node], version: int) -> list[dict[str, Any]] | None:
    """The nodes' documents once every node is at `version`, else None."""
    docs = [n.state() for n in nodes]
    return docs if all(d["version"] == version for d in docs) else None


def same_document(docs: list[dict[str, Any]]) -> None:
    first = {k: docs[0][k] for k in ("version", "scene_id", "state", "mute", "solo")}
    for d in docs[1:]:
        assert {k: d[k] for k in first} == first


def _light(lid: str) -> dict[str, Any]:
    return {
        "op": "add_light",
        "light": {"kind": "point", "id": lid, "position": [0.0, 0.0, 1.0], "intensity": 1.0},
    }


async def _control(node: Node) -> ClientConnection:
    return await websockets.connect(node.ws + "/ws/control", open_timeout=10)


def test_concurrent_edits_on_two_nodes_land_exactly_once(
    three: tuple[list[Node], Proxy],
) -> None:
    (a, b, c), _ = three
    start = a.state()["version"]
    n = 25

    async def operator(node: Node, who: str) -> list[int]:
        acks = []
        headers = {"X-Andon-Client": who}
        async with httpx.AsyncClient(base_url=node.url, timeout=15, headers=headers) as http:
            base = start
            for i in range(n):
                r = await http.patch(
                    "/api/state", json={"base_version": base, "ops": [_light(f"{who}{i}")]}
                )
                assert r.status_code == 200, r.text
                base = r.json()["version"]
                acks.append(base)
        return acks

    async def go() -> tuple[list[int], list[int], list[int]]:
        ws = await _control(c)  # the third node's operator page, watching
        seen: list[int] = []

        async def listen() -> None:
            while not seen or seen[-1] < start + 2 * n:
                msg = json.loads(await ws.recv())
                if msg["type"] == "state":
                    seen.append(msg["version"])

        listener = asyncio.create_task(listen())
        try:
            acks_a, acks_b = await asyncio.wait_for(
                asyncio.gather(operator(a, "alice"), operator(b, "bob")), 60
            )
            await asyncio.wait_for(listener, 20)
        finally:
            listener.cancel()
            await ws.close()
        return acks_a, acks_b, seen

    acks_a, acks_b, seen = asyncio.run(go())
    # versions: unique, contiguous, one per edit
    assert sorted(acks_a + acks_b) == list(range(start + 1, start + 2 * n + 1))
    docs = wait_for(lambda: converged([a, b, c], start + 2 * n), 15, "all nodes at one version")
    same_document(docs)
    ids = [x["id"] for x in docs[0]["state"]["lights"]]
    expected = {f"{who}{i}" for who in ("alice", "bob") for i in range(n)}
    assert len(ids) == len(set(ids)) and expected <= set(ids), "every edit exactly once"
    # the third node told its subscriber every change in version order (coalescing may
    # skip intermediate versions for a slow page, never reorder them)
    assert seen == sorted(set(seen)) and seen[-1] == start + 2 * n


def test_the_same_field_from_two_nodes_at_once_one_wins_one_is_stale(
    three: tuple[list[Node], Proxy],
) -> None:
    (a, b, _), _ = three

    async def both(base: int, round_: int) -> list[httpx.Response]:
        async def edit(node: Node, who: str, value: float) -> httpx.Response:
            async with httpx.AsyncClient(
                base_url=node.url, timeout=15, headers={"X-Andon-Client": who}
            ) as http:
                return await http.patch(
                    "/api/state",
                    json={
                        "base_version": base,
                        "ops": [{"op": "update_light", "id": "key", "set": {"intensity": value}}],
                    },
                )

        return list(
            await asyncio.gather(edit(a, "alice", 100.0 + round_), edit(b, "bob", 200.0 + round_))
        )

    for round_ in range(5):
        base = a.state()["version"]
        wait_for(lambda base=base: b.state()["version"] == base, 10, "b at a's version")
        replies = asyncio.run(both(base, round_))
        assert sorted(r.status_code for r in replies) == [200, 409], [r.text for r in replies]
        stale = next(r for r in replies if r.status_code == 409).json()
        assert stale["code"] == "stale" and stale["field"] == "lights.key.intensity"
        docs = wait_for(lambda base=base: converged([a, b], base + 1), 10, "a and b converged")
        intensity = docs[0]["state"]["lights"][0]["intensity"]
        assert intensity in (100.0 + round_, 200.0 + round_)


def test_presets_and_scene_activation_reach_every_node(
    three: tuple[list[Node], Proxy], tiny_module: Path
) -> None:
    (a, b, c), _ = three

    async def go() -> tuple[dict[str, Any], dict[str, Any], int | None]:
        ws = await _control(c)
        try:
            with a.client() as http:
                r = await asyncio.to_thread(http.put, "/api/presets/cue-a")
                assert r.status_code == 200, r.text
            while True:  # node c's page hears of node a's preset
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if msg["type"] == "presets" and any(x["name"] == "cue-a" for x in msg["presets"]):
                    presets = msg
                    break
            stream = await websockets.connect(c.ws + "/ws/stream", open_timeout=10, max_size=None)
            await stream.send(p.encode(p.Hello(views=(SPEC,))))
            assert isinstance(p.decode(await asyncio.wait_for(stream.recv(), 10)), p.Welcome)
            with b.client() as http:  # upload on b, activate on a
                r = await asyncio.to_thread(
                    http.post,
                    "/api/scenes?id=second",
                    content=zip_folder(tiny_module),
                    headers={"content-type": "application/zip"},
                )
                assert r.status_code == 201, r.text
            with a.client() as http:
                r = await asyncio.to_thread(http.post, "/api/scenes/second/activate")
                assert r.status_code == 200, r.text
            while True:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 15))
                if msg["type"] == "scene" and msg["scene_id"] == "second":
                    scene = msg
                    break
            try:  # node c's stream session is asked to reconnect to the new scene
                while True:
                    await asyncio.wait_for(stream.recv(), 15)
            except websockets.ConnectionClosed as exc:
                code = exc.rcvd.code if exc.rcvd else None
        finally:
            await ws.close()
        return presets, scene, code

    presets, scene, code = asyncio.run(go())
    assert scene["plan"]["bounds"] == [-2.0, -2.0, 2.0, 2.0]
    assert code == 4001
    version = a.state()["version"]
    docs = wait_for(lambda: converged([a, b, c], version), 15, "all nodes on the new scene")
    assert {d["scene_id"] for d in docs} == {"second"}
    for node in (a, b, c):
        with node.client() as http:
            assert [x["id"] for x in http.get("/api/scenes").json()["scenes"]] == [
                "bundle",
                "second",
            ]
            assert http.get("/api/presets").json()["presets"] == []  # presets are per scene
    with c.client() as http:  # back to the first scene, from the third node
        assert http.post("/api/scenes/bundle/activate").status_code == 200
        listed = http.get("/api/presets").json()["presets"]
    assert [x["name"] for x in listed] == ["cue-a"]
    assert [x["name"] for x in presets["presets"]] == ["cue-a"]
    version = c.state()["version"]
    wait_for(lambda: converged([a, b, c], version), 15, "all nodes back on the first scene")
    # a fade running on node a is stopped by an edit on node b
    with a.client() as http:
        r = http.post("/api/presets/cue-a/recall", json={"fade": 30})
        assert r.status_code == 200, r.text
    wait_for(lambda: c.state()["fading"] is not None, 10, "the fade shown on node c")
    with b.client() as http:
        r = http.patch("/api/state", json={"ops": [{"op": "set_tone", "tone": [1, 1, 1]}]})
        assert r.status_code == 200, r.text
    time.sleep(0.5)
    docs = wait_for(lambda: converged([a, b, c], r.json()["version"]), 10, "no fade step after")
    assert all(d["fading"] is None for d in docs)


def test_a_node_killed_and_restarted_catches_up(three: tuple[list[Node], Proxy]) -> None:
    (a, b, c), _ = three
    with b.client() as http:
        r = http.patch("/api/state", json={"ops": [{"op": "set_tone", "tone": [0.3, 0.3, 0.4]}]})
        assert r.status_code == 200, r.text
        acked = r.json()["version"]
        assert http.put("/api/presets/before-kill").status_code == 200
    b.kill()  # right after the acknowledgement
    with a.client() as http:
        for i in range(3):
            r = http.patch("/api/state", json={"ops": [_light(f"while-down-{i}")]})
            assert r.status_code == 200, r.text
    b.start().wait_ready()
    docs = wait_for(lambda: converged([a, b, c], acked + 3), 15, "the restarted node caught up")
    same_document(docs)
    assert docs[1]["state"]["tone"] == [0.3, 0.3, 0.4]
    with b.client() as http:
        assert "before-kill" in [x["name"] for x in http.get("/api/presets").json()["presets"]]
        # and it takes part again: its edit reaches the others
        r = http.patch("/api/state", json={"ops": [{"op": "remove_light", "id": "while-down-0"}]})
        assert r.status_code == 200, r.text
    wait_for(lambda: converged([a, b, c], acked + 4), 15, "b's edit everywhere")


async def _frame(ws: ClientConnection, seq: int) -> p.Relit:
    await ws.send(p.encode(p.Frame(seq, time.monotonic(), (p.FrameView("v", POSE, FRAME),))))
    while True:
        m = p.decode(await asyncio.wait_for(ws.recv(), 20))
        if isinstance(m, p.Relit):
            return m


FRAME = jpeg(w=32, h=24)


def test_a_node_cut_off_from_redis_serves_its_last_state_refuses_edits_and_catches_up(
    three: tuple[list[Node], Proxy], redis_server: RedisServer
) -> None:
    (a, b, c), proxy = three

    async def go() -> dict[str, Any]:
        out: dict[str, Any] = {}
        stream = await websockets.connect(c.ws + "/ws/stream", open_timeout=10, max_size=None)
        control = None
        try:
            await stream.send(p.encode(p.Hello(views=(SPEC,))))
            assert isinstance(p.decode(await asyncio.wait_for(stream.recv(), 10)), p.Welcome)
            out["before"] = await _frame(stream, 1)
            proxy.cut()
            out["health"] = await asyncio.to_thread(
                wait_for,
                lambda: (h := c.health()) is not None and h["store"] == "degraded" and h,
                10,
                "node c degraded",
            )
            out["up"] = await asyncio.to_thread(metric, c, "andon_store_up")
            with c.client() as http:
                out["refused"] = await asyncio.to_thread(
                    http.patch, "/api/state", json={"ops": [{"op": "set_time", "time": 5}]}
                )
            control = await _control(c)
            await control.send(
                json.dumps({"type": "edit", "id": "e", "ops": [{"op": "set_time", "time": 6}]})
            )
            while True:
                msg = json.loads(await asyncio.wait_for(control.recv(), 10))
                if msg["type"] == "error" and msg["id"] == "e":
                    out["control"] = msg
                    break
            with a.client() as http:  # the others go on
                for t in (7, 8):
                    r = await asyncio.to_thread(
                        http.patch, "/api/state", json={"ops": [{"op": "set_time", "time": t}]}
                    )
                    assert r.status_code == 200, r.text
                out["moved_to"] = r.json()["version"]
            out["during"] = await _frame(stream, 2)
            out["c_during"] = await asyncio.to_thread(c.state)
            proxy.restore()
            out["back"] = await asyncio.to_thread(
                wait_for,
                lambda: (h := c.health()) is not None and h["store"] == "ok" and h,
                15,
                "node c reachable again",
            )
            await asyncio.to_thread(
                wait_for,
                lambda: converged([a, b, c], out["moved_to"]),
                15,
                "node c caught up",
            )
            out["after"] = await _frame(stream, 3)
            out["up_after"] = await asyncio.to_thread(metric, c, "andon_store_up")
        finally:
            proxy.restore()
            await stream.close()
            if control is not None:
                await control.close()
        return out

    out = asyncio.run(go())
    before, during, after = out["before"], out["during"], out["after"]
    v0 = before.state_version
    # cut off: still streaming, with the last state it had
    assert during.state_version == v0 == out["c_during"]["version"]
    assert out["health"]["status"] == "degraded" and out["health"]["store_error"]
    assert out["up"] == 0.0
    refused = out["refused"]
    assert refused.status_code == 503
    body = refused.json()
    assert body["code"] == "store_unavailable" and body["field"] == "store"
    assert f"127.0.0.1:{proxy.port}" in body["detail"] and "unreachable" in body["detail"]
    assert body["current_version"] == v0
    assert out["control"]["code"] == "store_unavailable"
    assert "unreachable" in out["control"]["message"]
    # back: caught up with what the others did meanwhile, refused edits never applied
    assert out["back"]["status"] == "ok" and out["up_after"] == 1.0
    assert after.state_version == out["moved_to"] == v0 + 2
    assert c.state()["state"]["time"] == 8.0


def _dead(node: Node) -> bool:
    h = node.health()
    return h is not None and h["store"] == "degraded"


def _ok(node: Node) -> bool:
    h = node.health()
    return h is not None and h["store"] == "ok"


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


def test_redis_stalled_then_crashed_and_restarted_nodes_reconnect_and_resync(
    tmp_path: Path, tiny: Path
) -> None:
    server = RedisServer(tmp_path / "redis", persistent=True).start()
    try:
        with cluster([server.url] * 3, "restart", tmp_path / "shared", tiny, tmp_path) as nodes:
            a, b, _ = nodes
            # stalled (SIGSTOP): connections stay open, nothing answers
            server.pause()
            try:
                for n in nodes:
                    wait_for(lambda n=n: _dead(n), 10, f"{n.name} degraded by a silent Redis")
            finally:
                server.resume()
            for n in nodes:
                wait_for(lambda n=n: _ok(n), 10, f"{n.name} back after the stall")
            with a.client() as http:
                r = http.patch("/api/state", json={"ops": [{"op": "set_glare", "sigma": 2.5}]})
                assert r.status_code == 200, r.text
                acked = r.json()["version"]
            server.kill()  # a crash right after the acknowledgement
            for n in nodes:
                wait_for(lambda n=n: _dead(n), 10, f"{n.name} degraded by a dead Redis")
            with b.client() as http:
                r = http.patch("/api/state", json={"ops": [{"op": "set_glare", "sigma": 9}]})
            assert r.status_code == 503 and r.json()["code"] == "store_unavailable"
            failures = [metric(n, "andon_store_failures_total") for n in nodes]
            time.sleep(2.0)
            during = [
                metric(n, "andon_store_failures_total") - f
                for n, f in zip(nodes, failures, strict=True)
            ]
            # back-off: a few attempts in 2 s (0.1 s doubling to 0.8 s), not a tight loop
            assert all(1 <= d <= 12 for d in during), during
            server.start()  # the same port and folder: the append-only file is replayed
            with server.client() as r:
                assert int(r.get("{restart}:version")) == acked
            for n in nodes:
                wait_for(lambda n=n: _ok(n), 15, f"{n.name} reconnected")
            docs = wait_for(lambda: converged(nodes, acked), 10, "nodes resynchronised")
            assert docs[2]["state"]["glare"]["sigma"] == 2.5
            with b.client() as http:
                r = http.patch("/api/state", json={"ops": [{"op": "set_glare", "sigma": 3.0}]})
                assert r.status_code == 200, r.text
            docs = wait_for(lambda: converged(nodes, acked + 1), 10, "b's edit everywhere")
            assert docs[0]["state"]["glare"]["sigma"] == 3.0
    finally:
        server.kill()


def test_redis_restarted_empty_is_healed_from_the_nodes(tmp_path: Path, tiny: Path) -> None:
    server = RedisServer(tmp_path / "redis").start()  # no persistence at all
    try:
        with cluster([server.url] * 2, "empty", tmp_path / "shared", tiny, tmp_path) as nodes:
            a, b = nodes
            with a.client() as http:
                for t in (1, 2, 3):
                    r = http.patch("/api/state", json={"ops": [{"op": "set_time", "time": t}]})
                    assert r.status_code == 200, r.text
                acked = r.json()["version"]
            wait_for(lambda: converged(nodes, acked), 10, "b at a's version")
            server.kill()
            for n in nodes:
                wait_for(lambda n=n: _dead(n), 10, f"{n.name} degraded")
            server.start()  # everything is gone from Redis
            for n in nodes:
                wait_for(lambda n=n: _ok(n), 15, f"{n.name} reconnected")
            with server.client() as r:  # a node wrote its state back: versions never go back
                wait_for(lambda: r.get("{empty}:version") == str(acked), 10, "the store healed")
                assert r.get("{empty}:active") == "bundle"
            with b.client() as http:
                r = http.patch("/api/state", json={"ops": [{"op": "set_time", "time": 4}]})
                assert r.status_code == 200, r.text
                assert r.json()["version"] == acked + 1
            docs = wait_for(lambda: converged(nodes, acked + 1), 10, "both nodes go on")
            assert docs[0]["state"]["time"] == 4.0
    finally:
        server.kill()
