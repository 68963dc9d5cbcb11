"""Photometric read-outs for the operator page, computed with the float64 reference on the
engine thread (never GL): the illuminance at a point split by light, and a false-colour
illuminance map.

Per channel k, a pixel's relit illuminance is ``tone_k · E_real,k + Σ_lights ΔE_l,k +
Σ_baked ΔE_b,k`` (DESIGN.md §1). E_real is the exact real illuminance where the scene has
`real_lighting` (demo and synthetic scenes); otherwise it is read back from the captured
pixel through the material's illuminance–RGB model, divided by the camera's exposure; CG
objects and emitter shells use the scene's real-illuminance estimate. A single lux figure
is the luminance-weighted sum ``0.2126 R + 0.7152 G + 0.0722 B`` of the channels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.geometry import Intrinsics, Pose, look_at
from andon.engine.lighting import Emitter, LightingState
from andon.engine.lightmap import sample_bilinear
from andon.engine.reference import (
    LAYER_CG,
    LAYER_NONE,
    LAYER_SHELL,
    LAYER_SURFACE,
    GBuffer,
)
from andon.server.worker import EngineScene

LUMA = np.array([0.2126, 0.7152, 0.0722])
LAYER_NAMES = {LAYER_NONE: "none", LAYER_SURFACE: "surface", LAYER_CG: "cg", LAYER_SHELL: "shell"}


@dataclass(frozen=True)
class Camera:
    """A camera to read out from: intrinsics, pose, and (for a session's view) the captured
    (h, w, 3) uint8 RGB image and its relative exposure."""

    intrinsics: Intrinsics
    pose: Pose
    captured: NDArray[np.uint8] | None = None
    exposure: float | None = None


@dataclass(frozen=True)
class Illuminance:
    """Per-pixel illuminance (lux, per channel) of a view, split by source.

    real : (h, w, 3) the real light after tone. lights : id → (h, w, 3). baked : id →
    (h, w, 3). gbuffer : what each pixel sees.
    """

    real: NDArray[np.float64]
    lights: dict[str, NDArray[np.float64]]
    baked: dict[str, NDArray[np.float64]]
    gbuffer: GBuffer

    @property
    def total(self) -> NDArray[np.float64]:
        out = self.real.copy()
        for v in (*self.lights.values(), *self.baked.values()):
            out += v
        return out


def _real_estimate(es: EngineScene, gb: GBuffer) -> NDArray[np.float64]:
    scene = es.bundle.scene
    out = np.broadcast_to(np.asarray(scene.cg_real_illuminance), gb.layer.shape + (3,)).copy()
    for i, cg in enumerate(scene.cg_objects):
        if cg.real_illuminance is not None:
            out[(gb.layer == LAYER_CG) & (gb.obj == i)] = cg.real_illuminance
    return out


def illuminance(es: EngineScene, cam: Camera, state: LightingState) -> Illuminance:
    """The illuminance split of every pixel of `cam` under `state` (engine thread)."""
    ref = es.reference()
    scene = es.bundle.scene
    intr, pose = cam.intrinsics, cam.pose
    origin = np.asarray(pose.position, dtype=np.float64)
    gb, casters = ref.gbuffer(intr, pose, state)
    h, w = gb.layer.shape
    layer = gb.layer.ravel()
    pts = gb.position.reshape(-1, 3)
    nrm = gb.normal.reshape(-1, 3)
    own = np.where(layer == LAYER_SHELL, gb.obj.ravel(), -1)
    lit = np.flatnonzero(layer != LAYER_NONE)

    lights: dict[str, NDArray[np.float64]] = {}
    for li, light in enumerate(state.lights):
        if not light.enabled:
            continue
        out = np.zeros((h * w, 3))
        color = np.asarray(light.color)
        if isinstance(light, Emitter):
            others = lit[own[lit] != li]
            e = ref.light_illuminance(
                light, pts[others], nrm[others], origin, casters, light.transparency
            )
            out[others] = e[:, None] * color
            inner = lit[own[lit] == li]
            if len(inner):
                e = ref.light_illuminance(light, pts[inner], -nrm[inner], origin, None)
                out[inner] = e[:, None] * color
        else:
            e = ref.light_illuminance(light, pts[lit], nrm[lit], origin, casters)
            out[lit] = e[:, None] * color
        lights[light.id] = out.reshape(h, w, 3)

    baked: dict[str, NDArray[np.float64]] = {}
    surf = np.flatnonzero(layer == LAYER_SURFACE)
    for b in scene.baked_lights:
        live = state.baked.get(b.id)
        scale = 1.0 if live is None else live.scale
        color = np.ones(3) if live is None else np.asarray(live.color)
        out = np.zeros((h * w, 3))
        if scale > 0 and len(surf):
            lm = es.bundle.lightmap(b.id, state.time)
            out[surf] = scale * color * sample_bilinear(lm, gb.uv.reshape(-1, 2)[surf])
        baked[b.id] = out.reshape(h, w, 3)

    real = _real_illuminance(es, cam, gb)
    tone = np.asarray(state.tone, dtype=np.float64)
    return Illuminance(real * tone, lights, baked, gb)


def _real_illuminance(es: EngineScene, cam: Camera, gb: GBuffer) -> NDArray[np.float64]:
    """(h, w, 3) lux of the real light before tone (see the module docstring)."""
    scene = es.bundle.scene
    virtual = (gb.layer == LAYER_CG) | (gb.layer == LAYER_SHELL)
    estimate = _real_estimate(es, gb)
    if scene.real_lighting is not None:
        real = es.reference().real_illuminance(cam.intrinsics, cam.pose)
    elif cam.captured is not None:
        codes = cam.captured.astype(np.float64)
        real = np.zeros(codes.shape)
        default = scene.material_index(scene.default_material)
        mat = np.where(gb.layer == LAYER_NONE, default, gb.material)
        for m in np.unique(mat):
            sel = mat == m
            real[sel] = scene.materials[int(m)].response.inverse(codes[sel])
        real /= cam.exposure or 1.0
    else:
        real = estimate.copy()
    real[virtual] = estimate[virtual]
    return real


def _lux(rgb: NDArray[np.float64]) -> float:
    return float(np.asarray(rgb) @ LUMA)


def probe(es: EngineScene, cam: Camera, state: LightingState, u: int, v: int) -> dict[str, Any]:
    """The illuminance at pixel (u, v) of `cam`, split into real (after tone), each light
    and each baked light: [r, g, b] lux and a lux figure each."""
    intr = cam.intrinsics
    if not (0 <= u < intr.width and 0 <= v < intr.height):
        raise ValueError(f"expected a pixel inside {intr.width}x{intr.height}, got ({u}, {v})")
    # a 1×1 camera whose only pixel centre is (u, v) of the full one
    one = Intrinsics(intr.fx, intr.fy, intr.cx - u, intr.cy - v, 1, 1)
    captured = None if cam.captured is None else cam.captured[v : v + 1, u : u + 1]
    ill = illuminance(es, Camera(one, cam.pose, captured, cam.exposure), state)
    gb = ill.gbuffer
    layer = int(gb.layer[0, 0])
    material = int(gb.material[0, 0])
    point = None
    if layer != LAYER_NONE:
        point = (gb.position[0, 0] + np.asarray(cam.pose.position)).tolist()
    parts = [
        {"id": k, "rgb": x[0, 0].tolist(), "lux": _lux(x[0, 0])} for k, x in ill.lights.items()
    ]
    baked = [{"id": k, "rgb": x[0, 0].tolist(), "lux": _lux(x[0, 0])} for k, x in ill.baked.items()]
    total = ill.total[0, 0]
    return {
        "pixel": [u, v],
        "layer": LAYER_NAMES.get(layer, str(layer)),
        "material": None if material < 0 else es.bundle.scene.materials[material].id,
        "point": point,
        "normal": gb.normal[0, 0].tolist() if layer != LAYER_NONE else None,
        "real": {"rgb": ill.real[0, 0].tolist(), "lux": _lux(ill.real[0, 0])},
        "lights": parts,
        "baked": baked,
        "total": {"rgb": total.tolist(), "lux": _lux(total)},
        "state_version": state.version,
    }


def false_colour(
    es: EngineScene,
    cam: Camera,
    state: LightingState,
    min_lux: float | None = None,
    max_lux: float | None = None,
) -> tuple[NDArray[np.uint8], float, float]:
    """A false-colour (turbo, log10 scale) image (h, w, 3) uint8 RGB of the relit
    illuminance of every pixel, and the lux at the bottom and top of the scale (automatic:
    the decades around the 1st and 99.5th percentiles). Pixels with no surface are grey."""
    import cv2

    ill = illuminance(es, cam, state)
    lux = ill.total @ LUMA
    seen = ill.gbuffer.layer != LAYER_NONE
    values = lux[seen] if seen.any() else np.array([1.0])
    lo = (
        min_lux
        if min_lux is not None
        else 10 ** np.floor(np.log10(max(np.percentile(values, 1), 0.1)))
    )
    hi = (
        max_lux
        if max_lux is not None
        else 10 ** np.ceil(np.log10(max(np.percentile(values, 99.5), lo * 10)))
    )
    lo, hi = float(lo), float(max(hi, lo * 1.001))
    t = (np.log10(np.maximum(lux, lo)) - np.log10(lo)) / (np.log10(hi) - np.log10(lo))
    idx = np.clip(np.rint(t * 255), 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(idx, cv2.COLORMAP_TURBO)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~seen] = 64
    return rgb, lo, hi


def scale_bar(lo: float, hi: float, steps: int = 5) -> list[dict[str, Any]]:
    """Ticks of the false-colour scale: position t ∈ [0, 1] and lux, log spaced."""
    ticks = np.geomspace(lo, hi, steps)
    return [{"t": i / (steps - 1), "lux": float(x)} for i, x in enumerate(ticks)]


def scale_colours(n: int = 32) -> list[str]:
    """The false-colour ramp as CSS colours (for the page's scale bar)."""
    import cv2

    idx = np.linspace(0, 255, n).astype(np.uint8).reshape(-1, 1)
    bgr = cv2.applyColorMap(idx, cv2.COLORMAP_TURBO).reshape(-1, 3)
    return [f"rgb({r},{g},{b})" for b, g, r in bgr.tolist()]


# -- the virtual observer camera -----------------------------------------------------------


@dataclass(frozen=True)
class ObserverCamera:
    """The service's own preview camera: position and target (metres, world), horizontal
    field of view (degrees) and image width (pixels; height = 3/4 of it)."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    fov_deg: float = 60.0
    width: int = 160

    def camera(self) -> tuple[Intrinsics, Pose]:
        w = self.width
        h = max(1, round(w * 3 / 4))
        f = (w / 2) / np.tan(np.radians(self.fov_deg) / 2)
        intr = Intrinsics(float(f), float(f), (w - 1) / 2, (h - 1) / 2, w, h)
        pose = look_at(self.position, self.target)
        return intr, pose

    def to_json(self) -> dict[str, Any]:
        return {
            "position": list(self.position),
            "target": list(self.target),
            "fov_deg": self.fov_deg,
            "width": self.width,
        }


def default_observer(es: EngineScene, width: int) -> ObserverCamera:
    """Where the virtual observer starts: the first key of the scene's first camera path,
    else inside the front of the room looking in (a flat scene: from in front, above)."""
    scene = es.bundle.scene
    if scene.camera_paths:
        key = scene.camera_paths[0].keys[0]
        pose = Pose.from_values(key.position, key.quaternion)
        ahead = pose.position + pose.rotation[:, 2]
        return ObserverCamera(
            (float(pose.position[0]), float(pose.position[1]), float(pose.position[2])),
            (float(ahead[0]), float(ahead[1]), float(ahead[2])),
            60.0,
            width,
        )
    v = es.bundle.surface.vertices
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = (lo + hi) / 2
    ext = float(max(hi[0] - lo[0], hi[1] - lo[1], 0.5))
    height = float(hi[2] - lo[2])
    if height < 0.3 * ext:  # a flat scene: stand back from it, above
        position = (float(centre[0]), float(lo[1] - 0.4 * ext), float(hi[2] + 0.5 * ext))
    else:  # a room: inside its front edge, two thirds up
        position = (
            float(centre[0]),
            float(lo[1] + 0.08 * (hi[1] - lo[1])),
            float(lo[2] + 0.65 * height),
        )
    target = (float(centre[0]), float(centre[1]), float(lo[2] + 0.25 * height))
    return ObserverCamera(position, target, 60.0, width)


def observer_capture(es: EngineScene, intr: Intrinsics, pose: Pose) -> NDArray[np.uint8]:
    """What a real camera at the observer's pose would capture: the scene's real lighting
    through the materials' models, or, without real lighting, every surface at the scene's
    real-illuminance estimate."""
    ref = es.reference()
    scene = es.bundle.scene
    if scene.real_lighting is not None:
        return ref.capture(intr, pose)
    gb, _ = ref.gbuffer(intr, pose, None, include_virtual=False)
    e = np.broadcast_to(np.asarray(scene.cg_real_illuminance), gb.layer.shape + (3,))
    out = np.zeros(gb.layer.shape + (3,))
    default = scene.material_index(scene.default_material)
    mat = np.where(gb.layer == LAYER_NONE, default, gb.material)
    for m in np.unique(mat):
        sel = mat == m
        out[sel] = scene.materials[int(m)].response.forward(e[sel])
    return np.rint(np.clip(out, 0, 255)).astype(np.uint8)
