"""The stream endpoint: several sessions against one state, latest frame wins, bad messages,
floods, slow and vanishing clients, exposure, scene changes."""

from __future__ import annotations

import asyncio
import json
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import websockets
from test_server_harness import (
    POSE,
    VIEW,
    VIEW_R,
    Running,
    decode,
    frame,
    get_text,
    hello,
    jpeg,
    open_stream,
    recv,
    recv_until,
    run,
    running_service,
    serving,
    settings_for,
    tiny_scene,
)

from andon import protocol as p
from andon.engine.bundle import load_bundle
from andon.engine.errors import InputError
from andon.engine.lighting import LightingState, parse_lighting_state
from andon.engine.reference import View
from andon.engine.renderer import ReferenceRenderer


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


@pytest.fixture
def service(tmp_path: Path, tiny: Path) -> Iterator[Running]:
    yield from serving(tmp_path, tiny)


class FakeRenderer:
    """Fills each view with a grey level of the state's light count, after `delay_s`."""

    name = "fake"

    def __init__(self, delay_s: float = 0.0, noise: bool = False) -> None:
        self.delay_s = delay_s
        self.noise = noise
        self.calls = 0

    def relight(self, views: Sequence[View], state: LightingState) -> list[np.ndarray]:
        self.calls += 1
        time.sleep(self.delay_s)
        out = []
        for v in views:
            if self.noise:
                rng = np.random.default_rng(self.calls)
                out.append(rng.integers(0, 256, v.image.shape, dtype=np.uint8))
            else:
                out.append(np.full_like(v.image, 40 * len(state.lights) + 20))
        return out

    def close(self) -> None:
        pass


def _edit(running: Running, ops: list[dict[str, Any]]) -> int:
    with running.client() as c:
        r = c.patch("/api/state", json={"ops": ops})
    assert r.status_code == 200, r.text
    version: int = r.json()["version"]
    return version


def test_relit_frame_matches_the_reference_renderer(service: Running, tiny: Path) -> None:
    async def go() -> p.Relit:
        ws, _ = await open_stream(service)
        await ws.send(frame(1))
        relit, _ = await recv_until(ws, p.Relit)
        await ws.close()
        return relit

    relit = run(go())
    state = parse_lighting_state((tiny / "state.json").read_text(), "state.json")
    captured = decode(jpeg())
    expected = ReferenceRenderer(load_bundle(tiny)).relight(
        [View(captured, VIEW.intrinsics(), POSE)], state.model_copy(update={"version": 1})
    )[0]
    got = decode(relit.views[0].jpeg).astype(int)
    assert relit.state_version == service.services.live.version
    # JPEG q90 round trip of the reply: a few code values
    assert np.abs(got - expected.astype(int)).mean() < 2.0
    # the light makes part of the frame brighter than the toned, unlit level 10 + 0.5·50
    assert got.max() > 45 and np.median(got) >= 34
    assert set(relit.timings.to_wire()) == {"decode_ms", "queue_ms", "render_ms", "encode_ms"}
    assert relit.timings.render_ms > 0


def test_two_hmds_and_an_observer_each_get_their_own_sequence(service: Running) -> None:
    async def client(role: str, views: tuple[p.ViewSpec, ...], seqs: range) -> list[p.Relit]:
        ws, welcome = await open_stream(service, hello(views=views, role=role))
        assert welcome.scene_id == "bundle"
        names = tuple(v.name for v in views)
        out = []
        for s in seqs:  # one frame in flight at a time: every frame is rendered
            await ws.send(frame(s, names))
            m = await recv(ws)
            assert isinstance(m, p.Relit), m
            out.append(m)
        await ws.close()
        return out

    async def go() -> list[list[p.Relit]]:
        return list(
            await asyncio.gather(
                client("hmd", (VIEW, VIEW_R), range(100, 104)),
                client("hmd", (VIEW, VIEW_R), range(500, 504)),
                client("observer", (VIEW,), range(0, 4)),
            )
        )

    a, b, obs = run(go())
    assert [m.seq for m in a] == [100, 101, 102, 103]
    assert [m.seq for m in b] == [500, 501, 502, 503]
    assert [m.seq for m in obs] == [0, 1, 2, 3]
    assert all(len(m.views) == 2 for m in a + b) and all(len(m.views) == 1 for m in obs)
    version = service.services.live.version
    assert {m.state_version for m in a + b + obs} == {version}


