"""The real-time relighting pipeline on the GPU (DESIGN.md §1, real-time steps 4–9).

Per frame, for all views side by side in one submission: upload the captured images,
render the G-buffer (surface model, CG objects, exact emitter spheres), update the shadow
tiles of lights that moved, run the relighting pass (ΔE per pixel, baked lightmaps, the
illuminance–RGB conversion), blur the emitter layer into glare, read back 8-bit RGB.

Only what the scene and state need runs: shader variants are compiled per set of features
(lights, IES, shadows, tables, CG objects, baked lights, glare), the glare passes run only
when an emitter is in view with strength > 0, shadow tiles only for lights that changed, and
lights that provably change no pixel by half a code value are skipped (`culling.py`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import SceneBundle
from andon.engine.culling import negligible
from andon.engine.errors import InputError
from andon.engine.geometry import gl_projection, photometric_frame
from andon.engine.gl.context import GlContext
from andon.engine.gl.glare_pass import GlarePass
from andon.engine.gl.illum_map import ILLUM_MAP_STILL_FRAMES, IlluminanceMap
from andon.engine.gl.scene_gpu import GpuSettings, SceneGpu
from andon.engine.gl.shaders import build_program
from andon.engine.gl.shadows import ShadowAtlas
from andon.engine.glare import sigma_pixels
from andon.engine.lighting import Emitter, LightingState, PointLight, SpotLight
from andon.engine.reference import View

AnyLight = PointLight | SpotLight | Emitter
KIND_CODE = {"point": 0.0, "spot": 1.0, "emitter": 2.0}
# one texture unit per sampler name, the same in every program, so a frame binds each
# texture once and every pass of the frame finds it
TEXTURE_UNITS = {
    "u_captured": 0,
    "u_g0": 1,
    "u_g1": 2,
    "u_g2": 3,
    "u_lut": 4,
    "u_inverse": 5,
    "u_ies": 6,
    "u_shadow": 7,
    "u_cached": 8,
    "u_baked": 9,
}


@dataclass(frozen=True)
class _Camera:
    """One view's matrices for a frame (positions relative to the frame origin)."""

    view: View
    origin: NDArray[np.float64]
    clip_from_origin: NDArray[np.float64]
    clip_from_anchor: NDArray[np.float64]
    anchor_rel: NDArray[np.float64]
    eye_rel: NDArray[np.float64]
    forward: NDArray[np.float64]
    near: float
    far: float


def _slot_defines(lights: Sequence[AnyLight], shadow_slots: dict[str, Any]) -> dict[str, str]:
    """Each slot's light kind, shadow kind and IES use as shader defines (lights.glsl)."""
    if not lights:
        return {}
    kinds, shadows, ies = [], [], []
    for light in lights:
        slot = shadow_slots.get(light.id)
        kinds.append(str(int(KIND_CODE[light.kind])))
        shadows.append("0" if slot is None else str(int(slot.kind)))
        ies.append("1" if light.ies is not None else "0")
    return {
        "SLOT_KINDS": ", ".join(kinds),
        "SLOT_SHADOWS": ", ".join(shadows),
        "SLOT_IES": ", ".join(ies),
    }


