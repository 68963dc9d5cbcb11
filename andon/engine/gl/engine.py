"""The real-time relighting pipeline on the GPU (DESIGN.md §1, real-time steps 4–9).

Per frame, for all views side by side in one submission: upload the captured images,
update the shadow tiles of lights that moved and the illuminance map of lights that stopped,
then (the forward path, `forward.py`) a depth pre-pass and one shading pass that computes
the relit codes where the surface model, CG objects and exact emitter spheres are
rasterised — or (`GpuSettings(forward=False)`) a G-buffer pass and a full-screen relighting
pass —, glare around the emitters, and read-back of 8-bit RGB.

Only what the scene and state need runs: shader variants are compiled per set of features
(lights and each light slot's kind, IES, shadows, tables, CG objects, baked lights, glare),
the glare passes run only when an emitter is in view with strength > 0, shadow tiles only
for lights that changed, and lights that provably change no pixel by half a code value are
skipped (`culling.py`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import SceneBundle
from andon.engine.culling import light_bound_lux, negligible_below_lux
from andon.engine.errors import InputError
from andon.engine.geometry import photometric_frame
from andon.engine.gl.cameras import (
    AnyLight,
    Camera,
    draw_shells,
    frame_cameras,
    frustum_corners,
    geometry_uniforms,
    shell_rect,
)
from andon.engine.gl.context import GlContext
from andon.engine.gl.forward import ForwardPath
from andon.engine.gl.glare_pass import GlarePass
from andon.engine.gl.illum_map import IlluminanceMap
from andon.engine.gl.reach import band_maxima
from andon.engine.gl.scene_gpu import (
    CLOSED_TABLE_KNOTS,
    GpuSettings,
    SceneGpu,
    piecewise_linear_glsl,
)
from andon.engine.gl.settle import Stillness, advance
from andon.engine.gl.shaders import build_program, members
from andon.engine.gl.shadows import ShadowAtlas
from andon.engine.gl.shell_meshes import ShellMeshes
from andon.engine.glare import sigma_pixels
from andon.engine.lighting import Emitter, LightingState, SpotLight
from andon.engine.photometry import IES_ANGLE_TOLERANCE
from andon.engine.reference import View

KIND_CODE = {"point": 0.0, "spot": 1.0, "emitter": 2.0}
# vec4 rows per light slot in `u_lights` (lights.glsl LIGHT_ROWS)
LIGHT_ROWS = 8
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
    "u_cached_cg": 10,
    "u_live": 11,
    "u_shadow_moving": 12,
    # the maps of lights whose gain is changing (DIMMED_MAX of them), surfaces' then CG's
    "u_dimmed0": 13,
    "u_dimmed1": 14,
    "u_dimmed_cg0": 15,
    "u_dimmed_cg1": 16,
}
# lights in the maps whose gain (intensity · colour) is changing that the shading pass reads
# from their own maps per pixel; any further ones are folded into the sum every frame
DIMMED_MAX = 2
# lights switched off (or culled) whose illuminance maps are kept, the most recent ones
PARKED_MAX = 4


def _slot_defines(
    lights: Sequence[AnyLight],
    shadow_slots: dict[str, Any],
    ies_use: Callable[[str], IesUse],
) -> dict[str, str]:
    """Each slot's light kind, shadow kind and IES use as shader defines (lights.glsl), the
    compiled-in curves of axially symmetric IES files with few polar angles, and the polar
    range outside which a file read from its texture is dark; `ies_use(file)`: that file's
    SLOT_IES code, curve and range (`_ies_kind`)."""
    if not lights:
        return {}
    kinds, shadows, moving, ies = [], [], [], []
    curves: dict[int, str] = {}
    cuts: dict[int, str] = {}
    for i, light in enumerate(lights):
        slot = shadow_slots.get(light.id)
        kinds.append(str(int(KIND_CODE[light.kind])))
        shadows.append("0" if slot is None else str(int(slot.kind)))
        moving.append("1" if slot is not None and slot.moving else "0")
        if light.ies is None:
            ies.append("0")
            continue
        code, curve, cut = ies_use(light.ies)
        if curve is not None:
            curves[i] = curve
        if cut is not None:
            cuts[i] = cut
        ies.append(code)
    out = {
        "SLOT_KINDS": ", ".join(kinds),
        "SLOT_SHADOWS": ", ".join(shadows),
        "SLOT_IES": ", ".join(ies),
    }
    if "1" in moving:  # some slot's tiles are in the moving lights' texture (shadows.py)
        out["SLOT_SHADOW_MOVING"] = ", ".join(moving)
    out.update(_per_slot_macro("IES_CURVE", "IES_F", curves, "0.0"))
    out.update(_per_slot_macro("IES_CUT", "IES_C", cuts, "1.0"))
    return out


def _per_slot_macro(name: str, prefix: str, bodies: dict[int, str], rest: str) -> dict[str, str]:
    """Defines of a macro `name(i, t)` that is slot i's `prefix<i>(t)` (from `bodies`, by
    slot) and `rest` for the other slots; none when no slot has one."""
    if not bodies:
        return {}
    out = {f"{prefix}{i}(t)": body for i, body in bodies.items()}
    chain = rest
    for i in sorted(bodies, reverse=True):
        chain = f"((i) == {i} ? {prefix}{i}(t) : {chain})"
    out[f"{name}(i, t)"] = chain
    return out


# an IES file's SLOT_IES code, its compiled-in curve, and its texture's polar cut (GLSL)
IesUse = tuple[str, str | None, str | None]


def _ies_kind(phot: Any) -> IesUse:
    """An IES file's SLOT_IES code (lights.glsl: 1 a table, 2 axially symmetric, 3 the
    same with its curve compiled in), that curve's GLSL (`_ies_curve`) or None, and for a
    type C file read from its texture the GLSL of 1 inside its polar range and 0 outside
    (`Photometry.intensity` is dark there: the texture's linear filtering would spread
    the last measured angle's light over the next texel), else None."""
    axial = phot.photometric_type == "C" and phot.symmetry == "axial"
    curve = _ies_curve(phot) if axial else None
    code = "3" if curve is not None else ("2" if axial else "1")
    cut = None
    if curve is None and phot.photometric_type == "C":
        theta = np.radians(np.asarray(phot.vertical_angles_deg, dtype=np.float64))
        lo, hi = float(theta[0] - IES_ANGLE_TOLERANCE), float(theta[-1] + IES_ANGLE_TOLERANCE)
        cut = f"(((t) >= {lo!r} && (t) <= {hi!r}) ? 1.0 : 0.0)"
    return code, curve, cut


def _ies_curve(phot: Any) -> str | None:
    """GLSL of an axially symmetric type C file's intensity over its peak at polar angle t
    (radians): linear between its polar angles and zero outside them, as
    `Photometry.intensity` (None when it has more than CLOSED_TABLE_KNOTS angles)."""
    theta = np.radians(np.asarray(phot.vertical_angles_deg, dtype=np.float64))
    if not 2 <= len(theta) <= CLOSED_TABLE_KNOTS or np.any(np.diff(theta) <= 0.0):
        return None
    peak = float(phot.max_candela)
    values = np.asarray(phot.candela, dtype=np.float64)[0] / (peak if peak > 0 else 1.0)
    body = piecewise_linear_glsl("t", theta, values)
    lo, hi = float(theta[0] - IES_ANGLE_TOLERANCE), float(theta[-1] + IES_ANGLE_TOLERANCE)
    return f"(((t) >= {lo!r} && (t) <= {hi!r}) ? {body} : 0.0)"


def _upload(texture: Any, views: Sequence[View], staging: NDArray[np.uint8]) -> None:
    """Write the views' RGB images side by side into the RGBA `texture`, through `staging`,
    an (h, n·w, 4) uint8 host buffer kept with the texture (fresh frame-sized arrays every
    frame would cost page faults and copies)."""
    w = views[0].intrinsics.width
    for i, v in enumerate(views):
        part = staging[:, i * w : (i + 1) * w]
        out = cv2.cvtColor(v.image, cv2.COLOR_RGB2RGBA, dst=part)
        if not np.shares_memory(out, part):  # OpenCV chose not to write in place
            part[...] = out
    texture.write(staging)


def _read_back(
    fbo: Any, n: int, w: int, h: int, staging: NDArray[np.uint8]
) -> list[NDArray[np.uint8]]:
    """The (h, w, 3) RGB images of `n` views side by side in `fbo` (8-bit RGBA), read
    through the (h, n·w, 4) uint8 host buffer `staging`; the images are new arrays."""
    fbo.read_into(staging, components=4, dtype="f1")
    return [
        np.asarray(cv2.cvtColor(staging[:, i * w : (i + 1) * w], cv2.COLOR_RGBA2RGB), np.uint8)
        for i in range(n)
    ]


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
    lights_dimmed: int = 0  # cached lights whose changing gain the pass reads from their maps
    illum_map_renders: int = 0
    baked_folded: bool = False  # the baked lightmaps are in the illuminance map's sum
    depth_prepass: bool = False  # the forward path drew a depth pre-pass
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
        self.shadows = ShadowAtlas(self.ctx, self.gpu, self.settings, self.gl.copy_texture)
        self.glare = GlarePass(self.ctx, self.settings, self.gl.wait, self.gl.texture_barrier)
        self.shell_meshes = ShellMeshes(self.ctx, bundle)
        self.forward = ForwardPath(
            self.ctx,
            self.gpu,
            self.scene.material_index,
            self.scene.material_index(self.scene.default_material),
            self.glare,
            self.shell_meshes,
        )
        self._gbuffer_prog = build_program(self.ctx, "gbuffer.glsl")
        self._gbuffer_vao = self.ctx.vertex_array(
            self._gbuffer_prog,
            [(self.gpu.vbo, "3f 3f 2f 3f", "in_position", "in_normal", "in_uv", "in_ids")],
        )
        self._shell_prog = build_program(self.ctx, "shell.glsl")
        self._shell_vao = self.ctx.vertex_array(
            self._shell_prog, [(self.gpu.cube, "3f", "in_corner")]
        )
        self._shell_mesh_prog: Any = None  # the G-buffer's shell meshes (made on first use)
        self._relight: dict[tuple[Any, ...], tuple[Any, Any]] = {}
        self._relight_named: dict[str, tuple[Any, Any]] = {}
        self._last_target: dict[str, Any] | None = None
        self._last_frame: tuple[list[Camera], list[AnyLight], int, int] | None = None
        self._targets: dict[tuple[int, int, bool], dict[str, Any]] = {}
        # reduced-resolution ΔE targets (GpuSettings.live_scale), per (views, eye w, h)
        self._live_targets: dict[tuple[int, int, int], dict[str, Any]] = {}
        self._virtual_cg = self._virtual_cg_illuminance()
        # lights adding less than this anywhere are skipped (culling.py)
        self._cull_lux = negligible_below_lux(self.gpu.materials)
        self._ies_bands: dict[str, NDArray[np.float64]] = {}
        self._ies_uses: dict[str, IesUse] = {}
        # f⁻¹(f(E estimate)) of each material, the real-illuminance estimate of shells
        e = np.asarray(self.scene.cg_real_illuminance, dtype=np.float64)[None]
        self._shell_e = [f.inverse(f.forward(e))[0] for f in self.gpu.materials]
        # the maps (illum_map.py): the surface model's in its lightmap atlas, the CG
        # objects' in their chart per triangle; lights are cached only with a surface map
        self.illum: IlluminanceMap | None = None
        self.cg_illum: IlluminanceMap | None = None
        if self.settings.illum_map and bundle.surface.uv is not None:
            res = self.settings.illum_map_resolution
            self.illum = IlluminanceMap(self.ctx, self.gpu, (res, res), 1, self.gl.wait)
            if self.gpu.cg_atlas_size is not None:
                self.cg_illum = IlluminanceMap(
                    self.ctx, self.gpu, self.gpu.cg_atlas_size, 2, self.gl.wait
                )
        # how long each light's map key and its gain have stood (settle.py)
        self._still: dict[str, tuple[Stillness, Stillness]] = {}
        # (sampler, gain − the gain in the sum) of the maps the pass reads this frame, for the
        # surface map and the CG map
        self._dimmed: tuple[list[tuple[Any, Any]], list[tuple[Any, Any]]] = ([], [])
        # how long the baked term's keyframe time and gains have stood (settle.py)
        self._baked_still: tuple[Stillness, Stillness] | None = None
        # gains the pass multiplies the baked lightmaps by this frame (None: the sum holds
        # them as they are)
        self._baked_pass: NDArray[np.float32] | None = None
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
            # RGBA: llvmpipe uploads and reads back four 8-bit channels ~6× faster than three
            t["captured"] = ctx.texture(size, 4, dtype="f1")
            t["captured"].filter = (ctx.NEAREST, ctx.NEAREST)
            # host memory the frames are uploaded and read back through (_upload)
            t["staging"] = np.empty((height, width, 4), dtype=np.uint8)
            t["depth"] = ctx.depth_renderbuffer(size)  # the G-buffer's (_gbuffer_targets) too
            # a texture: the glare's composite reads the pixels it adds to
            t["final"] = ctx.texture(size, 4, dtype="f1")
            t["final"].filter = (ctx.NEAREST, ctx.NEAREST)
            forward = self.settings.forward
            t["depth_fbo"] = ctx.framebuffer(depth_attachment=t["depth"])
            if glare:
                dtype = "f2" if self.settings.half_float else "f4"
                t["layer"] = ctx.texture(size, 4, dtype=dtype)
                # the glare's downsampling averages 2×2 texels in one filtered fetch
                t["layer"].filter = (ctx.LINEAR, ctx.LINEAR)
                t["layer"].repeat_x = t["layer"].repeat_y = False
                if forward:
                    # the whole shading pass, its colour masks choosing the targets
                    t["glare_fbo"] = ctx.framebuffer([t["final"], t["layer"]], t["depth"])
                else:
                    t["shade_fbo"] = ctx.framebuffer([t["final"], t["layer"]])
            t["final_fbo"] = ctx.framebuffer([t["final"]], t["depth"] if forward else None)
            self._targets[key] = t
        return self._targets[key]

    def _gbuffer_targets(self, t: dict[str, Any]) -> None:
        """The G-buffer's three float targets and framebuffer in `t`, made when first drawn
        into: the forward path's frames never are (only `gbuffer()` asks for them)."""
        if "gfbo" in t:
            return
        ctx = self.ctx
        t["g"] = [ctx.texture(t["final"].size, 4, dtype="f4") for _ in range(3)]
        for g in t["g"]:
            g.filter = (ctx.NEAREST, ctx.NEAREST)
        t["gfbo"] = ctx.framebuffer(t["g"], t["depth"])

    def _live_target(self, n: int, w: int, h: int) -> dict[str, Any]:
        """The reduced-resolution pass's float target and depth: `n` views of
        ⌈w / live_scale⌉ × ⌈h / live_scale⌉ side by side, read back interpolated."""
        key = (n, w, h)
        if key not in self._live_targets:
            s = self.settings.live_scale
            size = (n * -(-w // s), -(-h // s))
            tex = self.ctx.texture(size, 4, dtype="f4")
            tex.filter = (self.ctx.NEAREST, self.ctx.NEAREST)
            tex.repeat_x = tex.repeat_y = False
            depth = self.ctx.depth_renderbuffer(size)
            fbo = self.ctx.framebuffer([tex], depth)
            self._live_targets[key] = {"fbo": fbo, "depth": depth, "texture": tex, "size": size}
        return self._live_targets[key]

    def _relight_program(self, defines: dict[str, Any]) -> tuple[Any, Any]:
        """The deferred relighting program with `defines` (cached per variant)."""
        key = tuple(sorted(defines.items()))
        if key not in self._relight:
            prog = build_program(self.ctx, "relight.glsl", defines)
            self._relight[key] = (prog, self.ctx.vertex_array(prog, []))
        return self._relight[key]

    # -- per frame -----------------------------------------------------------------------

    def _active_lights(self, state: LightingState) -> tuple[list[AnyLight], int]:
        lights = [x for x in state.lights if x.enabled and (x.intensity is None or x.intensity > 0)]
        if not self.settings.cull:
            return lights, 0
        kept = []
        for light in lights:
            pos = np.asarray(light.position, dtype=np.float64)
            shell = None
            if isinstance(light, Emitter):  # the nearest its shell comes to it
                shell = light.shell_radius * self.shell_meshes.shape(light).inner
            peak = self._peak(light) * max(light.color)
            if light_bound_lux(pos, light.radius, peak, self.gpu.bbox, shell) < self._cull_lux:
                continue
            kept.append(light)
        return kept, len(lights) - len(kept)

    def _ies_use(self, relpath: str) -> IesUse:
        """`_ies_kind` of an IES file, found once (the frame's defines ask every frame)."""
        if relpath not in self._ies_uses:
            self._ies_uses[relpath] = _ies_kind(self.bundle.photometry(relpath))
        return self._ies_uses[relpath]

    def _ies_band(self, relpath: str) -> NDArray[np.float64]:
        """`reach.band_maxima` of an IES file's table as the shader's texture holds it."""
        if relpath not in self._ies_bands:
            phot = self.bundle.photometry(relpath)
            table = phot.to_table(self.settings.ies_theta, self.settings.ies_psi)
            values = np.asarray(table.values, dtype=np.float64)
            peak = float(phot.max_candela)
            self._ies_bands[relpath] = band_maxima(values / peak if peak > 0 else values * 0.0)
        return self._ies_bands[relpath]

    def _peak(self, light: AnyLight) -> float:
        """The most candela the light sends anywhere (its tilt included)."""
        return self._intensity_scale(light) * self._tilt(light)

    def _tilt(self, light: AnyLight) -> float:
        """The lamp's output as the luminaire is mounted: the IES file's TILT multiplier at
        the light's orientation (1 without tilt data or an IES file). It depends only on
        what the light's map key holds (direction, roll), so the maps hold it and the gain
        does not."""
        if light.ies is None:
            return 1.0
        phot = self.bundle.photometry(light.ies)
        if phot.tilt is None:  # most files: no orientation to work out every frame
            return 1.0
        return phot.tilt_multiplier(photometric_frame(light.direction, light.roll))

    def _light_uniforms(
        self, lights: list[AnyLight], origin: NDArray[np.float64], slots: dict[str, Any]
    ) -> NDArray[np.float32]:
        out = np.zeros((len(lights) * LIGHT_ROWS, 4), dtype=np.float64)
        for i, light in enumerate(lights):
            basis = photometric_frame(light.direction, light.roll)
            rel = np.asarray(light.position, dtype=np.float64) - origin
            layer = -1.0 if light.ies is None else float(self.gpu.ies_layer(light.ies))
            scale = self._intensity_scale(light) * self._tilt(light)
            cos_in = cos_out = cone = 0.0
            if isinstance(light, SpotLight):
                cos_in = math.cos(math.radians(light.inner_angle))
                cos_out = math.cos(math.radians(light.outer_angle))
                # 0: a hard cone edge (inner = outer); otherwise the smoothstep's slope
                cone = 1.0 / (cos_in - cos_out) if cos_in - cos_out > 1e-12 else 0.0
            slot = slots.get(light.id)
            row = out[i * LIGHT_ROWS : (i + 1) * LIGHT_ROWS]
            row[0] = (*rel, light.radius)
            row[1] = (*light.color, scale)
            row[2] = (*basis[:, 2], KIND_CODE[light.kind])
            # 1 / r² (infinite for r = 0: the light term then divides by d² alone)
            inv_r2 = 1.0 / light.radius**2 if light.radius > 0 else math.inf
            row[3] = (*basis[:, 0], inv_r2)
            row[4] = (*basis[:, 1], cos_out)
            t = light.transparency if isinstance(light, Emitter) else 1.0
            row[5] = (
                layer,
                t,
                -1.0 if slot is None else float(slot.first_tile),
                0.0 if slot is None else float(slot.kind),
            )
            shadow = (
                (0.0,) * 7
                if slot is None
                else slot.receiver_constants(self.shadows.cell_size(slot))
            )
            row[6] = shadow[:4]
            row[7] = (cone, *shadow[4:])
        return out.astype(np.float32)

    def _intensity_scale(self, light: AnyLight) -> float:
        """The candela the light's distribution (peak 1) is scaled by."""
        if light.ies is not None and light.intensity is None:
            return float(self.bundle.photometry(light.ies).max_candela)
        return float(light.intensity or 0.0)

    def _gain(self, light: AnyLight) -> NDArray[np.float32]:
        """(3,) what ΔE of the light scales with on real surfaces and CG objects: intensity ·
        colour (· transparency for an emitter). The illuminance maps hold each light at
        unit gain and the sum multiplies, so a dimmer or colour change re-renders no map."""
        t = light.transparency if isinstance(light, Emitter) else 1.0
        return (
            np.asarray(light.color, dtype=np.float64) * self._intensity_scale(light) * t
        ).astype(np.float32)

    @staticmethod
    def _map_key(light: AnyLight) -> tuple[Any, ...]:
        """What a light's illuminance maps depend on: all but its gain (and `enabled`)."""
        gain = {"enabled", "intensity", "color", "transparency"}
        return tuple(light.model_dump(exclude=gain).items())

    @staticmethod
    def _unit_gain(light: AnyLight) -> AnyLight:
        """The light at gain 1 (what its maps are rendered with)."""
        unit: dict[str, Any] = {"color": (1.0, 1.0, 1.0), "intensity": 1.0}
        if isinstance(light, Emitter):
            unit["transparency"] = 1.0
        return light.model_copy(update=unit)

    def _baked_gains(self, state: LightingState) -> NDArray[np.float32]:
        """(n_baked, 3) live scale · colour of each baked light."""
        gains = np.ones((len(self.gpu.baked_ids), 3), dtype=np.float32)
        for b, bid in enumerate(self.gpu.baked_ids):
            live = state.baked.get(bid)
            if live is not None:
                gains[b] = np.asarray(live.color) * live.scale
        return gains

    def _folded_baked(self, state: LightingState) -> tuple[Any, NDArray[np.float32], bool] | None:
        """The baked term for the illuminance map's sum — (keyframe time, gains, whether the
        gains are changing) — once the time counts as stopped (settle.py); None while it
        changes (the shading pass then samples the lightmaps itself, with their gains).
        While the gains change (a dimmer drag) the sum keeps the gains it has and the pass
        adds the lightmaps times the change."""
        if self.illum is None or not self.gpu.baked_ids:
            return None
        gains = self._baked_gains(state)
        prev = self._baked_still
        when = advance(None if prev is None else prev[0], float(state.time))
        gain = advance(None if prev is None else prev[1], gains.tobytes())
        self._baked_still = (when, gain)
        if not when.settled:
            return None
        return when.value, gains, not gain.settled

    def _cached_lights(
        self,
        lights: list[AnyLight],
        shadow_slots: dict[str, Any],
        stats: FrameStats,
        baked: tuple[Any, NDArray[np.float32], bool] | None,
        absent: dict[str, AnyLight],
    ) -> tuple[set[str], NDArray[np.float32] | None]:
        """Ids of the lights served from the illuminance map this frame (the rule is in
        illum_map.py), after bringing the map up to date (with the `baked` term of
        `_folded_baked` in its sum, when given), and the baked gains less those the sum
        holds them with where they differ (IlluminanceMap.update). `absent`: the state's
        lights that are not lit this frame (switched off, culled), by id."""
        if self.illum is None:
            return set(), None
        # lights switched off or culled keep their record, in the order they left, and
        # the last PARKED_MAX of them their maps (out of the sums) while they stay the
        # same: switched on again they rejoin the sums without a render
        present = {x.id for x in lights}
        still = {i: r for i, r in self._still.items() if i not in present and i in absent}
        gains = {x.id: self._gain(x) for x in lights}
        for light in lights:
            prev = self._still.get(light.id)
            still[light.id] = (
                advance(None if prev is None else prev[0], self._map_key(light)),
                advance(None if prev is None else prev[1], gains[light.id].tobytes()),
            )
        self._still = still
        parked = {}
        left = [i for i in still if i not in present]
        for light_id in left[max(0, len(left) - PARKED_MAX) :]:
            held = self.illum.key_of(light_id)
            if held is not None and held[0] == self._map_key(absent[light_id]):
                parked[light_id] = held
        # a map is kept while its light's geometry and its shadow tiles stay the same; only
        # whole tiles serve the maps: those at full resolution (a light that just stopped
        # reaches them a frame or more later; moving tiles may hold just the faces in view)
        ready = [
            (i, (k.value, shadow_slots[i].resolution if i in shadow_slots else 0))
            for i, (k, _) in still.items()
            if i in present
            and k.settled
            and (i not in shadow_slots or shadow_slots[i].resolution == self.shadows.res)
        ]
        # at most one light enters the maps a frame (lights that stop together do not make
        # one slow frame); the others stay per pixel until their turn
        chosen = [x for x in ready if self.illum.holds(*x)]
        # lights held whose gain is changing (a dimmer drag) keep theirs in the sums, and
        # the pass adds their own maps times the change (the rest fold it into the sums)
        reading = [i for i, _ in chosen if not still[i][1].settled][:DIMMED_MAX]
        chosen += [x for x in ready if not self.illum.holds(*x)][:1]
        by_id = {x.id: x for x in lights}
        before = self.illum.renders + (self.cg_illum.renders if self.cg_illum else 0)

        def render_one(light_id: str, prog: Any) -> dict[str, Any]:
            light = self._unit_gain(by_id[light_id])
            slots = {light_id: shadow_slots[light_id]} if light_id in shadow_slots else {}
            defines = {
                "N_LIGHTS": 1,
                "HAS_IES": light.ies is not None,
                "HAS_SHADOWS": bool(slots),
                **_slot_defines([light], slots, self._ies_use),
            }
            if prog is None:
                return defines
            uniforms = self._light_uniforms([light], self.gpu.anchor, slots)
            # the rows the program reads (a light without shadows: not its shadow rows)
            self._apply(prog, {"u_lights": uniforms.tobytes()})
            unit = 0
            if light.ies is not None and "u_ies" in members(prog):  # not with its curve compiled in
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

        triples = [(i, k, gains[i]) for i, k in chosen]
        term = None if baked is None else baked[:2]
        dimming = baked is not None and baked[2]
        surface, baked_rest = self.illum.update(
            triples, render_one, term, reading, baked_reading=dimming, parked=parked
        )
        cg = (
            []
            if self.cg_illum is None
            else self.cg_illum.update(triples, render_one, None, reading, parked=parked)[0]
        )
        self._dimmed = surface, cg
        stats.lights_cached = len(chosen)
        stats.lights_dimmed = len(self._dimmed[0])
        after = self.illum.renders + (self.cg_illum.renders if self.cg_illum else 0)
        stats.illum_map_renders = after - before
        return {i for i, _ in chosen}, baked_rest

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
        _upload(t["captured"], views, t["staging"])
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
        self.gl.wait()
        return _read_back(t["final_fbo"], n, w, h, t["staging"])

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
        self.gl.wait()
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
        shapes = {e.id: self.shell_meshes.shape(e) for e in shells}
        spheres = [  # about each light, holding its shell
            (np.asarray(e.position, dtype=np.float64), 1.01 * e.shell_radius * shapes[e.id].outer)
            for e in shells
        ]
        cameras = frame_cameras(
            views, origin, self.gpu.anchor, self.gpu.bbox, self.gpu.triangle_bounds, spheres
        )

        def box_of(e: Emitter) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
            return shapes[e.id].lo, shapes[e.id].hi

        footprints = [shell_rect(cam, shells, box_of) for cam in cameras]  # shells' pixels
        glare = state.glare.strength > 0 and any(fp is not None for fp in footprints)
        stats.glare = glare
        t = self._targets_for(n * w, h, glare)
        self._last_target = t

        t0 = time.perf_counter()
        _upload(t["captured"], views, t["staging"])
        self.gpu.update_baked(state.time)
        t1 = self._sync()

        # shells are drawn for every enabled emitter, lit or culled, so their slots must
        # exist: emitters that were culled still get a (dark) slot for their shell
        shadowed = [x for x in lights if x.shadows]
        before = self.shadows.renders
        frusta = [frustum_corners(c) for c in cameras] if self.settings.shadow_view_faces else None
        shadow_slots = self.shadows.update(shadowed, frusta, spheres)
        stats.shadow_tiles_rendered = self.shadows.renders - before
        folded = self._folded_baked(state)
        stats.baked_folded = folded is not None
        lit = {x.id for x in lights}
        absent = {x.id: x for x in state.lights if x.id not in lit}
        cached, baked_rest = self._cached_lights(lights, shadow_slots, stats, folded, absent)
        # what the pass multiplies the baked lightmaps by: their gains, or with the
        # lightmaps in the sum the change of the gains since (a dimmer drag), or nothing
        if self.gpu.baked is None:
            self._baked_pass = None
        elif folded is None:
            self._baked_pass = self._baked_gains(state)
        else:
            self._baked_pass = baked_rest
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
            "N_BAKED": 0 if self._baked_pass is None else len(self.gpu.baked_ids),
            "N_CACHED": int(bool(cached) or folded is not None),
            "CACHED_CG": bool(cached) and self.cg_illum is not None,
            "N_DIMMED": len(self._dimmed[0]),
            "N_DIMMED_CG": len(self._dimmed[1]),
            "HAS_TABLE": self.gpu.has_table,
            "N_TABLE_ROWS": self.gpu.table_rows,
            "LUT_SIZE": self.settings.lut_size,
            "HAS_IES": any(x.ies for x in lights),
            "HAS_SHADOWS": bool(shadow_slots),
            "GLARE": glare,
            # the per-pixel lights' ΔE from a reduced-resolution pass (forward path)
            "LIVE_REDUCED": bool(live) and self.settings.forward and self.settings.live_scale > 1,
            **_slot_defines(slot_lights, shadow_slots, self._ies_use),
        }
        stats.variant = defines
        self._last_frame = (cameras, slot_lights, w, h)
        if self.settings.forward:
            masks = None
            if live and self.gpu.reach is not None:
                masks = self.gpu.reach.masks(
                    live, self.gpu.anchor, self._peak, self._ies_band, self._cull_lux
                )
            self.forward.hold(len(cameras))
            meshes = any(e.shell_mesh is not None for e in shells)
            programs = self.forward.programs(defines, masks, shell_meshes=meshes)
            # the pre-pass pays where fragments evaluate lights (a hidden one shaded costs
            # more than drawing the triangles twice); surfaces and CG objects that read only
            # the illuminance maps shade in one pass (GpuSettings.depth_prepass)
            per_pixel_cg = bool(defines["N_CG"]) and not defines["CACHED_CG"] and bool(lights)
            prepass = self.settings.depth_prepass == "always" or bool(live) or per_pixel_cg
            stats.depth_prepass = prepass
            self.forward.depth_prepass(cameras, t["depth_fbo"], w, h, surfaces=prepass)
            t3 = self._sync()
            uniforms = self._frame_uniforms(
                t, state, slot_lights, lights, origin, shadow_slots, cached, folded is not None
            )
            if defines["LIVE_REDUCED"]:
                live_t = self._live_target(n, w, h)
                live_t["texture"].use(TEXTURE_UNITS["u_live"])
                uniforms["u_live"] = TEXTURE_UNITS["u_live"]
                uniforms["u_live_frame"] = (1.0 / (n * w), 1.0 / h, 1.0 / w, 1.0 / n)
                uniforms["u_live_inset"] = 0.5 / live_t["size"][0]
            for prog in programs.all():
                self._apply(prog, uniforms)
            # a pass that samples what this frame drew before it waits for it here (the
            # driver would, holding the interpreter lock: context.py); the depth pre-pass
            # is only depth-tested against, so the shading pass is set up while it runs
            if defines["LIVE_REDUCED"]:
                lw, lh = live_t["size"][0] // n, live_t["size"][1]
                if stats.shadow_tiles_rendered:
                    self.gl.wait()
                self.forward.live_pass(programs, cameras, live_t["fbo"], lw, lh)
            sigma = sigma_pixels(state.glare.sigma, views[0].intrinsics)
            if glare:
                # the shading pass writes the shells' codes into the cleared glare layer
                regions = self.forward.glare_rects(footprints, sigma, w, h)
                self.forward.clear_layer(t["glare_fbo"], regions)
            if stats.shadow_tiles_rendered or defines["LIVE_REDUCED"]:
                self.gl.wait()
            self.forward.shade(
                programs,
                cameras,
                slot_lights,
                t["glare_fbo"] if glare else t["final_fbo"],
                w,
                h,
                glare=glare,
                prepassed=prepass,
            )
            t4 = self._sync()
            self._unbind_dimmed()
            if glare:
                self.forward.glare(regions, t, sigma, state.glare.strength, w)
        else:
            self._render_gbuffer(cameras, slot_lights, t, w, h)
            t3 = self._sync()
            prog, vao = self._relight_program(defines)
            self.gl.wait()  # the G-buffer and shadow tiles it samples
            self._apply(
                prog,
                self._frame_uniforms(
                    t, state, slot_lights, lights, origin, shadow_slots, cached, folded is not None
                ),
            )
            inv = np.array([1.0 / v.exposure for v in views], dtype=np.float32)
            self._apply(prog, {"u_inv_exposure": inv.tobytes(), "u_eye_width": w})
            target = t["shade_fbo"] if glare else t["final_fbo"]
            target.use()
            target.viewport = (0, 0, n * w, h)
            ctx.disable(ctx.DEPTH_TEST)
            vao.render(vertices=3)
            t4 = self._sync()
            self._unbind_dimmed()
            if glare:
                sx, sy = sigma_pixels(state.glare.sigma, views[0].intrinsics)
                self.glare.run(
                    t["final"], t["layer"], w, (sx, sy), state.glare.strength, t["final_fbo"]
                )
        t5 = self._sync()
        self.gl.wait()
        out = _read_back(t["final_fbo"], n, w, h, t["staging"])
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

    def _render_gbuffer(
        self,
        cameras: list[Camera],
        slot_lights: list[AnyLight],
        t: dict[str, Any],
        w: int,
        h: int,
    ) -> None:
        ctx = self.ctx
        self._gbuffer_targets(t)
        fbo = t["gfbo"]
        fbo.use()
        fbo.viewport = (0, 0, len(cameras) * w, h)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        for i, cam in enumerate(cameras):
            fbo.viewport = (i * w, 0, w, h)
            geometry_uniforms(self._gbuffer_prog, cam)
            self._gbuffer_vao.render()
            draw_shells(
                self._shell_prog,
                self._shell_vao,
                cam,
                slot_lights,
                self.scene.material_index,
                self._gbuffer_shell_mesh,
            )

    def _gbuffer_shell_mesh(self, relpath: str) -> tuple[Any, Any]:
        """(program, vertex array) writing the G-buffer of the shell mesh `relpath`."""
        if self._shell_mesh_prog is None:
            self._shell_mesh_prog = build_program(self.ctx, "shell.glsl", {"MESH": True})
        return self._shell_mesh_prog, self.shell_meshes.vertex_array(self._shell_mesh_prog, relpath)

    def _frame_uniforms(
        self,
        t: dict[str, Any],
        state: LightingState,
        slot_lights: list[AnyLight],
        lit: list[AnyLight],
        origin: NDArray[np.float64],
        shadow_slots: dict[str, Any],
        cached: set[str],
        folded: bool,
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
                    uniforms[i * LIGHT_ROWS + 1, 3] = 0.0
            u["u_lights"] = uniforms.tobytes()
            shell_e = np.zeros((len(slot_lights), 3), dtype=np.float32)
            for i, light in enumerate(slot_lights):
                if isinstance(light, Emitter):
                    shell_e[i] = self._shell_e[self.scene.material_index(light.shell_material)]
            u["u_virtual_e_shell"] = shell_e.tobytes()
        if self.gpu.ies is not None:
            bind("u_ies", self.gpu.ies)
            u["u_ies_size"] = (float(self.settings.ies_theta), float(self.settings.ies_psi))
        if shadow_slots:
            bind("u_shadow", self.shadows.texture)
            u["u_atlas"] = self.shadows.atlas_uniform
            if any(s.moving for s in shadow_slots.values()):
                bind("u_shadow_moving", self.shadows.moving_texture)
                u["u_atlas_moving"] = self.shadows.moving_atlas_uniform
        if (cached or folded) and self.illum is not None:
            bind("u_cached", self.illum.sum)
        if cached and self.cg_illum is not None:
            bind("u_cached_cg", self.cg_illum.sum)
        for suffix, dimmed in zip(("", "_cg"), self._dimmed, strict=True):
            for k, (sampler, _) in enumerate(dimmed):
                name = f"u_dimmed{suffix}{k}"
                sampler.use(TEXTURE_UNITS[name])
                u[name] = TEXTURE_UNITS[name]
            if dimmed:
                u[f"u_dimmed{suffix}_gain"] = np.asarray(
                    [g for _, g in dimmed], np.float32
                ).tobytes()
        if self._baked_pass is not None:
            bind("u_baked", self.gpu.baked)
            u["u_baked_gain"] = self._baked_pass.tobytes()
        return u

    def _unbind_dimmed(self) -> None:
        """Take the dimmed maps' samplers off their units once the shading pass is drawn
        (a sampler bound to a unit overrides the filtering of whatever is bound there)."""
        for suffix, dimmed in zip(("", "_cg"), self._dimmed, strict=True):
            for k, (sampler, _) in enumerate(dimmed):
                sampler.clear(TEXTURE_UNITS[f"u_dimmed{suffix}{k}"])

    @staticmethod
    def _apply(prog: Any, uniforms: dict[str, Any]) -> None:
        """Write the uniforms of `uniforms` that `prog` declares (bytes for arrays)."""
        names = members(prog)
        for name, value in uniforms.items():
            if name in names:
                u = prog[name]
                if isinstance(value, bytes):
                    # a compiler keeps only the part of an array a program reads (a program
                    # of the first slots only): write that prefix
                    u.write(value[: u.array_length * u.dimension * 4])
                else:
                    u.value = value

    # -- life cycle ----------------------------------------------------------------------

    def close(self) -> None:
        """Release every GL object in reverse order of creation; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self.gl.park()
        for tgt in self._targets.values():
            for name in (  # framebuffers before what they hold
                "final_fbo",
                "glare_fbo",
                "depth_fbo",
                "shade_fbo",
                "gfbo",
                "final",
                "depth",
                "captured",
                "layer",
            ):
                if name in tgt:
                    tgt[name].release()
            for g in tgt.get("g", []):
                g.release()
        self._targets.clear()
        for tgt in self._live_targets.values():
            for name in ("fbo", "depth", "texture"):
                tgt[name].release()
        self._live_targets.clear()
        for prog, vao in [*self._relight.values(), *self._relight_named.values()]:
            vao.release()
            prog.release()
        self._relight.clear()
        self._relight_named.clear()
        self._shell_vao.release()
        self._shell_prog.release()
        self.shell_meshes.release()  # its vertex arrays feed this and the forward programs
        if self._shell_mesh_prog is not None:
            self._shell_mesh_prog.release()
        self._gbuffer_vao.release()
        self._gbuffer_prog.release()
        self.forward.release()
        self.glare.release()
        for m in (self.illum, self.cg_illum):
            if m is not None:
                m.release()
        self.shadows.release()
        self.gpu.release()
        if self._own_context:
            self.gl.release()

    def __enter__(self) -> GlEngine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


GlRenderer = GlEngine
