"""The accuracy of the bake, measured: the numbers of docs/baking.md.

Run `python -m andon.engine.bake.accuracy [--quick] [--json]` to reproduce the table; the
tests call the same functions on smaller cases and hold them to the stated bounds.

1. `sphere_closed_form`: direct light only (-ab 0) from a `light` sphere of radius r over a
   plane, per lightmap texel, against the exact E = π L r² cos θ / d² (179 L in lux).
2. `point_light_agreement`: the reference's real-time point light (and a spot and an IES
   downlight) against rtrace -I -ab 0 of the Radiance sphere it becomes, at the texels of a
   floor with an occluding box, where every ray to the light's sphere is unblocked.
3. `convergence`: the demo room's lantern baked with several settings against a
   high-quality Radiance reference bake (many bounces and samples): error against bake time.
4. `view_path_agreement`: rpict -i view images re-projected into the lightmap against the
   direct bake of the same texels.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.bake.lightmap_bake import (
    PRESETS,
    REFERENCE_SETTINGS,
    BakeSettings,
    bake_scene,
    bundle_samples,
    grey_lux,
    rtrace_irradiance,
    texel_samples,
    write_points,
)
from andon.engine.bake.radiance import RADIANCE_EFFICACY, RadianceWriter
from andon.engine.bake.views import (
    parse_view,
    project_views,
    read_radiance_picture,
    render_view_picture,
)
from andon.engine.bundle import load_bundle
from andon.engine.lighting import PointLight, SpotLight
from andon.engine.meshes import write_ply
from andon.engine.raycast import RayCaster
from andon.engine.reference import ReferenceRelighter

F64 = NDArray[np.float64]


def _material(mid: str, rho: float) -> dict[str, Any]:
    ch = {"kind": "linear", "gain": 1.0, "offset": 0.0}
    return {"id": mid, "response": {"r": ch, "g": ch, "b": ch}, "reflectance": [rho, rho, rho]}


def _box(lo: Sequence[float], hi: Sequence[float]) -> tuple[F64, NDArray[np.int64]]:
    """Axis-aligned box with outward faces (bottom included)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array(
        [[x, y, z] for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)], dtype=np.float64
    )
    f = np.array(
        [
            [0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 5], [0, 5, 4],
            [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5],
        ]
    )  # fmt: skip
    return v, f


def floor_scene(
    folder: Path,
    size: float = 2.0,
    box: tuple[Sequence[float], Sequence[float]] | None = None,
    lamp: tuple[F64, NDArray[np.int64]] | None = None,
    luminance: float = 1000.0,
    reflectance: float = 0.5,
) -> Path:
    """A bundle: a square floor (side `size` m, facing +Z at z = 0), optionally a box on it,
    optionally a baked light `lamp` (its emitting mesh) of `luminance` cd/m²; uv atlas and
    lightmap to be made by the bake. Returns scene.json's path."""
    folder.mkdir(parents=True, exist_ok=True)
    h = size / 2
    v = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    write_ply(folder / "floor.ply", v, np.array([[0, 1, 2], [0, 2, 3]]))
    surface = [{"mesh": "floor.ply", "material": "m"}]
    if box is not None:
        write_ply(folder / "box.ply", *_box(*box))
        surface.append({"mesh": "box.ply", "material": "m"})
    doc: dict[str, Any] = {
        "name": "accuracy floor",
        "materials": [_material("m", reflectance), _material("bg", 0.5)],
        "surface": surface,
        "default_material": "bg",
        "lightmap_uv": "uv.npy",
    }
    if lamp is not None:
        write_ply(folder / "lamp.ply", *lamp)
        doc["baked_lights"] = [
            {
                "id": "lamp",
                "lightmap": "lamp.npy",
                "source": {"mesh": "lamp.ply", "luminance": luminance},
            }
        ]
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder / "scene.json"


def _square_lamp(centre: Sequence[float], side: float) -> tuple[F64, NDArray[np.int64]]:
    """A horizontal square emitter facing down (−Z)."""
    cx, cy, cz = centre
    h = side / 2
    v = np.array(
        [[cx - h, cy - h, cz], [cx - h, cy + h, cz], [cx + h, cy + h, cz], [cx + h, cy - h, cz]]
    )
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _relative(a: F64, b: F64, floor: float) -> F64:
    """|a/b − 1| where b > floor."""
    m = b > floor
    return np.asarray(np.abs(a[m] / b[m] - 1.0))


