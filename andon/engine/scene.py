"""The scene format: what is in the room, what it is made of, and how it is seen.

A scene is a JSON document (`scene.json`) beside the files it names (meshes, lightmaps,
IES files), all given as paths relative to the scene's folder: a scene bundle. Units as in
DESIGN.md §3: metres, world frame right-handed with Z up, lux, candela, degrees.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, model_validator

from andon.engine.errors import InputError
from andon.engine.geometry import COORD_MAX, Intrinsics
from andon.engine.lighting import Light, LightingState
from andon.engine.models import (
    BundlePath,
    Identifier,
    NonNegative,
    Quaternion,
    Rgb,
    StrictModel,
    UnitRgb,
    Vec3,
    parse_document,
    read_document,
    write_document,
)
from andon.engine.response import RgbResponse

SCENE_FORMAT = "andon.scene/1"


def _unit_quaternion(q: Quaternion) -> Quaternion:
    n = math.sqrt(sum(c * c for c in q))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"expected a unit quaternion [w, x, y, z], got |q| = {n:.6g}")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


UnitQuaternion = Annotated[Quaternion, AfterValidator(_unit_quaternion)]


class Material(StrictModel):
    """A surface material: its illuminance–RGB model per channel (E lux → code value) and its
    diffuse reflectance (used by the Radiance bake)."""

    id: Identifier
    response: RgbResponse
    reflectance: UnitRgb = (0.5, 0.5, 0.5)


class SurfacePart(StrictModel):
    """One mesh file of the surface model (被照面モデル), registered to the real room.

    Either `material` gives every triangle one material, or `materials` maps the names of
    the file's parts (OBJ groups/`usemtl` names, glTF mesh or node names) to materials; a
    part named in neither is an error at load time.
    """

    mesh: BundlePath
    material: Identifier | None = None
    materials: dict[str, Identifier] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _has_material(self) -> SurfacePart:
        if self.material is None and not self.materials:
            raise ValueError("give `material` or `materials`")
        return self


class Placement(StrictModel):
    """Object-to-world transform: scale, then rotate, then translate."""

    position: Vec3 = (0.0, 0.0, 0.0)
    quaternion: UnitQuaternion = (1.0, 0.0, 0.0, 0.0)
    scale: float = Field(default=1.0, gt=0.0, le=COORD_MAX)


class CgObject(StrictModel):
    """A virtual (CG) object composited into the frames, hidden by real surfaces by depth."""

    id: Identifier
    mesh: BundlePath
    material: Identifier
    placement: Placement = Placement()
    real_illuminance: Rgb | None = Field(
        default=None,
        description="Illuminance (lux) this object seems to receive in the real room, "
        "overriding the scene's `cg_real_illuminance` (a self-lit paper lantern: high).",
    )


class AreaLight(StrictModel):
    """An area light whose light is baked offline: a diffuse emitting mesh with a uniform
    luminance (cd/m²), or the total flux (lm) it emits, and an RGB colour."""

    mesh: BundlePath
    placement: Placement = Placement()
    luminance: NonNegative | None = None
    flux: NonNegative | None = None
    color: Rgb = (1.0, 1.0, 1.0)

    @model_validator(mode="after")
    def _one_amount(self) -> AreaLight:
        if (self.luminance is None) == (self.flux is None):
            raise ValueError("give exactly one of `luminance` (cd/m²) or `flux` (lm)")
        return self


class LightmapKeyframe(StrictModel):
    time: NonNegative
    lightmap: BundlePath


class BakedLight(StrictModel):
    """Illuminance a light adds to the surface model, precomputed per lightmap texel.

    `lightmap` is a `.npy` array (height, width, 3) float16 or float32, lux per channel, over
    the scene's `lightmap_uv` atlas. A pre-scripted animation gives `keyframes` instead; the
    state's `time` blends the two nearest keyframes linearly.
    """

    id: Identifier
    lightmap: BundlePath | None = None
    keyframes: tuple[LightmapKeyframe, ...] = ()
    source: AreaLight | None = Field(default=None, description="What the bake lit.")

    @model_validator(mode="after")
    def _one_source(self) -> BakedLight:
        if (self.lightmap is None) == (not self.keyframes):
            raise ValueError("give exactly one of `lightmap` or `keyframes`")
        times = [k.time for k in self.keyframes]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError(f"keyframe times must increase, got {times}")
        return self


class IntrinsicsSpec(StrictModel):
    """Pinhole intrinsics of the undistorted image (OpenCV convention, pixels)."""

    fx: float = Field(gt=0.0)
    fy: float = Field(gt=0.0)
    cx: float
    cy: float
    width: int = Field(gt=0, le=16384)
    height: int = Field(gt=0, le=16384)

    def to_intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height)


class CameraView(StrictModel):
    """One camera (eye) of a rig; `offset` is its pose in the rig's frame (OpenCV axes)."""

    name: Identifier
    intrinsics: IntrinsicsSpec
    offset: Placement = Placement()

    @model_validator(mode="after")
    def _rigid_offset(self) -> CameraView:
        if self.offset.scale != 1.0:
            raise ValueError("a camera offset is rigid: scale must be 1")
        return self


class CameraRig(StrictModel):
    name: Identifier
    views: tuple[CameraView, ...] = Field(min_length=1)


class PathKey(StrictModel):
    """The rig's pose (camera-to-world, OpenCV camera axes) at `time` seconds."""

    time: NonNegative
    position: Vec3
    quaternion: UnitQuaternion


