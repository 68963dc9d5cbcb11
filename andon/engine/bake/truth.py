"""Ground-truth mode: one view of a scene under a lighting state, rendered in Radiance with
every light and full inter-reflection, beside the real-time result.

What the real-time method approximates, the truth computes: virtual point, spot and emitter
lights reflect off the room (the real-time path adds only their direct light), baked area
lights light the CG objects too (lightmaps cover the surface model only), soft shadows come
from the lights' real sizes, and CG objects get the real room's light at their own surface
instead of the scene's one estimate. Both sides see the same pixels: the reference's
G-buffer (Embree hits of the pixel centres) gives the points, and `rtrace -I` computes the
irradiance there with each pixel's normal. Per pixel p of material m, channel k:

    truth c'_k = f_k( tone_k · E_real,k + E_virtual,k )

- E_virtual: Radiance, everything virtual at once — surface model and CG objects (diffuse,
  their reflectances), the state's lights as spheres of their radius (IES through ies2rad,
  emitters at t·I), the baked lights' area-light sources at the state's scale and colour
  (keyframed ones as the two keyframe sources around `time`, weighted as the engine blends
  their lightmaps), with the stated ambient settings. A baked light's CG body is left out,
  its emitting mesh stands in for it. An emitter's shell pixels add the emitter's own light
  from inside (normal flipped, full I, unshadowed), as the real-time model defines shells.
- E_real on the real surface: the room under `real_lighting` rendered in Radiance (surface
  model only, full inter-reflection) plus its `ambient`; the real-time side relights a
  capture synthesised from that same illuminance (rounded codes, as a camera would give), so
  both start from one real room. With `capture` given, both read it back with f⁻¹ instead.
- E_real on CG objects and shells: an object's own `real_illuminance` when it has one (a
  self-lit lantern), else Radiance's real illuminance at the object (real lights, surface
  model and CG objects), or with `cg_real="estimate"` the scene's `cg_real_illuminance`.
- Pixels with no geometry: f_default(tone · E_real) on both sides. Glare: the same Gaussian
  of the shell pixels as the reference, so it does not count as error.

Summary figures compare the two 8-bit images: PSNR (peak 255, capped at 100 dB for identical
images), the share of pixels whose largest channel difference is within 1 and within 3 code
values, per layer too, and the relative error of the real-time added illuminance ΔE against
Radiance's E_virtual on the surface.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from andon.engine.bake.keyframes import load_keyframes, stored_keyframes_path
from andon.engine.bake.lightmap_bake import (
    DEFAULT_TIMEOUT,
    LIFT_FRACTION,
    BakeSettings,
    default_processes,
    grey_lux,
    scripted_irradiance,
    write_points,
)
from andon.engine.bake.radiance import (
    RadianceWriter,
    collapse_warnings,
    emission_rgb,
    local_origin,
    source_luminance,
    triangle_areas,
)
from andon.engine.bundle import SceneBundle, apply_placement
from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics, Pose
from andon.engine.glare import gaussian_blur, sigma_pixels
from andon.engine.lighting import Emitter, LightingState
from andon.engine.meshes import load_mesh
from andon.engine.reference import (
    LAYER_CG,
    LAYER_NONE,
    LAYER_SHELL,
    LAYER_SURFACE,
    GBuffer,
    ReferenceRelighter,
    View,
)
from andon.engine.scene import AreaLight

F64 = NDArray[np.float64]
CgReal = Literal["radiance", "estimate"]
PSNR_CAP = 100.0
LAYER_NAMES = {LAYER_NONE: "none", LAYER_SURFACE: "surface", LAYER_CG: "cg", LAYER_SHELL: "shell"}


@dataclass(frozen=True)
class TruthResult:
    """A ground-truth render beside the real-time one.

    truth, realtime : (h, w, 3) uint8 RGB. error : (h, w) int, largest channel difference
    |truth − realtime| in code values. capture : (h, w, 3) uint8, the captured frame both
    started from. e_virtual : (h, w, 3) lux Radiance added (virtual and baked lights);
    delta_e : (h, w, 3) lux the real-time path added; e_real : (h, w, 3) lux of the real
    light used by the truth. summary : the figures (see `summarise`).
    """

    truth: NDArray[np.uint8]
    realtime: NDArray[np.uint8]
    error: NDArray[np.int64]
    capture: NDArray[np.uint8]
    e_virtual: F64
    delta_e: F64
    e_real: F64
    layer: NDArray[np.int8]
    summary: dict[str, Any] = field(default_factory=dict)


def psnr(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> float:
    """PSNR (dB, peak 255) of two 8-bit images, capped at 100 dB."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    if mse <= 0.0:
        return PSNR_CAP
    return min(PSNR_CAP, 10.0 * math.log10(255.0**2 / mse))