def _grow(
    rect: tuple[int, int, int, int], by: int, x_offset: int, w: int, h: int, align: int
) -> tuple[int, int, int, int]:
    """`rect` (x0, y0, x1, y1 within one eye) grown by `by` pixels, clamped to the eye,
    aligned outwards to multiples of `align`, as (x, y, width, height) in the side-by-side
    frame whose eye starts at `x_offset`."""
    x0 = max(0, (rect[0] - by) // align * align)
    y0 = max(0, (rect[1] - by) // align * align)
    x1 = min(w, -(-(rect[2] + by) // align) * align)
    y1 = min(h, -(-(rect[3] + by) // align) * align)
    return (x_offset + x0, y0, x1 - x0, y1 - y0)


@dataclass(frozen=True)
class _ForwardPrograms:
    """(program, vertex array, first vertex, count) per triangle group; (program, vertex
    array) of the shells and of the background."""

    groups: list[tuple[Any, Any, int, int]]
    # the same in the opposite order, triangles too (the shading pass: see _shade_forward)
    reversed_groups: list[tuple[Any, Any, int, int]]
    shell: tuple[Any, Any]
    background: tuple[Any, Any]


@dataclass
class FrameStats:
    """Milliseconds per stage of the last frame, and what ran."""

    upload_ms: float = 0.0
    gbuffer_ms: float = 0.0
    shadows_ms: float = 0.0
    lighting_ms: float = 0.0
    glare_ms: float = 0.0
    readback_ms: float = 0.0
    lights_used: int = 0
    lights_culled: int = 0
    lights_cached: int = 0
    illum_map_renders: int = 0
    shadow_tiles_rendered: int = 0
    glare: bool = False
    variant: dict[str, Any] = field(default_factory=dict)

    @property
    def total_ms(self) -> float:
        return (
            self.upload_ms
            + self.gbuffer_ms
            + self.shadows_ms
            + self.lighting_ms
            + self.glare_ms
            + self.readback_ms
        )


class GlEngine:
    """`Engine(scene)`: relights views of one scene bundle with OpenGL.

    Create, use and close on one thread (the context's owner). `relight(views, state)`
    returns (h, w, 3) uint8 RGB images, one per view; all views must share one image size.
    """

    name = "gl"

    def __init__(
        self,
        bundle: SceneBundle,
        settings: GpuSettings | None = None,
        context: GlContext | None = None,
    ) -> None:
        self.settings = settings or GpuSettings()
        self._own_context = context is None
        self.gl = context or GlContext()
        self.ctx = self.gl.ctx
        self.bundle = bundle
        self.scene = bundle.scene
        self.gpu = SceneGpu(self.ctx, bundle, self.settings)
        self.shadows = ShadowAtlas(self.ctx, self.gpu, self.settings)
        self.glare = GlarePass(self.ctx, self.settings)
        self._gbuffer_prog = build_program(self.ctx, "gbuffer.glsl")
        self._gbuffer_vao = self.ctx.vertex_array(
            self._gbuffer_prog,
            [(self.gpu.vbo, "3f 3f 2f 3f", "in_position", "in_normal", "in_uv", "in_ids")],
        )
        self._shell_prog = build_program(self.ctx, "shell.glsl")
        self._shell_vao = self.ctx.vertex_array(
            self._shell_prog, [(self.gpu.cube, "3f", "in_corner")]
        )
        self._relight: dict[tuple[Any, ...], tuple[Any, Any]] = {}
        self._reversed: dict[tuple[Any, ...], Any] = {}  # forward.glsl over reversed triangles
        self._relight_named: dict[str, tuple[Any, Any]] = {}
        self._last_target: dict[str, Any] | None = None
        self._last_frame: tuple[list[_Camera], list[AnyLight], int, int] | None = None
        self._targets: dict[tuple[int, int, bool], dict[str, Any]] = {}
        self._virtual_cg = self._virtual_cg_illuminance()
        self.illum: IlluminanceMap | None = None
        if self.settings.illum_map and bundle.surface.uv is not None:
            self.illum = IlluminanceMap(self.ctx, self.gpu, self.settings.illum_map_resolution)
        self._still: dict[str, tuple[Any, int]] = {}
        self.stats = FrameStats()
        self._closed = False

    # -- set-up --------------------------------------------------------------------------

    def _virtual_cg_illuminance(self) -> NDArray[np.float32]:
        """f⁻¹(f(E estimate)) per CG object, as the reference computes it (float64)."""
        out = []
        for obj in self.scene.cg_objects:
            e = np.asarray(obj.real_illuminance or self.scene.cg_real_illuminance, dtype=np.float64)
            f = self.gpu.materials[self.scene.material_index(obj.material)]
            out.append(f.inverse(f.forward(e[None]))[0])
        return np.asarray(out, dtype=np.float32).reshape(-1, 3)

    def _targets_for(self, width: int, height: int, glare: bool) -> dict[str, Any]:
        key = (width, height, glare)
        if key not in self._targets:
            ctx = self.ctx
            size = (width, height)
            t: dict[str, Any] = {}
            t["captured"] = ctx.texture(size, 3, dtype="f1")
            t["captured"].filter = (ctx.NEAREST, ctx.NEAREST)
            t["g"] = [ctx.texture(size, 4, dtype="f4") for _ in range(3)]
            for g in t["g"]:
                g.filter = (ctx.NEAREST, ctx.NEAREST)
            t["depth"] = ctx.depth_renderbuffer(size)
            t["gfbo"] = ctx.framebuffer(t["g"], t["depth"])
            t["final"] = ctx.renderbuffer(size, 4, dtype="f1")
            forward = self.settings.forward
            t["final_fbo"] = ctx.framebuffer([t["final"]], t["depth"] if forward else None)
            if glare:
                dtype = "f2" if self.settings.half_float else "f4"
                t["relit"] = ctx.texture(size, 4, dtype=dtype)
                t["layer"] = ctx.texture(size, 4, dtype=dtype)
                for x in (t["relit"], t["layer"]):
                    x.filter = (ctx.NEAREST, ctx.NEAREST)
                if forward:
                    t["relit_fbo"] = ctx.framebuffer([t["relit"]], t["depth"])
                    t["layer_fbo"] = ctx.framebuffer([t["layer"]], t["depth"])
                else:
                    t["relit_fbo"] = ctx.framebuffer([t["relit"], t["layer"]])
            self._targets[key] = t
        return self._targets[key]

    def _relight_program(
        self, defines: dict[str, Any], name: str = "relight.glsl"
    ) -> tuple[Any, Any]:
        """A program of `name` with `defines` and its vertex array (cached per variant)."""
        key = (name, *sorted(defines.items()))
        if key not in self._relight:
            prog = build_program(self.ctx, name, defines)
            layout: list[tuple[Any, ...]]
            if name == "forward.glsl":
                layout = [
                    (self.gpu.vbo, "3f 3f 2f 3f", "in_position", "in_normal", "in_uv", "in_ids")
                ]
            elif name == "shell.glsl":
                layout = [(self.gpu.cube, "3f", "in_corner")]
            elif name == "depth.glsl":
                layout = [(self.gpu.vbo, "3f 32x", "in_position")]
            else:
                layout = []
            # a variant may not read every attribute (CG objects have no lightmap uv)
            vao = self.ctx.vertex_array(prog, layout, skip_errors=True)
            self._relight[key] = (prog, vao)
            if name == "forward.glsl":
                self._reversed[key] = self.ctx.vertex_array(
                    prog, layout, self.gpu.reversed_ibo, 4, skip_errors=True
                )
        return self._relight[key]

    # -- per frame -----------------------------------------------------------------------

    def _active_lights(self, state: LightingState) -> tuple[list[AnyLight], int]:
        lights = [x for x in state.lights if x.enabled and (x.intensity is None or x.intensity > 0)]
        if not self.settings.cull:
            return lights, 0
        kept = []
        for light in lights:
            peak = self._peak(light)
            if negligible(light, peak, self.gpu.bbox, self.gpu.materials):
                continue
            kept.append(light)
        return kept, len(lights) - len(kept)

    def _peak(self, light: AnyLight) -> float:
        if light.ies is not None and light.intensity is None:
            return float(self.bundle.photometry(light.ies).max_candela)
        return float(light.intensity or 0.0)

    def _light_uniforms(
        self, lights: list[AnyLight], origin: NDArray[np.float64], slots: dict[str, Any]
    ) -> NDArray[np.float32]:
        out = np.zeros((len(lights) * 7, 4), dtype=np.float64)
        for i, light in enumerate(lights):
            basis = photometric_frame(light.direction, light.roll)
            rel = np.asarray(light.position, dtype=np.float64) - origin
            if light.ies is not None:
                layer = float(self.gpu.ies_layer(light.ies))
                peak = float(self.bundle.photometry(light.ies).max_candela)
                scale = peak if light.intensity is None else float(light.intensity)
            else:
                layer, scale = -1.0, float(light.intensity or 0.0)
            cos_in = cos_out = 0.0
            if isinstance(light, SpotLight):
                cos_in = math.cos(math.radians(light.inner_angle))
                cos_out = math.cos(math.radians(light.outer_angle))
            slot = slots.get(light.id)
            out[i * 7 + 0] = (*rel, light.radius)
            out[i * 7 + 1] = (*light.color, scale)
            out[i * 7 + 2] = (*basis[:, 2], KIND_CODE[light.kind])
            out[i * 7 + 3] = (*basis[:, 0], cos_in)
            out[i * 7 + 4] = (*basis[:, 1], cos_out)
            t = light.transparency if isinstance(light, Emitter) else 1.0
            out[i * 7 + 5] = (
                layer,
                t,
                -1.0 if slot is None else float(slot.first_tile),
                0.0 if slot is None else float(slot.kind),
            )
            out[i * 7 + 6] = (
                0.0 if slot is None else slot.far,
                0.0 if slot is None else slot.tan_half,
                0.0,
                0.0 if slot is None else float(slot.resolution),
            )
        return out.astype(np.float32)

    @staticmethod
    def _light_key(light: AnyLight) -> tuple[Any, ...]:
        return tuple(light.model_dump(exclude={"enabled"}).items())

    def _cached_lights(
        self, lights: list[AnyLight], shadow_slots: dict[str, Any], stats: FrameStats
    ) -> set[str]:
        """Ids of the lights served from the illuminance map this frame (the rule is in
        illum_map.py), after bringing the map up to date."""
        if self.illum is None:
            return set()
        still: dict[str, tuple[Any, int]] = {}
        for light in lights:
            key = self._light_key(light)
            prev = self._still.get(light.id)
            count = prev[1] + 1 if prev is not None and prev[0] == key else 1
            still[light.id] = (key, count)
        self._still = still
        chosen = [(i, k) for i, (k, c) in still.items() if c >= ILLUM_MAP_STILL_FRAMES]
        by_id = {x.id: x for x in lights}
        before = self.illum.renders

        def render_one(light_id: str, prog: Any) -> dict[str, Any]:
            light = by_id[light_id]
            slots = {light_id: shadow_slots[light_id]} if light_id in shadow_slots else {}
            defines = {
                "N_LIGHTS": 1,
                "HAS_IES": light.ies is not None,
                "HAS_SHADOWS": bool(slots),
                **_slot_defines([light], slots),
            }
            if prog is None:
                return defines
            uniforms = self._light_uniforms([light], self.gpu.anchor, slots)
            prog["u_lights"].write(uniforms.tobytes())
            unit = 0
            if light.ies is not None:
                self.gpu.ies.use(unit)
                prog["u_ies"].value = unit
                prog["u_ies_size"].value = (
                    float(self.settings.ies_theta),
                    float(self.settings.ies_psi),
                )
                unit += 1
            if slots:
                self.shadows.texture.use(unit)
                prog["u_shadow"].value = unit
                prog["u_atlas"].value = self.shadows.atlas_uniform
            return defines

        self.illum.update(chosen, render_one)
        stats.lights_cached = len(chosen)
        stats.illum_map_renders = self.illum.renders - before
        return {i for i, _ in chosen}

    def _emitters_in_view(self, lights: Sequence[AnyLight], views: Sequence[View]) -> bool:
        """Whether any emitter's sphere can cover a pixel of any view (a conservative test
        against each view's frustum)."""
        for light in lights:
            if not isinstance(light, Emitter):
                continue
            for v in views:
                c = v.pose.to_camera(np.asarray(light.position))
                r = light.shell_radius
                if c[2] + r <= 0:
                    continue
                intr = v.intrinsics
                z = max(c[2], 1e-9)
                # the sphere's projected centre and a generous radius in pixels
                u = intr.fx * c[0] / z + intr.cx
                w = intr.fy * c[1] / z + intr.cy
                if c[2] - r <= 0:
                    return True
                rad = max(intr.fx, intr.fy) * r / math.sqrt(max(c[2] ** 2 - r * r, 1e-18)) + 2
                if -rad <= u <= intr.width + rad and -rad <= w <= intr.height + rad:
                    return True
        return False

    def _sync(self) -> float:
        if self.settings.profile:
            self.ctx.finish()
        return time.perf_counter()

    def null_frame(self, views: Sequence[View]) -> list[NDArray[np.uint8]]:
        """The null pipeline: upload, one trivial pass and read-back, no relighting (the
        floor `andon bench` compares the relighting's cost with)."""
        self.gl.check_thread()
        (w, h), n = (views[0].intrinsics.width, views[0].intrinsics.height), len(views)
        t = self._targets_for(n * w, h, False)
        t["captured"].write(
            np.ascontiguousarray(np.concatenate([v.image for v in views], 1)).tobytes()
        )
        if "copy" not in self._relight_named:
            prog = build_program(self.ctx, "copy.glsl")
            self._relight_named["copy"] = (prog, self.ctx.vertex_array(prog, []))
        prog, vao = self._relight_named["copy"]
        t["captured"].use(0)
        prog["u_captured"].value = 0
        t["final_fbo"].use()
        t["final_fbo"].viewport = (0, 0, n * w, h)
        self.ctx.disable(self.ctx.DEPTH_TEST)
        vao.render(vertices=3)
        raw = t["final_fbo"].read(components=3, dtype="f1")
        image = np.frombuffer(raw, dtype=np.uint8).reshape(h, n * w, 3)
        return [np.ascontiguousarray(image[:, i * w : (i + 1) * w]) for i in range(n)]

    def gbuffer(self) -> list[NDArray[np.float32]]:
        """The last frame's G-buffer as (h, n·w, 4) float32 arrays: position (relative to the
        first view) and layer, normal and material, uv and object. The forward path renders
        it on request (its frames need none)."""
        if self._last_target is None or self._last_frame is None:
            raise RuntimeError("no frame has been relit yet")
        t = self._last_target
        if self.settings.forward:
            cameras, slot_lights, eye_w, eye_h = self._last_frame
            self._render_gbuffer(cameras, slot_lights, t, eye_w, eye_h)
        w, h = t["g"][0].size
        return [np.frombuffer(g.read(), dtype=np.float32).reshape(h, w, 4) for g in t["g"]]

    def relight(self, views: Sequence[View], state: LightingState) -> list[NDArray[np.uint8]]:
        """Relit (h, w, 3) uint8 RGB images, one per view, against one state snapshot."""
        if self._closed:
            raise RuntimeError("engine is closed")
        self.gl.check_thread()
        if not views:
            return []
        sizes = {(v.intrinsics.width, v.intrinsics.height) for v in views}
        if len(sizes) != 1:
            raise InputError(f"expected views of one image size, got {sorted(sizes)}", "views")
        self.scene.check_state(state)
        (w, h), n = sizes.pop(), len(views)
        if n * w > self.gl.info.max_texture_size:
            raise InputError(f"{n} views of width {w} exceed the GL texture size", "views")
        stats = FrameStats()
        ctx = self.ctx
        origin = np.asarray(views[0].pose.position, dtype=np.float64)
        lights, stats.lights_culled = self._active_lights(state)
        stats.lights_used = len(lights)
        emitters = [x for x in lights if isinstance(x, Emitter)]
        shells = [x for x in state.lights if isinstance(x, Emitter) and x.enabled]
        glare = state.glare.strength > 0 and bool(shells) and self._emitters_in_view(shells, views)
        stats.glare = glare
        t = self._targets_for(n * w, h, glare)
        self._last_target = t

        t0 = time.perf_counter()
        captured = np.concatenate([v.image for v in views], axis=1)
        t["captured"].write(np.ascontiguousarray(captured).tobytes())
        self.gpu.update_baked(state.time)
        t1 = self._sync()

        # shells are drawn for every enabled emitter, lit or culled, so their slots must
        # exist: emitters that were culled still get a (dark) slot for their shell
        shadowed = [x for x in lights if x.shadows]
        before = self.shadows.renders
        shadow_slots = self.shadows.update(shadowed)
        stats.shadow_tiles_rendered = self.shadows.renders - before
        cached = self._cached_lights(lights, shadow_slots, stats)
        # slot order: lights evaluated per pixel first, then those the illuminance map holds
        # (real surfaces stop before them), then shells of culled emitters (dark, but drawn)
        live = [x for x in lights if x.id not in cached]
        slot_lights = live + [x for x in lights if x.id in cached]
        slot_lights += [e for e in shells if e not in emitters]
        t2 = self._sync()

        defines = {
            "N_VIEWS": n,
            "N_LIGHTS": len(slot_lights),
            "N_LIVE": len(live),
            "N_MAT": len(self.scene.materials),
            "N_CG": len(self.scene.cg_objects),
            "N_BAKED": len(self.gpu.baked_ids),
            "N_CACHED": int(bool(cached)),
            "HAS_TABLE": self.gpu.has_table,
            "N_TABLE_ROWS": self.gpu.table_rows,
            "LUT_SIZE": self.settings.lut_size,
            "HAS_IES": any(x.ies for x in lights),
            "HAS_SHADOWS": bool(shadow_slots),
            "GLARE": glare,
            **_slot_defines(slot_lights, shadow_slots),
        }
        stats.variant = defines
        cameras = self._cameras(views, origin)
        self._last_frame = (cameras, slot_lights, w, h)
        if self.settings.forward:
            programs = self._forward_programs(defines)
            self._depth_prepass(cameras, t, w, h)
            t3 = self._sync()
            uniforms = self._frame_uniforms(
                t, state, slot_lights, lights, origin, shadow_slots, cached
            )
            for prog, *_ in (*programs.groups, programs.shell, programs.background):
                self._apply(prog, uniforms)
            self._shade_forward(
                programs, cameras, slot_lights, t["final_fbo"], w, h, first_pass=True
            )
            t4 = self._sync()
            if glare:
                self._glare_forward(programs, cameras, slot_lights, t, state, w, h)
        else:
            self._render_gbuffer(cameras, slot_lights, t, w, h)
            t3 = self._sync()
            prog, vao = self._relight_program(defines)
            self._apply(
                prog,
                self._frame_uniforms(t, state, slot_lights, lights, origin, shadow_slots, cached),
            )
            inv = np.array([1.0 / v.exposure for v in views], dtype=np.float32)
            self._apply(prog, {"u_inv_exposure": inv.tobytes(), "u_eye_width": w})
            target = t["relit_fbo"] if glare else t["final_fbo"]
            target.use()
            target.viewport = (0, 0, n * w, h)
            ctx.disable(ctx.DEPTH_TEST)
            vao.render(vertices=3)
            t4 = self._sync()
            if glare:
                sx, sy = sigma_pixels(state.glare.sigma, views[0].intrinsics)
                self.glare.run(
                    t["relit"], t["layer"], w, (sx, sy), state.glare.strength, t["final_fbo"]
                )
        t5 = self._sync()
        raw = t["final_fbo"].read(components=3, dtype="f1")
        image = np.frombuffer(raw, dtype=np.uint8).reshape(h, n * w, 3)
        out = [np.ascontiguousarray(image[:, i * w : (i + 1) * w]) for i in range(n)]
        t6 = time.perf_counter()
        self.gl.collect()
        stats.upload_ms = (t1 - t0) * 1e3
        stats.shadows_ms = (t2 - t1) * 1e3
        stats.gbuffer_ms = (t3 - t2) * 1e3
        stats.lighting_ms = (t4 - t3) * 1e3
        stats.glare_ms = (t5 - t4) * 1e3
        stats.readback_ms = (t6 - t5) * 1e3
        self.stats = stats
        return out

    def _cameras(self, views: Sequence[View], origin: NDArray[np.float64]) -> list[_Camera]:
        """Each view's matrices, positions relative to the frame origin."""
        anchor_rel = self.gpu.anchor - origin
        near, far = self._depth_range(views)
        translate = np.eye(4)
        translate[:3, 3] = anchor_rel
        out = []
        for v in views:
            eye_rel = np.asarray(v.pose.position, dtype=np.float64) - origin
            r = v.pose.rotation
            view = np.eye(4)
            view[:3, :3] = r.T
            view[:3, 3] = -r.T @ eye_rel
            clip_from_origin = gl_projection(v.intrinsics, near, far) @ view
            out.append(
                _Camera(
                    view=v,
                    origin=origin,
                    clip_from_origin=clip_from_origin,
                    clip_from_anchor=clip_from_origin @ translate,
                    anchor_rel=anchor_rel,
                    eye_rel=eye_rel,
                    forward=r[:, 2],
                    near=near,
                    far=far,
                )
            )
        return out

    def _geometry_uniforms(self, prog: Any, cam: _Camera) -> None:
        prog["u_clip_from_anchor"].write(cam.clip_from_anchor.T.astype(np.float32).tobytes())
        if "u_anchor_to_origin" in prog:
            prog["u_anchor_to_origin"].value = tuple(cam.anchor_rel.astype(np.float32))

    def _draw_shells(
        self,
        prog: Any,
        vao: Any,
        cam: _Camera,
        slot_lights: list[AnyLight],
    ) -> None:
        for slot, light in enumerate(slot_lights):
            if not isinstance(light, Emitter):
                continue
            centre = np.asarray(light.position, dtype=np.float64) - cam.origin
            prog["u_sphere"].value = (*centre.astype(np.float32), light.shell_radius)
            prog["u_clip_from_origin"].write(cam.clip_from_origin.T.astype(np.float32).tobytes())
            prog["u_eye"].value = tuple(cam.eye_rel.astype(np.float32))
            prog["u_forward"].value = tuple(cam.forward.astype(np.float32))
            prog["u_depth"].value = (cam.near, cam.far)
            if "u_material" in prog:  # not in the depth-only variant
                prog["u_material"].value = float(self.scene.material_index(light.shell_material))
                prog["u_slot"].value = float(slot)
            vao.render()

    def _render_gbuffer(
        self,
        cameras: list[_Camera],
        slot_lights: list[AnyLight],
        t: dict[str, Any],
        w: int,
        h: int,
    ) -> None:
        ctx = self.ctx
        fbo = t["gfbo"]
        fbo.use()
        fbo.viewport = (0, 0, len(cameras) * w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        for i, cam in enumerate(cameras):
            fbo.viewport = (i * w, 0, w, h)
            self._geometry_uniforms(self._gbuffer_prog, cam)
            self._gbuffer_vao.render()
            self._draw_shells(self._shell_prog, self._shell_vao, cam, slot_lights)

    # -- the forward path ------------------------------------------------------------------

    def _forward_programs(self, defines: dict[str, Any]) -> _ForwardPrograms:
        """The forward path's programs for this frame's variant: one per triangle group
        (layer, table materials or not) with its vertex range, the shells', the background's."""
        base = {k: v for k, v in defines.items() if k not in ("N_VIEWS", "GLARE")}
        groups = []
        reversed_groups = []
        n = self.gpu.n_vertices
        for (layer, table), (first, count) in self.gpu.draws.items():
            d = dict(base, LAYER=layer, HAS_TABLE=table)
            prog, vao = self._relight_program(d, "forward.glsl")
            groups.append((prog, vao, first, count))
            rev = self._reversed[("forward.glsl", *sorted(d.items()))]
            reversed_groups.append((prog, rev, n - first - count, count))
        reversed_groups.reverse()
        shell = self._relight_program(dict(base, FORWARD=True), "shell.glsl")
        default = self.scene.material_index(self.scene.default_material)
        background = self._relight_program(
            {
                "N_MAT": base["N_MAT"],
                "HAS_TABLE": self.gpu.is_table_material(default),
                "N_TABLE_ROWS": base["N_TABLE_ROWS"],
                "LUT_SIZE": base["LUT_SIZE"],
            },
            "background.glsl",
        )
        return _ForwardPrograms(groups, reversed_groups, shell, background)

    def _depth_prepass(self, cameras: list[_Camera], t: dict[str, Any], w: int, h: int) -> None:
        """Depth of the nearest surface or CG object per pixel, nothing else (shells write
        their own depth in the first shading pass: they are small)."""
        ctx = self.ctx
        fbo = t["final_fbo"]
        fbo.color_mask = (False, False, False, False)
        fbo.depth_mask = True
        fbo.use()
        fbo.viewport = (0, 0, len(cameras) * w, h)
        fbo.clear(depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.depth_func = "<"
        ctx.disable(ctx.CULL_FACE)
        prog, vao = self._relight_program({}, "depth.glsl")
        for i, cam in enumerate(cameras):
            fbo.viewport = (i * w, 0, w, h)
            self._geometry_uniforms(prog, cam)
            vao.render()
        fbo.color_mask = (True, True, True, True)

    def _shade_forward(
        self,
        programs: _ForwardPrograms,
        cameras: list[_Camera],
        slot_lights: list[AnyLight],
        fbo: Any,
        w: int,
        h: int,
        rects: list[tuple[int, int, int, int] | None] | None = None,
        codes: bool = False,
        shells_only: bool = False,
        first_pass: bool = False,
    ) -> None:
        """Shade every visible pixel into `fbo` (8-bit, or unclipped codes with `codes`),
        only inside each view's `rects` entry (x, y, w, h in the side-by-side frame) when
        given, only the shells with `shells_only`. The depth pre-pass must have run, and
        the `first_pass` after it adds the shells' depth."""
        ctx = self.ctx
        scale = 1.0 if codes else 1.0 / 255.0
        for prog, *_ in (*programs.groups, programs.shell, programs.background):
            prog["u_output_scale"].value = scale
        fbo.depth_mask = False
        fbo.use()
        ctx.enable(ctx.DEPTH_TEST)
        ctx.depth_func = "=="
        for i, cam in enumerate(cameras):
            rect = None if rects is None else rects[i]
            if rects is not None and rect is None:
                continue
            fbo.viewport = (i * w, 0, w, h)
            fbo.scissor = rect
            inv_exposure = 1.0 / cam.view.exposure
            if not shells_only:
                # Where triangles tie at the stored depth (a box's faces meet at an edge,
                # back faces kept), the pre-pass kept the first drawn, as the G-buffer
                # does; with an equality test the last drawn wins, so draw in reverse.
                for prog, vao, first, count in programs.reversed_groups:
                    self._geometry_uniforms(prog, cam)
                    if "u_inv_exposure" in prog:  # CG objects do not read the capture
                        prog["u_inv_exposure"].value = inv_exposure
                    vao.render(first=first, vertices=count)
            # shells are not in the pre-pass: the first pass writes their depth over what
            # they hide; later passes (glare) find it there and test for equality
            if first_pass:
                ctx.depth_func = "<"
                fbo.depth_mask = True
                fbo.use()
            self._draw_shells(*programs.shell, cam, slot_lights)
            if first_pass:
                fbo.depth_mask = False
                fbo.use()
                ctx.depth_func = "=="
            if not shells_only:
                programs.background[0]["u_inv_exposure"].value = inv_exposure
                programs.background[1].render(vertices=3)
        fbo.scissor = None
        fbo.depth_mask = True
        ctx.depth_func = "<"

    def _glare_forward(
        self,
        programs: _ForwardPrograms,
        cameras: list[_Camera],
        slot_lights: list[AnyLight],
        t: dict[str, Any],
        state: LightingState,
        w: int,
        h: int,
    ) -> None:
        """Glare around the emitters only: the blur has a finite support, so outside each
        shell's screen rectangle grown by that support the glare is exactly zero and the
        8-bit frame already written stays. Inside, the relit codes and the glare layer
        (shells only) are shaded again into float targets, blurred and composited."""
        sx, sy = sigma_pixels(state.glare.sigma, cameras[0].view.intrinsics)
        support, align = self.glare.support((sx, sy), w, h)
        inner: list[tuple[int, int, int, int] | None] = []
        outer: list[tuple[int, int, int, int] | None] = []
        for i, cam in enumerate(cameras):
            fp = self._shell_rect(cam, slot_lights)
            inner.append(None if fp is None else _grow(fp, support, i * w, w, h, 1))
            outer.append(None if fp is None else _grow(fp, 2 * support, i * w, w, h, align))
        if all(r is None for r in inner):
            return
        # the glare layer: zero in the outer rectangles but for the shells' relit codes
        layer_fbo = t["layer_fbo"]
        layer_fbo.depth_mask = False  # clear() would clear the shared depth buffer too
        layer_fbo.use()
        for r in outer:
            if r is not None:
                layer_fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=r)
        self._shade_forward(
            programs, cameras, slot_lights, layer_fbo, w, h, outer, codes=True, shells_only=True
        )
        self._shade_forward(programs, cameras, slot_lights, t["relit_fbo"], w, h, inner, codes=True)
        self.ctx.disable(self.ctx.DEPTH_TEST)
        self.glare.run(
            t["relit"],
            t["layer"],
            w,
            (sx, sy),
            state.glare.strength,
            t["final_fbo"],
            regions=[(a, b) for a, b in zip(inner, outer, strict=True) if a and b],
        )

    def _shell_rect(
        self, cam: _Camera, slot_lights: list[AnyLight]
    ) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (x0, y0, x1, y1, exclusive ends, within the eye) that
        holds every shell pixel of this view, or None when no shell is in view: the
        projected corners of the proxy cube, which encloses the sphere; the whole eye when
        a shell reaches behind the camera."""
        intr = cam.view.intrinsics
        w, h = intr.width, intr.height
        box: list[float] | None = None
        for light in slot_lights:
            if not isinstance(light, Emitter):
                continue
            r = light.shell_radius * 1.01
            corners = np.array(
                [[x, y, z] for x in (-r, r) for y in (-r, r) for z in (-r, r)]
            ) + np.asarray(light.position, dtype=np.float64)
            c = cam.view.pose.to_camera(corners)
            if (c[:, 2] <= 1e-9).any():
                if (c[:, 2] <= 0).all():
                    continue
                return (0, 0, w, h)
            u = intr.fx * c[:, 0] / c[:, 2] + intr.cx
            v = intr.fy * c[:, 1] / c[:, 2] + intr.cy
            # framebuffer rows are image rows (geometry.gl_projection)
            x0, x1 = float(u.min()) - 1.0, float(u.max()) + 2.0
            y0, y1 = float(v.min()) - 1.0, float(v.max()) + 2.0
            if x1 < 0 or y1 < 0 or x0 > w or y0 > h:
                continue
            box = (
                [x0, y0, x1, y1]
                if box is None
                else [min(box[0], x0), min(box[1], y0), max(box[2], x1), max(box[3], y1)]
            )
        if box is None:
            return None
        x0, y0 = max(0, math.floor(box[0])), max(0, math.floor(box[1]))
        x1, y1 = min(w, math.ceil(box[2])), min(h, math.ceil(box[3]))
        if x1 <= x0 or y1 <= y0:
            return None
        return (x0, y0, x1, y1)

    def _depth_range(self, views: Sequence[View]) -> tuple[float, float]:
        """Near and far planes that hold the whole scene for every view."""
        lo, hi = self.gpu.bbox
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        far = max(float(np.linalg.norm(corners - v.pose.position, axis=1).max()) for v in views)
        far = far * 1.05 + 1.0
        return max(far * 1e-6, 1e-4), far

    def _frame_uniforms(
        self,
        t: dict[str, Any],
        state: LightingState,
        slot_lights: list[AnyLight],
        lit: list[AnyLight],
        origin: NDArray[np.float64],
        shadow_slots: dict[str, Any],
        cached: set[str],
    ) -> dict[str, Any]:
        """Bind this frame's textures to their fixed units and return the uniform values
        every shading program of the frame takes (`_apply` writes those a program has)."""
        u: dict[str, Any] = {}

        def bind(name: str, tex: Any) -> None:
            unit = TEXTURE_UNITS[name]
            tex.use(unit)
            u[name] = unit

        bind("u_captured", t["captured"])
        if not self.settings.forward:
            for k in range(3):
                bind(f"u_g{k}", t["g"][k])
        u["u_response"] = self.gpu.response_uniform.tobytes()
        if self.gpu.lut is not None:
            bind("u_lut", self.gpu.lut)
            bind("u_inverse", self.gpu.inverse)
        u["u_tone"] = tuple(float(x) for x in state.tone)
        u["u_default_material"] = self.scene.material_index(self.scene.default_material)
        if len(self._virtual_cg):
            u["u_virtual_e_cg"] = self._virtual_cg.tobytes()
        if slot_lights:
            # culled emitters keep a slot for their shell with zero intensity
            uniforms = self._light_uniforms(slot_lights, origin, shadow_slots)
            for i, light in enumerate(slot_lights):
                if light not in lit:
                    uniforms[i * 7 + 1, 3] = 0.0
                if light.id in cached:
                    uniforms[i * 7 + 6, 2] = 1.0
            u["u_lights"] = uniforms.tobytes()
            shell_e = np.zeros((len(slot_lights), 3), dtype=np.float32)
            for i, light in enumerate(slot_lights):
                if isinstance(light, Emitter):
                    f = self.gpu.materials[self.scene.material_index(light.shell_material)]
                    e = np.asarray(self.scene.cg_real_illuminance, dtype=np.float64)
                    shell_e[i] = f.inverse(f.forward(e[None]))[0]
            u["u_virtual_e_shell"] = shell_e.tobytes()
        if self.gpu.ies is not None:
            bind("u_ies", self.gpu.ies)
            u["u_ies_size"] = (float(self.settings.ies_theta), float(self.settings.ies_psi))
        if shadow_slots:
            bind("u_shadow", self.shadows.texture)
            u["u_atlas"] = self.shadows.atlas_uniform
        if cached and self.illum is not None:
            bind("u_cached", self.illum.sum)
        if self.gpu.baked is not None:
            bind("u_baked", self.gpu.baked)
            gains = np.zeros((len(self.gpu.baked_ids), 3), dtype=np.float32)
            for b, bid in enumerate(self.gpu.baked_ids):
                live = state.baked.get(bid)
                scale = 1.0 if live is None else live.scale
                color = (1.0, 1.0, 1.0) if live is None else live.color
                gains[b] = np.asarray(color) * scale
            u["u_baked_gain"] = gains.tobytes()
        return u

    @staticmethod
    def _apply(prog: Any, uniforms: dict[str, Any]) -> None:
        """Write the uniforms of `uniforms` that `prog` declares (bytes for arrays)."""
        for name, value in uniforms.items():
            if name in prog:
                if isinstance(value, bytes):
                    prog[name].write(value)
                else:
                    prog[name].value = value

    # -- life cycle ----------------------------------------------------------------------

    def close(self) -> None:
        """Release every GL object in reverse order of creation; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.gl.park()
        for tgt in self._targets.values():
            for name in (
                "final_fbo",
                "final",
                "gfbo",
                "depth",
                "captured",
                "relit_fbo",
                "relit",
                "layer",
            ):
                if name in tgt:
                    tgt[name].release()
            for g in tgt["g"]:
                g.release()
        self._targets.clear()
        for prog, vao in [*self._relight.values(), *self._relight_named.values()]:
            vao.release()
            prog.release()
        self._relight.clear()
        self._relight_named.clear()
        self._shell_vao.release()
        self._shell_prog.release()
        self._gbuffer_vao.release()
        self._gbuffer_prog.release()
        self.glare.release()
        if self.illum is not None:
            self.illum.release()
        self.shadows.release()
        self.gpu.release()
        if self._own_context:
            self.gl.release()

    def __enter__(self) -> GlEngine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


GlRenderer = GlEngine
