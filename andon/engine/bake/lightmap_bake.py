"""Lightmaps of baked lights with Radiance: `rtrace -I` at every lightmap texel.

For each baked light of a scene with an area-light `source` (and each keyframe of a
keyframed one), `bake_scene`:

1. loads the surface model and CG objects (the scene's `lightmap_uv` atlas, or a new one from
   xatlas with padding between charts when the file does not exist yet);
2. puts a sample at the centre of every texel that lies on a surface triangle: the point on
   the triangle, lifted off it by 1e-5 of the scene's extent along the face normal (so the
   surface does not shadow its own sample), and the face normal — the normal the reference
   and the GL engine shade with;
3. writes the scene for Radiance (`radiance.RadianceWriter`): diffuse materials, the surface
   model, the CG objects (less the light's own body: a CG object with the light's id, or
   with the source's mesh and placement), and only this light's emitting mesh;
4. runs `rtrace -I -h -fad` with the stated ambient settings on all cores (`-n`), no ambient
   term (`-av 0 0 0`), and turns each texel's irradiance into illuminance per channel,
   E_k = 179 × value_k lux (grey E = 179 × (0.265 R + 0.670 G + 0.065 B));
5. dilates the texels into the empty texels around every chart (so bilinear filtering at
   seams does not pull in black) and stores the lightmap where the scene says, as float16
   `.npy` (float32 when a value exceeds float16's range, or when asked), written to a
   temporary file and renamed, so a reader never sees half a lightmap;
6. records the finished job in `bake/manifest.json` with a key over everything that went into
   it (settings, resolution, geometry, materials, atlas, source), so that `resume=True`
   skips finished jobs whose inputs did not change: an interrupted bake loses only the
   light it was working on.

The Radiance files, octrees, texel points and raw results stay in `bake/radiance/` of the
bundle with `bake.sh` and a README, to inspect or re-run by hand.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from andon.engine.bake.keyframes import (
    KeyframeSpec,
    keyframe_targets,
    load_keyframes,
    store_keyframes,
    stored_keyframes_path,
    with_keyframes,
)
from andon.engine.bake.radiance import (
    LUMINANCE_WEIGHTS,
    RADIANCE_EFFICACY,
    RadianceWriter,
    collapse_warnings,
    emission_rgb,
    local_origin,
    radiance_bin,
    source_luminance,
    stream_radiance,
    triangle_areas,
)
from andon.engine.bundle import Geometry, SceneBundle, apply_placement, cg_layer, surface_layer
from andon.engine.errors import InputError
from andon.engine.lightmap import Texels, atlas_uv, dilate, rasterize_texels
from andon.engine.meshes import load_mesh
from andon.engine.scene import AreaLight, BakedLight, CgObject, Scene, load_scene, parse_scene

if TYPE_CHECKING:
    from andon.engine.bake.views import ViewImage

F64 = NDArray[np.float64]

DEFAULT_RESOLUTION = 256
DEFAULT_TIMEOUT = 24 * 3600.0  # seconds one rtrace run may take
LIFT_FRACTION = 1e-5  # texel samples are lifted this fraction of the scene's extent
DILATION_PASSES = 4
FLOAT16_LIMIT = 60000.0  # lux; above it a lightmap is stored as float32
MANIFEST_FORMAT = "andon.bake-manifest/1"
KEY_VERSION = 1  # bump when the bake's method changes, so resume redoes old results

Dtype = Literal["auto", "float16", "float32"]
# Direct settings of the indirect runs (Radiance's defaults): see `BakeSettings.passes`.
INDIRECT_DIRECT_OPTIONS = ("-ds", "0.2", "-dt", "0.05", "-dc", "0.5", "-dj", "0")
# Share of a bake's progress bar given to the quick direct runs.
_DIRECT_SHARE = 0.05


# ------------------------------------------------------------------ settings


@dataclass(frozen=True)
class BakeSettings:
    """Radiance's ambient (indirect) and direct settings of a bake.

    ab : ambient bounces (0 = direct light only). ad : ambient divisions (hemisphere rays per
    irradiance-cache value). as_ : ambient super-samples. aa : ambient accuracy (0 turns the
    irradiance cache off: every texel is sampled independently). ar : ambient resolution
    (cache density over the scene's size). lw : limit weight of a ray path. ds : direct
    subdivision of large light sources (smaller is more accurate near them). Direct jitter
    is 0 (`-dj 0`), every source is tested (`-dt 0 -dc 1`), no ambient value (`-av 0 0 0`).
    """

    ab: int = 5
    ad: int = 512
    as_: int = 128
    aa: float = 0.15
    ar: int = 128
    lw: float = 1e-4
    ds: float = 0.02

    def __post_init__(self) -> None:
        checks = [
            ("ab", self.ab >= 0, "≥ 0"),
            ("ad", self.ad >= 1, "≥ 1"),
            ("as", self.as_ >= 0, "≥ 0"),
            ("aa", 0.0 <= self.aa <= 1.0, "in [0, 1]"),
            ("ar", self.ar >= 0, "≥ 0"),
            ("lw", 0.0 <= self.lw < 1.0, "in [0, 1)"),
            ("ds", 0.0 <= self.ds <= 1.0, "in [0, 1]"),
        ]
        for name, ok, want in checks:
            if not ok:
                value = self.as_ if name == "as" else getattr(self, name)
                raise InputError(f"expected {want}, got {value}", f"-{name}")

    def rtrace_options(self) -> list[str]:
        """Options of the whole computation in one run (rpict views, by-hand runs): these
        ambient settings with the accurate direct settings."""
        return [*self.ambient_options(), *self.direct_options()]

    def ambient_options(self) -> list[str]:
        """The ambient (indirect) options; no ambient value (`-av 0 0 0 -aw 0`)."""
        return [
            *("-ab", str(self.ab), "-ad", str(self.ad), "-as", str(self.as_)),
            *("-aa", f"{self.aa:g}", "-ar", str(self.ar), "-lw", f"{self.lw:g}"),
            *("-av", "0", "0", "0", "-aw", "0"),
        ]

    def direct_options(self) -> list[str]:
        """Accurate direct light: subdivision `ds`, no jitter, every source partition tested."""
        return ["-ds", f"{self.ds:g}", "-dj", "0", "-dt", "0", "-dc", "1"]

    def passes(self) -> list[tuple[str, list[str]]]:
        """The rtrace runs of a bake: (suffix, options), combined by `combine_passes`.

        With -ab 0 one run, the direct light. Otherwise the direct light is computed once
        accurately (`direct`), and the indirect light as the difference of two runs that
        share Radiance's faster default direct settings (`-ds 0.2 -dt 0.05 -dc 0.5`):
        `total` (with the ambient settings) minus `coarse` (-ab 0). With no direct jitter
        both compute the identical direct part at the texel, so the difference is exactly
        the indirect light, while the direct light at every indirect bounce — thousands of
        rays per texel — costs what Radiance's defaults cost instead of the accurate
        subdivision's many shadow rays.
        """
        direct = ["-ab", "0", "-av", "0", "0", "0", "-aw", "0", *self.direct_options()]
        if self.ab == 0:
            return [("direct", direct)]
        coarse = ["-av", "0", "0", "0", "-aw", "0", *INDIRECT_DIRECT_OPTIONS]
        return [
            ("direct", direct),
            ("coarse", ["-ab", "0", *coarse]),
            ("total", [*self.ambient_options(), *INDIRECT_DIRECT_OPTIONS]),
        ]

    def as_dict(self) -> dict[str, float]:
        """Settings by Radiance option name (`as` for `as_`)."""
        d: dict[str, float] = asdict(self)
        d["as"] = d.pop("as_")
        return {k: d[k] for k in ("ab", "ad", "as", "aa", "ar", "lw", "ds")}

    def with_options(self, **options: float | None) -> BakeSettings:
        """A copy with the given options (None keeps the current value; `as` or `as_`)."""
        given = {("as_" if k == "as" else k): v for k, v in options.items() if v is not None}
        ints = {"ab", "ad", "as_", "ar"}
        values: dict[str, Any] = {k: int(v) if k in ints else float(v) for k, v in given.items()}
        return replace(self, **values)


# The presets of `andon bake --quality`, measured on the demo room in docs/baking.md: in a
# bright room the missing bounces, not the number of divisions, dominate the error, so every
# preset spends on bounces first.
PRESETS: dict[str, BakeSettings] = {
    "draft": BakeSettings(ab=3, ad=256, as_=64, aa=0.2, ar=64, lw=1e-3, ds=0.1),
    "medium": BakeSettings(ab=5, ad=512, as_=128, aa=0.15, ar=128, lw=1e-4, ds=0.02),
    "high": BakeSettings(ab=6, ad=1024, as_=256, aa=0.1, ar=256, lw=5e-5, ds=0.02),
}
# The high-quality reference the accuracy study measures the presets against.
REFERENCE_SETTINGS = BakeSettings(ab=6, ad=2048, as_=512, aa=0.05, ar=512, lw=1e-5, ds=0.01)


def default_processes() -> int:
    """Cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# ------------------------------------------------------------------ geometry and texels


@dataclass(frozen=True)
class BakeGeometry:
    """What a bake lights: the surface model and the CG objects, in the world frame.

    surface : the surface model as `load_bundle` builds it (degenerate faces dropped).
    kept : (m_file,) bool over the surface files' faces in order (the uv file's layout).
    cg : the CG objects (face_object = index into `cg_objects`), or None.
    """

    surface: Geometry
    kept: NDArray[np.bool_]
    cg: Geometry | None
    cg_objects: tuple[CgObject, ...]

    def extent(self) -> float:
        """Largest side (m) of the surface model's bounding box."""
        return float(np.ptp(self.surface.vertices, axis=0).max())


def load_geometry(scene: Scene, root: Path) -> BakeGeometry:
    """The scene's meshes as `load_bundle` joins them, without needing its lightmaps or uv
    atlas to exist (a first bake makes them)."""
    surface, kept = surface_layer(scene, root, [])
    return BakeGeometry(surface, kept, cg_layer(scene, root, []), scene.cg_objects)


@dataclass(frozen=True)
class TexelSamples:
    """The lightmap texels on the surface and where Radiance samples them.

    width, height : lightmap size in texels. texels : which texels, on which triangle.
    points : (k, 3) float64 world metres, lifted off the surface by `lift` m along `normals`.
    normals : (k, 3) float64 unit face normals.
    """

    width: int
    height: int
    texels: Texels
    points: F64
    normals: F64
    lift: float

    @property
    def count(self) -> int:
        return len(self.points)

    def covered(self) -> NDArray[np.bool_]:
        """(height, width) True on texels with a sample."""
        mask = np.zeros((self.height, self.width), dtype=bool)
        mask[self.texels.rows, self.texels.cols] = True
        return mask

    def lightmap(
        self, values: F64, passes: int = DILATION_PASSES, mask: NDArray[np.bool_] | None = None
    ) -> F64:
        """(height, width, 3) lightmap of per-sample `values` (k, 3), dilated `passes`
        texels into the empty texels around the charts; `mask` (k,) limits the samples
        that count (the others are filled by dilation like empty texels)."""
        keep = np.ones(self.count, dtype=bool) if mask is None else np.asarray(mask, bool)
        out = np.zeros((self.height, self.width, 3))
        rows, cols = self.texels.rows[keep], self.texels.cols[keep]
        out[rows, cols] = values[keep]
        covered = np.zeros((self.height, self.width), dtype=bool)
        covered[rows, cols] = True
        return dilate(out, covered, passes)

    def values_at(self, lightmap: F64) -> F64:
        """(k, 3) texel values of a lightmap of this size."""
        return np.asarray(lightmap[self.texels.rows, self.texels.cols], dtype=np.float64)


def texel_samples(
    surface: Geometry, uv: F64, width: int, height: int, lift: float | None = None
) -> TexelSamples:
    """Samples at the centres of the texels on the surface triangles (see the module
    docstring); `lift` in metres (default 1e-5 of the surface's extent)."""
    if lift is None:
        lift = LIFT_FRACTION * float(np.ptp(surface.vertices, axis=0).max())
    texels = rasterize_texels(uv, width, height)
    tri = surface.vertices[surface.faces[texels.triangle]]
    normals = surface.face_normals()[texels.triangle]
    points = np.einsum("kc,kcj->kj", texels.barycentric, tri) + lift * normals
    return TexelSamples(width, height, texels, points, normals, float(lift))


def bundle_samples(bundle: SceneBundle, width: int, height: int) -> TexelSamples:
    """Texel samples of a loaded bundle's surface model (InputError without a uv atlas)."""
    if bundle.surface.uv is None:
        raise InputError("the scene has no lightmap_uv atlas", "scene.lightmap_uv")
    return texel_samples(
        bundle.surface,
        bundle.surface.uv,
        width,
        height,
        LIFT_FRACTION * float(np.ptp(bundle.surface.vertices, axis=0).max()),
    )


def write_points(path: Path, points: F64, normals: F64) -> None:
    """rtrace -I input: one `x y z nx ny nz` line per sample (Radiance coordinates)."""
    tmp = path.with_name(path.name + ".tmp")
    np.savetxt(tmp, np.hstack([points, normals]), fmt="%.10g")
    tmp.replace(path)


def rtrace_irradiance(
    folder: Path,
    octree: str,
    points_file: str,
    count: int,
    settings: BakeSettings,
    *,
    output: str,
    processes: int,
    timeout: float = DEFAULT_TIMEOUT,
    on_progress: Callable[[float], None] | None = None,
    warnings: list[str] | None = None,
) -> F64:
    """Illuminance (count, 3) lux per channel at the samples of `points_file` (both in
    `folder`) from the rtrace -I runs of `settings.passes()`: direct + (total − coarse).
    The raw results stay in `folder` as `<output stem>.<pass>.irr` (float64 W/m² per
    channel, three per sample); rtrace's warnings are appended to `warnings`."""
    passes = settings.passes()
    stem = output.removesuffix(".irr")
    raw: dict[str, F64] = {}
    for i, (suffix, options) in enumerate(passes):
        lo, hi = (0.0, 1.0) if len(passes) == 1 else _progress_span(i)
        report = None
        if on_progress is not None:
            cb = on_progress

            def report(
                f: float, lo: float = lo, hi: float = hi, cb: Callable[[float], None] = cb
            ) -> None:
                cb(lo + (hi - lo) * f)

        out = f"{stem}.{suffix}.irr"
        if suffix == "total":  # the processes share one irradiance cache, made afresh
            (folder / f"{stem}.amb").unlink(missing_ok=True)
            options = [*options, "-af", f"{stem}.amb"]
        err = stream_radiance(
            ["rtrace", "-h", "-I", "-fad", *options, "-n", str(processes), octree],
            cwd=folder,
            stdin=Path(points_file),
            stdout=Path(out),
            expected_bytes=count * 24,
            timeout=timeout,
            on_progress=report,
        )
        if warnings is not None:
            warnings.extend(ln for ln in err.splitlines() if "warning" in ln)
        values = np.fromfile(folder / out, dtype=np.float64).reshape(count, 3)
        if not np.all(np.isfinite(values)):
            raise InputError(f"rtrace returned non-finite values in {out}", "rtrace")
        raw[suffix] = values
    total = raw["direct"]
    if "total" in raw:
        total = total + np.maximum(raw["total"] - raw["coarse"], 0.0)
    return RADIANCE_EFFICACY * np.maximum(total, 0.0)


def _progress_span(i: int) -> tuple[float, float]:
    return [(0.0, _DIRECT_SHARE / 2), (_DIRECT_SHARE / 2, _DIRECT_SHARE), (_DIRECT_SHARE, 1.0)][i]


def rtrace_command(
    settings: BakeSettings, processes: int, octree: str, points: str, out: str
) -> list[str]:
    """The shell lines `rtrace_irradiance` runs (for the scripts), and how they combine."""
    stem = out.removesuffix(".irr")
    lines = []
    for sfx, opts in settings.passes():
        cache = ""
        if sfx == "total":
            lines.append(f"rm -f {stem}.amb")
            cache = f" -af {stem}.amb"
        lines.append(
            f"rtrace -h -I -fad {' '.join(opts)}{cache} -n {processes} {octree} "
            f"< {points} > {stem}.{sfx}.irr"
        )
    if len(lines) > 1:
        lines.append(f"# lux = 179 × ({stem}.direct + {stem}.total − {stem}.coarse), per channel")
    else:
        lines.append(f"# lux = 179 × {stem}.direct, per channel")
    return lines


def scripted_irradiance(
    writer: RadianceWriter,
    octree: str,
    points_file: str,
    count: int,
    settings: BakeSettings,
    *,
    output: str,
    processes: int,
    timeout: float,
    label: str,
    progress: bool | None,
) -> F64:
    """`rtrace_irradiance` in `writer`'s folder, its shell lines added to `writer.commands`
    first and its warnings to `writer.warnings`, under a progress bar `label` (`progress`
    as `Progress`'s `enabled`)."""
    from andon.progress import Progress

    writer.commands.extend(rtrace_command(settings, processes, octree, points_file, output))
    with Progress(label, 1.0, enabled=progress) as bar:
        return rtrace_irradiance(
            writer.folder,
            octree,
            points_file,
            count,
            settings,
            output=output,
            processes=processes,
            timeout=timeout,
            on_progress=bar.update,
            warnings=writer.warnings,
        )


def save_lightmap(path: Path, lightmap: F64, dtype: Dtype = "auto") -> str:
    """Store a (h, w, 3) lux lightmap as `.npy` atomically (temporary file, then rename);
    `auto` is float16 unless a value exceeds 60000 lux. Returns the dtype written."""
    if dtype == "auto":
        dtype = "float16" if float(np.max(lightmap, initial=0.0)) <= FLOAT16_LIMIT else "float32"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.save(fh, np.asarray(lightmap, dtype=dtype))
    tmp.replace(path)
    return dtype


# ------------------------------------------------------------------ jobs


@dataclass(frozen=True)
class BakeJob:
    """One lightmap to bake: a baked light, or one keyframe of it.

    name : `<light id>` or `<light id>.k<index>`; target : bundle path of the lightmap;
    body : ids of the CG objects left out (the light's own body).
    """

    name: str
    light_id: str
    keyframe: int | None
    time: float
    source: AreaLight
    target: str
    body: tuple[str, ...]


@dataclass(frozen=True)
class JobResult:
    """What a job did. seconds : wall time (0 when skipped). texels : samples traced.
    mean_lux, max_lux : of the grey illuminance over the texels. uncovered : texels no view
    image saw (view imports only)."""

    job: BakeJob
    file: str
    width: int
    height: int
    texels: int
    seconds: float
    mean_lux: float
    max_lux: float
    dtype: str
    skipped: bool
    source: str = "rtrace"
    uncovered: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "light": self.job.light_id,
            "keyframe": self.job.keyframe,
            "time": self.job.time,
            "file": self.file,
            "width": self.width,
            "height": self.height,
            "texels": self.texels,
            "seconds": round(self.seconds, 3),
            "mean_lux": round(self.mean_lux, 4),
            "max_lux": round(self.max_lux, 4),
            "dtype": self.dtype,
            "skipped": self.skipped,
            "source": self.source,
            "uncovered": self.uncovered,
        }