def test_named_rig_of_the_scene_resolves_its_views(service: Running) -> None:
    async def go() -> tuple[p.Welcome, p.Relit]:
        ws, welcome = await open_stream(service, p.encode(p.Hello(rig="stereo")))
        await ws.send(frame(1, ("right", "left")))
        relit, _ = await recv_until(ws, p.Relit)
        await ws.close()
        return welcome, relit

    welcome, relit = run(go())
    assert [v.name for v in welcome.views] == ["left", "right"]
    assert [v.name for v in relit.views] == ["right", "left"]


def test_an_edit_reaches_the_next_frame(service: Running) -> None:
    async def go() -> tuple[p.Relit, p.Relit, int]:
        ws, _ = await open_stream(service)
        await ws.send(frame(1))
        before, _ = await recv_until(ws, p.Relit)
        version = await asyncio.to_thread(
            _edit,
            service,
            [{"op": "update_light", "id": "key", "set": {"intensity": 400.0}}],
        )
        await ws.send(frame(2))
        after, _ = await recv_until(ws, p.Relit)
        await ws.close()
        return before, after, version

    before, after, version = run(go())
    assert after.state_version == version == before.state_version + 1
    a, b = decode(before.views[0].jpeg).astype(int), decode(after.views[0].jpeg).astype(int)
    assert (b - a).max() > 50  # where the light is, much brighter


def test_exposure_is_divided_out_of_the_real_light(service: Running) -> None:
    async def go(exposure: float | None) -> np.ndarray:
        ws, _ = await open_stream(service)
        view = p.FrameView("left", POSE, jpeg(), exposure)
        await ws.send(p.encode(p.Frame(1, 0.0, (view,))))
        relit, _ = await recv_until(ws, p.Relit)
        await ws.close()
        return decode(relit.views[0].jpeg).astype(float)

    normal, doubled = run(go(None)), run(go(2.0))
    # c' = 10 + tone·(60 − 10)/exposure + ΔE: the real part halves (25 → 12.5) everywhere
    diff = normal - doubled
    assert abs(float(np.median(diff)) - 12.5) < 1.5


def _expect_error(m: p.Message, code: str, field: str | None, words: str) -> None:
    assert isinstance(m, p.Error), m
    assert m.code == code, m
    assert m.field == field, m
    assert words in m.message, m


