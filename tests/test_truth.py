"""Ground-truth mode: Radiance renders of a view beside the real-time result."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from andon.engine.bake import accuracy
from andon.engine.bake.lightmap_bake import BakeSettings, bake_scene
from andon.engine.bake.truth import psnr, render_truth, write_truth
from andon.engine.bundle import load_bundle
from andon.engine.demo import downlight_ies
from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics, look_at
from andon.engine.lighting import (
    BakedLightState,
    Emitter,
    LightingState,
    PointLight,
    SpotLight,
)
from andon.engine.meshes import write_ply
from andon.engine.reference import LAYER_CG, LAYER_SHELL, LAYER_SURFACE

INTR = Intrinsics(72.0, 72.0, 47.5, 35.5, 96, 72)
POSE = look_at((0.0, -2.2, 1.8), (0.0, 0.0, 0.2))
DIRECT = BakeSettings(ab=0)


def _room(folder: Path, reflectance: float, real: bool = True, walls: bool = False) -> Path:
    """A floor (and, with `walls`, a closed 3 m room around it) of one diffuse material
    with a linear response, a CG ball, an IES file and a real ceiling light."""
    scene = accuracy.floor_scene(folder, 3.0, reflectance=reflectance)
    doc = json.loads(scene.read_text())
    doc.pop("lightmap_uv")
    for m in doc["materials"]:
        ch = {"kind": "linear", "gain": 1.5, "offset": 0.0}
        m["response"] = {"r": ch, "g": ch, "b": ch}
    if walls:
        v, f = accuracy._box((-1.5, -1.5, 0.0), (1.5, 1.5, 2.5))
        write_ply(folder / "walls.ply", v, f[:, ::-1])  # faces into the room
        doc["surface"].append({"mesh": "walls.ply", "material": "m"})
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.15)
    write_ply(folder / "ball.ply", np.asarray(ball.vertices), np.asarray(ball.faces))
    doc["cg_objects"] = [
        {
            "id": "ball",
            "mesh": "ball.ply",
            "material": "m",
            "placement": {"position": [0.4, 0.3, 0.15]},
        }
    ]
    doc["cg_real_illuminance"] = [30.0, 30.0, 30.0]
    if real:
        doc["real_lighting"] = {
            "lights": [
                {"kind": "point", "id": "ceiling", "position": [0, 0, 2.4], "intensity": 200.0}
            ],
            "ambient": [10.0, 10.0, 10.0],
        }
    (folder / "down.ies").write_text(downlight_ies(300.0), newline="")
    scene.write_text(json.dumps(doc))
    return scene


def _state() -> LightingState:
    return LightingState(
        lights=(
            PointLight(
                id="p", position=(-0.4, 0.2, 1.0), intensity=40.0, radius=0.01, color=(1, 0.8, 0.5)
            ),
            SpotLight(
                id="s",
                position=(0.6, -0.6, 1.4),
                direction=(-0.4, 0.5, -1.0),
                intensity=120.0,
                radius=0.01,
                inner_angle=15.0,
                outer_angle=30.0,
            ),
            PointLight(
                id="ies",
                position=(0.0, 0.5, 1.6),
                direction=(0.2, 0.0, -1.0),
                intensity=None,
                ies="down.ies",
                radius=0.01,
            ),
        ),
        tone=(0.5, 0.5, 0.5),
    )


def test_truth_equals_the_real_time_result_when_nothing_reflects(tmp_path: Path) -> None:
    bundle = load_bundle(_room(tmp_path / "black", reflectance=0.0))
    result = render_truth(
        bundle, _state(), INTR, POSE, tmp_path / "rad", settings=DIRECT, processes=1
    )
    s = result.summary
    # no inter-reflection to miss: the real-time light equals Radiance's within 1 %
    d = s["delta_e_surface"]
    assert d["pixels"] > 1000 and abs(d["median_relative_error"]) < 0.002
    assert d["p95_abs_relative_error"] < 0.01
    surf = s["layers"]["surface"]
    assert surf["within_1"] > 0.99 and surf["psnr_db"] > 40.0
    assert s["layers"]["cg"]["pixels"] > 20  # the ball is in view
    assert result.truth.dtype == np.uint8 and result.truth.shape == (72, 96, 3)
    assert 0.0 <= s["within_1"] <= s["within_3"] <= 1.0
    assert s["psnr_db"] == pytest.approx(psnr(result.truth, result.realtime), abs=1e-3)
    files = write_truth(result, tmp_path / "out")
    for key in ("truth", "realtime", "error", "compare", "summary"):
        assert Path(files[key]).is_file()
    assert json.loads(Path(files["summary"]).read_text())["within_3"] == s["within_3"]
    assert (tmp_path / "rad" / "truth.sh").read_text().count("rtrace -h -I") >= 2


def test_truth_shows_the_inter_reflection_real_time_lights_miss(tmp_path: Path) -> None:
    bundle = load_bundle(_room(tmp_path / "white", reflectance=0.8, walls=True))
    gi = BakeSettings(ab=2, ad=128, as_=32, aa=0.2, ar=32, lw=2e-3)
    result = render_truth(bundle, _state(), INTR, POSE, tmp_path / "rad", settings=gi)
    d = result.summary["delta_e_surface"]
    # the bright room adds a lot of reflected light the real-time path leaves out
    assert d["median_relative_error"] < -0.2
    assert result.summary["within_3"] < 0.9


def test_an_emitter_shell_and_the_cg_estimate_match_the_real_time_model(tmp_path: Path) -> None:
    bundle = load_bundle(_room(tmp_path / "shell", reflectance=0.0))
    state = LightingState(
        lights=(
            Emitter(
                id="fairy",
                position=(-0.3, 0.0, 0.5),
                intensity=5.0,
                radius=0.01,
                transparency=0.6,
                shell_radius=0.12,
                shell_material="m",
            ),
        )
    )
    result = render_truth(
        bundle, state, INTR, POSE, tmp_path / "rad", settings=DIRECT, cg_real="estimate"
    )
    layers = result.summary["layers"]
    assert layers["shell"]["pixels"] > 10
    assert layers["shell"]["within_3"] > 0.95 and layers["cg"]["within_3"] > 0.95
    shell = result.layer == LAYER_SHELL
    assert result.e_virtual[shell].min() > 0.0  # lit from inside
    # with Radiance's real light on the ball instead, the ball changes (the estimate is 30 lux)
    other = render_truth(bundle, state, INTR, POSE, tmp_path / "rad2", settings=DIRECT)
    cg = result.layer == LAYER_CG
    assert np.abs(other.e_real[cg] - result.e_real[cg]).max() > 1.0


def test_truth_of_a_baked_light_agrees_with_its_lightmap(tmp_path: Path) -> None:
    lamp = (
        np.array([[-0.15, -0.15, 0.9], [-0.15, 0.15, 0.9], [0.15, 0.15, 0.9], [0.15, -0.15, 0.9]]),
        np.array([[0, 1, 2], [0, 2, 3]]),
    )
    scene = accuracy.floor_scene(tmp_path / "baked", 3.0, lamp=lamp, luminance=600.0)
    doc = json.loads(scene.read_text())
    doc["real_lighting"] = {"lights": [], "ambient": [20.0, 20.0, 20.0]}
    scene.write_text(json.dumps(doc))
    bake_scene(scene, settings=DIRECT, resolution=48, processes=1, progress=False)
    bundle = load_bundle(scene)
    state = LightingState(baked={"lamp": BakedLightState(scale=2.0, color=(1.0, 0.7, 0.4))})
    result = render_truth(bundle, state, INTR, POSE, tmp_path / "rad", settings=DIRECT)
    surf = result.layer == LAYER_SURFACE
    g_true = result.e_virtual[surf][:, 0]
    g_rt = result.delta_e[surf][:, 0]
    lit = g_true > 0.2 * g_true.max()
    assert lit.sum() > 200
    # the lightmap (48² texels, bilinear) against per-pixel Radiance: within 2 % mostly
    assert np.median(np.abs(g_rt[lit] / g_true[lit] - 1.0)) < 0.02
    ratio = result.e_virtual[surf][lit] / result.e_virtual[surf][lit][:, :1]
    np.testing.assert_allclose(ratio, np.broadcast_to([1.0, 0.7, 0.4], ratio.shape), rtol=1e-6)
    assert result.summary["layers"]["surface"]["within_3"] > 0.95


def test_truth_needs_real_lighting_or_a_capture(tmp_path: Path) -> None:
    bundle = load_bundle(_room(tmp_path / "noreal", reflectance=0.5, real=False))
    with pytest.raises(InputError, match="no `real_lighting`"):
        render_truth(bundle, _state(), INTR, POSE, tmp_path / "rad", settings=DIRECT)
    with pytest.raises(InputError, match="expected a 96x72 RGB capture"):
        render_truth(
            bundle, _state(), INTR, POSE, tmp_path / "rad", capture=np.zeros((4, 4, 3), np.uint8)
        )
    capture = np.full((72, 96, 3), 60, dtype=np.uint8)
    result = render_truth(
        bundle, _state(), INTR, POSE, tmp_path / "rad", settings=DIRECT, capture=capture
    )
    assert result.summary["capture"] == "given"
    assert np.array_equal(result.capture, capture)
    # the real light is read back from the capture on both sides: f⁻¹(60) = 40 lux
    surf = result.layer == LAYER_SURFACE
    np.testing.assert_allclose(result.e_real[surf], 40.0)
    with pytest.raises(InputError, match="unknown baked light"):
        render_truth(
            bundle,
            LightingState(baked={"x": BakedLightState()}),
            INTR,
            POSE,
            tmp_path / "rad",
            capture=capture,
        )


def test_andon_truth_writes_the_comparison(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene = _room(tmp_path / "cli", reflectance=0.3)
    doc = json.loads(scene.read_text())
    intr = {"fx": 480.0, "fy": 480.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}
    doc["rigs"] = [{"name": "cam", "views": [{"name": "c", "intrinsics": intr}]}]
    doc["camera_paths"] = [
        {
            "name": "still",
            "rig": "cam",
            "keys": [
                {"time": 0.0, "position": list(POSE.position), "quaternion": list(POSE.quaternion)}
            ],
        }
    ]
    scene.write_text(json.dumps(doc))
    state = tmp_path / "state.json"
    state.write_text(_state().model_dump_json())
    from andon.commands import truth

    parser = argparse.ArgumentParser()
    truth.configure(parser)
    args = parser.parse_args(
        [str(scene), "--state", str(state), "--out", str(tmp_path / "out")]
        + ["--scale", "0.05", "--ab", "1", "--ad", "64", "--as", "0", "--json"]
    )
    assert truth.run(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["width"], out["height"]) == (32, 24)
    assert out["settings"]["ab"] == 1 and out["renderer"] == "reference"
    assert 0.0 <= out["within_1"] <= out["within_3"] <= 1.0
    assert Path(out["files"]["compare"]).is_file()
    args = parser.parse_args([str(scene), "--out", str(tmp_path / "o2"), "--view", "nope"])
    from andon.cli import CommandError

    with pytest.raises(CommandError, match="unknown view 'nope'"):
        truth.run(args)
