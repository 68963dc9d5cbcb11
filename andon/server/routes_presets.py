"""REST for presets (a lighting designer's cues): list, get, save, recall with a fade,
delete. Presets belong to the active scene."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Header, Request
from pydantic import BaseModel, Field

from andon.server.security import require_operator, require_viewer
from andon.server.services import services_of

router = APIRouter(prefix="/api/presets", tags=["presets"])


class SavePreset(BaseModel):
    """Save `state` (a lighting state), or the current state when it is omitted."""

    state: dict[str, Any] | None = None


class Recall(BaseModel):
    """Cross-fade to the preset over `fade` seconds (0: at once)."""

    fade: float = Field(default=0.0, ge=0.0, le=3600.0)


@router.get("", dependencies=[Depends(require_viewer)])
async def list_presets(request: Request) -> dict[str, Any]:
    """The active scene's presets: [{name, saved_at (unix s), version}]."""
    return {"presets": await services_of(request).live.presets()}


@router.get("/{name}", dependencies=[Depends(require_viewer)])
async def get_preset(request: Request, name: str) -> dict[str, Any]:
    return {"name": name, **await services_of(request).live.get_preset(name)}


@router.put("/{name}", dependencies=[Depends(require_operator)])
async def save_preset(
    request: Request, name: str, body: SavePreset | None = None
) -> dict[str, Any]:
    """Save (or overwrite) a preset; answered once durable."""
    state = None if body is None else body.state
    return await services_of(request).live.save_preset(name, state)


@router.post("/{name}/recall", dependencies=[Depends(require_operator)])
async def recall_preset(
    request: Request,
    name: str,
    body: Recall | None = None,
    x_andon_client: str | None = Header(default=None),
) -> dict[str, Any]:
    """Recall a preset; the answer names the version of the fade's first step."""
    fade = 0.0 if body is None else body.fade
    author = (x_andon_client or "rest")[:64]
    doc = await services_of(request).live.recall(name, fade, author=author)
    return {"version": doc.version, "fade": fade}


@router.delete("/{name}", dependencies=[Depends(require_operator)])
async def delete_preset(request: Request, name: str) -> dict[str, Any]:
    await services_of(request).live.delete_preset(name)
    return {"deleted": name}