def test_each_bad_message_gets_an_error_and_the_session_continues(
    tmp_path: Path, tiny: Path
) -> None:
    settings = settings_for(tmp_path, tiny, max_frame_bytes=64 * 1024)
    nan_pose = msgpack.packb(
        {
            "type": "frame",
            "seq": 4,
            "capture_time": 0.0,
            "views": [
                {
                    "name": "left",
                    "pose": {"position": [0.0, float("nan"), 1.0], "quaternion": [1, 0, 0, 0]},
                    "jpeg": jpeg(),
                }
            ],
        },
        use_bin_type=True,
    )
    bad_quat = msgpack.packb(
        {
            "type": "frame",
            "seq": 5,
            "capture_time": 0.0,
            "views": [
                {
                    "name": "left",
                    "pose": {"position": [0.0, 0.0, 1.0], "quaternion": [0.9, 0, 0, 0]},
                    "jpeg": jpeg(),
                }
            ],
        },
        use_bin_type=True,
    )
    corrupt = b"\xff\xd8\xff" + bytes(range(256)) * 4
    cases: list[tuple[bytes | str, str, str | None, str]] = [
        (frame(1, image=corrupt), p.BAD_JPEG, "views[0].jpeg", "do not decode"),
        (frame(2, ("left", "right")), p.VIEW_MISMATCH, "views", "expected 1 views named ['left']"),
        (frame(3, ("middle",)), p.VIEW_MISMATCH, "views", "got 1: ['middle']"),
        (nan_pose, p.BAD_POSE, "views[0].pose.position", "finite"),
        (bad_quat, p.BAD_POSE, "views[0].pose.quaternion", "unit quaternion"),
        (frame(6, image=jpeg(w=64, h=48)), p.BAD_JPEG, "views[0].jpeg", "expected a 48x36 image"),
        (frame(7, image=b"\xff\xd8\xff" + b"\x00" * 70_000), p.TOO_LARGE, None, "at most 65536"),
        (msgpack.packb([1, 2, 3]), p.BAD_MESSAGE, None, "expected a msgpack map, got list"),
        (b"\xc1\xc1", p.BAD_MESSAGE, None, "undecodable"),
        ("hello as text", p.BAD_MESSAGE, None, "got text"),
        (hello(), p.BAD_MESSAGE, "type", "expected a frame, got hello"),
    ]

    async def go() -> list[p.Message]:
        ws, _ = await open_stream(running)
        replies = []
        for data, *_ in cases:
            await ws.send(data)
            replies.append(await recv(ws))
            await ws.send(frame(99))  # a good frame still gets relit after every bad one
            ok, before = await recv_until(ws, p.Relit)
            assert ok.seq == 99 and before == []
        await ws.close()
        return replies

    with running_service(settings) as running:
        replies = run(go())
        metrics = get_text(running, "/metrics")
    for reply, (_, code, field, words) in zip(replies, cases, strict=True):
        _expect_error(reply, code, field, words)
    assert isinstance(replies[0], p.Error) and replies[0].seq == 1
    assert 'andon_bad_messages_total{code="bad_jpeg"} 2.0' in metrics


def test_unknown_rig_in_hello_is_named_and_a_good_hello_follows(service: Running) -> None:
    async def go() -> tuple[p.Message, p.Welcome]:
        ws = await websockets.connect(service.ws + "/ws/stream", open_timeout=10)
        await ws.send(p.encode(p.Hello(rig="tripod")))
        err = await recv(ws)
        await ws.send(hello())
        welcome = await recv(ws)
        await ws.close()
        assert isinstance(welcome, p.Welcome)
        return err, welcome

    err, welcome = run(go())
    _expect_error(err, p.UNKNOWN_RIG, "rig", "unknown rig 'tripod' (known: ['stereo'])")
    assert welcome.scene_id == "bundle"


def test_a_flood_of_bad_messages_closes_only_that_session(tmp_path: Path, tiny: Path) -> None:
    settings = settings_for(tmp_path, tiny, max_bad_messages=5)

    async def go() -> tuple[int | None, p.Relit]:
        bad, _ = await open_stream(running)
        good, _ = await open_stream(running)
        for i in range(20):
            try:
                await bad.send(frame(i, image=b"\xff\xd8\xffjunk"))
            except websockets.ConnectionClosed:
                break
        try:
            while True:
                await recv(bad, 10)
        except websockets.ConnectionClosed as exc:
            code = exc.rcvd.code if exc.rcvd else None
        await good.send(frame(1))
        relit, _ = await recv_until(good, p.Relit)
        await good.close()
        return code, relit

    with running_service(settings) as running:
        code, relit = run(go())
        closed = get_text(running, "/metrics")
    assert code == 1008
    assert relit.seq == 1
    assert 'andon_sessions_closed_total{reason="flood"} 1.0' in closed


