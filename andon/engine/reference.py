"""The float64 reference relighter: the oracle every faster path is held to.

It implements the per-pixel formula of DESIGN.md §1 by ray casting at pixel centres, in
float64, favouring clarity over speed:

    c'_k = f_k( tone_k · f_k⁻¹(c_k) + ΔE_k ),
    ΔE_k = Σ_lights color_k · V · I(ω) · max(0, N·ω) / max(d², r²) + Σ_baked scale·color_k·B(uv)

All positions are camera-relative (world axes, origin at the camera) so a scene far from the
world origin loses nothing. Conventions and choices the faster paths must share:

- V (visibility): a shadow ray runs from the light's surface (distance r from its centre)
  toward the point and is blocked by the surface model and CG objects (never by emitter
  shells) if it hits closer than d − (1e-4·d + 1e-5 m). A point inside a light's radius is
  unshadowed.
- d → 0: where the light sits on the point, ω is taken as the surface normal, so the
  contribution is bounded by I/r² (r ≥ MIN_LIGHT_RADIUS).
- Spots fall off as smoothstep(cos outer, cos inner, cos α).
- IES lights: I = intensity · D(dir)/max D, or D(dir) itself when intensity is null.
- Emitters reach the room with t·I; their own shell is lit from inside with the normal
  flipped, by the full I and unshadowed.
- CG objects and shells start from f(E_real estimate) instead of a captured pixel; pixels
  with no geometry get tone through the default material only.
- Glare: the relit shell pixels form the glare layer, blurred by the exact Gaussian of
  `glare.py`, scaled by the state's strength and added to the frame; output clipped to
  [0, 255] and rounded to uint8.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import Geometry, SceneBundle
from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics, Pose, photometric_frame
from andon.engine.glare import gaussian_blur, sigma_pixels
from andon.engine.lighting import BakedLightState, Emitter, LightingState, PointLight, SpotLight
from andon.engine.lightmap import sample_bilinear
from andon.engine.raycast import RayCaster

AnyLight = PointLight | SpotLight | Emitter

LAYER_NONE = 0
LAYER_SURFACE = 1
LAYER_CG = 2
LAYER_SHELL = 3

SHADOW_BIAS_RELATIVE = 1e-4
SHADOW_BIAS_ABSOLUTE = 1e-5  # metres


@dataclass(frozen=True)
class View:
    """One camera's input.

    image : (h, w, 3) uint8, RGB, the undistorted captured frame (h, w as `intrinsics`).
    pose : camera-to-world.
    exposure : the camera's exposure relative to the one its materials' illuminance–RGB
        models were measured at (2.0: twice the light gathered). The real illuminance read
        back from a pixel is f⁻¹(c) / exposure, and the relit frame is at the calibration
        exposure, whatever an auto-exposing camera did; CG objects are not affected.
    """

    image: NDArray[np.uint8]
    intrinsics: Intrinsics
    pose: Pose
    exposure: float = 1.0

    def __post_init__(self) -> None:
        expected = (self.intrinsics.height, self.intrinsics.width, 3)
        if self.image.shape != expected or self.image.dtype != np.uint8:
            raise InputError(
                f"expected a {expected} uint8 RGB image, got {self.image.shape} {self.image.dtype}",
                "view.image",
            )
        if not (math.isfinite(self.exposure) and self.exposure > 0):
            raise InputError(f"expected a positive exposure, got {self.exposure}", "view.exposure")


@dataclass(frozen=True)
class GBuffer:
    """What each pixel centre sees.

    layer : (h, w) int8, LAYER_NONE / SURFACE / CG / SHELL.
    material : (h, w) int64 index into scene.materials, −1 for no geometry.
    position : (h, w, 3) float64, metres, world axes relative to the camera position.
    normal : (h, w, 3) float64 unit outward normal, world axes (0 for no geometry).
    uv : (h, w, 2) float64 lightmap uv of surface pixels, NaN elsewhere.
    obj : (h, w) int64: the surface part (SURFACE), CG object (CG) or the emitter's index in
        state.lights (SHELL) each pixel shows; −1 for no geometry.
    """

    layer: NDArray[np.int8]
    material: NDArray[np.int64]
    position: NDArray[np.float64]
    normal: NDArray[np.float64]
    uv: NDArray[np.float64]
    obj: NDArray[np.int64]


@dataclass(frozen=True)
class RelitView:
    """A relit view.

    image : (h, w, 3) uint8 RGB. codes : (h, w, 3) float64 in [0, 255] before rounding.
    delta_e : (h, w, 3) float64 lux added by virtual and baked lights.
    glare : (h, w, 3) float64 code values the glare added (before clipping).
    """

    image: NDArray[np.uint8]
    codes: NDArray[np.float64]
    delta_e: NDArray[np.float64]
    glare: NDArray[np.float64]
    gbuffer: GBuffer


def _relative(geom: Geometry, origin: NDArray[np.float64]) -> NDArray[np.float64]:
    return geom.vertices - origin


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1.0), 0.0)


class ReferenceRelighter:
    """Relights views of one scene bundle in float64 (see the module docstring)."""

    def __init__(self, bundle: SceneBundle) -> None:
        self.bundle = bundle
        self.scene = bundle.scene
        self._responses = [m.response for m in self.scene.materials]
        self._default = self.scene.material_index(self.scene.default_material)

    # -- geometry --------------------------------------------------------------------------

    def _layers(self, include_cg: bool) -> list[tuple[int, Geometry]]:
        layers = [(LAYER_SURFACE, self.bundle.surface)]
        if include_cg and self.bundle.cg is not None:
            layers.append((LAYER_CG, self.bundle.cg))
        return layers

    def _casters(self, origin: NDArray[np.float64], include_cg: bool) -> RayCaster:
        layers = self._layers(include_cg)
        verts, faces, offset = [], [], 0
        for _, g in layers:
            verts.append(_relative(g, origin))
            faces.append(g.faces + offset)
            offset += len(g.vertices)
        return RayCaster(np.concatenate(verts), np.concatenate(faces))

    def gbuffer(
        self,
        intrinsics: Intrinsics,
        pose: Pose,
        state: LightingState | None,
        include_virtual: bool = True,
    ) -> tuple[GBuffer, RayCaster]:
        """Ray-cast every pixel centre; returns the G-buffer and the shadow casters (surface
        model and, with `include_virtual`, CG objects) in the same camera-relative frame."""
        origin = np.asarray(pose.position, dtype=np.float64)
        h, w = intrinsics.height, intrinsics.width
        rays = _unit(intrinsics.pixel_rays().reshape(-1, 3) @ pose.rotation.T)
        n = len(rays)
        zeros = np.zeros((n, 3))
        casters = self._casters(origin, include_virtual)
        hits = casters.first_hits(zeros, rays)

        layer = np.zeros(n, dtype=np.int8)
        material = np.full(n, -1, dtype=np.int64)
        normal = np.zeros((n, 3))
        uv = np.full((n, 2), np.nan)
        obj = np.full(n, -1, dtype=np.int64)
        depth = hits.distance.copy()

        hit = np.flatnonzero(hits.triangle >= 0)
        face = hits.triangle[hit]
        start = 0
        for kind, g in self._layers(include_virtual):
            sel = (face >= start) & (face < start + g.n_faces)
            px, f = hit[sel], face[sel] - start
            layer[px] = kind
            material[px] = g.face_material[f]
            obj[px] = g.face_object[f]
            normal[px] = g.face_normals()[f]
            if kind == LAYER_SURFACE and g.uv is not None:
                uv[px] = np.einsum("kc,kcj->kj", hits.barycentric[px], g.uv[f])
            start += g.n_faces

        if include_virtual and state is not None:
            for li, light in enumerate(state.lights):
                if not isinstance(light, Emitter) or not light.enabled:
                    continue
                t, nrm = self._shell_hits(light, origin, rays)
                closer = t < depth
                depth[closer] = t[closer]
                layer[closer] = LAYER_SHELL
                material[closer] = self.scene.material_index(light.shell_material)
                normal[closer] = nrm[closer]
                uv[closer] = np.nan
                obj[closer] = li

        position = np.where(np.isfinite(depth)[:, None], rays * depth[:, None], 0.0)
        gb = GBuffer(
            layer.reshape(h, w),
            material.reshape(h, w),
            position.reshape(h, w, 3),
            normal.reshape(h, w, 3),
            uv.reshape(h, w, 2),
            obj.reshape(h, w),
        )
        return gb, casters

    def _shell_hits(
        self, light: Emitter, origin: NDArray[np.float64], rays: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distance (inf for a miss) and outward normal of camera rays on an emitter's shell:
        an exact sphere, or the shell mesh with interpolated vertex normals."""
        centre = np.asarray(light.position) - origin
        if light.shell_mesh is None:
            # |o + t·d − c|² = R² with o = 0, |d| = 1: t = b ± sqrt(b² − |c|² + R²), b = d·c
            b = rays @ centre
            disc = b * b - (centre @ centre - light.shell_radius**2)
            root = np.sqrt(np.maximum(disc, 0.0))
            near, far = b - root, b + root
            t = np.where(near > 0, near, far)
            t = np.where((disc >= 0) & (t > 0), t, np.inf)
            p = rays * np.where(np.isfinite(t), t, 0.0)[:, None]
            return t, _unit(p - centre)
        mesh = self.bundle.shell_mesh(light.shell_mesh)
        verts = mesh.vertices * light.shell_radius + centre
        caster = RayCaster(verts, mesh.faces)
        hits = caster.first_hits(np.zeros_like(rays), rays)
        vn = mesh.vertex_normals()
        nrm = np.zeros_like(rays)
        ok = hits.triangle >= 0
        nrm[ok] = _unit(
            np.einsum("kc,kcj->kj", hits.barycentric[ok], vn[mesh.faces[hits.triangle[ok]]])
        )
        return hits.distance, nrm

    # -- light -----------------------------------------------------------------------------

    def light_illuminance(
        self,
        light: AnyLight,
        points: NDArray[np.float64],
        normals: NDArray[np.float64],
        origin: NDArray[np.float64],
        casters: RayCaster | None,
        scale: float = 1.0,
    ) -> NDArray[np.float64]:
        """Illuminance (n,) lux, before colour, that `light` (scaled by `scale`) adds at
        camera-relative `points` (n, 3) with unit `normals` (n, 3); `casters` None means
        no shadows."""
        lp = np.asarray(light.position, dtype=np.float64) - origin
        v = lp - points
        d2 = np.einsum("ij,ij->i", v, v)
        d = np.sqrt(d2)
        # ω: unit direction to the light; where the light sits on the point take ω = N
        omega = np.where(d[:, None] > 0, v / np.where(d > 0, d, 1.0)[:, None], normals)
        cos_in = np.maximum(0.0, np.einsum("ij,ij->i", normals, omega))
        intensity = self._intensity(light, -omega) * scale
        e = intensity * cos_in / np.maximum(d2, light.radius**2)
        if casters is not None and light.shadows:
            lit = np.flatnonzero(e > 0)
            if len(lit):
                blocked = self._blocked(lp, points[lit], d[lit], light.radius, casters)
                e[lit[blocked]] = 0.0
        return e

    def _intensity(self, light: AnyLight, directions: NDArray[np.float64]) -> NDArray[np.float64]:
        """Luminous intensity (cd) of `light` toward unit world `directions` (n, 3)."""
        axis = np.asarray(light.direction, dtype=np.float64)
        if light.ies is not None:
            phot = self.bundle.photometry(light.ies)
            local = directions @ photometric_frame(axis, light.roll)
            dist = np.asarray(phot.intensity_local(local), dtype=np.float64)
            if light.intensity is None:
                out = dist
            else:
                peak = float(phot.max_candela)
                out = dist * (light.intensity / peak) if peak > 0 else np.zeros(len(directions))
            # the lamp's output as the luminaire is mounted (LM-63 TILT; 1 without it)
            out = out * phot.tilt_multiplier(photometric_frame(axis, light.roll))
        else:
            out = np.full(len(directions), float(light.intensity or 0.0))
        if isinstance(light, SpotLight):
            cos_a = directions @ axis
            c_out = np.cos(np.radians(light.outer_angle))
            c_in = np.cos(np.radians(light.inner_angle))
            if c_in - c_out > 1e-12:
                x = np.clip((cos_a - c_out) / (c_in - c_out), 0.0, 1.0)
                out = out * x * x * (3.0 - 2.0 * x)
            else:  # inner = outer: a hard edge
                out = out * (cos_a >= c_out)
        return out

    @staticmethod
    def _blocked(
        lp: NDArray[np.float64],
        points: NDArray[np.float64],
        d: NDArray[np.float64],
        radius: float,
        casters: RayCaster,
    ) -> NDArray[np.bool_]:
        inside = d <= radius
        dirs = (points - lp) / np.where(d > 0, d, 1.0)[:, None]
        start = lp + dirs * radius
        hits = casters.first_hits(np.broadcast_to(start, points.shape).copy(), dirs)
        bias = SHADOW_BIAS_RELATIVE * d + SHADOW_BIAS_ABSOLUTE
        return ~inside & (hits.distance + radius < d - bias)

    def delta_e(
        self,
        gb: GBuffer,
        state: LightingState,
        origin: NDArray[np.float64],
        casters: RayCaster | None,
    ) -> NDArray[np.float64]:
        """(h, w, 3) lux added by the state's lights and baked lights at each pixel."""
        h, w = gb.layer.shape
        out = np.zeros((h * w, 3))
        layer = gb.layer.ravel()
        pts = gb.position.reshape(-1, 3)
        nrm = gb.normal.reshape(-1, 3)
        own = np.where(layer == LAYER_SHELL, gb.obj.ravel(), -1)
        lit = np.flatnonzero(layer != LAYER_NONE)
        for li, light in enumerate(state.lights):
            if not light.enabled:
                continue
            color = np.asarray(light.color)
            if isinstance(light, Emitter):
                # light into the room: t·I, everywhere but on its own shell
                others = lit[own[lit] != li]
                e = self.light_illuminance(
                    light, pts[others], nrm[others], origin, casters, light.transparency
                )
                out[others] += e[:, None] * color
                inner = lit[own[lit] == li]
                if len(inner):  # its shell, lit from inside: normal flipped, full I, no shadow
                    e = self.light_illuminance(light, pts[inner], -nrm[inner], origin, None)
                    out[inner] += e[:, None] * color
            else:
                e = self.light_illuminance(light, pts[lit], nrm[lit], origin, casters)
                out[lit] += e[:, None] * color
        if self.scene.baked_lights:
            surf = np.flatnonzero(layer == LAYER_SURFACE)
            uv = gb.uv.reshape(-1, 2)[surf]
            for baked in self.scene.baked_lights:
                live = state.baked.get(baked.id)
                scale = 1.0 if live is None else live.scale
                color = np.ones(3) if live is None else np.asarray(live.color)
                if scale == 0.0:
                    continue
                lm = self.bundle.lightmap(baked.id, state.time)
                out[surf] += scale * color * sample_bilinear(lm, uv)
        return out.reshape(h, w, 3)

    # -- conversion ------------------------------------------------------------------------

    def _convert(
        self,
        gb: GBuffer,
        captured: NDArray[np.float64],
        delta: NDArray[np.float64],
        tone: NDArray[np.float64],
        real_e: NDArray[np.float64] | None = None,
        exposure: float = 1.0,
    ) -> NDArray[np.float64]:
        """Codes c' per pixel; `real_e` (h, w, 3) lux, when given, replaces f⁻¹(captured)
        on real surfaces and in the background (the ground truth's exact illuminance)."""
        h, w = gb.layer.shape
        layer = gb.layer.ravel()
        mat = gb.material.ravel()
        cap = captured.reshape(-1, 3)
        de = delta.reshape(-1, 3)
        out = np.zeros((h * w, 3))
        virt_e = self._virtual_real_illuminance(gb)
        none = np.flatnonzero(layer == LAYER_NONE)
        f_def = self._responses[self._default]
        exact = None if real_e is None else real_e.reshape(-1, 3)
        e_none = f_def.inverse(cap[none]) / exposure if exact is None else exact[none]
        out[none] = f_def.forward(tone * e_none)
        for m in np.unique(mat[layer != LAYER_NONE]):
            f = self._responses[int(m)]
            real = np.flatnonzero((mat == m) & (layer == LAYER_SURFACE))
            e_real = f.inverse(cap[real]) / exposure if exact is None else exact[real]
            out[real] = f.forward(tone * e_real + de[real])
            virt = np.flatnonzero((mat == m) & ((layer == LAYER_CG) | (layer == LAYER_SHELL)))
            if len(virt):
                e_virtual = f.inverse(f.forward(virt_e[virt]))
                out[virt] = f.forward(tone * e_virtual + de[virt])
        return np.clip(out, 0.0, 255.0).reshape(h, w, 3)

    def _virtual_real_illuminance(self, gb: GBuffer) -> NDArray[np.float64]:
        """(h·w, 3) lux: the real-illuminance estimate each CG/shell pixel starts from."""
        layer = gb.layer.ravel()
        obj = gb.obj.ravel()
        out = np.broadcast_to(np.asarray(self.scene.cg_real_illuminance), (len(layer), 3)).copy()
        for i, cg in enumerate(self.scene.cg_objects):
            if cg.real_illuminance is not None:
                out[(layer == LAYER_CG) & (obj == i)] = cg.real_illuminance
        return out

    # -- the whole frame -------------------------------------------------------------------

    def relight_view(self, view: View, state: LightingState) -> RelitView:
        """Relight one view under `state` (see the module docstring for every convention)."""
        return self._render(
            view.intrinsics, view.pose, state, view.image.astype(np.float64), None, view.exposure
        )

    def ground_truth(self, intrinsics: Intrinsics, pose: Pose, state: LightingState) -> RelitView:
        """What the relit view should be: the room's exact real illuminance (from
        `real_lighting`, no camera quantisation or JPEG) toned and lit by `state`."""
        real_e = self.real_illuminance(intrinsics, pose)
        black = np.zeros((intrinsics.height, intrinsics.width, 3))
        return self._render(intrinsics, pose, state, black, real_e)

    def _render(
        self,
        intrinsics: Intrinsics,
        pose: Pose,
        state: LightingState,
        captured: NDArray[np.float64],
        real_e: NDArray[np.float64] | None = None,
        exposure: float = 1.0,
    ) -> RelitView:
        self.scene.check_state(state)
        origin = np.asarray(pose.position, dtype=np.float64)
        gb, casters = self.gbuffer(intrinsics, pose, state)
        delta = self.delta_e(gb, state, origin, casters)
        tone = np.asarray(state.tone, dtype=np.float64)
        codes = self._convert(gb, captured, delta, tone, real_e, exposure)
        glare = np.zeros_like(codes)
        shell = gb.layer == LAYER_SHELL
        if shell.any() and state.glare.strength > 0:
            layer = np.where(shell[..., None], codes, 0.0)
            sx, sy = sigma_pixels(state.glare.sigma, intrinsics)
            glare = state.glare.strength * gaussian_blur(layer, sx, sy)
            codes = np.clip(codes + glare, 0.0, 255.0)
        image = np.rint(codes).astype(np.uint8)
        return RelitView(image, codes, delta, glare, gb)

    def relight(self, views: Sequence[View], state: LightingState) -> list[RelitView]:
        """Relight every view (both eyes, several cameras) against one state snapshot."""
        return [self.relight_view(v, state) for v in views]

    def real_illuminance(self, intrinsics: Intrinsics, pose: Pose) -> NDArray[np.float64]:
        """(h, w, 3) lux of the scene's `real_lighting` on the real room (surface model
        only), ambient included; the background pixels get the ambient alone."""
        return self._real(intrinsics, pose)[0]

    def _real(self, intrinsics: Intrinsics, pose: Pose) -> tuple[NDArray[np.float64], GBuffer]:
        real = self.scene.real_lighting
        if real is None:
            raise InputError("scene has no `real_lighting` to synthesise captures", "scene")
        origin = np.asarray(pose.position, dtype=np.float64)
        gb, casters = self.gbuffer(intrinsics, pose, None, include_virtual=False)
        # baked lights are virtual: off in the real room
        off = {b.id: BakedLightState(scale=0.0) for b in self.scene.baked_lights}
        state = LightingState(lights=real.lights, baked=off)
        return self.delta_e(gb, state, origin, casters) + np.asarray(real.ambient), gb

    def capture(self, intrinsics: Intrinsics, pose: Pose) -> NDArray[np.uint8]:
        """A synthetic captured frame (h, w, 3) uint8 RGB: the real room only (no CG
        objects, no shells) under the scene's `real_lighting`, through each material's
        illuminance–RGB model, rounded. InputError if the scene has no real lighting."""
        real_e, gb = self._real(intrinsics, pose)
        none = np.zeros(real_e.shape)
        codes = self._convert(gb, none, none, np.ones(3), real_e)  # c = f(E_real)
        return np.rint(codes).astype(np.uint8)