# ------------------------------------------------------------------ 1. sphere, closed form


def sphere_closed_form(
    work: Path, resolution: int = 32, radius: float = 0.02, height: float = 0.5
) -> dict[str, Any]:
    """-ab 0 bake of a floor under a `light` sphere against E = π L r² cos θ / d²."""
    scene = floor_scene(work / "sphere", size=2.0)
    bundle_root = scene.parent
    from andon.engine.bake.lightmap_bake import load_geometry
    from andon.engine.lightmap import atlas_uv
    from andon.engine.scene import load_scene

    parsed = load_scene(scene)
    geo = load_geometry(parsed, bundle_root)
    uv = atlas_uv(geo.surface.vertices, geo.surface.faces, resolution)
    samples = texel_samples(geo.surface, uv, resolution, resolution)
    w = RadianceWriter(work / "sphere" / "radiance")
    luminance = 5000.0  # cd/m²
    rgb = luminance / RADIANCE_EFFICACY
    mats = w.materials(parsed.materials)
    surf = w.triangles(
        "surface",
        geo.surface.vertices,
        geo.surface.faces,
        ["mat_m", "mat_bg"],
        geo.surface.face_material,
    )
    centre = np.array([0.1, -0.05, height])
    w.write(
        "sphere.rad",
        f"void light lum\n0\n0\n3 {rgb} {rgb} {rgb}\n"
        f"lum sphere ball\n0\n0\n4 {centre[0]} {centre[1]} {centre[2]} {radius}\n",
    )
    octree = w.octree("sphere", [mats, surf, "sphere.rad"])
    write_points(w.folder / "texels.pts", w.local(samples.points), samples.normals)
    started = time.monotonic()
    e = rtrace_irradiance(
        w.folder,
        octree,
        "texels.pts",
        samples.count,
        BakeSettings(ab=0),
        output="sphere.irr",
        processes=1,
    )
    seconds = time.monotonic() - started
    lightmap = samples.lightmap(e)
    got = samples.values_at(lightmap)[:, 1]
    d_vec = centre - samples.points
    d = np.linalg.norm(d_vec, axis=1)
    cos = np.einsum("ij,ij->i", d_vec, samples.normals) / d
    exact = math.pi * luminance * radius**2 * np.maximum(cos, 0.0) / d**2
    rel = _relative(got, exact, 0.0)
    return {
        "texels": samples.count,
        "median_relative_error": float(np.median(rel)),
        "max_relative_error": float(rel.max()),
        "seconds": seconds,
        "radius_m": radius,
        "height_m": height,
    }


# ------------------------------------------------------------------ 2. point light vs rtrace