def test_latest_frame_wins_under_load(tmp_path: Path, tiny: Path) -> None:
    settings = settings_for(tmp_path, tiny)
    renderer = FakeRenderer(delay_s=0.15)

    async def go() -> list[p.Message]:
        ws, welcome = await open_stream(running, hello(max_in_flight=2))
        assert welcome.max_in_flight == 2
        for s in range(12):
            await ws.send(frame(s))
            await asyncio.sleep(0.01)
        answered: dict[int, p.Message] = {}
        while len(answered) < 12:
            m = await recv(ws)
            assert isinstance(m, p.Relit | p.Dropped), m
            assert m.seq not in answered, f"seq {m.seq} answered twice"
            answered[m.seq] = m
        await ws.close()
        return [answered[s] for s in range(12)]

    with running_service(settings, renderer_factory=lambda b: renderer) as running:
        replies = run(go())
        metrics = get_text(running, "/metrics")
    dropped = [m for m in replies if isinstance(m, p.Dropped)]
    relit = [m for m in replies if isinstance(m, p.Relit)]
    assert dropped and all(m.reason == p.SUPERSEDED for m in dropped), str(
        [m.reason for m in dropped]
    )
    assert isinstance(replies[-1], p.Relit), "the newest frame is always rendered"
    # 12 frames in ~0.15 s against a 0.15 s renderer: only a few were rendered
    assert len(relit) <= 8
    assert f'andon_frames_dropped_total{{reason="superseded"}} {len(dropped)}.0' in metrics


