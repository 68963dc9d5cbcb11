"""`andon client`: stream stereo frames with poses to the service and show what comes back."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", default="ws://127.0.0.1:8000/ws/stream", help="stream endpoint")
    parser.add_argument("--token", help="viewer token (or ANDON_VIEWER_TOKEN)")
    parser.add_argument("--rig", help="camera rig of the scene (default: the scene's first)")
    src = parser.add_argument_group("capture")
    src.add_argument(
        "--source",
        default="demo",
        choices=("demo", "cameras", "sbs", "video", "folder"),
        help="demo scene frames, two camera devices, one side-by-side device, two video files, "
        "two image folders",
    )
    src.add_argument("--left", help="left device index, video file or folder")
    src.add_argument("--right", help="right device index, video file or folder")
    src.add_argument("--scene", help="scene bundle for --source demo (default: build the demo)")
    src.add_argument("--scale", type=float, default=1.0, help="demo resolution factor")
    src.add_argument("--fps", type=float, default=30.0, help="capture rate of paced sources")
    src.add_argument("--calibration", help="OpenCV YAML stereo calibration: undistort frames")
    src.add_argument("--keep-all", action="store_true", help="keep all pixels when undistorting")
    trk = parser.add_argument_group("tracking")
    trk.add_argument(
        "--tracker",
        default="auto",
        choices=("auto", "static", "replay", "fastrak"),
        help="auto: the demo's camera path for --source demo, else static",
    )
    trk.add_argument("--tracker-port", help="Fastrak port URL (fastrak)")
    trk.add_argument("--replay", help="pose file (replay)")
    trk.add_argument("--tracker-calibration", help="TrackerCalibration JSON (fastrak)")
    out = parser.add_argument_group("output")
    out.add_argument("--display", type=int, default=None, help="show full screen on display N")
    out.add_argument("--record", help="record the relit frames to this video file")
    out.add_argument("--frames", type=int, help="stop after this many relit frames")
    out.add_argument("--in-flight", type=int, default=2, help="frames in flight (1–8)")
    out.add_argument("--jpeg-quality", type=int, default=90)
    out.add_argument("--json", action="store_true", help="print a JSON summary at the end")


def run(args: argparse.Namespace) -> int:
    from andon import protocol as p
    from andon.cli import CommandError
    from andon.client.streaming import CallbackSink, PygameSink, StreamClient, VideoSink

    token = args.token or os.environ.get("ANDON_VIEWER_TOKEN")
    source, poses, names, rig = _sources(args)
    hello = p.Hello(
        role="hmd",
        rig=rig if isinstance(rig, str) else None,
        views=() if isinstance(rig, str) else rig,
        codec=p.Codec(args.jpeg_quality),
        max_in_flight=args.in_flight,
        token=token,
    )
    sink: Any
    if args.record:
        sink = VideoSink(args.record, fps=args.fps)
    elif args.display is not None:
        sink = PygameSink(args.display)
    else:
        sink = CallbackSink(lambda _relit: None)
    client = StreamClient(
        args.url,
        source,
        poses,
        hello,
        sink,
        view_names=names,
        undistort=_undistorters(args),
        jpeg_quality=args.jpeg_quality,
        max_frames=args.frames,
    )
    started = time.monotonic()
    try:
        with source, client:
            while not client.wait(timeout=1.0):
                if not args.json:
                    print(client.stats.line(), file=sys.stderr)
    except KeyboardInterrupt:
        pass
    finally:
        sink.close()
    stats = client.stats
    if stats.relit == 0 and stats.last_error:
        raise CommandError(stats.last_error)
    if args.json:
        print(
            json.dumps(
                {
                    "relit": stats.relit,
                    "sent": stats.sent,
                    "dropped": stats.dropped,
                    "errors": stats.errors,
                    "reconnects": stats.reconnects,
                    "rtt_ms_p50": stats.latency(50),
                    "rtt_ms_p95": stats.latency(95),
                    "seconds": round(time.monotonic() - started, 2),
                    "last_error": stats.last_error,
                }
            )
        )
    return 0


def _sources(args: argparse.Namespace) -> tuple[Any, Any, tuple[str, ...], Any]:
    from andon.cli import CommandError
    from andon.client import capture as cap
    from andon.client import tracking

    if args.source == "demo":
        from pathlib import Path
        from tempfile import mkdtemp

        from andon.client.demo_source import DemoCaptures, DemoPoses
        from andon.engine.bundle import load_bundle
        from andon.engine.demo import build_demo
        from andon.progress import Progress

        scene = args.scene or build_demo(Path(mkdtemp(prefix="andon-demo-")))
        bundle = load_bundle(scene)
        with Progress("captures") as bar:
            captures = DemoCaptures(bundle, scale=args.scale, progress=bar.update)
        synthetic = cap.SyntheticSource(captures.render, fps=args.fps)
        poses: Any = DemoPoses(captures, lambda: synthetic.epoch)
        if args.scale == 1.0:
            return synthetic, poses, captures.names, args.rig or captures.rig.name
        # a scaled demo is not the scene's rig: send its views inline
        from andon import protocol as p

        views = tuple(
            p.ViewSpec(n, i.fx, i.fy, i.cx, i.cy, i.width, i.height)
            for n, i in zip(captures.names, captures.intrinsics, strict=True)
        )
        return synthetic, poses, captures.names, views
    names = ("left", "right")
    source: Any
    if args.source == "cameras":
        source = cap.StereoCapture(
            cap.CameraSource(int(args.left)), cap.CameraSource(int(args.right))
        )
    elif args.source == "sbs":
        source = cap.SideBySideSource(cap.CameraSource(int(args.left or 0)))
    elif args.source == "video":
        source = cap.StereoCapture(cap.VideoFileSource(args.left), cap.VideoFileSource(args.right))
    else:
        source = cap.StereoCapture(
            cap.ImageFolderSource(args.left, fps=args.fps),
            cap.ImageFolderSource(args.right, fps=args.fps),
        )
    if args.tracker == "replay":
        poses = tracking.ReplayPoseSource.from_file(args.replay)
    elif args.tracker == "fastrak":
        if not args.tracker_port or not args.tracker_calibration:
            raise CommandError("--tracker fastrak needs --tracker-port and --tracker-calibration")
        from andon.client.fastrak import FastrakConfig

        calib = tracking.TrackerCalibration.load(args.tracker_calibration)
        config = FastrakConfig(port=args.tracker_port, stations=(calib.station,))
        poses = tracking.FastrakPoseSource(config, calib)
    else:
        from andon.engine.geometry import Pose

        poses = tracking.StaticPoseSource(Pose.from_values([0, 0, 1.5], [1, 0, 0, 0]))
    if not args.rig:
        raise CommandError("--rig names the scene's camera rig for camera, video or folder input")
    return source, poses, names, args.rig


def _undistorters(args: argparse.Namespace) -> Any:
    if not args.calibration:
        return None
    from andon.client.calibration import StereoCalibration, Undistorter, load_calibration

    calib = load_calibration(args.calibration)
    cams = [calib.left, calib.right] if isinstance(calib, StereoCalibration) else [calib, calib]
    return [Undistorter(c, keep_all_pixels=args.keep_all).apply for c in cams]