def point_light_agreement(
    work: Path, resolution: int = 48, ies: Path | None = None
) -> dict[str, Any]:
    """The reference's point, spot (and IES) lights against rtrace -I -ab 0 at the unshadowed
    texels of a floor with a box (every ray from the texel to 7 points of the light's sphere
    unblocked)."""
    scene = floor_scene(work / "point", size=3.0, box=((-0.3, 0.2, 0.0), (0.1, 0.5, 0.4)))
    if ies is not None:
        shutil.copyfile(ies, scene.parent / "lamp.ies")
    from andon.engine.bake.lightmap_bake import load_geometry
    from andon.engine.lightmap import atlas_uv
    from andon.engine.scene import load_scene

    geo = load_geometry(load_scene(scene), scene.parent)
    uv = atlas_uv(geo.surface.vertices, geo.surface.faces, resolution)
    np.save(scene.parent / "uv.npy", uv.astype(np.float32))
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    samples = bundle_samples(bundle, resolution, resolution)
    lights: list[PointLight | SpotLight] = [
        PointLight(
            id="point", position=(0.3, -0.2, 1.1), intensity=120.0, radius=0.005,
            color=(1.0, 0.8, 0.6),
        ),
        SpotLight(
            id="spot", position=(-0.6, -0.5, 1.3), direction=(0.5, 0.6, -1.0), intensity=400.0,
            radius=0.005, inner_angle=20.0, outer_angle=35.0,
        ),
    ]  # fmt: skip
    if ies is not None:
        lights.append(
            PointLight(
                id="ies", position=(0.5, 0.6, 1.6), direction=(-0.3, -0.2, -1.0), roll=25.0,
                intensity=None, ies="lamp.ies", radius=0.005,
            )
        )  # fmt: skip
    w = RadianceWriter(work / "point" / "radiance")
    mats = w.materials(bundle.scene.materials)
    surf = w.triangles(
        "surface",
        bundle.surface.vertices,
        bundle.surface.faces,
        ["mat_m", "mat_bg"],
        bundle.surface.face_material,
    )
    write_points(w.folder / "texels.pts", w.local(samples.points), samples.normals)
    caster = RayCaster(bundle.surface.vertices, bundle.surface.faces)
    out: dict[str, Any] = {"texels": samples.count, "lights": {}}
    zero = np.zeros(3)
    for light in lights:
        peak = bundle.photometry(light.ies).max_candela if light.ies else None
        f = w.realtime_light(
            light.id, light, 1.0, bundle.file(light.ies) if light.ies else None, peak
        )
        octree = w.octree(light.id, [mats, surf, f])
        e = rtrace_irradiance(
            w.folder,
            octree,
            "texels.pts",
            samples.count,
            BakeSettings(ab=0),
            output=f"{light.id}.irr",
            processes=1,
        )
        ref_e = ref.light_illuminance(light, samples.points, samples.normals, zero, None)
        ref_rgb = ref_e[:, None] * np.asarray(light.color)
        clear = _unshadowed(caster, samples.points, np.asarray(light.position), light.radius)
        lit = clear & (ref_e > 1e-3 * ref_e.max())
        rel = np.abs(e[lit] / np.where(ref_rgb[lit] > 0, ref_rgb[lit], 1.0) - 1.0)[ref_rgb[lit] > 0]
        out["lights"][light.id] = {
            "texels": int(lit.sum()),
            "median_relative_error": float(np.median(rel)),
            "max_relative_error": float(rel.max()),
        }
    return out


def _unshadowed(caster: RayCaster, points: F64, centre: F64, radius: float) -> NDArray[np.bool_]:
    """True where rays to the light's centre and six points on its sphere hit nothing."""
    ok = np.ones(len(points), dtype=bool)
    offsets = [np.zeros(3)] + [s * radius * e for e in np.eye(3) for s in (-1.0, 1.0)]
    for off in offsets:
        target = centre + off
        v = target - points
        d = np.linalg.norm(v, axis=1)
        hits = caster.first_hits(points, v / d[:, None])
        ok &= hits.distance >= d
    return ok


# ------------------------------------------------------------------ 3. convergence


@dataclass(frozen=True)
class Setting:
    name: str
    settings: BakeSettings


def convergence_settings() -> list[Setting]:
    """The settings the convergence study compares (docs/baking.md)."""
    return [
        Setting("direct only", PRESETS["medium"].with_options(ab=0)),
        Setting(
            "2 bounces",
            BakeSettings(ab=2, ad=256, as_=64, aa=0.2, ar=128, lw=2e-3, ds=0.1),
        ),
        Setting("draft", PRESETS["draft"]),
        Setting(
            "3 bounces, many divisions",
            BakeSettings(ab=3, ad=1024, as_=256, aa=0.1, ar=256, lw=5e-4, ds=0.02),
        ),
        Setting("medium (default)", PRESETS["medium"]),
        Setting("high", PRESETS["high"]),
    ]


def demo_lantern(work: Path, resolution: int) -> Path:
    """The demo room at `resolution`, its lantern ready to bake."""
    from andon.engine.demo import build_demo

    return build_demo(work / f"demo{resolution}", lightmap_resolution=resolution)


def bake_lantern(
    scene: Path, settings: BakeSettings, processes: int | None
) -> tuple[F64, float, int]:
    """(lightmap texel values (k, 3) lux, seconds, texels) of the demo lantern baked with
    `settings`."""
    report = bake_scene(scene, settings=settings, processes=processes, progress=False)
    result = report.results[0]
    bundle = load_bundle(scene)
    lm = bundle.lightmaps["lantern"][0][1]
    samples = bundle_samples(bundle, result.width, result.height)
    return samples.values_at(lm), result.seconds, result.texels


def _settings_tag(s: BakeSettings) -> str:
    return "_".join(f"{k}{v:g}" for k, v in s.as_dict().items())