@dataclass
class BakeReport:
    """Summary of `bake_scene`."""

    scene: Path
    settings: BakeSettings
    processes: int
    results: list[JobResult] = field(default_factory=list)
    seconds: float = 0.0
    radiance_folder: Path | None = None
    atlas_created: bool = False
    scene_updated: bool = False
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "scene": str(self.scene),
            "settings": self.settings.as_dict(),
            "processes": self.processes,
            "texels": sum(r.texels for r in self.results if not r.skipped),
            "seconds": round(self.seconds, 3),
            "radiance_folder": str(self.radiance_folder) if self.radiance_folder else None,
            "atlas_created": self.atlas_created,
            "scene_updated": self.scene_updated,
            "lights": [r.as_dict() for r in self.results],
            "warnings": self.warnings,
        }


def _sha(*chunks: bytes) -> str:
    h = hashlib.sha256()
    for c in chunks:
        h.update(hashlib.sha256(c).digest())
    return h.hexdigest()


def _file_sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _body_ids(
    baked: BakedLight, source: AreaLight, cg_objects: Sequence[CgObject]
) -> tuple[str, ...]:
    """CG objects that are the light's body: same id, or same mesh and placement."""
    return tuple(
        o.id
        for o in cg_objects
        if o.id == baked.id or (o.mesh == source.mesh and o.placement == source.placement)
    )


