"""REST for scenes: upload (zip body or multipart), list, get, activate, delete.

``POST /api/scenes?id=ID&activate=true`` stores a new scene (409 if the id exists);
``PUT /api/scenes/{id}`` stores or replaces one. Either is refused with a 4xx naming the
problem before anything stored changes.
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request

from andon.server.scenes import check_scene_id, receive_upload, scene_json, store_upload_sync
from andon.server.security import require_operator, require_viewer
from andon.server.services import Services, services_of
from andon.server.store import StoreError

router = APIRouter(prefix="/api/scenes", tags=["scenes"])


async def _upload(
    request: Request, scene_id: str | None, replace: bool, activate: bool
) -> dict[str, Any]:
    svc = services_of(request)
    if scene_id is not None:
        check_scene_id(scene_id)
    svc.live.require_store()
    try:
        upload = await receive_upload(request, svc.limits)
    except Exception:
        svc.metrics.uploads.labels("refused").inc()
        raise
    try:
        sid = scene_id or upload.fields.get("id") or None
        if sid is not None:
            check_scene_id(sid)
        activate = activate or upload.fields.get("activate", "").lower() in ("1", "true", "yes")
        record = await asyncio.to_thread(
            store_upload_sync, svc.store, upload, sid, replace, svc.limits
        )
    except Exception:
        svc.metrics.uploads.labels("refused").inc()
        raise
    finally:
        await upload.close()
    svc.metrics.uploads.labels("accepted").inc()
    if activate or record.id == svc.live.scene_id:
        await svc.live.activate(record.id)
    return {**record.to_json(), "active": svc.live.scene_id == record.id}


@router.post("", status_code=201, dependencies=[Depends(require_operator)])
async def upload_scene(
    request: Request,
    id: str | None = Query(default=None, description="scene id (default: from its name)"),
    activate: bool = Query(default=False),
) -> dict[str, Any]:
    """Upload a new scene bundle: a zip body (application/zip) or multipart/form-data with
    one zip file or the bundle's files (file names = paths in the bundle)."""
    return await _upload(request, id, replace=False, activate=activate)


@router.put("/{scene_id}", dependencies=[Depends(require_operator)])
async def replace_scene(
    request: Request, scene_id: str, activate: bool = Query(default=False)
) -> dict[str, Any]:
    """Store or replace scene `scene_id` (the active scene is reloaded)."""
    return await _upload(request, scene_id, replace=True, activate=activate)


def _listing(svc: Services, records: list[Any]) -> list[dict[str, Any]]:
    return [{**r.to_json(), "active": r.id == svc.live.scene_id} for r in records]


@router.get("", dependencies=[Depends(require_viewer)])
async def list_scenes(request: Request) -> dict[str, Any]:
    svc = services_of(request)
    records = await asyncio.to_thread(svc.store.list_scenes)
    return {"scenes": _listing(svc, records), "active": svc.live.scene_id}


@router.get("/{scene_id}", dependencies=[Depends(require_viewer)])
async def get_scene(request: Request, scene_id: str) -> dict[str, Any]:
    """A scene's record and its scene.json (and the plan, when it is active)."""
    svc = services_of(request)
    record = await asyncio.to_thread(svc.store.get_scene, scene_id)
    if record is None:
        raise HTTPException(404, f"unknown scene {scene_id!r}")
    doc = await asyncio.to_thread(scene_json, record)
    active = svc.live.scene_id == scene_id
    return {
        **record.to_json(),
        "active": active,
        "scene": doc,
        "plan": svc.live.plan if active else None,
    }


@router.post("/{scene_id}/activate", dependencies=[Depends(require_operator)])
async def activate_scene(request: Request, scene_id: str) -> dict[str, Any]:
    """Make a stored scene the active one (stream sessions are asked to reconnect)."""
    svc = services_of(request)
    try:
        await svc.live.activate(scene_id)
    except StoreError as exc:
        raise HTTPException(404, str(exc)) from None
    return {"active": scene_id, "state_version": svc.live.version}


@router.delete("/{scene_id}", dependencies=[Depends(require_operator)])
async def delete_scene(request: Request, scene_id: str) -> dict[str, Any]:
    """Delete a scene that is not active (409 for the active one)."""
    svc = services_of(request)
    svc.live.require_store()
    try:
        deleted = await asyncio.to_thread(svc.store.delete_scene, scene_id)
    except StoreError as exc:
        raise HTTPException(409, str(exc)) from None
    if not deleted:
        raise HTTPException(404, f"unknown scene {scene_id!r}")
    return {"deleted": scene_id}