def lightmap_error(values: F64, reference: F64) -> dict[str, float]:
    """Grey-illuminance error of texel values against a reference: RMS relative to the mean
    reference illuminance, mean bias, and the 95th percentile of per-texel relative error over
    texels above 5 % of the mean."""
    a, b = grey_lux(values), grey_lux(reference)
    mean = float(b.mean())
    m = b > 0.05 * mean
    rel = np.abs(a[m] / b[m] - 1.0)
    return {
        "rms_of_mean": float(np.sqrt(np.mean((a - b) ** 2)) / mean),
        "bias": float(a.mean() / mean - 1.0),
        "p95_relative": float(np.percentile(rel, 95)),
    }


def convergence(
    work: Path,
    resolution: int = 64,
    settings: Sequence[Setting] | None = None,
    reference: BakeSettings = REFERENCE_SETTINGS,
    processes: int | None = None,
) -> dict[str, Any]:
    """Bake the demo lantern with each setting and with `reference`; error against time."""
    scene = demo_lantern(work, resolution)
    cached = work / f"reference_{resolution}_{_settings_tag(reference)}.npz"
    if cached.is_file():  # a kept work folder reuses its (expensive) reference bake
        data = np.load(cached)
        ref_values, ref_seconds, texels = (
            data["values"],
            float(data["seconds"]),
            int(data["texels"]),
        )
    else:
        ref_values, ref_seconds, texels = bake_lantern(scene, reference, processes)
        np.savez(cached, values=ref_values, seconds=ref_seconds, texels=texels)
    rows = []
    for s in settings or convergence_settings():
        values, seconds, _ = bake_lantern(scene, s.settings, processes)
        rows.append(
            {
                "name": s.name,
                "settings": s.settings.as_dict(),
                "seconds": seconds,
                **lightmap_error(values, ref_values),
            }
        )
    return {
        "resolution": resolution,
        "texels": texels,
        "reference": {"settings": reference.as_dict(), "seconds": ref_seconds},
        "mean_reference_lux": float(grey_lux(ref_values).mean()),
        "rows": rows,
    }


# ------------------------------------------------------------------ 4. view images


VIEWS = (
    "-vtv -vp 1.3 -1.6 1.7 -vd -0.6 0.7 -0.8 -vu 0 0 1 -vh 70 -vv 55",
    "-vtv -vp -1.4 1.5 1.5 -vd 0.7 -0.7 -0.7 -vu 0 0 1 -vh 70 -vv 55",
)


def view_path_agreement(
    work: Path,
    resolution: int = 48,
    image: tuple[int, int] = (320, 240),
    views: Sequence[str] = VIEWS,
) -> dict[str, Any]:
    """Direct bake (-ab 0) of a floor with a box under a square lamp, against rpict -i
    pictures from `views` re-projected into the same texels."""
    lamp = _square_lamp((0.0, 0.0, 1.0), 0.2)
    scene = floor_scene(work / "views", 2.0, box=((-0.2, -0.2, 0.0), (0.2, 0.2, 0.3)), lamp=lamp)
    settings = BakeSettings(ab=0)
    report = bake_scene(
        scene, settings=settings, resolution=resolution, processes=1, progress=False
    )
    bundle = load_bundle(scene)
    samples = bundle_samples(bundle, resolution, resolution)
    direct = samples.values_at(bundle.lightmaps["lamp"][0][1])
    folder = scene.parent / "bake" / "radiance"
    pictures = []
    started = time.monotonic()
    for i, text in enumerate(views):
        path = render_view_picture(
            folder,
            "lamp.oct",
            parse_view(text),
            image[0],
            image[1],
            settings.rtrace_options(),
            f"view{i}.hdr",
        )
        pictures.append(read_radiance_picture(path))
    occ_v = np.concatenate([bundle.surface.vertices, lamp[0]])
    occ_f = np.concatenate([bundle.surface.faces, lamp[1] + len(bundle.surface.vertices)])
    proj = project_views(samples.points, samples.normals, pictures, (occ_v, occ_f))
    seconds = time.monotonic() - started
    g_view, g_direct = grey_lux(proj.values), grey_lux(direct)
    lit = proj.seen & (g_direct > 0.1 * g_direct.max())
    rel = np.abs(g_view[lit] / g_direct[lit] - 1.0)
    under_box = (
        (np.abs(samples.points[:, 0]) < 0.2)
        & (np.abs(samples.points[:, 1]) < 0.2)
        & (samples.points[:, 2] < 0.01)
    )
    single = [project_views(samples.points, samples.normals, [p], (occ_v, occ_f)) for p in pictures]
    return {
        "texels": samples.count,
        "seen": int(proj.seen.sum()),
        "uncovered": proj.uncovered,
        "uncovered_under_box": int((~proj.seen & under_box).sum()),
        "under_box": int(under_box.sum()),
        "seen_by_one_view": [int(s.seen.sum()) for s in single],
        "median_relative_error": float(np.median(rel)),
        "p95_relative_error": float(np.percentile(rel, 95)),
        "rms_of_mean": float(
            np.sqrt(np.mean((g_view[proj.seen] - g_direct[proj.seen]) ** 2))
            / g_direct[proj.seen].mean()
        ),
        "seconds": seconds,
        "bake_seconds": report.results[0].seconds,
        "image": list(image),
    }


