"""`andon demo`: the service on the embedded demo scene with a simulated HMD streaming.

Live (the default): builds the demo scene, starts `andon serve` on it, and runs the HMD
client with synthetic captured stereo frames and the camera path's poses against it,
printing the operator page's address and the client's statistics; the relit stream is
recorded to a video. Open the page to edit the lights while it runs.

`--offline`: no service; for each frame of the path the demo synthesises the captured pair
(the room under its own real lights, through the materials' illuminance–RGB models and
JPEG, as a camera would send it), relights it (GL engine or float64 reference) under the
demo's lighting state (the fairy moves), and compares it with the ground truth rendered
from the exact real illuminance.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="andon-demo", help="output folder (default: %(default)s)")
    parser.add_argument(
        "--offline", action="store_true", help="render the path to files, no service"
    )
    parser.add_argument("--port", type=int, default=8000, help="service port (live)")
    parser.add_argument("--frames", type=int, help="stop after this many relit frames (live)")
    parser.add_argument(
        "--fps", type=float, default=2.0, help="offline: frames per second of the path"
    )
    parser.add_argument(
        "--capture-fps", type=float, default=30.0, help="live: the simulated cameras' rate"
    )
    parser.add_argument("--scale", type=float, default=1.0, help="resolution factor (0.05–1)")
    parser.add_argument("--jpeg-quality", type=int, default=90, help="capture JPEG quality")
    parser.add_argument(
        "--renderer",
        choices=("auto", "gl", "reference"),
        default="auto",
        help="relight with the GL engine, the float64 reference, or GL when available",
    )
    parser.add_argument(
        "--bake",
        choices=("draft", "medium", "high"),
        help="bake the lantern with Radiance (inter-reflections included) at this quality "
        "instead of the direct-only lightmap the demo computes at once",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def _build(out: Path, quality: str | None) -> Path:
    """The demo scene in `out/scene`, its lantern baked with Radiance when `quality` is given."""
    from andon.engine.demo import build_demo
    from andon.progress import Progress

    with Progress("build scene") as bar:
        scene_path = build_demo(out / "scene", progress=bar.update)
    if quality is not None:
        from andon.engine.bake.lightmap_bake import PRESETS, bake_scene

        bake_scene(scene_path, settings=PRESETS[quality])
    return scene_path


def run(args: argparse.Namespace) -> int:
    return run_offline(args) if args.offline else run_live(args)


def run_live(args: argparse.Namespace) -> int:
    """The service plus a simulated HMD client, until Ctrl-C or `--frames`."""
    import os
    import subprocess
    import sys
    import time
    import urllib.request

    from andon import protocol as p
    from andon.cli import CommandError
    from andon.client.capture import SyntheticSource
    from andon.client.demo_source import DemoCaptures, DemoPoses
    from andon.client.streaming import StreamClient, VideoSink
    from andon.engine.bundle import load_bundle
    from andon.progress import Progress

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene_path = _build(out, args.bake)
    bundle = load_bundle(scene_path)
    with Progress("captures") as bar:
        captures = DemoCaptures(bundle, keyframes=8, scale=args.scale, progress=bar.update)
    base = f"http://127.0.0.1:{args.port}"
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "andon",
            "serve",
            "--scene",
            str(scene_path.parent),
            "--port",
            str(args.port),
            "--data-dir",
            str(out / "data"),
            "--renderer",
            args.renderer,
            "--log-level",
            "warning",
        ],
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stdout=sys.stderr,  # stdout carries only the demo's own report (--json)
    )
    started = time.monotonic()
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(base + "/api/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if server.poll() is not None:
                raise CommandError(f"the service exited with code {server.returncode}")
            if time.monotonic() > deadline:
                raise CommandError("the service did not answer /api/health within 120 s")
            time.sleep(0.2)
        if not args.json:
            print(f"operator page: {base}/   (Ctrl-C stops the demo)", flush=True)
        source = SyntheticSource(captures.render, fps=args.capture_fps)
        poses = DemoPoses(captures, lambda: source.epoch)
        views = tuple(
            p.ViewSpec(n, i.fx, i.fy, i.cx, i.cy, i.width, i.height)
            for n, i in zip(captures.names, captures.intrinsics, strict=True)
        )
        hello = p.Hello(role="hmd", views=views, codec=p.Codec(args.jpeg_quality))
        sink = VideoSink(str(out / "relit.avi"), fps=source.fps)
        client = StreamClient(
            base.replace("http", "ws") + "/ws/stream",
            source,
            poses,
            hello,
            sink,
            view_names=captures.names,
            jpeg_quality=args.jpeg_quality,
            max_frames=args.frames,
        )
        try:
            with source, client:
                while not client.wait(timeout=1.0):
                    if not args.json:
                        print(client.stats.line(), file=sys.stderr, flush=True)
        except KeyboardInterrupt:
            pass
        finally:
            sink.close()
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    stats = client.stats
    summary = {
        "mode": "live",
        "operator_page": base + "/",
        "relit": stats.relit,
        "sent": stats.sent,
        "dropped": stats.dropped,
        "errors": stats.errors,
        "fps": stats.fps(),
        "rtt_ms_p50": stats.latency(50),
        "rtt_ms_p95": stats.latency(95),
        "video": str(out / "relit.avi"),
        "seconds": round(time.monotonic() - started, 2),
    }
    if stats.relit == 0:
        raise CommandError(f"no relit frame came back: {stats.last_error}")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"relit {stats.relit} stereo frames; recorded to {summary['video']}")
    return 0


def run_offline(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from andon.cli import CommandError
    from andon.engine.bundle import load_bundle
    from andon.engine.demo import demo_state, path_pose, view_poses
    from andon.engine.reference import ReferenceRelighter, View
    from andon.engine.renderer import open_renderer
    from andon.progress import Progress

    if not 0.05 <= args.scale <= 1.0:
        raise CommandError(f"--scale must lie in [0.05, 1], got {args.scale}")
    if not 0.0 < args.fps <= 60.0:
        raise CommandError(f"--fps must lie in (0, 60], got {args.fps}")
    if not 1 <= args.jpeg_quality <= 100:
        raise CommandError(f"--jpeg-quality must lie in [1, 100], got {args.jpeg_quality}")
    out = Path(args.out)
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    scene_path = _build(out, args.bake)
    bundle = load_bundle(scene_path)
    scene = bundle.scene
    path = scene.camera_paths[0]
    rig = scene.rig(path.rig)
    ref = ReferenceRelighter(bundle)
    renderer = open_renderer(bundle, args.renderer)
    duration = path.keys[-1].time
    times = [i / args.fps for i in range(int(duration * args.fps) + 1)]
    errors = []
    with Progress("relight", len(times) * len(rig.views)) as bar:
        for i, t in enumerate(times):
            state = demo_state(t, version=i)
            poses = view_poses(rig, path_pose(path, t))
            views = []
            for cam, pose in zip(rig.views, poses, strict=True):
                intr = cam.intrinsics.to_intrinsics().scaled(args.scale)
                captured = ref.capture(intr, pose)
                ok, jpeg = cv2.imencode(
                    ".jpg",
                    cv2.cvtColor(captured, cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, args.jpeg_quality],
                )
                if not ok:
                    raise CommandError("JPEG encoding failed")
                (frames_dir / f"{i:03d}_{cam.name}_captured.jpg").write_bytes(jpeg.tobytes())
                decoded = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
                if decoded is None:
                    raise CommandError("JPEG decoding failed")
                rgb = np.asarray(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB), dtype=np.uint8)
                views.append(View(rgb, intr, pose))
            relit = renderer.relight(views, state)
            for cam, view, image in zip(rig.views, views, relit, strict=True):
                truth = ref.ground_truth(view.intrinsics, view.pose, state)
                errors.append(float(np.abs(image.astype(np.float64) - truth.codes).mean()))
                relit_png = frames_dir / f"{i:03d}_{cam.name}_relit.png"
                cv2.imwrite(str(relit_png), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
                bar.advance()
    renderer.close()
    summary = {
        "scene": str(scene_path),
        "frames": len(times),
        "views_per_frame": len(rig.views),
        "resolution": [
            rig.views[0].intrinsics.to_intrinsics().scaled(args.scale).width,
            rig.views[0].intrinsics.to_intrinsics().scaled(args.scale).height,
        ],
        "renderer": renderer.name,
        "mean_abs_error_vs_truth": float(np.mean(errors)),
        "max_view_mean_abs_error_vs_truth": float(np.max(errors)),
        "seconds": round(time.monotonic() - started, 2),
        "output": str(frames_dir),
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"relit {summary['frames']} stereo frames of {scene.name!r} into {frames_dir}")
        print(
            f"mean |relit − ground truth| = {summary['mean_abs_error_vs_truth']:.2f} code values "
            f"(JPEG q{args.jpeg_quality} and 8-bit capture), {summary['seconds']} s"
        )
    return 0