def summarise(
    truth: NDArray[np.uint8],
    realtime: NDArray[np.uint8],
    layer: NDArray[np.int8],
    e_virtual: F64,
    delta_e: F64,
) -> dict[str, Any]:
    """The figures of a comparison (see the module docstring)."""
    err = np.abs(truth.astype(np.int64) - realtime.astype(np.int64)).max(axis=2)
    out: dict[str, Any] = {
        "pixels": int(err.size),
        "psnr_db": round(psnr(truth, realtime), 3),
        "within_1": round(float(np.mean(err <= 1)), 5),
        "within_3": round(float(np.mean(err <= 3)), 5),
        "mean_abs_error": round(float(np.abs(truth.astype(float) - realtime).mean()), 4),
        "max_abs_error": int(err.max(initial=0)),
        "layers": {},
    }
    for code, name in LAYER_NAMES.items():
        sel = layer == code
        if sel.any():
            out["layers"][name] = {
                "pixels": int(sel.sum()),
                "within_1": round(float(np.mean(err[sel] <= 1)), 5),
                "within_3": round(float(np.mean(err[sel] <= 3)), 5),
                "psnr_db": round(psnr(truth[sel], realtime[sel]), 3),
            }
    surf = layer == LAYER_SURFACE
    g_true = grey_lux(e_virtual[surf])
    g_rt = grey_lux(delta_e[surf])
    lit = g_true > 0.01 * float(g_true.max(initial=0.0))
    if lit.any():
        rel = (g_rt[lit] - g_true[lit]) / g_true[lit]
        out["delta_e_surface"] = {
            "pixels": int(lit.sum()),
            "median_relative_error": round(float(np.median(rel)), 5),
            "p95_abs_relative_error": round(float(np.percentile(np.abs(rel), 95)), 5),
            "mean_truth_lux": round(float(g_true[lit].mean()), 4),
            "mean_realtime_lux": round(float(g_rt[lit].mean()), 4),
        }
    return out


BakedSource = tuple[str, str, AreaLight, float, tuple[float, float, float]]


def _baked_sources(
    bundle: SceneBundle, state: LightingState, warnings: list[str]
) -> list[BakedSource]:
    """(baked light id, name, source, luminance weight, colour) of every baked light the
    state turns on; a keyframed one as the keyframes around the state's time."""
    out = []
    for baked in bundle.scene.baked_lights:
        live = state.baked.get(baked.id)
        scale = 1.0 if live is None else live.scale
        color = (1.0, 1.0, 1.0) if live is None else live.color
        if scale == 0.0:
            continue
        if baked.source is None:
            warnings.append(f"baked light {baked.id!r} has no source: left out of the truth")
            continue
        keys: list[tuple[float, AreaLight]] = [(0.0, baked.source)]
        spec_path = stored_keyframes_path(bundle.root, baked.id)
        if baked.keyframes:
            if spec_path.is_file():
                keys = load_keyframes(spec_path).sources(baked.source)
            else:
                warnings.append(
                    f"baked light {baked.id!r} is keyframed but its keyframe file is missing: "
                    "the truth uses its `source`"
                )
        if len(keys) == 1:
            out.append((baked.id, baked.id, keys[0][1], scale, color))
            continue
        times = [t for t, _ in keys]
        t = state.time
        if t <= times[0]:
            pairs = [(0, 1.0)]
        elif t >= times[-1]:
            pairs = [(len(keys) - 1, 1.0)]
        else:
            i = int(np.searchsorted(times, t, side="right")) - 1
            w = (t - times[i]) / (times[i + 1] - times[i])
            pairs = [(i, 1.0 - w), (i + 1, w)]
        for i, w in pairs:
            if w > 0.0:
                out.append((baked.id, f"{baked.id}.k{i:03d}", keys[i][1], scale * w, color))
    return out


