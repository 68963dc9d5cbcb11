"""`andon render`: one view of a scene bundle with the float64 reference relighter."""

from __future__ import annotations

import argparse
import json
import time


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", help="scene.json or the folder holding it")
    parser.add_argument("--state", help="lighting-state JSON (default: none, tone 1)")
    parser.add_argument("--path", help="camera path name (default: the first)")
    parser.add_argument("--time", type=float, default=0.0, help="seconds along the path")
    parser.add_argument("--view", help="camera of the rig (default: the first)")
    parser.add_argument("--capture", help="captured RGB image (default: synthesise one)")
    parser.add_argument("--scale", type=float, default=1.0, help="resolution factor")
    parser.add_argument("--out", required=True, help="output image (PNG)")
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from andon.cli import CommandError
    from andon.engine.bundle import load_bundle
    from andon.engine.demo import path_pose, view_poses
    from andon.engine.lighting import LightingState, load_lighting_state
    from andon.engine.reference import ReferenceRelighter, View

    bundle = load_bundle(args.scene)
    scene = bundle.scene
    if not scene.camera_paths:
        raise CommandError("the scene has no camera path to render from")
    path = scene.camera_path(args.path) if args.path else scene.camera_paths[0]
    rig = scene.rig(path.rig)
    names = [v.name for v in rig.views]
    index = names.index(args.view) if args.view in names else 0
    if args.view and args.view not in names:
        raise CommandError(f"unknown view {args.view!r} of rig {rig.name!r} (known: {names})")
    pose = view_poses(rig, path_pose(path, args.time))[index]
    intr = rig.views[index].intrinsics.to_intrinsics().scaled(args.scale)
    state = load_lighting_state(args.state) if args.state else LightingState()
    ref = ReferenceRelighter(bundle)
    started = time.monotonic()
    if args.capture:
        img = cv2.imread(args.capture, cv2.IMREAD_COLOR)
        if img is None:
            raise CommandError(f"{args.capture}: not a readable image")
        if img.shape[:2] != (intr.height, intr.width):
            raise CommandError(
                f"{args.capture}: expected {intr.width}x{intr.height}, "
                f"got {img.shape[1]}x{img.shape[0]}"
            )
        captured = np.ascontiguousarray(img[..., ::-1], dtype=np.uint8)
    else:
        captured = ref.capture(intr, pose)
    result = ref.relight_view(View(captured, intr, pose), state)
    if not cv2.imwrite(args.out, result.image[..., ::-1]):
        raise CommandError(f"{args.out}: cannot write the image")
    if args.json:
        print(
            json.dumps(
                {
                    "out": args.out,
                    "width": intr.width,
                    "height": intr.height,
                    "state_version": state.version,
                    "seconds": round(time.monotonic() - started, 3),
                }
            )
        )
    return 0
