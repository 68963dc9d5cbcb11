"""Health and Prometheus metrics: the names exist and the counters move."""

from __future__ import annotations

import asyncio
import re
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from test_server_harness import (
    Running,
    frame,
    get_text,
    open_stream,
    recv_until,
    serving,
    tiny_scene,
)

from andon import protocol as p


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


@pytest.fixture
def service(tmp_path: Path, tiny: Path) -> Iterator[Running]:
    yield from serving(tmp_path, tiny)


NAMES = [
    "andon_frames_received_total",
    "andon_frames_relit_total",
    "andon_frames_dropped_total",
    "andon_bad_messages_total",
    "andon_sessions_closed_total",
    "andon_stage_seconds_bucket",
    "andon_stage_seconds_count",
    "andon_sessions",
    "andon_control_subscribers",
    "andon_state_version",
    "andon_edits_total",
    "andon_frame_queue_depth",
    "andon_uploads_total",
]


def _value(text: str, name: str, labels: str = "") -> float:
    pattern = re.escape(name + (("{" + labels + "}") if labels else "")) + r" ([0-9.e+-]+)"
    m = re.search(pattern, text)
    return float(m.group(1)) if m else 0.0


def test_health_reports_what_runs(service: Running) -> None:
    with service.client() as c:
        h = c.get("/api/health").json()
    assert h["status"] == "ok"
    assert h["protocol"] == p.PROTOCOL_VERSION
    assert h["state_version"] == service.services.live.version
    assert h["sessions"] == 0 and h["frame_queue"] == 0


def test_metrics_names_exist_and_counters_move(service: Running) -> None:
    before = get_text(service, "/metrics")
    for name in NAMES:
        assert name in before, name

    async def go() -> str:
        ws, _ = await open_stream(service)
        await ws.send(frame(1))
        await recv_until(ws, p.Relit)
        await ws.send(frame(2, image=b"\xff\xd8\xffno"))
        await recv_until(ws, p.Error)
        during = await asyncio.to_thread(get_text, service, "/metrics")
        await ws.close()
        return during

    during = asyncio.run(go())
    with service.client() as c:
        c.patch("/api/state", json={"ops": [{"op": "set_tone", "tone": [1, 1, 1]}]})
        c.patch("/api/state", json={"ops": [{"op": "remove_light", "id": "ghost"}]})
    after = get_text(service, "/metrics")
    assert _value(during, "andon_sessions", 'role="hmd"') == 1.0
    assert _value(after, "andon_frames_received_total", 'role="hmd"') == 2.0
    assert _value(after, "andon_frames_relit_total", 'role="hmd"') == 1.0
    assert _value(after, "andon_bad_messages_total", 'code="bad_jpeg"') == 1.0
    for stage in ("decode", "queue", "render", "encode", "total"):
        assert _value(after, "andon_stage_seconds_count", f'stage="{stage}"') >= 1.0, stage
    assert _value(after, "andon_edits_total", 'result="accepted"') == 1.0
    assert _value(after, "andon_edits_total", 'result="unknown"') == 1.0
    assert _value(after, "andon_state_version") == service.services.live.version
    assert _value(after, "andon_sessions", 'role="hmd"') == 0.0
