"""Keyframed bakes: one baked light, a pre-scripted animation of its area light, a lightmap
per keyframe. The engine and the reference blend the two keyframes around the lighting
state's `time` linearly (`SceneBundle.lightmap`), so a keyframe is what the light does at
that instant (the paper bakes every frame of a known CG animation).

A keyframe file (JSON, format `andon.bake-keyframes/1`) names the baked light and lists its
keyframes; each keyframe is the scene's `source` of that light with some fields replaced:

    {"format": "andon.bake-keyframes/1", "light": "lantern",
     "keyframes": [{"time": 0.0},
                   {"time": 2.0, "placement": {"position": [0.3, 0.0, 0.0]}},
                   {"time": 4.0, "luminance": 120.0, "color": [1.0, 0.6, 0.3]}]}

`time` in seconds (strictly increasing); `mesh`, `placement`, `luminance` (cd/m²) or `flux`
(lm) and `color` replace the source's. `andon bake --keyframes FILE` keeps a copy in the
bundle (`bake/keyframes/<light>.json`), so later bakes of the light redo its keyframes.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path, PurePosixPath
from typing import Literal

from pydantic import Field, ValidationError, model_validator

from andon.engine.errors import InputError
from andon.engine.models import (
    BundlePath,
    Identifier,
    NonNegative,
    Rgb,
    StrictModel,
    format_validation_error,
)
from andon.engine.scene import AreaLight, BakedLight, LightmapKeyframe, Placement

KEYFRAMES_FORMAT = "andon.bake-keyframes/1"


class SourceKeyframe(StrictModel):
    """The area light at `time` seconds: the fields given replace the scene's source."""

    time: NonNegative
    mesh: BundlePath | None = None
    placement: Placement | None = None
    luminance: NonNegative | None = None
    flux: NonNegative | None = None
    color: Rgb | None = None

    @model_validator(mode="after")
    def _one_amount(self) -> SourceKeyframe:
        if self.luminance is not None and self.flux is not None:
            raise ValueError("give at most one of `luminance` (cd/m²) or `flux` (lm)")
        return self

    def apply(self, base: AreaLight) -> AreaLight:
        """The base source with this keyframe's fields."""
        update: dict[str, object] = {}
        if self.mesh is not None:
            update["mesh"] = self.mesh
        if self.placement is not None:
            update["placement"] = self.placement
        if self.color is not None:
            update["color"] = self.color
        if self.luminance is not None:
            update.update(luminance=self.luminance, flux=None)
        if self.flux is not None:
            update.update(flux=self.flux, luminance=None)
        return AreaLight.model_validate({**base.model_dump(), **update})


class KeyframeSpec(StrictModel):
    """A keyframed bake of one baked light."""

    format: Literal["andon.bake-keyframes/1"] = "andon.bake-keyframes/1"
    light: Identifier
    keyframes: tuple[SourceKeyframe, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _increasing(self) -> KeyframeSpec:
        times = [k.time for k in self.keyframes]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError(f"keyframe times must increase, got {times}")
        return self

    def sources(self, base: AreaLight) -> list[tuple[float, AreaLight]]:
        """(time s, area light) per keyframe."""
        return [(k.time, k.apply(base)) for k in self.keyframes]


def parse_keyframes(data: str | bytes, source: str) -> KeyframeSpec:
    """Validate a keyframe document; InputError names each bad field."""
    try:
        return KeyframeSpec.model_validate_json(data)
    except ValidationError as exc:
        raise format_validation_error(exc, source) from None


def load_keyframes(path: str | Path) -> KeyframeSpec:
    """Read and validate a keyframe file."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read keyframes: {exc.strerror}", str(p)) from None
    return parse_keyframes(text, str(p))


def stored_keyframes_path(root: Path, light_id: str) -> Path:
    """Where the bundle keeps the keyframe file of a baked light."""
    return root / "bake" / "keyframes" / f"{light_id}.json"


def store_keyframes(root: Path, spec: KeyframeSpec) -> Path:
    """Copy a keyframe spec into the bundle (atomically); returns its path."""
    path = stored_keyframes_path(root, spec.light)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(spec.model_dump(mode="json"), indent=2) + "\n")
    tmp.replace(path)
    return path


def keyframe_targets(baked: BakedLight, count: int) -> list[str]:
    """Bundle paths of a light's keyframe lightmaps: `<folder>/<id>.k000.npy`, ... beside its
    current lightmap (or first keyframe)."""
    first = baked.lightmap if baked.lightmap is not None else baked.keyframes[0].lightmap
    folder = PurePosixPath(first).parent
    return [str(folder / f"{baked.id}.k{i:03d}.npy") for i in range(count)]


def with_keyframes(baked: BakedLight, times: list[float], paths: list[str]) -> BakedLight:
    """The baked light with these keyframes instead of its lightmap(s)."""
    keys = tuple(LightmapKeyframe(time=t, lightmap=p) for t, p in zip(times, paths, strict=True))
    return BakedLight.model_validate(
        {**baked.model_dump(), "lightmap": None, "keyframes": [k.model_dump() for k in keys]}
    )