class CameraPath(StrictModel):
    name: Identifier
    rig: Identifier
    keys: tuple[PathKey, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _increasing(self) -> CameraPath:
        times = [k.time for k in self.keys]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError(f"path key times must increase, got {times}")
        return self


class RealLighting(StrictModel):
    """The room's own light, used only to synthesise captured frames (the demo, tests)."""

    lights: tuple[Light, ...] = ()
    ambient: Rgb = (0.0, 0.0, 0.0)


class Scene(StrictModel):
    """A whole scene; see docs/scene-format.md."""

    format: Literal["andon.scene/1"] = "andon.scene/1"
    name: str = Field(min_length=1, max_length=200)
    materials: tuple[Material, ...] = Field(min_length=1)
    surface: tuple[SurfacePart, ...] = Field(min_length=1)
    default_material: Identifier = Field(
        description="Material of pixels that no surface covers: tone only, no virtual light."
    )
    lightmap_uv: BundlePath | None = Field(
        default=None,
        description="`.npy` (n_triangles, 3, 2) float32 lightmap uv per triangle corner of "
        "the surface model, in its load order; uv (0, 0) = the lightmap's first texel corner.",
    )
    cg_objects: tuple[CgObject, ...] = ()
    cg_real_illuminance: Rgb = Field(
        default=(100.0, 100.0, 100.0),
        description="Estimate of the real illuminance (lux) on CG objects.",
    )
    baked_lights: tuple[BakedLight, ...] = ()
    rigs: tuple[CameraRig, ...] = ()
    camera_paths: tuple[CameraPath, ...] = ()
    real_lighting: RealLighting | None = None

    @model_validator(mode="after")
    def _references(self) -> Scene:
        material_ids = [m.id for m in self.materials]
        _unique(material_ids, "materials")
        known = set(material_ids)

        def need(mid: str, where: str) -> None:
            if mid not in known:
                raise ValueError(f"{where}: unknown material id {mid!r} (known: {sorted(known)})")

        need(self.default_material, "default_material")
        for i, part in enumerate(self.surface):
            if part.material is not None:
                need(part.material, f"surface[{i}].material")
            for name, mid in part.materials.items():
                need(mid, f"surface[{i}].materials.{name}")
        _unique([o.id for o in self.cg_objects], "cg_objects")
        for i, obj in enumerate(self.cg_objects):
            need(obj.material, f"cg_objects[{i}].material")
        _unique([b.id for b in self.baked_lights], "baked_lights")
        if self.baked_lights and self.lightmap_uv is None:
            raise ValueError("baked_lights need `lightmap_uv` (the lightmap atlas)")
        _unique([r.name for r in self.rigs], "rigs")
        rigs = {r.name for r in self.rigs}
        for i, path in enumerate(self.camera_paths):
            if path.rig not in rigs:
                raise ValueError(f"camera_paths[{i}].rig: unknown rig {path.rig!r}")
        return self

    def material_index(self, material_id: str) -> int:
        """Index of a material in `materials` (the id the GPU and the reference use)."""
        for i, m in enumerate(self.materials):
            if m.id == material_id:
                return i
        raise KeyError(material_id)

    def rig(self, name: str) -> CameraRig:
        for r in self.rigs:
            if r.name == name:
                return r
        raise InputError(f"unknown rig {name!r} (known: {[r.name for r in self.rigs]})", "rig")

    def camera_path(self, name: str) -> CameraPath:
        for p in self.camera_paths:
            if p.name == name:
                return p
        known = [p.name for p in self.camera_paths]
        raise InputError(f"unknown camera path {name!r} (known: {known})", "camera_path")

    def check_state(self, state: LightingState, source: str = "lighting state") -> None:
        """Raise InputError if `state` names materials or baked lights this scene lacks."""
        known = {m.id for m in self.materials}
        for i, light in enumerate(state.lights):
            if light.kind == "emitter" and light.shell_material not in known:
                raise InputError(
                    f"unknown material id {light.shell_material!r} (known: {sorted(known)})",
                    f"{source}: lights[{i}].shell_material",
                )
        baked = {b.id for b in self.baked_lights}
        for bid in state.baked:
            if bid not in baked:
                raise InputError(
                    f"unknown baked light {bid!r} (known: {sorted(baked)})",
                    f"{source}: baked.{bid}",
                )


def _unique(ids: list[str], where: str) -> None:
    seen: set[str] = set()
    for i, x in enumerate(ids):
        if x in seen:
            raise ValueError(f"{where}[{i}]: duplicate id {x!r}")
        seen.add(x)


def parse_scene(data: str | bytes | dict[str, object], source: str) -> Scene:
    """Validate a scene document; InputError names each bad field by JSON path and value."""
    return parse_document(Scene, data, source)


def load_scene(path: str | Path) -> Scene:
    """Read and validate `scene.json` (meshes are loaded by `load_bundle`)."""
    return read_document(Scene, path, "scene")


def save_scene(scene: Scene, path: str | Path) -> None:
    """Write `scene` as indented JSON."""
    write_document(scene, path)


def scene_json_schema() -> dict[str, object]:
    """JSON Schema of the scene and lighting-state documents (docs/scene.schema.json)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "andon scene and lighting state",
        "$defs": {
            "Scene": Scene.model_json_schema(ref_template="#/$defs/Scene/$defs/{model}"),
            "LightingState": LightingState.model_json_schema(
                ref_template="#/$defs/LightingState/$defs/{model}"
            ),
        },
        "oneOf": [{"$ref": "#/$defs/Scene"}, {"$ref": "#/$defs/LightingState"}],
    }
