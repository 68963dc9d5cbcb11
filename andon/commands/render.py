"""`andon render`: one view of a scene bundle with the float64 reference relighter."""

from __future__ import annotations

import argparse
import json
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from andon.engine.geometry import Intrinsics, Pose
    from andon.engine.scene import Scene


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


def camera_view(
    scene: Scene, path_name: str | None, seconds: float, view: str | None, scale: float
) -> tuple[Pose, Intrinsics]:
    """Pose and intrinsics (scaled by `scale`) of the rig camera `view` (default: the first)
    `seconds` along the camera path `path_name` (default: the first).

    Raises CommandError when the scene has no camera path or the rig no such view.
    """
    from andon.cli import CommandError
    from andon.engine.demo import path_pose, view_poses

    if not scene.camera_paths:
        raise CommandError("the scene has no camera path to render from")
    path = scene.camera_path(path_name) if path_name else scene.camera_paths[0]
    rig = scene.rig(path.rig)
    names = [v.name for v in rig.views]
    if view and view not in names:
        raise CommandError(f"unknown view {view!r} of rig {rig.name!r} (known: {names})")
    index = names.index(view) if view else 0
    pose = view_poses(rig, path_pose(path, seconds))[index]
    return pose, rig.views[index].intrinsics.to_intrinsics().scaled(scale)


def read_capture(path: str, intr: Intrinsics) -> NDArray[np.uint8]:
    """The captured image at `path` as (h, w, 3) RGB, checked to be `intr`'s size.

    Raises CommandError when it is unreadable or of another size.
    """
    import cv2
    import numpy as np

    from andon.cli import CommandError

    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise CommandError(f"{path}: not a readable image")
    if img.shape[:2] != (intr.height, intr.width):
        raise CommandError(
            f"{path}: expected {intr.width}x{intr.height}, got {img.shape[1]}x{img.shape[0]}"
        )
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def run(args: argparse.Namespace) -> int:
    import cv2

    from andon.cli import CommandError
    from andon.engine.bundle import load_bundle
    from andon.engine.lighting import LightingState, load_lighting_state
    from andon.engine.reference import ReferenceRelighter, View

    bundle = load_bundle(args.scene)
    pose, intr = camera_view(bundle.scene, args.path, args.time, args.view, args.scale)
    state = load_lighting_state(args.state) if args.state else LightingState()
    ref = ReferenceRelighter(bundle)
    started = time.monotonic()
    if args.capture:
        captured = read_capture(args.capture, intr)
    else:
        captured = ref.capture(intr, pose)
    result = ref.relight_view(View(captured, intr, pose), state)
    if not cv2.imwrite(args.out, cv2.cvtColor(result.image, cv2.COLOR_RGB2BGR)):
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