# ------------------------------------------------------------------ the table


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


def markdown(results: dict[str, Any]) -> str:
    """The docs/baking.md tables of `run_all`'s results."""
    lines = ["| check | texels | median error | worst error | bound |", "|---|---|---|---|---|"]
    s = results["sphere"]
    lines.append(
        f"| sphere light, -ab 0, vs closed form (r = {s['radius_m']} m, h = {s['height_m']} m) "
        f"| {s['texels']} | {_pct(s['median_relative_error'])} "
        f"| {_pct(s['max_relative_error'])} | 1 % per texel |"
    )
    for lid, r in results["point"]["lights"].items():
        lines.append(
            f"| reference {lid} light vs rtrace -I -ab 0, unshadowed | {r['texels']} "
            f"| {_pct(r['median_relative_error'])} | {_pct(r['max_relative_error'])} | 1 % |"
        )
    v = results["views"]
    lines.append(
        f"| view images ({len(VIEWS)} × {v['image'][0]}×{v['image'][1]} rpict -i) vs direct bake, "
        f"texels > 10 % of max | {v['seen']} seen, {v['uncovered']} uncovered "
        f"| {_pct(v['median_relative_error'])} | p95 {_pct(v['p95_relative_error'])} | — |"
    )
    c = results["convergence"]
    lines += [
        "",
        f"Demo lantern at {c['resolution']}² texels ({c['texels']} on the surface), against "
        f"the reference ({_opts(c['reference']['settings'])}, {c['reference']['seconds']:.0f} s); "
        f"mean reference illuminance {c['mean_reference_lux']:.2f} lux:",
        "",
        "| setting | options | seconds | RMS error / mean | bias | p95 texel error |",
        "|---|---|---|---|---|---|",
    ]
    for r in c["rows"]:
        lines.append(
            f"| {r['name']} | `{_opts(r['settings'])}` | {r['seconds']:.1f} "
            f"| {_pct(r['rms_of_mean'])} | {100 * r['bias']:+.2f} % | {_pct(r['p95_relative'])} |"
        )
    return "\n".join(lines) + "\n"


def _opts(s: dict[str, float]) -> str:
    order = ["ab", "ad", "as", "aa", "ar", "lw", "ds"]
    return " ".join(f"-{k} {s[k]:g}" for k in order)


def run_all(work: Path, quick: bool = False, processes: int | None = None) -> dict[str, Any]:
    """Every check; `quick` bakes the demo lightmap at 32² texels instead of 64²."""
    from andon.engine.demo import downlight_ies

    ies = work / "downlight.ies"
    work.mkdir(parents=True, exist_ok=True)
    ies.write_text(downlight_ies(), newline="")
    return {
        "sphere": sphere_closed_form(work, 64),
        "point": point_light_agreement(work, 64, ies),
        "views": view_path_agreement(work, 64),
        "convergence": convergence(
            work, 32 if quick else 64, reference=REFERENCE_SETTINGS, processes=processes
        ),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="demo lightmap at 32² texels instead of 64²"
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--processes", type=int, help="rtrace processes (default: all cores)")
    parser.add_argument("--keep", help="work folder to keep (default: a temporary one)")
    args = parser.parse_args(argv)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="andon-accuracy-"))
    try:
        results = run_all(work, args.quick, args.processes)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(results, indent=2) if args.json else markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
