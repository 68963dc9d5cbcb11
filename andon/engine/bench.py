"""`andon bench`: speed against error for every knob of the GL engine (DESIGN.md §5).

On the demo scene (two shadowed lights, an emitter with glare, one baked light), for each
setting: milliseconds per stereo frame (median and p95 over many frames after warm-up, with
lights still or every light moving every frame) beside the error of its output against the
float64 reference (PSNR, share of pixels within one code value), and per-stage times from
a profiled run. Baselines measured in the same run: the null pipeline (upload, one trivial
pass, read-back) and a vectorised float32 NumPy/OpenCV relighter on the same G-buffer.
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.agreement import psnr
from andon.engine.bundle import SceneBundle, load_bundle
from andon.engine.demo import build_demo, demo_state, path_pose, view_poses
from andon.engine.geometry import Intrinsics
from andon.engine.lighting import LightingState
from andon.engine.reference import ReferenceRelighter, View

BENCH_TIME = 1.0  # seconds along the demo's camera path
# rows on the camera path: the rig's poses this far apart from BENCH_TIME on (a frame at
# 30 fps), taken in turn, one a frame, so that the views change every frame as an HMD's do
PATH_POSES = 8
PATH_STEP = 1.0 / 30.0
PAIRED_BLOCK = 5  # frames a setting and the default take in turns in a paired pass


@dataclass(frozen=True)
class Row:
    """One setting: a name, GpuSettings overrides, whether lights move every frame and
    whether the views follow the demo's camera path (otherwise they stay at BENCH_TIME)."""

    config: str
    overrides: dict[str, Any]
    moving: bool = False
    # > 0: every light moves for this many frames, then stands for as many (p95 then holds
    # the frames in which stopped lights enter the illuminance maps)
    cycle: int = 0
    path: bool = False
    # moving rows: only the light of this id moves (an operator dragging one light)
    only: str | None = None
    # the light of this id has its dimmer moved every frame, the others stand
    dimmed: str | None = None
    # moving rows: the lights move every `step` frames (the page sends a dragged light's
    # position about ten times a second, a few frames apart)
    step: int = 1


FULL_ROWS = (
    Row("default (lights still)", {}),
    Row("default, every light moving", {}, moving=True),
    Row("dE per pixel (no illuminance map), still", {"illum_map": False}),
    Row("deferred G-buffer pass instead of forward, still", {"forward": False}),
    Row("depth pre-pass in every frame, still", {"depth_prepass": "always"}),
    Row("deferred G-buffer pass instead of forward, moving", {"forward": False}, moving=True),
    Row("illuminance map 512", {"illum_map_resolution": 512}),
    Row("illuminance map 2048", {"illum_map_resolution": 2048}),
    Row("shadows 512", {"shadow_resolution": 512}),
    Row("shadows 2048", {"shadow_resolution": 2048}),
    Row(
        "moving lights' shadows at full resolution, moving",
        {"shadow_moving_resolution": 0},
        moving=True,
    ),
    Row("moving lights' shadows at 256, moving", {"shadow_moving_resolution": 256}, moving=True),
    Row("shadows dual-paraboloid, moving", {"shadow_kind": "paraboloid"}, moving=True),
    Row(
        "shadows without 2x2 filtering (nearest), moving", {"shadow_filter": "nearest"}, moving=True
    ),
    # the closest measured point to the moving target on two llvmpipe cores, and its error
    Row(
        "moving lights' shadows at 256 without 2x2 filtering, moving",
        {"shadow_moving_resolution": 256, "shadow_filter": "nearest"},
        moving=True,
    ),
    # the per-pixel lights' dE on a quarter of the pixels, interpolated within each plane
    Row("moving lights' dE at half resolution, moving", {"live_scale": 2}, moving=True),
    # both ways of trading a moving light's detail for time that keep filtered shadows
    Row(
        "moving lights' dE at half resolution and shadows at 256, moving",
        {"live_scale": 2, "shadow_moving_resolution": 256},
        moving=True,
    ),
    Row("tables through LUT 1024 (not compiled in)", {"closed_tables": False}),
    Row("tables through LUT 256", {"lut_size": 256, "closed_tables": False}),
    Row("tables through LUT 4096", {"lut_size": 4096, "closed_tables": False}),
    Row("glare exact (full resolution)", {"glare_max_sigma": 1e9}),
    Row("glare pyramid, sigma <= 1.5 px per level", {"glare_max_sigma": 1.5}),
    Row("half-float buffers", {"half_float": True}),
    Row("no light culling, moving", {"cull": False}, moving=True),
    Row("light masks per triangle (0.5 m grid), moving", {"light_reach": 0.5}, moving=True),
    Row("CG objects lit per pixel (no CG map), still", {"cg_map": False}),
    Row("default, lights moving 6 frames then still 6", {}, cycle=6),
    Row("the table spot dragged, the other lights still", {}, moving=True, only="table-spot"),
    Row(
        "the table spot dragged in steps of three frames, the other lights still",
        {},
        moving=True,
        only="table-spot",
        step=3,
    ),
    Row("the table spot's dimmer moving, the lights still", {}, dimmed="table-spot"),
    # an HMD's views change every frame; "× default" is then the price of that against the
    # rows above, whose views stand still
    Row("camera on its path, lights still", {}, path=True),
    Row("camera on its path, every light moving", {}, moving=True, path=True),
)
LARGE_ROWS = FULL_ROWS[:3]
QUICK_ROWS = (
    *FULL_ROWS[:4],
    next(r for r in FULL_ROWS if r.config == "glare exact (full resolution)"),
)