def plan_jobs(
    scene: Scene,
    root: Path,
    lights: Sequence[str] | None = None,
    keyframes: Sequence[KeyframeSpec] = (),
) -> list[BakeJob]:
    """The jobs of a bake: every baked light with a `source` (or those named), each keyframe
    of a keyframed light (from `keyframes`, or the copy the bundle keeps).

    InputError: no baked light has a source; an unknown light id; a named light without a
    source; keyframes for a light the scene lacks; a keyframed light without keyframe file.
    """
    by_id = {b.id: b for b in scene.baked_lights}
    with_source = [b.id for b in scene.baked_lights if b.source is not None]
    if not with_source:
        raise InputError(
            "nothing to bake: no baked light has an area-light `source` "
            f"(baked lights: {sorted(by_id) or 'none'})",
            "scene.baked_lights",
        )
    specs: dict[str, KeyframeSpec] = {}
    for given in keyframes:
        spec = given
        if spec.light not in by_id:
            raise InputError(
                f"keyframes for unknown baked light {spec.light!r} (known: {sorted(by_id)})",
                "keyframes",
            )
        specs[spec.light] = spec
    chosen = list(lights) if lights else with_source
    for lid in chosen:
        if lid not in by_id:
            raise InputError(f"unknown baked light {lid!r} (known: {sorted(by_id)})", "--light")
        if by_id[lid].source is None:
            raise InputError(
                f"baked light {lid!r} has no `source` area light to bake "
                f"(lights with a source: {with_source})",
                "--light",
            )
    jobs: list[BakeJob] = []
    for lid in dict.fromkeys(chosen):
        baked = by_id[lid]
        source = baked.source
        assert source is not None
        found = specs.get(lid)
        if found is None and stored_keyframes_path(root, lid).is_file():
            found = load_keyframes(stored_keyframes_path(root, lid))
        if found is None and baked.keyframes:
            raise InputError(
                f"baked light {lid!r} has keyframes but no keyframe file to bake them from: "
                "give --keyframes FILE",
                "--light",
            )
        if found is None:
            assert baked.lightmap is not None
            body = _body_ids(baked, source, scene.cg_objects)
            jobs.append(BakeJob(lid, lid, None, 0.0, source, baked.lightmap, body))
            continue
        targets = keyframe_targets(baked, len(found.keyframes))
        for i, ((t, src), target) in enumerate(zip(found.sources(source), targets, strict=True)):
            body = _body_ids(baked, src, scene.cg_objects) + _body_ids(
                baked, source, scene.cg_objects
            )
            jobs.append(
                BakeJob(f"{lid}.k{i:03d}", lid, i, t, src, target, tuple(dict.fromkeys(body)))
            )
    return jobs