def _bodies(bundle: SceneBundle, sources: Sequence[BakedSource]) -> set[int]:
    """Indices of the CG objects that are the body of a rendered baked light: the same id,
    or the same mesh and placement as one of its sources."""
    ids = {bid for bid, *_ in sources}
    out = set()
    for i, obj in enumerate(bundle.scene.cg_objects):
        same = any(
            obj.mesh == src.mesh and obj.placement == src.placement for *_, src, _w, _c in sources
        )
        if obj.id in ids or same:
            out.add(i)
    return out


class _Truth:
    """Radiance side of one truth render."""

    def __init__(
        self,
        bundle: SceneBundle,
        folder: Path,
        settings: BakeSettings,
        processes: int,
        timeout: float,
        progress: bool | None,
    ) -> None:
        self.bundle = bundle
        self.settings = settings
        self.processes = processes
        self.timeout = timeout
        self.progress = progress
        surf = bundle.surface
        self.writer = RadianceWriter(folder, local_origin(surf.vertices))
        self.lift = LIFT_FRACTION * float(np.ptp(surf.vertices, axis=0).max())
        w = self.writer
        mats = w.materials(bundle.scene.materials)
        names = [w.material_name(m.id) for m in bundle.scene.materials]
        self.base = [
            mats,
            w.triangles("surface", surf.vertices, surf.faces, names, surf.face_material),
        ]
        self.names = names

    def cg_file(self, name: str, drop: set[int]) -> list[str]:
        cg = self.bundle.cg
        if cg is None:
            return []
        keep = ~np.isin(cg.face_object, sorted(drop))
        if not keep.any():
            return []
        return [
            self.writer.triangles(
                name, cg.vertices, cg.faces[keep], self.names, cg.face_material[keep]
            )
        ]

    def light_file(self, name: str, light: Any, scale: float) -> str:
        ies = self.bundle.file(light.ies) if light.ies else None
        peak = self.bundle.photometry(light.ies).max_candela if light.ies else None
        return self.writer.realtime_light(name, light, scale, ies, peak)

    def area_file(
        self, name: str, source: AreaLight, weight: float, color: Sequence[float]
    ) -> list[str]:
        mesh = load_mesh(self.bundle.file(source.mesh), source.mesh)
        world = apply_placement(mesh.vertices, source.placement)
        area = float(triangle_areas(world, mesh.faces).sum())
        lum = source_luminance(source, area) * weight
        rgb = emission_rgb(lum, np.asarray(source.color) * np.asarray(color))
        return self.writer.area_light(f"baked_{name}", world, mesh.faces, rgb)

    def irradiance(self, octree: str, name: str, points: F64, normals: F64) -> F64:
        """lux (k, 3) at world points with normals (lifted along them)."""
        k = len(points)
        if k == 0:
            return np.zeros((0, 3))
        pts = f"{name}.pts"
        write_points(
            self.writer.folder / pts, self.writer.local(points + self.lift * normals), normals
        )
        return scripted_irradiance(
            self.writer,
            octree,
            pts,
            k,
            self.settings,
            output=f"{name}.irr",
            processes=self.processes,
            timeout=self.timeout,
            label=f"truth {name}",
            progress=self.progress,
        )