def test_replies_leave_in_frame_order_when_an_encode_is_slow(
    tmp_path: Path, tiny: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Encodes run side by side in the pool; a slow one must not let the next frame's reply
    overtake it."""
    import andon.server.sessions as sessions

    real = sessions.encode_jpeg
    calls = 0

    def encode(image: np.ndarray, quality: int) -> bytes:
        nonlocal calls
        calls += 1
        if calls == 1:  # the first frame's encode (one view) is slow
            time.sleep(0.4)
        return real(image, quality)

    monkeypatch.setattr(sessions, "encode_jpeg", encode)
    settings = settings_for(tmp_path, tiny)

    async def go() -> list[int]:
        ws, _ = await open_stream(running, hello(max_in_flight=2))
        for s in range(2):
            await ws.send(frame(s))
        seqs = []
        while len(seqs) < 2:
            m = await recv(ws)
            assert isinstance(m, p.Relit), m
            seqs.append(m.seq)
        await ws.close()
        return seqs

    with running_service(settings, renderer_factory=lambda b: FakeRenderer()) as running:
        assert run(go()) == [0, 1]
    assert calls == 2


def test_a_client_that_stops_reading_does_not_delay_another(tmp_path: Path, tiny: Path) -> None:
    """A reads nothing while sending large frames: its replies pile up in the kernel's
    buffers, then in its own bounded outbox (turned into slow_client notices); B keeps
    getting replies quickly throughout."""
    settings = settings_for(tmp_path, tiny, outbox_size=2, max_in_flight=2)
    big = p.ViewSpec("cam", 400.0, 400.0, 319.5, 239.5, 640, 480)
    rng = np.random.default_rng(1)
    big_jpeg = jpeg(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), 640, 480, 95)
    renderer = FakeRenderer(noise=True)

    async def go() -> tuple[list[float], int]:
        raw = socket.socket()
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        raw.connect(("127.0.0.1", running.port))
        slow = await websockets.connect(
            running.ws + "/ws/stream", sock=raw, max_size=None, max_queue=1, open_timeout=10
        )
        await slow.send(hello(views=(big,)))
        fast, _ = await open_stream(running)
        latencies = []
        for s in range(40):
            await slow.send(frame(s, ("cam",), image=big_jpeg))
            if s % 4 == 0:
                t0 = time.perf_counter()
                await fast.send(frame(s))
                await recv_until(fast, p.Relit, timeout=10)
                latencies.append(time.perf_counter() - t0)
        session = [x for x in running.services.sessions.sessions.values() if x.role == "hmd"]
        longest = max(len(x.outbox) for x in session)
        await fast.close()
        slow.transport.abort()  # type: ignore[attr-defined]
        return latencies, longest

    with running_service(settings, renderer_factory=lambda b: renderer) as running:
        latencies, longest = run(go())
        metrics = get_text(running, "/metrics")
    assert max(latencies) < 2.0, latencies
    assert longest <= 2
    line = next(x for x in metrics.splitlines() if 'reason="slow_client"' in x and "total" in x)
    assert float(line.split()[-1]) > 0


class BrokenRenderer(FakeRenderer):
    """Fails its frames from the `fail_from`-th on (0: every frame) with an internal error,
    or with the InputError a frame's own bad input gets (`input_error`)."""

    def __init__(self, fail_from: int | None, input_error: bool = False) -> None:
        super().__init__()
        self.fail_from, self.input_error, self.closed = fail_from, input_error, False

    def relight(self, views: Sequence[View], state: LightingState) -> list[np.ndarray]:
        if self.fail_from is not None and self.calls >= self.fail_from:
            self.calls += 1
            if self.input_error:
                raise InputError("views: expected views of one image size", "views")
            raise KeyError("a half-made cache entry")
        return super().relight(views, state)

    def close(self) -> None:
        self.closed = True


@pytest.mark.parametrize("kind", ["once", "always", "input"])
def test_an_internal_render_error_reopens_the_renderer(
    tmp_path: Path, tiny: Path, kind: str
) -> None:
    """A frame whose rendering fails inside the renderer gets `render_failed`, and the
    scene's renderer is opened afresh (what it kept between frames may be half updated):
    the next frames are rendered by the new one, the old one is closed. A renderer that
    fails every frame is reopened at most once in REOPEN_MIN_S; a frame's own bad input
    (an InputError) reopens nothing."""
    opened: list[BrokenRenderer] = []

    def factory(_bundle: Any) -> BrokenRenderer:
        first = not opened
        fail_from = {"once": 1 if first else None, "always": 0, "input": 1 if first else None}
        opened.append(BrokenRenderer(fail_from[kind], input_error=kind == "input"))
        return opened[-1]

    async def go() -> list[p.Message]:
        ws, _ = await open_stream(running)
        replies = []
        for s in range(4):
            await ws.send(frame(s))
            replies.append(await recv(ws))
        await ws.close()
        return replies

    with running_service(settings_for(tmp_path, tiny), renderer_factory=factory) as running:
        replies = run(go())
        with running.client() as c:
            health = c.get("/api/health").json()
    kinds = [type(m).__name__ for m in replies]
    if kind == "once":
        assert kinds == ["Relit", "Error", "Relit", "Relit"], replies
        assert replies[1].code == p.RENDER_FAILED and "half-made" in replies[1].message
        assert len(opened) == 2 and opened[0].closed and opened[1].calls == 2
        assert health["renderers_reopened"] == 1
    elif kind == "always":
        assert kinds == ["Error"] * 4, replies
        assert len(opened) == 2 and health["renderers_reopened"] == 1
    else:
        assert kinds == ["Relit", "Error", "Error", "Error"], replies
        assert len(opened) == 1 and health["renderers_reopened"] == 0


def test_a_client_vanishing_mid_frame_does_not_disturb_others(service: Running) -> None:
    async def go() -> p.Relit:
        other, _ = await open_stream(service)
        for _ in range(3):
            gone, _ = await open_stream(service)
            await gone.send(frame(1))
            gone.transport.abort()  # type: ignore[attr-defined]  # vanish, no close frame
        raw = socket.create_connection(("127.0.0.1", service.port))
        raw.sendall(b"GET /ws/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n")
        raw.close()  # half a handshake
        await other.send(frame(5))
        relit, _ = await recv_until(other, p.Relit)
        await other.close()
        return relit

    relit = run(go())
    assert relit.seq == 5
    deadline = time.monotonic() + 10
    while service.services.sessions.sessions and time.monotonic() < deadline:
        time.sleep(0.05)
    assert service.services.sessions.sessions == {}


def test_activating_another_scene_asks_sessions_to_reconnect(service: Running, tiny: Path) -> None:
    from andon.server.bundles import zip_folder

    with service.client() as c:
        r = c.post(
            "/api/scenes?id=second",
            content=zip_folder(tiny),
            headers={"content-type": "application/zip"},
        )
        assert r.status_code == 201, r.text

    async def go() -> int | None:
        ws, _ = await open_stream(service)
        with service.client() as c:
            await asyncio.to_thread(c.post, "/api/scenes/second/activate")
        try:
            while True:
                await recv(ws, 10)
        except websockets.ConnectionClosed as exc:
            return exc.rcvd.code if exc.rcvd else None

    assert run(go()) == 4001

    async def again() -> p.Welcome:
        ws, welcome = await open_stream(service)
        await ws.close()
        return welcome

    assert run(again()).scene_id == "second"


def test_viewer_token_is_needed_to_stream(tmp_path: Path, tiny: Path) -> None:
    settings = settings_for(tmp_path, tiny, viewer_token="watch", operator_token="run")

    async def go() -> tuple[p.Message, p.Welcome, p.Welcome]:
        ws = await websockets.connect(running.ws + "/ws/stream", open_timeout=10)
        await ws.send(hello())
        refused = await recv(ws)
        try:
            await recv(ws, 5)
        except websockets.ConnectionClosed as exc:
            assert exc.rcvd is not None and exc.rcvd.code == 4401
        ws2, in_hello = await open_stream(running, hello(token="watch"))
        await ws2.close()
        ws4 = await websockets.connect(running.ws + "/ws/stream?token=run", open_timeout=10)
        await ws4.send(hello())
        welcome = await recv(ws4)
        await ws4.close()
        assert isinstance(welcome, p.Welcome)
        return refused, in_hello, welcome

    with running_service(settings) as running:
        refused, a, b = run(go())
    _expect_error(refused, p.UNAUTHORIZED, "token", "expected a valid token, got none")
    assert a.session_id != b.session_id


def test_welcome_names_limits_and_lowers_in_flight(service: Running) -> None:
    async def go() -> p.Welcome:
        ws, welcome = await open_stream(service, hello(max_in_flight=8))
        await ws.close()
        return welcome

    welcome = run(go())
    assert welcome.max_in_flight == service.settings.max_in_flight
    assert welcome.limits["max_frame_bytes"] == service.settings.max_frame_bytes
    assert welcome.state_version == service.services.live.version
    assert json.dumps(welcome.limits)  # plain numbers


def test_jpeg_codec_keeps_the_rgb_channel_order() -> None:
    """The engine's images are RGB; a JPEG on the wire is an ordinary colour JPEG (what any
    decoder shows): red stays red both ways, through the server's codec and the client's."""
    import cv2

    from andon.client.streaming import _decode_all
    from andon.server import sessions

    h, w = 32, 48
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, :16, 0] = 255  # red | green | blue bands
    rgb[:, 16:32, 1] = 255
    rgb[:, 32:, 2] = 255
    bands = [
        (slice(4, -4), slice(2, 14)),
        (slice(4, -4), slice(18, 30)),
        (slice(4, -4), slice(34, 46)),
    ]

    def means(img: np.ndarray) -> np.ndarray:
        return np.array([img[ys, xs].reshape(-1, 3).mean(axis=0) for ys, xs in bands])

    expected = np.eye(3) * 255.0  # band k holds only channel k
    data = sessions.encode_jpeg(rgb, 95)
    as_bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_allclose(means(as_bgr[..., ::-1]), expected, atol=12.0)

    spec = p.ViewSpec("left", 40.0, 40.0, w / 2, h / 2, w, h)
    ok, from_bgr = cv2.imencode(".jpg", rgb[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    decoded = sessions.decode_jpeg(from_bgr.tobytes(), spec, "views[0].jpeg")
    assert decoded.dtype == np.uint8 and decoded.flags.c_contiguous
    np.testing.assert_allclose(means(decoded), expected, atol=12.0)

    (client_view,) = _decode_all([p.RelitImage("left", data)])
    np.testing.assert_allclose(means(client_view), expected, atol=12.0)


def test_stream_negotiates_no_per_message_compression(service: Running) -> None:
    """A client offering permessage-deflate (websockets' default) gets none: the frames are
    JPEGs, which only cost CPU to deflate."""

    async def go() -> list[Any]:
        ws, _ = await open_stream(service, compression="deflate")
        try:
            return list(ws.protocol.extensions)
        finally:
            await ws.close()

    assert asyncio.run(go()) == []
