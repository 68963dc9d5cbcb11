"""The operator page's live views: stream sessions, previews (relit or false-colour) of a
session's view or of the service's virtual observer camera, and illuminance probes.

A source is ``observer`` or ``<session id>:<view name>``. Read-outs use the float64
reference on the engine thread; previews of the observer are rendered there too (with the
active renderer) and cached per lighting-state version.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from pydantic import BaseModel, Field, field_validator

from andon.engine.reference import View
from andon.server.readouts import (
    Camera,
    ObserverCamera,
    default_observer,
    false_colour,
    observer_capture,
    probe,
    scale_bar,
    scale_colours,
)
from andon.server.security import require_operator, require_viewer
from andon.server.services import Services, services_of
from andon.server.sessions import encode_jpeg
from andon.server.worker import EngineScene, NoScene

router = APIRouter(prefix="/api", tags=["preview"])
NO_STORE = {"Cache-Control": "no-store"}


class ObserverBody(BaseModel):
    """The virtual observer camera: metres, degrees, pixels."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_deg: float = Field(default=60.0, gt=5.0, lt=170.0)
    width: int = Field(default=160, ge=16, le=640)

    @field_validator("position", "target")
    @classmethod
    def _finite(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError(f"expected finite numbers, got {list(v)}")
        return v


class ProbeBody(BaseModel):
    """A point of a source's image: x, y in [0, 1] from its top-left corner."""

    source: str = "observer"
    x: float = Field(ge=0.0, le=1.0)
    y: float = Field(ge=0.0, le=1.0)


async def _engine(svc: Services, fn: Any) -> Any:
    try:
        return await asyncio.wrap_future(svc.worker.call(fn))
    except NoScene:
        raise HTTPException(409, "no scene is active yet") from None


async def _observer(svc: Services) -> ObserverCamera:
    if svc.observer is None:
        width = svc.settings.preview_width
        svc.observer = await _engine(svc, lambda es: default_observer(es, width))
    assert svc.observer is not None
    return svc.observer


def _observer_camera(es: EngineScene, obs: ObserverCamera) -> Camera:
    intr, pose = obs.camera()
    key = ("capture", obs)
    if key not in es.cache:
        es.cache.clear()
        es.cache[key] = observer_capture(es, intr, pose)
    return Camera(intr, pose, es.cache[key], None)


def _session_camera(svc: Services, source: str) -> tuple[Camera, Any]:
    sid, _, view = source.partition(":")
    session = svc.sessions.sessions.get(sid)
    if session is None:
        raise HTTPException(
            404, f"unknown source {source!r}: expected 'observer' or 'SESSION:VIEW'"
        )
    last = session.last
    if last is None:
        raise HTTPException(409, f"session {sid} has sent no relit frame yet")
    names = [v.name for v in session.views]
    if view not in session.spec:
        raise HTTPException(404, f"unknown view {view!r} of session {sid} (known: {names})")
    i = [n for n in last.relit].index(view) if view in last.relit else 0
    v = last.views[i]
    return Camera(v.intrinsics, v.pose, v.image, last.exposures[i]), last


@router.get("/sessions", dependencies=[Depends(require_viewer)])
async def sessions(request: Request) -> dict[str, Any]:
    """The open stream sessions."""
    return {"sessions": services_of(request).sessions.list()}


@router.get("/observer", dependencies=[Depends(require_viewer)])
async def get_observer(request: Request) -> dict[str, Any]:
    return (await _observer(services_of(request))).to_json()


@router.put("/observer", dependencies=[Depends(require_operator)])
async def put_observer(request: Request, body: ObserverBody) -> dict[str, Any]:
    """Move the virtual observer camera."""
    d = [b - a for a, b in zip(body.position, body.target, strict=True)]
    if math.hypot(*d) < 1e-6:
        raise HTTPException(422, "expected a target away from the position, got the same point")
    obs = ObserverCamera(body.position, body.target, body.fov_deg, body.width)
    svc = services_of(request)
    svc.observer = obs
    return obs.to_json()


@router.get("/preview", dependencies=[Depends(require_viewer)])
async def preview(
    request: Request,
    source: str = Query(default="observer"),
    mode: str = Query(default="relit", pattern="^(relit|falsecolor)$"),
    min_lux: float | None = Query(default=None, gt=0),
    max_lux: float | None = Query(default=None, gt=0),
) -> Response:
    """A JPEG of the source: its relit image, or the false-colour illuminance map (scale in
    the X-Andon-Lux-Min / X-Andon-Lux-Max headers, lux, log10)."""
    svc = services_of(request)
    state = svc.live.render_state
    headers = dict(NO_STORE)
    headers["X-Andon-State-Version"] = str(state.version)
    if source == "observer":
        obs = await _observer(svc)
        if mode == "relit":
            key = ("relit", obs, state.version)

            def render(es: EngineScene) -> Any:
                if key not in es.cache:
                    cam = _observer_camera(es, obs)
                    assert cam.captured is not None
                    img = es.renderer.relight(
                        [View(cam.captured, cam.intrinsics, cam.pose)], state
                    )[0]
                    es.cache[key] = img
                return es.cache[key]

            image = await _engine(svc, render)
            jpeg = await asyncio.get_running_loop().run_in_executor(
                svc.pool, encode_jpeg, image, 85
            )
            return Response(jpeg, media_type="image/jpeg", headers=headers)
        colours = await _engine(
            svc, lambda es: false_colour(es, _observer_camera(es, obs), state, min_lux, max_lux)
        )
    else:
        cam, last = _session_camera(svc, source)
        headers["X-Andon-Seq"] = str(last.seq)
        if mode == "relit":
            view = source.partition(":")[2]
            headers["X-Andon-State-Version"] = str(last.state_version)
            return Response(last.relit[view], media_type="image/jpeg", headers=headers)
        colours = await _engine(svc, lambda es: false_colour(es, cam, state, min_lux, max_lux))
    image, lo, hi = colours
    headers["X-Andon-Lux-Min"] = f"{lo:.6g}"
    headers["X-Andon-Lux-Max"] = f"{hi:.6g}"
    jpeg = await asyncio.get_running_loop().run_in_executor(svc.pool, encode_jpeg, image, 90)
    return Response(jpeg, media_type="image/jpeg", headers=headers)


@router.get("/falsecolor/scale", dependencies=[Depends(require_viewer)])
async def falsecolor_scale(
    min_lux: float = Query(default=1.0, gt=0), max_lux: float = Query(default=1000.0, gt=0)
) -> dict[str, Any]:
    """The false-colour ramp (CSS colours, bottom to top) and log-spaced ticks."""
    return {"colours": scale_colours(), "ticks": scale_bar(min_lux, max(max_lux, min_lux * 1.001))}


@router.post("/probe", dependencies=[Depends(require_viewer)])
async def probe_point(request: Request, body: ProbeBody) -> dict[str, Any]:
    """The illuminance (lux) at a point of a source's image, split into the real light
    (after tone), each virtual light and each baked light."""
    svc = services_of(request)
    state = svc.live.render_state
    if body.source == "observer":
        obs = await _observer(svc)

        def run(es: EngineScene) -> Any:
            cam = _observer_camera(es, obs)
            return _probe(es, cam, state, body)

        result = await _engine(svc, run)
    else:
        cam, _ = _session_camera(svc, body.source)
        result = await _engine(svc, lambda es: _probe(es, cam, state, body))
    return {"source": body.source, **result}


def _probe(es: EngineScene, cam: Camera, state: Any, body: ProbeBody) -> dict[str, Any]:
    w, h = cam.intrinsics.width, cam.intrinsics.height
    u = min(w - 1, int(body.x * w))
    v = min(h - 1, int(body.y * h))
    return probe(es, cam, state, u, v)