def render_truth(
    bundle: SceneBundle,
    state: LightingState,
    intrinsics: Intrinsics,
    pose: Pose,
    folder: str | Path,
    *,
    settings: BakeSettings | None = None,
    renderer: Literal["reference", "gl", "auto"] = "reference",
    capture: NDArray[np.uint8] | None = None,
    cg_real: CgReal = "radiance",
    processes: int | None = None,
    timeout: float = DEFAULT_TIMEOUT,
    progress: bool | None = None,
) -> TruthResult:
    """Render the ground truth of one view and the real-time result beside it (see the
    module docstring). `folder` receives the Radiance input (README, truth.sh).

    InputError: the state names what the scene lacks; no `real_lighting` and no `capture`;
    a capture of the wrong size; RadianceError when a Radiance program fails.
    """
    from andon.engine.renderer import open_renderer

    scene = bundle.scene
    scene.check_state(state)
    h, w = intrinsics.height, intrinsics.width
    if capture is not None and capture.shape != (h, w, 3):
        raise InputError(f"expected a {w}x{h} RGB capture, got shape {capture.shape}", "capture")
    if capture is None and scene.real_lighting is None:
        raise InputError(
            "the scene has no `real_lighting` to render the real room from: give a capture",
            "capture",
        )
    started = time.monotonic()
    settings = settings or BakeSettings()
    processes = processes or default_processes()
    ref = ReferenceRelighter(bundle)
    origin = np.asarray(pose.position, dtype=np.float64)
    gb, casters = ref.gbuffer(intrinsics, pose, state)
    layer = gb.layer.ravel()
    pts = gb.position.reshape(-1, 3) + origin
    nrm = gb.normal.reshape(-1, 3)
    mat = gb.material.ravel()
    obj = gb.obj.ravel()
    n = h * w
    warnings: list[str] = []
    tr = _Truth(bundle, Path(folder), settings, processes, timeout, progress)
    wr = tr.writer

    # -- the virtual light, everything at once ---------------------------------------------
    wr.note("virtual: the state's lights and baked area lights, surface and CG objects")
    baked = _baked_sources(bundle, state, warnings)
    lights = []
    for light in state.lights:
        if light.enabled:
            lights.append(tr.light_file(f"virtual_{light.id}", light, _scale(light)))
    for _bid, name, src, weight, color in baked:
        lights += tr.area_file(name, src, weight, color)
    e_virtual = np.zeros((n, 3))
    geo = np.flatnonzero(layer != LAYER_NONE)
    if lights:
        files = list(tr.base) + tr.cg_file("cg_virtual", _bodies(bundle, baked)) + lights
        oct_v = wr.octree("virtual", files)
        e_virtual[geo] = tr.irradiance(oct_v, "virtual", pts[geo], nrm[geo])
    for li, light in enumerate(state.lights):  # each emitter's own shell, lit from inside
        inner = np.flatnonzero((layer == LAYER_SHELL) & (obj == li))
        if isinstance(light, Emitter) and light.enabled and len(inner):
            oct_e = wr.octree(f"shell_{light.id}", [tr.light_file(f"own_{light.id}", light, 1.0)])
            e_virtual[inner] += tr.irradiance(oct_e, f"shell_{light.id}", pts[inner], -nrm[inner])

    # -- the real light ----------------------------------------------------------------------
    surf = np.flatnonzero(layer == LAYER_SURFACE)
    virt = np.flatnonzero((layer == LAYER_CG) | (layer == LAYER_SHELL))
    none = np.flatnonzero(layer == LAYER_NONE)
    responses = [m.response for m in scene.materials]
    f_def = responses[scene.material_index(scene.default_material)]
    e_real = np.zeros((n, 3))
    real = scene.real_lighting
    capture_mode = "synthesised" if capture is None else "given"
    if capture is None:
        assert real is not None
        ambient = np.asarray(real.ambient, dtype=np.float64)
        wr.note("real: the room under real_lighting, surface model only")
        real_files = [
            tr.light_file(f"real_{i}", lt, _scale(lt))
            for i, lt in enumerate(real.lights)
            if lt.enabled
        ]
        e_real[:] = ambient
        if real_files:
            oct_r = wr.octree("real", list(tr.base) + real_files)
            e_real[surf] += tr.irradiance(oct_r, "real", pts[surf], nrm[surf])
        codes = np.zeros((n, 3))
        codes[none] = f_def.forward(e_real[none])
        for m in np.unique(mat[surf]):
            sel = surf[mat[surf] == m]
            codes[sel] = responses[int(m)].forward(e_real[sel])
        capture = np.rint(np.clip(codes, 0, 255)).astype(np.uint8).reshape(h, w, 3)
    else:
        cap = capture.reshape(-1, 3).astype(np.float64)
        e_real[none] = f_def.inverse(cap[none])
        for m in np.unique(mat[surf]):
            sel = surf[mat[surf] == m]
            e_real[sel] = responses[int(m)].inverse(cap[sel])
    e_est = _estimates(bundle, gb)
    override = np.zeros(n, dtype=bool)
    for i, cg in enumerate(scene.cg_objects):
        if cg.real_illuminance is not None:
            override |= (layer == LAYER_CG) & (obj == i)
    need = virt[~override[virt]]
    if cg_real == "radiance" and real is not None and len(need):
        wr.note("real light on CG objects and shells: surface model and CG objects")
        real_files = [
            tr.light_file(f"realcg_{i}", lt, _scale(lt))
            for i, lt in enumerate(real.lights)
            if lt.enabled
        ]
        e_real[need] = np.asarray(real.ambient, dtype=np.float64)
        if real_files:
            oct_rc = wr.octree("real_cg", list(tr.base) + tr.cg_file("cg_real", set()) + real_files)
            e_real[need] += tr.irradiance(oct_rc, "real_cg", pts[need], nrm[need])
        rest = virt[override[virt]]
    else:
        rest = virt
    for m in np.unique(mat[rest]) if len(rest) else []:
        sel = rest[mat[rest] == m]
        f = responses[int(m)]
        e_real[sel] = f.inverse(f.forward(e_est[sel]))

    # -- truth codes -------------------------------------------------------------------------
    tone = np.asarray(state.tone, dtype=np.float64)
    codes = np.zeros((n, 3))
    codes[none] = f_def.forward(tone * e_real[none])
    for m in np.unique(mat[geo]) if len(geo) else []:
        sel = geo[mat[geo] == m]
        codes[sel] = responses[int(m)].forward(tone * e_real[sel] + e_virtual[sel])
    image = np.clip(codes, 0.0, 255.0).reshape(h, w, 3)
    shell = gb.layer == LAYER_SHELL
    if shell.any() and state.glare.strength > 0:
        sx, sy = sigma_pixels(state.glare.sigma, intrinsics)
        glow = np.where(shell[..., None], image, 0.0)
        image = np.clip(image + state.glare.strength * gaussian_blur(glow, sx, sy), 0.0, 255.0)
    truth = np.rint(image).astype(np.uint8)
    seconds_radiance = time.monotonic() - started

    # -- the real-time side ------------------------------------------------------------------
    t0 = time.monotonic()
    engine = open_renderer(bundle, renderer)
    try:
        realtime = engine.relight([View(capture, intrinsics, pose)], state)[0]
        name = engine.name
    finally:
        engine.close()
    seconds_realtime = time.monotonic() - t0
    delta_e = ref.delta_e(gb, state, origin, casters)
    err = np.abs(truth.astype(np.int64) - realtime.astype(np.int64)).max(axis=2)
    ev = e_virtual.reshape(h, w, 3)
    summary = summarise(truth, realtime, gb.layer, ev, delta_e)
    summary.update(
        renderer=name,
        width=w,
        height=h,
        settings=settings.as_dict(),
        processes=processes,
        cg_real=cg_real,
        capture=capture_mode,
        seconds_radiance=round(seconds_radiance, 3),
        seconds_realtime=round(seconds_realtime, 3),
        warnings=warnings + collapse_warnings(wr.warnings),
    )
    wr.write_script(_README.format(origin=wr.origin.tolist()), "truth.sh")
    return TruthResult(
        truth, realtime, err, capture, ev, delta_e, e_real.reshape(h, w, 3), gb.layer, summary
    )