@dataclass(frozen=True)
class Target:
    """A speed target of the product for a machine with no GPU (2 cores, llvmpipe), on the
    demo scene at 640×480 per eye: a row's stereo frames per second at least `min_fps`, or
    its time at most `max_over_null` times the null pipeline's."""

    name: str
    config: str
    min_fps: float | None = None
    max_over_null: float | None = None


TARGET_RESOLUTION = (640, 480)
TARGETS = (
    Target("lights still: at least 60 stereo fps", "default (lights still)", min_fps=60.0),
    Target(
        "every light moving: at least 30 stereo fps", "default, every light moving", min_fps=30.0
    ),
    Target(
        "lights still: relighting at most 2x the null pipeline",
        "default (lights still)",
        max_over_null=2.0,
    ),
)


def targets(result: dict[str, Any]) -> list[dict[str, Any]]:
    """Each target of `TARGETS` against a run's rows at 640×480 (none where the run did not
    measure that resolution): the measured value, the bound and whether it is met. The
    targets are stated for a 2-core llvmpipe machine; elsewhere they are reported as is."""
    rows = {r["config"]: r for r in result["rows"] if tuple(r["resolution"]) == TARGET_RESOLUTION}
    verdicts = []
    for t in TARGETS:
        row = rows.get(t.config)
        if row is None:
            continue
        if t.min_fps is not None:
            value, bound, unit = row["fps_median"], t.min_fps, "stereo fps"
            met = value >= bound
        else:
            assert t.max_over_null is not None
            value, bound, unit = row["relight_over_null"], t.max_over_null, "x null"
            met = value <= bound
        verdicts.append(
            {
                "target": t.name,
                "config": t.config,
                "resolution": list(TARGET_RESOLUTION),
                "value": float(value),
                "bound": bound,
                "unit": unit,
                "met": bool(met),
            }
        )
    return verdicts


def moving_state(base: LightingState, k: int, only: str | None = None) -> LightingState:
    """`base` with every light (or only the light `only`) moved a little along a circle
    (frame k): a new state each frame, so shadow maps and the illuminance map must follow."""
    lights = []
    for i, light in enumerate(base.lights):
        if only is not None and light.id != only:
            lights.append(light)
            continue
        a = 0.2 * k + i
        offset = np.array([0.03 * math.cos(a), 0.03 * math.sin(a), 0.0])
        lights.append(light.model_copy(update={"position": tuple(np.add(light.position, offset))}))
    return base.model_copy(update={"lights": tuple(lights), "version": base.version + k})