# ------------------------------------------------------------------ the bake


def _atomic_json(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(path)


def update_scene_file(scene_path: Path, scene: Scene) -> bool:
    """Write `scene` over scene.json atomically, the previous file kept as
    `scene.json.bak`; False (nothing written) when the document is unchanged."""
    new = json.dumps(scene.model_dump(mode="json"), indent=2) + "\n"
    parse_scene(new, str(scene_path))  # never write a scene that does not load back
    old = scene_path.read_text() if scene_path.exists() else None
    if old is not None and json.loads(old) == json.loads(new):
        return False
    if old is not None:
        shutil.copyfile(scene_path, scene_path.with_name(scene_path.name + ".bak"))
    tmp = scene_path.with_name(scene_path.name + ".tmp")
    tmp.write_text(new)
    tmp.replace(scene_path)
    return True


class _Bake:
    """State of one `bake_scene` call."""

    def __init__(
        self,
        scene_path: Path,
        settings: BakeSettings,
        processes: int,
        timeout: float,
        dtype: Dtype,
        progress: bool | None,
    ) -> None:
        self.scene_path = scene_path
        self.root = scene_path.parent
        self.scene = load_scene(scene_path)
        self.settings = settings
        self.processes = processes
        self.timeout = timeout
        self.dtype: Dtype = dtype
        self.progress = progress
        self.geometry = load_geometry(self.scene, self.root)
        self.work = self.root / "bake"
        self.manifest_path = self.work / "manifest.json"
        self.manifest = self._read_manifest()
        origin = local_origin(self.geometry.surface.vertices)
        self.writer = RadianceWriter(self.work / "radiance", origin)
        self._samples: dict[tuple[int, int], TexelSamples] = {}
        self._points: dict[tuple[int, int], str] = {}
        self.uv: F64 | None = None
        self.uv_sha = ""
        self._shared: list[str] | None = None
        self._written: set[str] = set()

    def _read_manifest(self) -> dict[str, Any]:
        if not self.manifest_path.is_file():
            return {"format": MANIFEST_FORMAT, "jobs": {}}
        try:
            doc = json.loads(self.manifest_path.read_text())
        except (OSError, ValueError):
            return {"format": MANIFEST_FORMAT, "jobs": {}}
        if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
            return {"format": MANIFEST_FORMAT, "jobs": {}}
        doc.setdefault("jobs", {})
        return doc

    # -- atlas -----------------------------------------------------------------------------

    def atlas(self, resolution: int, new_atlas: bool) -> bool:
        """Load the uv atlas, or make one (xatlas, at `resolution`); True if made."""
        rel = self.scene.lightmap_uv
        assert rel is not None  # a scene with baked lights has one (validated)
        path = self.root / rel
        n_file = len(self.geometry.kept)
        made = False
        if path.is_file() and not new_atlas:
            try:
                full = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise InputError(f"not a readable .npy array: {exc}", rel) from None
            if full.shape != (n_file, 3, 2):
                raise InputError(
                    f"expected ({n_file}, 3, 2) uv per surface triangle corner, got {full.shape}"
                    " (delete it, or bake with a new atlas, to make one)",
                    rel,
                )
        else:
            surf = self.geometry.surface
            full = np.zeros((n_file, 3, 2), dtype=np.float32)
            full[self.geometry.kept] = atlas_uv(surf.vertices, surf.faces, resolution)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.name + ".tmp")
            with open(tmp, "wb") as fh:
                np.save(fh, full.astype(np.float32))
            tmp.replace(path)
            made = True
        self.uv_sha = _file_sha(path)
        self.uv = np.asarray(full, dtype=np.float64)[self.geometry.kept]
        return made

    def samples(self, width: int, height: int) -> tuple[TexelSamples, str]:
        """Texel samples of a lightmap size and their points file in the Radiance folder."""
        key = (width, height)
        if key not in self._samples:
            assert self.uv is not None
            samples = texel_samples(
                self.geometry.surface,
                self.uv,
                width,
                height,
                LIFT_FRACTION * self.geometry.extent(),
            )
            name = f"texels_{width}x{height}"
            write_points(
                self.writer.folder / f"{name}.pts",
                self.writer.local(samples.points),
                samples.normals,
            )
            np.savez(
                self.writer.folder / f"{name}.npz",
                rows=samples.texels.rows,
                cols=samples.texels.cols,
                triangle=samples.texels.triangle,
            )
            self._samples[key] = samples
            self._points[key] = f"{name}.pts"
        return self._samples[key], self._points[key]

    # -- per job ---------------------------------------------------------------------------

    def size_of(self, job: BakeJob, resolution: int | None) -> tuple[int, int]:
        if resolution is not None:
            return resolution, resolution
        path = self.root / job.target
        if path.is_file():
            try:
                arr = np.load(path, mmap_mode="r", allow_pickle=False)
                if arr.ndim == 3 and arr.shape[2] == 3:
                    return int(arr.shape[1]), int(arr.shape[0])
            except (OSError, ValueError):
                pass
        return DEFAULT_RESOLUTION, DEFAULT_RESOLUTION

    def job_key(self, job: BakeJob, width: int, height: int, extra: bytes = b"") -> str:
        g = self.geometry
        mesh_sha = _file_sha(self.root / job.source.mesh)
        doc = {
            "version": KEY_VERSION,
            "settings": self.settings.as_dict(),
            "size": [width, height],
            "lift": LIFT_FRACTION,
            "dilation": DILATION_PASSES,
            "source": job.source.model_dump(mode="json"),
            "mesh": mesh_sha,
            "uv": self.uv_sha,
            "body": list(job.body),
            "materials": [[m.id, list(m.reflectance)] for m in self.scene.materials],
            "cg": [o.model_dump(mode="json") for o in g.cg_objects],
        }
        parts = [json.dumps(doc, sort_keys=True).encode(), extra]
        for geom in (g.surface, g.cg):
            if geom is not None:
                parts += [
                    geom.vertices.tobytes(),
                    geom.faces.tobytes(),
                    geom.face_material.tobytes(),
                ]
        return _sha(*parts)

    def is_done(self, job: BakeJob, key: str) -> bool:
        entry = self.manifest["jobs"].get(job.name)
        path = self.root / job.target
        if not isinstance(entry, dict) or entry.get("key") != key or not path.is_file():
            return False
        return bool(entry.get("file_sha256") == _file_sha(path))

    def prepare(self, job: BakeJob) -> str:
        """Write the job's Radiance files and octree; returns the octree's name."""
        w = self.writer
        g = self.geometry
        if self._shared is None:
            w.note("scene geometry and materials")
            mats = w.materials(self.scene.materials)
            surf = w.triangles(
                "surface",
                g.surface.vertices,
                g.surface.faces,
                [w.material_name(m.id) for m in self.scene.materials],
                g.surface.face_material,
            )
            self._shared = [mats, surf]
        files = list(self._shared)
        if g.cg is not None:
            drop = [i for i, o in enumerate(g.cg_objects) if o.id in job.body]
            keep = ~np.isin(g.cg.face_object, drop)
            if keep.any():
                name = "cg" if not drop else f"cg_without_{'_'.join(job.body)}"
                if name not in self._written:
                    files_cg = w.triangles(
                        name,
                        g.cg.vertices,
                        g.cg.faces[keep],
                        [w.material_name(m.id) for m in self.scene.materials],
                        g.cg.face_material[keep],
                    )
                    self._written.add(name)
                else:
                    files_cg = f"{name}.rad"
                files.append(files_cg)
        mesh = load_mesh(self.root / job.source.mesh, job.source.mesh)
        world = apply_placement(mesh.vertices, job.source.placement)
        area = float(triangle_areas(world, mesh.faces).sum())
        lum = source_luminance(job.source, area)
        w.note(
            f"light {job.name}: {job.source.mesh}, {area:.6g} m², {lum:.6g} cd/m², "
            f"colour {list(job.source.color)}"
        )
        files += w.area_light(
            f"light_{job.name}", world, mesh.faces, emission_rgb(lum, job.source.color)
        )
        return w.octree(job.name, files)

    def run_job(
        self,
        job: BakeJob,
        width: int,
        height: int,
        key: str,
        views: Sequence[ViewImage] | None,
    ) -> JobResult:
        started = time.monotonic()
        samples, points = self.samples(width, height)
        uncovered = 0
        source = "rtrace"
        if views is None:
            octree = self.prepare(job)
            values = scripted_irradiance(
                self.writer,
                octree,
                points,
                samples.count,
                self.settings,
                output=f"{job.name}.irr",
                processes=self.processes,
                timeout=self.timeout,
                label=f"bake {job.name}",
                progress=self.progress,
            )
            lightmap = samples.lightmap(values)
        else:
            from andon.engine.bake.views import project_views

            source = "views"
            projection = project_views(samples.points, samples.normals, views, self.occluders(job))
            values = projection.values
            uncovered = int((~projection.seen).sum())
            lightmap = samples.lightmap(values, mask=projection.seen)
        dtype = save_lightmap(self.root / job.target, lightmap, self.dtype)
        seconds = time.monotonic() - started
        grey = grey_lux(samples.values_at(lightmap.astype(dtype)))  # as stored
        result = JobResult(
            job,
            job.target,
            width,
            height,
            samples.count,
            seconds,
            float(grey.mean()) if len(grey) else 0.0,
            float(grey.max(initial=0.0)),
            dtype,
            False,
            source,
            uncovered,
        )
        self.manifest["jobs"][job.name] = {
            "key": key,
            "file": job.target,
            "file_sha256": _file_sha(self.root / job.target),
            "dtype": dtype,
            "width": width,
            "height": height,
            "texels": samples.count,
            "seconds": round(seconds, 3),
            "settings": self.settings.as_dict(),
            "processes": self.processes,
            "source": source,
            "finished": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        }
        _atomic_json(self.manifest_path, self.manifest)
        return result

    def occluders(self, job: BakeJob) -> tuple[F64, NDArray[np.int64]]:
        """Triangles (world) that can hide a texel from a view: surface, CG objects and the
        light's emitting mesh."""
        g = self.geometry
        verts = [g.surface.vertices]
        faces = [g.surface.faces]
        offset = len(g.surface.vertices)
        if g.cg is not None:
            verts.append(g.cg.vertices)
            faces.append(g.cg.faces + offset)
            offset += len(g.cg.vertices)
        mesh = load_mesh(self.root / job.source.mesh, job.source.mesh)
        verts.append(apply_placement(mesh.vertices, job.source.placement))
        faces.append(mesh.faces + offset)
        return np.concatenate(verts), np.concatenate(faces)

    def skipped(self, job: BakeJob, width: int, height: int) -> JobResult:
        entry = self.manifest["jobs"][job.name]
        lm = np.load(self.root / job.target, allow_pickle=False).astype(np.float64)
        samples, _ = self.samples(width, height)
        grey = grey_lux(samples.values_at(lm))
        return JobResult(
            job,
            job.target,
            width,
            height,
            int(entry.get("texels", samples.count)),
            0.0,
            float(grey.mean()) if len(grey) else 0.0,
            float(grey.max(initial=0.0)),
            str(entry.get("dtype", lm.dtype)),
            True,
            str(entry.get("source", "rtrace")),
        )

    def readme(self) -> str:
        return _README.format(
            origin=self.writer.origin.tolist(),
            efficacy=RADIANCE_EFFICACY,
            bin=radiance_bin(),
        )


