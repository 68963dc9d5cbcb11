"""`andon bake`: bake the scene's baked lights into lightmaps with Radiance (rtrace -I).

Writes one lightmap per baked light (per keyframe for keyframed ones) where scene.json says,
updates scene.json when keyframes change (atomically, the previous one kept as
scene.json.bak), and leaves the Radiance input with a bake.sh in `bake/radiance/`.
"""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from andon.engine.bake.lightmap_bake import BakeSettings


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", help="scene.json or the folder holding it")
    parser.add_argument(
        "--quality",
        choices=("draft", "medium", "high"),
        default="medium",
        help="preset ambient settings (default: %(default)s; see docs/baking.md)",
    )
    parser.add_argument("--ab", type=int, help="ambient bounces (0 = direct light only)")
    parser.add_argument("--ad", type=int, help="ambient divisions")
    parser.add_argument("--as", dest="as_", type=int, metavar="AS", help="ambient super-samples")
    parser.add_argument("--aa", type=float, help="ambient accuracy (0 = no irradiance cache)")
    parser.add_argument("--ar", type=int, help="ambient resolution")
    parser.add_argument("--lw", type=float, help="limit weight")
    parser.add_argument("--ds", type=float, help="direct subdivision of large sources")
    parser.add_argument("--resolution", type=int, help="lightmap size in texels (square)")
    parser.add_argument(
        "--light", action="append", metavar="ID", help="bake only this baked light (repeatable)"
    )
    parser.add_argument(
        "--keyframes",
        action="append",
        default=[],
        metavar="FILE",
        help="keyframe file of a light's animation (andon.bake-keyframes/1; repeatable)",
    )
    parser.add_argument(
        "--views",
        nargs="+",
        metavar="FILE",
        help="import irradiance view images (rpict -i .hdr, or .json side files) into the "
        "lightmap of the one --light instead of tracing it",
    )
    parser.add_argument(
        "--resume", action="store_true", help="skip lights already baked with the same inputs"
    )
    parser.add_argument("--processes", type=int, help="rtrace processes (default: all cores)")
    parser.add_argument(
        "--dtype",
        choices=("auto", "float16", "float32"),
        default="auto",
        help="lightmap storage (auto: float16 unless above 60000 lux)",
    )
    parser.add_argument(
        "--new-atlas", action="store_true", help="repack the uv atlas at --resolution"
    )
    parser.add_argument("--timeout", type=float, default=24 * 3600.0, help="seconds per rtrace")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def ambient_settings(args: argparse.Namespace) -> BakeSettings:
    """The `--quality` preset with the given -ab/-ad/-as/-aa/-ar/-lw/-ds options in place
    of its own (the options of `andon bake` and `andon truth`)."""
    from andon.engine.bake.lightmap_bake import PRESETS

    return PRESETS[args.quality].with_options(
        ab=args.ab, ad=args.ad, as_=args.as_, aa=args.aa, ar=args.ar, lw=args.lw, ds=args.ds
    )


def run(args: argparse.Namespace) -> int:
    from andon.cli import CommandError
    from andon.engine.bake.lightmap_bake import bake_scene

    if args.processes is not None and args.processes < 1:
        raise CommandError(f"--processes must be ≥ 1, got {args.processes}")
    if args.timeout <= 0:
        raise CommandError(f"--timeout must be > 0, got {args.timeout}")
    settings = ambient_settings(args)
    views = None
    if args.views:
        from andon.engine.bake.views import load_view_image

        views = [load_view_image(v) for v in args.views]
    report = bake_scene(
        args.scene,
        lights=args.light,
        settings=settings,
        resolution=args.resolution,
        resume=args.resume,
        keyframes=args.keyframes,
        views=views,
        processes=args.processes,
        dtype=args.dtype,
        timeout=args.timeout,
        new_atlas=args.new_atlas,
        progress=None if not args.json else False,
    )
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
        return 0
    s = report.settings.as_dict()
    print(
        "settings: " + " ".join(f"-{k} {v:g}" for k, v in s.items()) + f", {report.processes} cores"
    )
    for r in report.results:
        what = "kept (resumed)" if r.skipped else f"{r.seconds:.1f} s"
        extra = f", {r.uncovered} texels no view saw" if r.source == "views" else ""
        print(
            f"{r.job.name}: {r.texels} texels of {r.width}x{r.height}, {what}, "
            f"mean {r.mean_lux:.4g} lux, max {r.max_lux:.4g} lux → {r.file}{extra}"
        )
    for w in report.warnings:
        print(f"warning: {w}")
    if report.scene_updated:
        print("scene.json updated (previous kept as scene.json.bak)")
    print(f"Radiance input and bake.sh: {report.radiance_folder}  ({report.seconds:.1f} s)")
    return 0