def _scale(light: Any) -> float:
    return float(light.transparency) if isinstance(light, Emitter) else 1.0


def _estimates(bundle: SceneBundle, gb: GBuffer) -> F64:
    """(h·w, 3) the real-time estimate of the real illuminance on CG and shell pixels."""
    layer = gb.layer.ravel()
    obj = gb.obj.ravel()
    scene = bundle.scene
    out = np.broadcast_to(np.asarray(scene.cg_real_illuminance), (len(layer), 3)).copy()
    for i, cg in enumerate(scene.cg_objects):
        if cg.real_illuminance is not None:
            out[(layer == LAYER_CG) & (obj == i)] = cg.real_illuminance
    return out


_README = """# Radiance input of a ground-truth render (written by `andon truth`)

`sh truth.sh` re-runs every Radiance command in order. Octrees: `virtual.oct` (the state's
lights and the baked area lights with surface model and CG objects), `shell_<id>.oct` (an
emitter's own light on its shell, from inside), `real.oct` (the room under real_lighting,
surface model only), `real_cg.oct` (real light on the CG objects). `<name>.pts` are the pixel
hit points (`x y z nx ny nz`, row by row, only the pixels of that pass) and
`<name>.<pass>.irr` rtrace's float64 W/m² per channel; lux = 179 × (direct + total − coarse),
the indirect light being the difference of two runs with Radiance's default direct
settings. Coordinates are world metres minus {origin}.
"""


