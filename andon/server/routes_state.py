"""REST for the lighting state: ``GET /api/state``, ``PATCH /api/state`` (an edit),
``PUT /api/state`` (replace the whole state). Answers come after the edit is durable."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Header, Request
from pydantic import BaseModel, Field

from andon.server.security import require_operator, require_viewer
from andon.server.services import services_of

router = APIRouter(prefix="/api", tags=["state"])


class Edit(BaseModel):
    """An edit: operations applied together (see docs/operator-guide.md), based on
    `base_version` (the stale-edit rule), or a blind write without it."""

    ops: list[dict[str, Any]] = Field(min_length=1, max_length=64)
    base_version: int | None = Field(default=None, ge=0)


class Replace(BaseModel):
    """A whole lighting state (format andon.lighting/1) to replace the current one."""

    state: dict[str, Any]
    mute: list[str] = []
    solo: list[str] = []
    base_version: int | None = Field(default=None, ge=0)


def _author(request: Request, client: str | None) -> str:
    if client:
        return client[:64]
    peer = request.client
    return f"rest:{peer.host}:{peer.port}" if peer else "rest"


@router.get("/state", dependencies=[Depends(require_viewer)])
async def get_state(request: Request) -> dict[str, Any]:
    """The current lighting-state document: version, scene, state, mute, solo."""
    live = services_of(request).live
    if live.doc is None:
        return {"version": 0, "scene_id": None, "state": None, "mute": [], "solo": []}
    return {**live.doc.to_json(), "fading": live.fading}


@router.patch("/state", dependencies=[Depends(require_operator)])
async def patch_state(
    request: Request, edit: Edit, x_andon_client: str | None = Header(default=None)
) -> dict[str, Any]:
    """Apply an edit; 200 with the new version once it is durable; 409 for a stale edit,
    404 for unknown lights, 422 for invalid values (naming the field)."""
    live = services_of(request).live
    doc = await live.edit(
        edit.ops, author=_author(request, x_andon_client), base_version=edit.base_version
    )
    return {"version": doc.version}


@router.put("/state", dependencies=[Depends(require_operator)])
async def put_state(
    request: Request, body: Replace, x_andon_client: str | None = Header(default=None)
) -> dict[str, Any]:
    """Replace the whole state (one edit touching everything)."""
    live = services_of(request).live
    op = {"op": "replace", "state": body.state, "mute": body.mute, "solo": body.solo}
    doc = await live.edit(
        [op], author=_author(request, x_andon_client), base_version=body.base_version
    )
    return {"version": doc.version}