def row_state(row: Row, state: LightingState, k: int) -> LightingState:
    """The state frame k of `row` relights: `state` still, its lights moving (every
    `row.step` frames; only `row.only`, when given), in the row's cycle of moving and
    standing, or with the dimmer of `row.dimmed` moving; a new version every frame."""
    if row.cycle:
        # moving, or standing where the last move left the lights
        last = k if (k // row.cycle) % 2 == 0 else (k // row.cycle) * row.cycle - 1
        return moving_state(state, last + 1).model_copy(update={"version": k})
    if row.moving:
        moved = moving_state(state, k // row.step + 1, row.only)
        return moved.model_copy(update={"version": state.version + k + 1})
    if row.dimmed:
        return dimmed_state(state, k + 1, row.dimmed)
    return state.model_copy(update={"version": k})


def dimmed_state(base: LightingState, k: int, light_id: str) -> LightingState:
    """`base` with the intensity (colour, for an IES light at its file's own candela) of
    light `light_id` at 60–90 % of its own for frame k, a new value each frame: an operator
    moving its dimmer."""
    f = 0.75 + 0.15 * math.sin(0.2 * k)
    lights = []
    for light in base.lights:
        if light.id == light_id:
            update: dict[str, Any] = (
                {"intensity": light.intensity * f}
                if light.intensity is not None
                else {"color": tuple(c * f for c in light.color)}
            )
            light = light.model_copy(update=update)
        lights.append(light)
    return base.model_copy(update={"lights": tuple(lights), "version": base.version + k})


def calibration() -> dict[str, float]:
    """Milliseconds (best of five) of two fixed single-threaded workloads: a pure-Python
    loop of 10⁶ additions and a float32 NumPy multiply-add over 4·10⁶ elements. Machines
    sold as one class differ (same core count and renderer, twice the frame time): these
    let runs on different machines be compared."""
    x = np.linspace(0.0, 1.0, 4_000_000, dtype=np.float32)
    y = np.empty_like(x)

    def best(work: Callable[[], object]) -> float:
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            work()
            times.append((time.perf_counter() - t0) * 1e3)
        return min(times)

    def loop() -> int:
        total = 0
        for i in range(1_000_000):
            total += i
        return total

    return {
        "python_loop_ms": best(loop),
        "numpy_float32_ms": best(lambda: np.multiply(x, 1.5, out=y).__iadd__(0.25)),
    }


def machine() -> dict[str, Any]:
    """CPU, cores, the GL renderer of this machine and its `calibration()`."""
    from andon.engine.gl.context import GlContext

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    with GlContext() as gl:
        info = gl.info
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "renderer": info.renderer,
        "gl_version": info.version,
        "gpu": None if info.software else info.renderer,
        "calibration": calibration(),
    }


def _percentile(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


class Bench:
    """Runs the rows at the given resolutions; `progress(fraction)` is called as it goes."""

    def __init__(
        self,
        folder: Path,
        resolutions: list[tuple[int, int]],
        rows: tuple[Row, ...],
        frames: int,
        warmup: int,
        large_rows: tuple[Row, ...] = LARGE_ROWS,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        self.folder = folder
        self.resolutions = resolutions
        self.rows = rows
        self.large_rows = large_rows
        self.frames = frames
        self.warmup = warmup
        self.progress = progress or (lambda _f: None)

    def _views(
        self, bundle: SceneBundle, ref: ReferenceRelighter, size: tuple[int, int], step: int = 0
    ) -> list[View]:
        """The demo rig's views at `size` and BENCH_TIME + `step` · PATH_STEP on its camera
        path, with the reference's captures of them (cached in the folder)."""
        rig = bundle.scene.rig("hmd")
        at = BENCH_TIME + step * PATH_STEP
        poses = view_poses(rig, path_pose(bundle.scene.camera_paths[0], at))
        base = rig.views[0].intrinsics.to_intrinsics()
        w, h = size
        # the demo's lens, scaled to the width; the height crops or extends the field
        s = w / base.width
        intr = Intrinsics(base.fx * s, base.fy * s, (w - 1) / 2, (h - 1) / 2, w, h)
        cache = self.folder / (
            f"capture_{w}x{h}.npz" if step == 0 else f"capture_{w}x{h}_{step}.npz"
        )
        if cache.is_file():
            data = np.load(cache)
            images = [data[f"v{i}"] for i in range(len(poses))]
        else:
            images = [ref.capture(intr, p) for p in poses]
            np.savez_compressed(cache, **{f"v{i}": im for i, im in enumerate(images)})
        return [View(im, intr, p) for im, p in zip(images, poses, strict=True)]

    def run(self) -> dict[str, Any]:
        from andon.engine.gl import GlContext, GlEngine, GpuSettings

        scene_path = self.folder / "scene" / "scene.json"
        if not scene_path.is_file():
            build_demo(self.folder / "scene")
        bundle = load_bundle(scene_path)
        ref = ReferenceRelighter(bundle)
        state = demo_state(BENCH_TIME)
        out: dict[str, Any] = {"machine": machine(), "rows": [], "baselines": []}
        plan = [
            (size, self.rows if i == 0 else self.large_rows)
            for i, size in enumerate(self.resolutions)
        ]
        total = sum(2 * len(r) + 2 for _, r in plan)
        done = 0
        with GlContext() as gl:
            for size, rows in plan:
                views = self._views(bundle, ref, size)
                path = [views]
                if any(row.path for row in rows):
                    path += [self._views(bundle, ref, size, k) for k in range(1, PATH_POSES)]
                reference = [r.image for r in ref.relight(views, state)]
                results = []
                for row in rows:
                    settings = replace(GpuSettings(), **row.overrides)
                    with GlEngine(bundle, settings, context=gl) as engine:
                        results.append(self._row(engine, row, path, state, reference, size))
                    done += 1
                    self.progress(done / total)
                # a second timing pass in reverse order: load from the machine's neighbours
                # only ever adds time, and a burst of it falls on other rows in each pass.
                # A setting's pass alternates with the default's on the same frames, so
                # its ratio to the default holds however the machine's speed drifts.
                # A row on the camera path takes turns with the default whose views stand,
                # a row with one light dragged or dimmed with the default with none.
                for row, result in reversed(list(zip(rows, results, strict=True))):
                    settings = replace(GpuSettings(), **row.overrides)
                    with GlEngine(bundle, settings, context=gl) as engine:
                        mine = self._frame(engine, row, path, state)
                        if row.overrides or row.path or row.only or row.dimmed:
                            with GlEngine(bundle, context=gl) as default:
                                standing = replace(row, overrides={}, path=False, dimmed=None)
                                if row.only:  # an operator's edit against the lights still
                                    standing = replace(standing, moving=False, only=None)
                                theirs = self._frame(default, standing, path, state)
                                times, base = self._paired(mine, theirs)
                            result["over_default"] = float(np.median(times) / np.median(base))
                        else:
                            times = self._time(mine)
                            result["over_default"] = None  # the default itself
                        _add_pass(result, times)
                    done += 1
                    self.progress(done / total)
                out["rows"] += results
                out["baselines"].append(self._baselines(gl, bundle, views, state, reference, size))
                done += 2
                self.progress(done / total)
        for row in out["rows"]:
            base = next(b for b in out["baselines"] if b["resolution"] == row["resolution"])
            row["relight_over_null"] = row["ms_median"] / max(base["null_ms_median"], 1e-9)
        out["targets"] = targets(out)
        return out

    def _baselines(
        self,
        gl: Any,
        bundle: SceneBundle,
        views: list[View],
        state: LightingState,
        reference: list[NDArray[np.uint8]],
        size: tuple[int, int],
    ) -> dict[str, Any]:
        """The null pipeline and the NumPy relighter on the engine's G-buffer."""
        from andon.engine.gl import GlEngine
        from andon.engine.numpy_relight import NumpyRelighter

        with GlEngine(bundle, context=gl) as engine:
            # two passes like the rows, the one with the lower median kept
            null = min(
                (self._time(lambda _k: engine.null_frame(views)) for _ in range(2)),
                key=lambda t: float(np.median(t)),
            )
            engine.relight(views, state)
            gbuffer = engine.gbuffer()
        numpy = NumpyRelighter(bundle)
        captured = np.concatenate([v.image for v in views], axis=1)
        origin = np.asarray(views[0].pose.position)

        def numpy_frame(_k: int) -> NDArray[np.uint8]:
            return numpy.relight(gbuffer, captured, state, views[0].intrinsics, size[0], origin)

        numpy_times = self._time(numpy_frame, frames=max(3, self.frames // 5), warmup=1)
        approx = numpy_frame(0)
        w = size[0]
        eyes = [approx[:, i * w : (i + 1) * w] for i in range(len(views))]
        within = [
            float((np.abs(a.astype(int) - b.astype(int)).max(-1) <= 1).mean())
            for a, b in zip(eyes, reference, strict=True)
        ]
        return {
            "resolution": list(size),
            "null_ms_median": float(np.median(null)),
            "null_ms_p95": _percentile(null, 95),
            "numpy_ms_median": float(np.median(numpy_times)),
            "numpy_psnr_db": float(min(psnr(a, b) for a, b in zip(eyes, reference, strict=True))),
            "numpy_within_1": float(min(within)),
            "numpy_note": "float32 NumPy/OpenCV on the engine's G-buffer, no shadows",
        }

    def _time(
        self, frame: Callable[[int], object], frames: int | None = None, warmup: int | None = None
    ) -> list[float]:
        for k in range(self.warmup if warmup is None else warmup):
            frame(k)
        times = []
        for k in range(self.frames if frames is None else frames):
            t0 = time.perf_counter()
            frame(k)
            times.append((time.perf_counter() - t0) * 1e3)
        return times

    def _paired(
        self, frame: Callable[[int], object], base: Callable[[int], object]
    ) -> tuple[list[float], list[float]]:
        """Times of `frame` and of `base` over the same frame numbers, in alternating
        blocks of PAIRED_BLOCK frames (which goes first alternates too); the first frame of
        each block, which pays for the switch between engines, is not counted."""
        for k in range(self.warmup):
            frame(k)
            base(k)
        times: tuple[list[float], list[float]] = ([], [])
        k = self.warmup
        block = 0
        while len(times[0]) < self.frames:
            order = (0, 1) if block % 2 == 0 else (1, 0)
            for i in order:
                run = (frame, base)[i]
                for j in range(PAIRED_BLOCK):
                    t0 = time.perf_counter()
                    run(k + j)
                    if j:
                        times[i].append((time.perf_counter() - t0) * 1e3)
            k += PAIRED_BLOCK
            block += 1
        return times

    @staticmethod
    def _frame(
        engine: Any, row: Row, path: list[list[View]], state: LightingState
    ) -> Callable[[int], list[NDArray[np.uint8]]]:
        """Frame k of `row`: the state it relights, still, moving or in its cycle, seen by
        `path[0]` or, for a row on the camera path, by `path[k mod len(path)]`."""

        def frame(k: int) -> list[NDArray[np.uint8]]:
            views = path[k % len(path)] if row.path else path[0]
            return list(engine.relight(views, row_state(row, state, k)))

        return frame

    def _row(
        self,
        engine: Any,
        row: Row,
        path: list[list[View]],
        state: LightingState,
        reference: list[NDArray[np.uint8]],
        size: tuple[int, int],
    ) -> dict[str, Any]:
        """The row's first timing pass, its error against the reference (for the views of
        `path[0]`, which `reference` is of) and its stages."""
        frame = self._frame(engine, row, path, state)
        times = self._time(frame)
        views = path[0]
        # the error of what this setting shows for the reference state: after warm-up for
        # still rows (the illuminance map is in use), the first frame of a move (or of a
        # dimmer at the reference's value) otherwise
        images = engine.relight(views, state.model_copy(update={"version": 10_000}))
        if not (row.moving or row.dimmed):
            images = engine.relight(views, state.model_copy(update={"version": 10_001}))
        err = [psnr(a, b) for a, b in zip(images, reference, strict=True)]
        within = [
            float((np.abs(a.astype(int) - b.astype(int)).max(-1) <= 1).mean())
            for a, b in zip(images, reference, strict=True)
        ]
        engine.settings = replace(engine.settings, profile=True)
        stages: dict[str, list[float]] = {}
        for k in range(max(3, self.frames // 4)):
            frame(self.frames + k)
            st = engine.stats
            for name in ("upload", "shadows", "gbuffer", "lighting", "glare", "readback"):
                stages.setdefault(name, []).append(getattr(st, f"{name}_ms"))
        engine.settings = replace(engine.settings, profile=False)
        result = {
            "config": row.config,
            "resolution": list(size),
            "lights_moving": row.moving,
            "cycle_frames": row.cycle,
            "camera_path": row.path,
            "moving_light": row.only,
            "dimmed_light": row.dimmed,
            "step_frames": row.step,
            "psnr_db": float(min(err)),
            "within_1": float(min(within)),
            "stages_ms": {k: float(np.median(v)) for k, v in stages.items()},
            "passes": [],
        }
        _add_pass(result, times)
        return result


def _add_pass(result: dict[str, Any], times: list[float]) -> None:
    """Record a timing pass of a row; its figures are those of the pass with the lower
    median."""
    result["passes"].append(
        {"ms_median": float(np.median(times)), "ms_p95": _percentile(times, 95)}
    )
    best = min(result["passes"], key=lambda p: p["ms_median"])
    result["ms_median"] = best["ms_median"]
    result["ms_p95"] = best["ms_p95"]
    result["fps_median"] = 1e3 / best["ms_median"]


def table(result: dict[str, Any]) -> str:
    """The result as a Markdown table."""
    m = result.get("machine", {})
    lines = []
    if "calibration" in m:
        c = m["calibration"]
        lines += [
            f"Machine: {m.get('cpu')}, {m.get('cores')} cores, {m.get('renderer')}; "
            f"calibration: Python loop {c['python_loop_ms']:.1f} ms, "
            f"NumPy float32 {c['numpy_float32_ms']:.1f} ms",
            "",
        ]
    lines += [
        "| setting | resolution | ms median | ms p95 | stereo fps | × null | × default "
        "| PSNR dB | within 1 |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        w, h = r["resolution"]
        lines.append(
            f"| {r['config']} | {w}×{h} | {r['ms_median']:.1f} | {r['ms_p95']:.1f} | "
            f"{r['fps_median']:.1f} | {r['relight_over_null']:.1f} | "
            f"{'–' if r.get('over_default') is None else format(r['over_default'], '.2f')} | "
            f"{r['psnr_db']:.1f} | {100 * r['within_1']:.2f} % |"
        )
    lines += [
        "",
        "| baseline | resolution | ms median | PSNR dB | within 1 |",
        "|---|---|---:|---:|---:|",
    ]
    for b in result["baselines"]:
        w, h = b["resolution"]
        lines.append(
            f"| null pipeline (upload, one pass, read-back) | {w}×{h} | "
            f"{b['null_ms_median']:.1f} | – | – |"
        )
        lines.append(
            f"| NumPy/OpenCV float32, no shadows | {w}×{h} | {b['numpy_ms_median']:.1f} | "
            f"{b['numpy_psnr_db']:.1f} | {100 * b['numpy_within_1']:.2f} % |"
        )
    if result.get("targets"):
        lines += [
            "",
            "Targets (2 cores, llvmpipe, 640×480 per eye; the medians of the rows above)",
            "",
            "| target | measured | met |",
            "|---|---:|---|",
        ]
        for t in result["targets"]:
            lines.append(
                f"| {t['target']} | {t['value']:.1f} {t['unit']} | {'yes' if t['met'] else 'no'} |"
            )
    stage_names = ("upload", "shadows", "gbuffer", "lighting", "glare", "readback")
    lines += [
        "",
        "Stages (ms, profiled run: the GPU is waited for after each stage)",
        "",
        "| setting | resolution | " + " | ".join(stage_names) + " |",
        "|---|---|" + "---:|" * len(stage_names),
    ]
    for r in result["rows"]:
        w, h = r["resolution"]
        cells = " | ".join(f"{r['stages_ms'][s]:.1f}" for s in stage_names)
        lines.append(f"| {r['config']} | {w}×{h} | {cells} |")
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> None:
    """A PNG scatter of milliseconds per stereo frame (log scale) against PSNR, one numbered
    point per row, the numbers explained beside the plot."""
    import cv2

    w, h, m, legend = 1400, 720, 80, 520
    img = np.full((h, w, 3), 255, np.uint8)
    rows = result["rows"]
    base = result["baselines"]
    xs = [r["ms_median"] for r in rows] + [b["numpy_ms_median"] for b in base]
    xs += [b["null_ms_median"] for b in base]
    ys = [min(r["psnr_db"], 80.0) for r in rows] + [b["numpy_psnr_db"] for b in base]
    lx0, lx1 = math.log10(min(xs) / 1.5), math.log10(max(xs) * 1.5)
    y0, y1 = min(ys) - 2, max(ys) + 2
    right = w - legend

    def px(x: float, y: float) -> tuple[int, int]:
        return (
            int(m + (math.log10(max(x, 1e-9)) - lx0) / (lx1 - lx0) * (right - 2 * m)),
            int(h - m - (y - y0) / (y1 - y0) * (h - 2 * m)),
        )

    black = (0, 0, 0)
    cv2.rectangle(img, (m, m), (right - m, h - m), black, 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(
        img,
        "ms per stereo frame (median, log scale)",
        (right // 2 - 190, h - 25),
        font,
        0.6,
        black,
        1,
    )
    cv2.putText(img, "PSNR vs float64 reference (dB)", (10, 40), font, 0.6, black, 1)
    for e in range(math.floor(lx0), math.ceil(lx1) + 1):
        for k in (1, 2, 5):
            xv = k * 10.0**e
            if lx0 <= math.log10(xv) <= lx1:
                x = px(xv, y0)[0]
                cv2.line(img, (x, h - m), (x, h - m + 5), black, 1)
                cv2.putText(img, f"{xv:g}", (x - 10, h - m + 22), font, 0.45, black, 1)
    for k in range(5):
        yv = y0 + (y1 - y0) * k / 4
        cv2.putText(img, f"{yv:.1f}", (10, px(1.0, yv)[1] + 5), font, 0.45, black, 1)
    for i, r in enumerate(rows, start=1):
        colour = (200, 60, 40) if r["resolution"][0] <= 640 else (40, 120, 200)
        p = px(r["ms_median"], min(r["psnr_db"], 80.0))
        cv2.circle(img, p, 5, colour, -1)
        cv2.putText(img, str(i), (p[0] + 6, p[1] - 5), font, 0.4, colour, 1)
        name = f"{i}. {r['config']} ({r['resolution'][0]}x{r['resolution'][1]})"
        cv2.putText(
            img,
            name[:62].encode("ascii", "replace").decode(),
            (right + 5, m + 16 * i),
            font,
            0.38,
            colour,
            1,
        )
    for b in base:
        p = px(b["numpy_ms_median"], b["numpy_psnr_db"])
        cv2.drawMarker(img, p, (0, 140, 0), cv2.MARKER_SQUARE, 10, 2)
        label = f"NumPy {b['resolution'][0]}x{b['resolution'][1]}"
        cv2.putText(img, label, (p[0] + 7, p[1] - 4), font, 0.4, (0, 140, 0), 1)
        n = px(b["null_ms_median"], y0 + 0.5)
        cv2.drawMarker(img, n, black, cv2.MARKER_TRIANGLE_UP, 10, 2)
        label = f"null {b['resolution'][0]}"
        cv2.putText(img, label, (n[0] + 7, n[1] - 4), font, 0.4, black, 1)
    cv2.imwrite(str(path), img)