_README = """# Radiance input of this scene's bake (written by `andon bake`)

Re-run every step by hand with `sh bake.sh` (it lists the exact commands andon ran, in
order, with PATH and RAYPATH set for the Radiance binaries of the pyradiance wheel in
{bin}).

Files:

- `materials.rad`: one diffuse `plastic` per scene material (`mat_<id>`), RGB = reflectance.
- `surface.rad` (or `surface.obj` → `surface.rtm` by obj2mesh, instanced as a `mesh`): the
  surface model. `cg*.rad`: the CG objects (without the light's own body, when it has one).
- `light_<job>.rad`: the baked light's emitting mesh (coplanar triangle pairs joined into
  quads) with a `light` material, radiance = colour × luminance / {efficacy} W/(sr·m²) per channel.
- `<job>.oct`: the octree of one job (one light or one keyframe).
- `texels_<w>x<h>.pts`: `x y z nx ny nz` per lightmap texel on the surface (rtrace -I input);
  `texels_<w>x<h>.npz`: their lightmap rows, columns and triangles.
- `<job>.direct.irr` (and with -ab > 0 `<job>.coarse.irr`, `<job>.total.irr`): rtrace's raw
  results, float64 W/m² R, G, B per texel in the order of the points. Illuminance per
  channel (lux) = {efficacy} × (direct + total − coarse): the direct light accurately, the
  indirect light as the difference of two runs with Radiance's default direct settings
  (see bake.sh); `<job>.amb` is the irradiance cache the rtrace processes shared. andon
  writes the lux into the lightmap at (rows, cols), dilates it 4 texels around the charts
  and saves the `.npy`.
- `andon.cal`: the spot fall-off of real-time spot lights (ground-truth renders only).

Coordinates are world metres minus {origin} (the scene's local origin). No ambient value is
used (`-av 0 0 0`); all light comes from the light sources.
"""