def write_truth(result: TruthResult, out: str | Path, error_scale: float = 16.0) -> dict[str, str]:
    """Write truth.png, realtime.png, capture.png, error.png (largest channel difference,
    `error_scale` codes = the top of the colour map), compare.png (real-time | truth |
    error), the irradiance arrays (.npy, lux) and summary.json into `out`; returns the
    paths by name."""
    import cv2

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    scaled = np.clip(result.error * (255.0 / error_scale), 0, 255).astype(np.uint8)
    heat = cv2.applyColorMap(scaled, cv2.COLORMAP_INFERNO)  # BGR
    files = {
        "truth": folder / "truth.png",
        "realtime": folder / "realtime.png",
        "capture": folder / "capture.png",
        "error": folder / "error.png",
        "compare": folder / "compare.png",
    }
    for key in ("truth", "realtime", "capture"):
        img = getattr(result, key)
        if not cv2.imwrite(str(files[key]), np.ascontiguousarray(img[..., ::-1])):
            raise InputError("cannot write the image", str(files[key]))
    cv2.imwrite(str(files["error"]), heat)
    side = np.concatenate([result.realtime[..., ::-1], result.truth[..., ::-1], heat], axis=1)
    cv2.imwrite(str(files["compare"]), np.ascontiguousarray(side))
    for key in ("e_virtual", "delta_e", "e_real"):
        path = folder / f"{key}.npy"
        np.save(path, getattr(result, key).astype(np.float32))
        files[key] = path
    summary = dict(result.summary, error_scale_codes=error_scale)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    files["summary"] = folder / "summary.json"
    return {k: str(v) for k, v in files.items()}
