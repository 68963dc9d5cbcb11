"""End to end on loopback: `andon serve` on the demo scene, and the HMD client with the
synthetic capture and the Fastrak simulator on a pseudo-terminal. Relit frames come back for
both eyes, in order, with the poses the tracker gave, and match the reference relighter."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from andon import protocol as p
from andon.client.capture import SyntheticSource
from andon.client.fastrak import FastrakConfig
from andon.client.fastrak_sim import FastrakSimulator
from andon.client.streaming import CallbackSink, RelitFrame, StreamClient
from andon.client.tracking import FastrakPoseSource, TrackerCalibration, TrackingError
from andon.engine.bundle import load_bundle
from andon.engine.demo import build_demo, path_pose, view_poses
from andon.engine.geometry import Pose
from andon.engine.lighting import parse_lighting_state
from andon.engine.reference import ReferenceRelighter, View

ROOT = Path(__file__).resolve().parents[1]
SCALE = 0.2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_demo(tmp_path_factory.mktemp("demo"), lightmap_resolution=96)


@pytest.fixture(scope="module")
def server(demo: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = _free_port()
    data = tmp_path_factory.mktemp("data")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "andon",
            "serve",
            "--scene",
            str(demo.parent),
            "--port",
            str(port),
            "--data-dir",
            str(data),
            "--renderer",
            "gl",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    try:
        while True:
            try:
                with urllib.request.urlopen(base + "/api/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
            assert time.monotonic() < deadline, "the service did not come up"
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stdout:
            proc.stdout.close()


def _wait_pose(source: FastrakPoseSource, camera: str) -> Pose:
    deadline = time.monotonic() + 10
    while True:
        try:
            return source.pose_at(time.monotonic(), camera)
        except TrackingError:
            assert time.monotonic() < deadline, "no pose from the simulated tracker"
            time.sleep(0.02)


def test_client_and_service_with_the_simulated_tracker(
    server: str, demo: Path, tmp_path: Path
) -> None:
    bundle = load_bundle(demo)
    scene = bundle.scene
    rig = scene.rig("hmd")
    wanted = view_poses(rig, path_pose(scene.camera_paths[0], 1.0))
    intr = [v.intrinsics.to_intrinsics().scaled(SCALE) for v in rig.views]
    ref = ReferenceRelighter(bundle)
    captures = tuple(ref.capture(i, w) for i, w in zip(intr, wanted, strict=True))

    still = ((10.0, -4.0, 8.0), (30.0, 10.0, 5.0))  # the headset holds still (in, deg)
    with FastrakSimulator(tmp_path / "tty", receivers=(1,), motion=lambda _s, _t: still) as sim:
        config = FastrakConfig(sim.port, settle_s=0.01, command_pause_s=0.0, reply_timeout_s=1.0)
        # first the sensor's pose as the tracker reports it, then the calibration that puts
        # each camera where the demo rig's eyes are: world_from_camera = S · sensor_from_camera
        identity = Pose.from_values([0, 0, 0], [1, 0, 0, 0])
        probe = TrackerCalibration(identity, {"left": identity})
        with FastrakPoseSource(config, probe) as src:
            sensor = _wait_pose(src, "left")
        to_camera = {
            name: Pose.from_matrix(np.linalg.inv(np.linalg.inv(sensor.matrix()) @ w.matrix()))
            for name, w in zip(("left", "right"), wanted, strict=True)
        }
        calibration = TrackerCalibration(identity, to_camera)
        got: list[RelitFrame] = []
        views = tuple(
            p.ViewSpec(n, i.fx, i.fy, i.cx, i.cy, i.width, i.height)
            for n, i in zip(("left", "right"), intr, strict=True)
        )
        with FastrakPoseSource(config, calibration) as poses:
            _wait_pose(poses, "left")
            source = SyntheticSource(lambda _t: captures, fps=15.0)
            hello = p.Hello(role="hmd", views=views, max_in_flight=2)
            client = StreamClient(
                server.replace("http", "ws") + "/ws/stream",
                source,
                poses,
                hello,
                CallbackSink(got.append),
                max_frames=6,
            )
            with source, client:
                assert client.wait(timeout=120), client.stats.last_error
    assert len(got) >= 6
    assert [f.seq for f in got] == sorted(f.seq for f in got)  # in order
    assert client.stats.errors == 0
    with urllib.request.urlopen(server + "/api/state", timeout=5) as r:
        doc = json.loads(r.read())
    state = parse_lighting_state(doc["state"], "GET /api/state")
    for frame in got[-2:]:
        assert frame.names == ("left", "right")
        for k in range(2):
            # the poses sent are the tracker's, turned into the rig's eyes by the calibration
            np.testing.assert_allclose(frame.poses[k].position, wanted[k].position, atol=1e-3)
            assert abs(float(frame.poses[k].quaternion @ wanted[k].quaternion)) > 1 - 1e-5
            # what the service saw is the capture through JPEG; relight that with the reference
            ok, buf = cv2.imencode(".jpg", captures[k][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            assert ok
            seen = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
            expected = ref.relight_view(View(seen, intr[k], frame.poses[k]), state).image
            diff = np.abs(frame.images[k].astype(int) - expected.astype(int))
            assert frame.images[k].shape == expected.shape
            # GL against the reference plus the reply's own JPEG (quality 90)
            assert diff.mean() < 3.0 and np.percentile(diff, 99) < 25, (diff.mean(), diff.max())


def test_client_reconnects_with_back_off_until_the_service_comes_up(
    demo: Path, tmp_path: Path
) -> None:
    from andon.client.tracking import StaticPoseSource

    port = _free_port()
    img = np.full((24, 32, 3), 80, np.uint8)
    views = (
        p.ViewSpec("left", 30, 30, 15.5, 11.5, 32, 24),
        p.ViewSpec("right", 30, 30, 15.5, 11.5, 32, 24),
    )
    pose = view_poses(
        load_bundle(demo).scene.rig("hmd"), path_pose(load_bundle(demo).scene.camera_paths[0], 1.0)
    )[0]
    got: list[RelitFrame] = []
    source = SyntheticSource(lambda _t: (img, img), fps=20.0)
    client = StreamClient(
        f"ws://127.0.0.1:{port}/ws/stream",
        source,
        StaticPoseSource(pose),
        p.Hello(role="hmd", views=views),
        CallbackSink(got.append),
        max_frames=3,
    )
    proc = None
    with source, client:
        deadline = time.monotonic() + 30
        while client.stats.reconnects < 3:  # 0.2 s, 0.4 s, 0.8 s apart
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert client.stats.relit == 0 and client.stats.last_error
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "andon",
                "serve",
                "--scene",
                str(demo.parent),
                "--port",
                str(port),
                "--data-dir",
                str(tmp_path / "data"),
                "--renderer",
                "gl",
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            assert client.wait(timeout=120), client.stats.last_error
        finally:
            proc.terminate()
            proc.wait(timeout=20)
    assert len(got) >= 3 and all(f.images[0].shape == (24, 32, 3) for f in got)
