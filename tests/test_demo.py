"""The embedded demo scene: it builds from code, and the reference renders its camera path
with every light kind against a known ground truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from andon.engine.bundle import SceneBundle, load_bundle
from andon.engine.demo import build_demo, demo_state, path_pose, view_poses
from andon.engine.lighting import BakedLightState, LightingState
from andon.engine.reference import LAYER_CG, LAYER_SHELL, ReferenceRelighter, View

SCALE = 0.15


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> SceneBundle:
    return load_bundle(build_demo(tmp_path_factory.mktemp("demo"), lightmap_resolution=96))


def test_demo_bundle_has_what_the_issue_lists(demo: SceneBundle) -> None:
    scene = demo.scene
    assert {m.id for m in scene.materials} >= {"tatami", "plaster", "shoji", "wood"}
    assert {o.id for o in scene.cg_objects} == {"lantern", "ball"}
    assert [b.id for b in scene.baked_lights] == ["lantern"]
    rig = scene.rig("hmd")
    assert [(v.intrinsics.width, v.intrinsics.height) for v in rig.views] == [(640, 480)] * 2
    baseline = np.subtract(rig.views[1].offset.position, rig.views[0].offset.position)
    assert np.linalg.norm(baseline) == pytest.approx(0.064)
    path = scene.camera_paths[0]
    assert path.keys[-1].time - path.keys[0].time >= 3.0
    kinds = {light.kind for light in demo_state().lights}
    assert kinds == {"point", "spot", "emitter"}
    assert any(light.ies for light in demo_state().lights)
    assert demo.lightmaps["lantern"][0][1].max() > 0
    assert demo.report == []


def _views(ref: ReferenceRelighter, demo: SceneBundle, t: float) -> list[View]:
    rig = demo.scene.rig("hmd")
    poses = view_poses(rig, path_pose(demo.scene.camera_paths[0], t))
    views = []
    for cam, pose in zip(rig.views, poses, strict=True):
        intr = cam.intrinsics.to_intrinsics().scaled(SCALE)
        views.append(View(ref.capture(intr, pose), intr, pose))
    return views


def test_reference_renders_the_camera_path_with_every_light_kind(demo: SceneBundle) -> None:
    ref = ReferenceRelighter(demo)
    per_light: dict[str, float] = {}
    shell_seen = glare_seen = cg_seen = 0
    errors = []
    for t in (0.0, 1.0, 2.0, 3.0, 4.0):
        state = demo_state(t)
        views = _views(ref, demo, t)
        for view, out in zip(views, ref.relight(views, state), strict=True):
            assert np.all(np.isfinite(out.codes))
            assert out.codes.min() >= 0 and out.codes.max() <= 255
            shell_seen += int((out.gbuffer.layer == LAYER_SHELL).sum())
            cg_seen += int((out.gbuffer.layer == LAYER_CG).sum())
            glare_seen += int(out.glare.sum() > 0)
            origin = np.asarray(view.pose.position)
            gb, casters = ref.gbuffer(view.intrinsics, view.pose, state)
            off = {"lantern": BakedLightState(scale=0.0)}
            for light in state.lights:
                solo = LightingState(lights=(light,), baked=off)
                key = light.kind + (":ies" if light.ies else "")
                peak = float(ref.delta_e(gb, solo, origin, casters).max())
                per_light[key] = per_light.get(key, 0.0) + peak
            baked = LightingState(baked={"lantern": BakedLightState(scale=1.0)})
            per_light["baked"] = per_light.get("baked", 0.0) + float(
                ref.delta_e(gb, baked, origin, casters).max()
            )
            truth = ref.ground_truth(view.intrinsics, view.pose, state)
            errors.append(np.abs(out.codes - truth.codes).mean())
    assert set(per_light) == {"emitter", "spot", "point:ies", "baked"}
    assert all(v > 1.0 for v in per_light.values()), per_light  # each adds over 1 lux
    assert shell_seen > 0 and glare_seen > 0 and cg_seen > 0
    # captures are 8-bit: relit against ground truth within one code value on average
    assert float(np.mean(errors)) < 1.0


def test_andon_demo_command_writes_frames_and_reports_json(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "andon",
            "demo",
            "--offline",
            "--out",
            str(tmp_path / "out"),
            "--scale",
            "0.1",
            "--fps",
            "0.5",
            "--json",
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["frames"] == 3 and summary["views_per_frame"] == 2
    assert summary["resolution"] == [64, 48]
    assert 0.0 <= summary["mean_abs_error_vs_truth"] < 2.0
    frames = sorted(p.name for p in (tmp_path / "out" / "frames").iterdir())
    assert len(frames) == 3 * 2 * 2
    assert "000_left_captured.jpg" in frames and "002_right_relit.png" in frames


def test_andon_demo_bake_replaces_the_direct_lantern_with_radiance_light(tmp_path: Path) -> None:
    """`--bake draft` bakes the lantern with inter-reflections: in this bright room that adds
    more than half again to the direct light the demo computes itself (docs/baking.md)."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    args = ["--offline", "--out", str(out), "--scale", "0.1", "--fps", "0.5", "--json"]
    result = subprocess.run(
        [sys.executable, "-m", "andon", "demo", *args, "--bake", "draft"],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    assert 0.0 <= json.loads(result.stdout)["mean_abs_error_vs_truth"] < 2.0
    baked = np.load(out / "scene" / "lantern.npy").astype(np.float64)
    direct = np.load(build_demo(tmp_path / "direct").parent / "lantern.npy").astype(np.float64)
    assert baked.shape == direct.shape
    assert baked.mean() > 1.5 * direct.mean()
    assert (out / "scene" / "bake" / "radiance" / "bake.sh").is_file()


def test_andon_demo_rejects_bad_arguments(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "andon",
            "demo",
            "--offline",
            "--out",
            str(tmp_path),
            "--scale",
            "3",
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "--scale must lie in [0.05, 1], got 3.0" in result.stderr


def test_live_demo_serves_and_streams_the_simulated_hmd(tmp_path: Path) -> None:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "andon",
            "demo",
            "--out",
            str(tmp_path / "live"),
            "--scale",
            "0.15",
            "--frames",
            "4",
            "--port",
            str(port),
            "--json",
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["mode"] == "live" and summary["relit"] >= 4 and summary["errors"] == 0
    assert summary["operator_page"] == f"http://127.0.0.1:{port}/"
    assert (tmp_path / "live" / "relit.avi").stat().st_size > 0