def bake_scene(
    scene_path: str | Path,
    *,
    lights: Sequence[str] | None = None,
    settings: BakeSettings | None = None,
    resolution: int | None = None,
    resume: bool = False,
    keyframes: Sequence[str | Path | KeyframeSpec] = (),
    views: Sequence[ViewImage] | None = None,
    processes: int | None = None,
    dtype: Dtype = "auto",
    timeout: float = DEFAULT_TIMEOUT,
    new_atlas: bool = False,
    progress: bool | None = None,
    on_job_done: Callable[[JobResult], None] | None = None,
) -> BakeReport:
    """Bake the lightmaps of a scene's baked lights (see the module docstring).

    scene_path : scene.json or its folder. lights : ids to bake (default: all with a
    source). resolution : lightmap width = height in texels (default: the existing
    lightmap's size, else 256). resume : skip jobs finished with the same inputs.
    keyframes : keyframe files or specs (each names its light; kept in the bundle).
    views : irradiance images to import instead of tracing (one light only).
    processes : rtrace -n (default: all cores). dtype : lightmap storage. timeout : seconds
    per rtrace run. new_atlas : repack the uv atlas (every baked light must be baked).
    progress : progress bar on stderr (None: when it is a terminal). on_job_done : called
    after each job is stored (the manifest and scene.json are already written then).

    Raises InputError (RadianceError) on bad input or a failing Radiance program.
    """
    started = time.monotonic()
    p = Path(scene_path)
    scene_file = p / "scene.json" if p.is_dir() else p
    if not scene_file.is_file():
        raise InputError("scene file not found", str(scene_file))
    bake = _Bake(
        scene_file,
        settings or BakeSettings(),
        processes or default_processes(),
        timeout,
        dtype,
        progress,
    )
    if resolution is not None and not 4 <= resolution <= 16384:
        raise InputError(f"expected a resolution in [4, 16384], got {resolution}", "--resolution")
    specs = [k if isinstance(k, KeyframeSpec) else load_keyframes(k) for k in keyframes]
    jobs = plan_jobs(bake.scene, bake.root, lights, specs)
    if views is not None and len({j.light_id for j in jobs}) != 1:
        raise InputError(
            "view images are imported into one baked light: name it with --light", "--views"
        )
    if new_atlas:
        missing = sorted({b.id for b in bake.scene.baked_lights} - {j.light_id for j in jobs})
        if missing:
            raise InputError(
                f"a new atlas makes the lightmaps of {missing} stale: bake them too", "--new-atlas"
            )
    for spec in specs:
        store_keyframes(bake.root, spec)
    report = BakeReport(scene_file, bake.settings, bake.processes)
    report.radiance_folder = bake.writer.folder
    report.atlas_created = bake.atlas(bake.size_of(jobs[0], resolution)[0], new_atlas)
    view_sha = b""
    if views is not None:
        view_sha = "".join(v.fingerprint() for v in views).encode()
    scene = bake.scene
    try:
        for job in jobs:
            width, height = bake.size_of(job, resolution)
            key = bake.job_key(job, width, height, view_sha)
            if resume and bake.is_done(job, key):
                if views is None:
                    bake.prepare(job)
                    bake.writer.commands.extend(
                        rtrace_command(
                            bake.settings,
                            bake.processes,
                            f"{job.name}.oct",
                            f"texels_{width}x{height}.pts",
                            f"{job.name}.irr",
                        )
                    )
                result = bake.skipped(job, width, height)
            else:
                result = bake.run_job(job, width, height, key, views)
            report.results.append(result)
            scene = _scene_after(scene, jobs, job)
            if job is _last_of_light(jobs, job) and update_scene_file(scene_file, scene):
                report.scene_updated = True
            if on_job_done is not None:
                on_job_done(result)
    finally:
        bake.writer.write_script(bake.readme())
        report.warnings = collapse_warnings(bake.writer.warnings)
        report.seconds = time.monotonic() - started
    return report


