"""`andon truth`: one view rendered in Radiance (every light, full inter-reflection) beside
the real-time result, with an error image, PSNR and the share of pixels within 1 and 3
code values."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", help="scene.json or the folder holding it")
    parser.add_argument("--state", help="lighting-state JSON (default: none, tone 1)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--path", help="camera path name (default: the first)")
    parser.add_argument("--time", type=float, default=0.0, help="seconds along the path")
    parser.add_argument("--view", help="camera of the rig (default: the first)")
    parser.add_argument("--scale", type=float, default=0.25, help="resolution factor")
    parser.add_argument(
        "--quality", choices=("draft", "medium", "high"), default="medium", help="ambient preset"
    )
    parser.add_argument("--ab", type=int, help="ambient bounces")
    parser.add_argument("--ad", type=int, help="ambient divisions")
    parser.add_argument("--as", dest="as_", type=int, metavar="AS", help="ambient super-samples")
    parser.add_argument("--aa", type=float, help="ambient accuracy")
    parser.add_argument("--ar", type=int, help="ambient resolution")
    parser.add_argument("--lw", type=float, help="limit weight")
    parser.add_argument("--ds", type=float, help="direct subdivision")
    parser.add_argument(
        "--renderer",
        choices=("reference", "gl", "auto"),
        default="reference",
        help="the real-time side (default: %(default)s)",
    )
    parser.add_argument("--capture", help="captured RGB image (default: synthesise one)")
    parser.add_argument(
        "--cg-real",
        choices=("radiance", "estimate"),
        default="radiance",
        help="real light on CG objects in the truth: Radiance's, or the scene's estimate",
    )
    parser.add_argument("--processes", type=int, help="rtrace processes (default: all cores)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    from andon.cli import CommandError
    from andon.commands.bake import ambient_settings
    from andon.commands.render import camera_view, read_capture
    from andon.engine.bake.truth import render_truth, write_truth
    from andon.engine.bundle import load_bundle
    from andon.engine.lighting import LightingState, load_lighting_state

    if not 0.01 <= args.scale <= 1.0:
        raise CommandError(f"--scale must lie in [0.01, 1], got {args.scale}")
    bundle = load_bundle(args.scene)
    pose, intr = camera_view(bundle.scene, args.path, args.time, args.view, args.scale)
    state = load_lighting_state(args.state) if args.state else LightingState()
    capture = read_capture(args.capture, intr) if args.capture else None
    settings = ambient_settings(args)
    out = Path(args.out)
    result = render_truth(
        bundle,
        state,
        intr,
        pose,
        out / "radiance",
        settings=settings,
        renderer=args.renderer,
        capture=capture,
        cg_real=args.cg_real,
        processes=args.processes,
        progress=None if not args.json else False,
    )
    files = write_truth(result, out)
    if args.json:
        print(json.dumps({**result.summary, "files": files}, indent=2))
        return 0
    s = result.summary
    print(
        f"{s['width']}x{s['height']} px, real time by {s['renderer']}: PSNR {s['psnr_db']:.2f} dB, "
        f"{100 * s['within_1']:.2f} % within 1 code, {100 * s['within_3']:.2f} % within 3, "
        f"largest difference {s['max_abs_error']}"
    )
    if "delta_e_surface" in s:
        d = s["delta_e_surface"]
        print(
            f"added light on the surface: real time {d['mean_realtime_lux']:.4g} lux, "
            f"Radiance {d['mean_truth_lux']:.4g} lux (median relative error "
            f"{100 * d['median_relative_error']:+.2f} %)"
        )
    for w in s["warnings"]:
        print(f"warning: {w}")
    print(f"images and summary.json in {out}")
    return 0
