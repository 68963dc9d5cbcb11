"""Health and Prometheus metrics (both without a token, for probes and scrapers)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from andon.protocol import PROTOCOL_VERSION
from andon.server.services import services_of

router = APIRouter(tags=["health"])


@router.get("/api/health")
async def health(request: Request) -> dict[str, Any]:
    """200 with what is running: scene, renderer, state version, sessions, auth mode, and
    the store. A node that cannot reach its shared store still answers 200 (it keeps
    serving streams with its last state) with ``status`` and ``store`` ``"degraded"`` and
    the reason in ``store_error``; edits are refused there meanwhile (docs/cluster.md)."""
    svc = services_of(request)
    ready = svc.live.doc is not None
    store = svc.live.health
    status = "starting" if not ready else "ok" if store.ok else "degraded"
    return {
        "status": status,
        "store_kind": svc.store.kind,
        **store.to_json(),
        "scene_id": svc.live.scene_id,
        "renderer": svc.worker.renderer_name,
        "state_version": svc.live.version,
        "sessions": len(svc.sessions.sessions),
        "control_subscribers": len(svc.hub.subscribers),
        "frames_rendered": svc.worker.frames_rendered,
        "renderers_reopened": svc.worker.renderers_reopened,
        "frame_queue": svc.worker.queued_frames,
        "protocol": PROTOCOL_VERSION,
        "auth": svc.guard.describe(),
    }


@router.get("/metrics")
async def metrics(request: Request) -> Response:
    """Prometheus text exposition of the andon_* metrics."""
    m = services_of(request).metrics
    m.frame_queue_depth.set(services_of(request).worker.queued_frames)
    return Response(m.render(), media_type=m.content_type)