def _last_of_light(jobs: list[BakeJob], job: BakeJob) -> BakeJob:
    return [j for j in jobs if j.light_id == job.light_id][-1]


def _scene_after(scene: Scene, jobs: list[BakeJob], job: BakeJob) -> Scene:
    """The scene once the last job of `job`'s light is done: keyframed lights list their
    keyframes."""
    if job is not _last_of_light(jobs, job) or job.keyframe is None:
        return scene
    own = [j for j in jobs if j.light_id == job.light_id]
    baked = [b for b in scene.baked_lights]
    for i, b in enumerate(baked):
        if b.id == job.light_id:
            baked[i] = with_keyframes(b, [j.time for j in own], [j.target for j in own])
    return Scene.model_validate(
        {**scene.model_dump(), "baked_lights": [b.model_dump() for b in baked]}
    )


def lux_from_radiance(values: F64) -> F64:
    """Radiance irradiance (W/m², per channel) → illuminance per channel (lux)."""
    return RADIANCE_EFFICACY * np.asarray(values, dtype=np.float64)


def grey_lux(values: F64) -> F64:
    """Grey illuminance (lux) of per-channel lux values (..., 3): 0.265 R + 0.670 G + 0.065 B
    (Radiance's luminance weights; the 179 is already in the channels)."""
    return np.asarray(values, dtype=np.float64) @ np.asarray(LUMINANCE_WEIGHTS)
