"""The Radiance bake: conversions, accuracy against closed forms and the reference, the
lightmap files, resume after an interruption, keyframes, errors, and `andon bake`."""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from andon.engine.bake import accuracy
from andon.engine.bake.keyframes import KeyframeSpec, parse_keyframes, stored_keyframes_path
from andon.engine.bake.lightmap_bake import (
    PRESETS,
    BakeSettings,
    JobResult,
    bake_scene,
    bundle_samples,
    grey_lux,
    load_geometry,
    rtrace_irradiance,
)
from andon.engine.bake.radiance import (
    RadianceError,
    RadianceWriter,
    emission_rgb,
    emitter_polygons,
    euler_xyz,
    luminance,
    radiance_tool,
    run_radiance,
    source_luminance,
)
from andon.engine.bundle import load_bundle
from andon.engine.demo import build_demo, downlight_ies
from andon.engine.errors import InputError
from andon.engine.geometry import quaternion_to_matrix
from andon.engine.lighting import BakedLightState, LightingState
from andon.engine.meshes import write_ply
from andon.engine.reference import LAYER_SURFACE, ReferenceRelighter
from andon.engine.scene import AreaLight, load_scene

DIRECT = BakeSettings(ab=0)


def lamp(centre: tuple[float, float, float], side: float) -> tuple[np.ndarray, np.ndarray]:
    """A horizontal square emitter facing down."""
    cx, cy, cz = centre
    h = side / 2
    v = np.array(
        [[cx - h, cy - h, cz], [cx - h, cy + h, cz], [cx + h, cy + h, cz], [cx + h, cy - h, cz]]
    )
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def two_lamp_scene(folder: Path, offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Path:
    """A 2 m floor with two baked square lamps (1000 and 400 cd/m²), shifted by `offset`."""
    scene = accuracy.floor_scene(folder, 2.0, lamp=lamp((0.3, 0.0, 0.8), 0.2))
    doc = json.loads(scene.read_text())
    write_ply(folder / "lamp2.ply", *lamp((-0.4, 0.3, 0.6), 0.1))
    doc["baked_lights"].append(
        {"id": "lamp2", "lightmap": "maps/lamp2.npy", "source": {"mesh": "lamp2.ply", "flux": 5.0}}
    )
    scene.write_text(json.dumps(doc))
    if any(offset):
        for name in ("floor.ply", "lamp.ply", "lamp2.ply"):
            from andon.engine.meshes import load_mesh

            m = load_mesh(folder / name)
            write_ply(folder / name, m.vertices + np.asarray(offset), m.faces)
    return scene


# ---------------------------------------------------------------- conversions


def test_radiance_rgb_converts_to_lux_with_179_and_its_luminance_weights() -> None:
    assert float(luminance([1.0, 1.0, 1.0])) == pytest.approx(179.0, rel=1e-9)
    assert float(luminance([1.0, 0.0, 0.0])) == pytest.approx(179.0 * 0.265074126)
    assert float(luminance([0.0, 1.0, 0.0])) == pytest.approx(179.0 * 0.670114631)
    # a light of 179 cd/m² and colour c is written with radiance c W/(sr·m²)
    assert emission_rgb(179.0, (1.0, 0.5, 0.25)) == pytest.approx((1.0, 0.5, 0.25))


def test_flux_of_a_lambertian_emitter_gives_luminance_flux_over_pi_area() -> None:
    src = AreaLight(mesh="x.ply", flux=100.0)
    assert source_luminance(src, 0.5) == pytest.approx(100.0 / (math.pi * 0.5))
    assert source_luminance(AreaLight(mesh="x.ply", luminance=42.0), 0.5) == 42.0
    with pytest.raises(InputError, match="area > 0"):
        source_luminance(src, 0.0)


def test_emitter_triangles_are_joined_into_convex_quads() -> None:
    v, f = lamp((0.0, 0.0, 1.0), 0.2)
    (quad,) = emitter_polygons(v, f)
    assert quad in ([0, 1, 2, 3], [1, 2, 3, 0], [2, 3, 0, 1], [3, 0, 1, 2])  # same cycle
    bent = v.copy()
    bent[3, 2] = 1.05  # not coplanar: stays two triangles
    assert len(emitter_polygons(bent, f)) == 2


@pytest.mark.parametrize(
    "q",
    [
        (1.0, 0.0, 0.0, 0.0),
        (0.8, 0.2, -0.3, 0.47),
        (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0),  # 90° about y: gimbal lock
    ],
)
def test_xform_euler_angles_rebuild_the_rotation(q: tuple[float, float, float, float]) -> None:
    r = quaternion_to_matrix(q)
    a, b, c = np.radians(euler_xyz(r))
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    assert np.abs(rz @ ry @ rx - r).max() < 1e-12


# ---------------------------------------------------------------- accuracy


def test_direct_light_of_a_sphere_matches_the_closed_form_per_texel(tmp_path: Path) -> None:
    result = accuracy.sphere_closed_form(tmp_path, resolution=32)
    assert result["texels"] == 32 * 32
    assert result["max_relative_error"] < 0.01


def test_reference_point_spot_and_ies_lights_match_rtrace_where_unshadowed(
    tmp_path: Path,
) -> None:
    ies = tmp_path / "down.ies"
    ies.write_text(downlight_ies(), newline="")
    result = accuracy.point_light_agreement(tmp_path, resolution=32, ies=ies)
    assert set(result["lights"]) == {"point", "spot", "ies"}
    for lid, r in result["lights"].items():
        assert r["texels"] > 100, lid
        assert r["max_relative_error"] < 0.01, (lid, r)


def test_square_lamp_bake_matches_a_numerical_integral(tmp_path: Path) -> None:
    v, f = lamp((0.0, 0.0, 0.5), 0.4)
    scene = accuracy.floor_scene(tmp_path / "b", 2.0, lamp=(v, f), luminance=800.0)
    report = bake_scene(scene, settings=DIRECT, resolution=24, processes=1, progress=False)
    assert report.atlas_created and report.results[0].texels == 24 * 24
    bundle = load_bundle(scene)
    samples = bundle_samples(bundle, 24, 24)
    got = grey_lux(samples.values_at(bundle.lightmaps["lamp"][0][1]))
    # E = Σ L cosθe cosθr dA / d² over a 200 × 200 grid on the lamp (facing down)
    g = (np.arange(200) + 0.5) / 200 * 0.4 - 0.2
    gx, gy = np.meshgrid(g, g)
    src = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 0.5)], axis=-1)
    dA = (0.4 / 200) ** 2
    exact = np.zeros(samples.count)
    for chunk in np.array_split(np.arange(samples.count), 8):
        d = src[None] - samples.points[chunk, None]
        d2 = np.einsum("kij,kij->ki", d, d)
        cos_r = d[..., 2] / np.sqrt(d2)
        exact[chunk] = (800.0 * dA * cos_r * cos_r / d2).sum(axis=1)
    rel = np.abs(got / exact - 1.0)
    assert rel.max() < 0.01, rel.max()


def test_coloured_light_and_coloured_walls_keep_rgb(tmp_path: Path) -> None:
    scene = accuracy.floor_scene(tmp_path / "c", 2.0, lamp=lamp((0.0, 0.0, 0.8), 0.2))
    doc = json.loads(scene.read_text())
    doc["baked_lights"][0]["source"]["color"] = [1.0, 0.5, 0.25]
    scene.write_text(json.dumps(doc))
    bake_scene(scene, settings=DIRECT, resolution=16, processes=1, progress=False)
    lm = np.load(scene.parent / "lamp.npy").astype(np.float64)
    lit = lm[..., 0] > 1.0
    assert np.abs(lm[lit, 1] / lm[lit, 0] - 0.5).max() < 2e-3  # float16 storage
    assert np.abs(lm[lit, 2] / lm[lit, 0] - 0.25).max() < 2e-3
    # a red wall beside the floor reflects red light onto it
    wall = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [1.0, -1.0, 1.0]])
    write_ply(scene.parent / "wall.ply", wall, np.array([[0, 1, 2], [0, 2, 3]]))
    doc = json.loads(scene.read_text())
    doc["baked_lights"][0]["source"]["color"] = [1.0, 1.0, 1.0]
    doc["materials"].append({**doc["materials"][0], "id": "red", "reflectance": [0.9, 0.1, 0.1]})
    doc["surface"].append({"mesh": "wall.ply", "material": "red"})
    scene.write_text(json.dumps(doc))
    (scene.parent / "uv.npy").unlink()
    gi = BakeSettings(ab=1, ad=256, as_=0, aa=0.0, lw=1e-3)
    bake_scene(scene, settings=gi, resolution=16, processes=1, progress=False)
    bundle = load_bundle(scene)
    samples = bundle_samples(bundle, 16, 16)
    values = samples.values_at(bundle.lightmaps["lamp"][0][1])
    near = (samples.points[:, 2] < 0.01) & (samples.points[:, 0] > 0.6)
    assert near.sum() > 5
    assert float(np.mean(values[near, 0] / values[near, 1])) > 1.05


# ---------------------------------------------------------------- files and resume


def test_bake_writes_lightmaps_manifest_and_a_rerunnable_script(tmp_path: Path) -> None:
    scene = two_lamp_scene(tmp_path / "s")
    report = bake_scene(scene, settings=DIRECT, resolution=16, processes=1, progress=False)
    assert [r.job.light_id for r in report.results] == ["lamp", "lamp2"]
    for rel in ("lamp.npy", "maps/lamp2.npy"):
        arr = np.load(scene.parent / rel)
        assert arr.shape == (16, 16, 3) and arr.dtype == np.float16
    manifest = json.loads((scene.parent / "bake" / "manifest.json").read_text())
    assert set(manifest["jobs"]) == {"lamp", "lamp2"}
    assert manifest["jobs"]["lamp"]["settings"]["ab"] == 0
    script = (scene.parent / "bake" / "radiance" / "bake.sh").read_text()
    assert script.count("rtrace -h -I") == 2 and "oconv" in script and "RAYPATH" in script
    # the flux-given lamp: L = Φ/(πA) with A = 0.01 m²
    lamp_rad = (scene.parent / "bake" / "radiance" / "light_lamp2.rad").read_text()
    assert f"luminance {5.0 / (math.pi * 0.01):.6g} cd/m²" in lamp_rad
    # the reference adds the bake with live scale and colour
    bundle = load_bundle(scene)
    # 1000 cd/m² × 0.04 m² / (0.8 m)² ≈ 62 lux right below the lamp
    assert bundle.lightmaps["lamp"][0][1].max() == pytest.approx(62.5, rel=0.05)


class Interrupt(Exception):
    pass


def test_interrupted_bake_resumes_without_redoing_finished_lights(tmp_path: Path) -> None:
    scene = two_lamp_scene(tmp_path / "r")
    done: list[str] = []

    def stop_after_first(result: JobResult) -> None:
        done.append(result.job.name)
        raise Interrupt

    with pytest.raises(Interrupt):
        bake_scene(
            scene,
            settings=DIRECT,
            resolution=16,
            processes=1,
            progress=False,
            on_job_done=stop_after_first,
        )
    first = scene.parent / "lamp.npy"
    assert done == ["lamp"] and first.is_file()
    assert not (scene.parent / "maps" / "lamp2.npy").exists()
    stamp = first.stat().st_mtime_ns
    os.utime(first, ns=(stamp - 10**9, stamp - 10**9))
    stamp = first.stat().st_mtime_ns
    report = bake_scene(scene, settings=DIRECT, resolution=16, processes=1, resume=True)
    assert [(r.job.name, r.skipped) for r in report.results] == [("lamp", True), ("lamp2", False)]
    assert first.stat().st_mtime_ns == stamp  # not rewritten
    assert (scene.parent / "maps" / "lamp2.npy").is_file()
    # inputs changed: resume redoes that light only
    before = report.results[1].mean_lux
    doc = json.loads(scene.read_text())
    doc["baked_lights"][1]["source"]["flux"] = 10.0
    scene.write_text(json.dumps(doc))
    report = bake_scene(scene, settings=DIRECT, resolution=16, processes=1, resume=True)
    assert [(r.job.name, r.skipped) for r in report.results] == [("lamp", True), ("lamp2", False)]
    assert report.results[1].mean_lux == pytest.approx(2 * before, rel=2e-3)
    # other settings: nothing is reused
    report = bake_scene(
        scene, settings=PRESETS["draft"].with_options(ab=0, ds=0.1), resolution=16, resume=True
    )
    assert [r.skipped for r in report.results] == [False, False]


def test_a_scene_far_from_the_origin_bakes_the_same(tmp_path: Path) -> None:
    near = two_lamp_scene(tmp_path / "near")
    far = two_lamp_scene(tmp_path / "far", offset=(10_000.0, -7_000.0, 3.0))
    for s in (near, far):
        bake_scene(s, settings=DIRECT, resolution=16, processes=1, progress=False)
    a = np.load(near.parent / "lamp.npy").astype(np.float64)
    b = np.load(far.parent / "lamp.npy").astype(np.float64)
    assert np.abs(a - b).max() <= 2e-3 * a.max()
    assert "10000" in (far.parent / "bake" / "radiance" / "README.md").read_text()


def test_keyframed_bake_writes_a_lightmap_per_keyframe_and_updates_the_scene(
    tmp_path: Path,
) -> None:
    scene = two_lamp_scene(tmp_path / "k")
    spec = parse_keyframes(
        json.dumps(
            {
                "format": "andon.bake-keyframes/1",
                "light": "lamp",
                "keyframes": [
                    {"time": 0.0},
                    {"time": 2.0, "luminance": 500.0},
                    {"time": 4.0, "placement": {"position": [-0.5, 0.0, 0.0]}},
                ],
            }
        ),
        "keys.json",
    )
    report = bake_scene(
        scene,
        keyframes=[spec],
        settings=DIRECT,
        resolution=16,
        processes=1,
        progress=False,
    )
    names = [r.job.name for r in report.results]
    assert names == ["lamp.k000", "lamp.k001", "lamp.k002", "lamp2"]
    assert report.scene_updated
    assert (scene.parent / "scene.json.bak").is_file()
    assert stored_keyframes_path(scene.parent, "lamp").is_file()
    baked = load_scene(scene).baked_lights[0]
    assert baked.lightmap is None and [k.time for k in baked.keyframes] == [0.0, 2.0, 4.0]
    bundle = load_bundle(scene)
    k0 = bundle.lightmap("lamp", 0.0)
    k1 = bundle.lightmap("lamp", 2.0)
    np.testing.assert_allclose(k1, 0.5 * k0, rtol=2e-3, atol=1e-3)
    np.testing.assert_allclose(bundle.lightmap("lamp", 1.0), 0.75 * k0, rtol=2e-3, atol=1e-3)
    # the moved keyframe lights another part of the floor: its brightest texel moved
    k2 = bundle.lightmap("lamp", 4.0)
    assert np.unravel_index(k2[..., 1].argmax(), k2.shape[:2]) != np.unravel_index(
        k0[..., 1].argmax(), k0.shape[:2]
    )
    # a later bake of the light redoes its keyframes from the kept file, and resumes
    again = bake_scene(scene, lights=["lamp"], settings=DIRECT, resolution=16, resume=True)
    assert [r.skipped for r in again.results] == [True, True, True]
    assert not again.scene_updated


def test_keyframe_files_are_validated() -> None:
    with pytest.raises(InputError, match="keyframe times must increase"):
        parse_keyframes('{"light": "a", "keyframes": [{"time": 1}, {"time": 1}]}', "k.json")
    with pytest.raises(InputError, match="at most one"):
        parse_keyframes(
            '{"light": "a", "keyframes": [{"time": 0, "luminance": 1, "flux": 2}]}', "k"
        )
    spec = parse_keyframes('{"light": "a", "keyframes": [{"time": 0, "flux": 2}]}', "k")
    base = AreaLight(mesh="m.ply", luminance=5.0, color=(1.0, 0.5, 0.5))
    ((t, src),) = spec.sources(base)
    assert t == 0.0 and src.flux == 2.0 and src.luminance is None and src.color == base.color


# ---------------------------------------------------------------- errors


def test_a_scene_without_an_area_light_to_bake_is_a_clear_error(tmp_path: Path) -> None:
    scene = accuracy.floor_scene(tmp_path / "e", 2.0)
    with pytest.raises(InputError, match="nothing to bake: no baked light has an area-light"):
        bake_scene(scene, settings=DIRECT, progress=False)


def test_an_unknown_light_id_lists_the_known_ones(tmp_path: Path) -> None:
    scene = two_lamp_scene(tmp_path / "u")
    with pytest.raises(
        InputError, match=r"unknown baked light 'lantern' \(known: \['lamp', 'lamp2'\]\)"
    ):
        bake_scene(scene, lights=["lantern"], settings=DIRECT, progress=False)
    spec = KeyframeSpec.model_validate({"light": "ghost", "keyframes": [{"time": 0.0}]})
    with pytest.raises(InputError, match="keyframes for unknown baked light 'ghost'"):
        bake_scene(scene, keyframes=[spec], settings=DIRECT, progress=False)


def test_a_failing_radiance_program_shows_its_stderr(tmp_path: Path) -> None:
    with pytest.raises(RadianceError) as info:
        run_radiance(["oconv", "no-such-file.rad"], cwd=tmp_path)
    err = info.value
    assert err.tool == "oconv" and err.returncode != 0
    assert "no-such-file.rad" in err.stderr and "no-such-file.rad" in str(err)
    assert "command: oconv no-such-file.rad" in str(err)
    (tmp_path / "bad.rad").write_text(
        "void plastic m\n0\n0\n5 .5 .5 .5 0 0\nm polygon p\n0\n0\n3 1 2 3\n"
    )
    with pytest.raises(RadianceError, match="oconv failed") as info:
        run_radiance(["oconv", "bad.rad"], cwd=tmp_path)
    assert 'bad # arguments for polygon "p"' in info.value.stderr
    with pytest.raises(RadianceError, match="not found"):
        radiance_tool("no-such-radiance-program")


def test_rtrace_failures_and_time_limits_are_radiance_errors(tmp_path: Path) -> None:
    (tmp_path / "p.pts").write_text("0 0 0 0 0 1\n")
    with pytest.raises(RadianceError, match="rtrace failed") as info:
        rtrace_irradiance(tmp_path, "missing.oct", "p.pts", 1, DIRECT, output="x.irr", processes=1)
    assert "missing.oct" in info.value.stderr
    assert not (tmp_path / "x.direct.irr").exists()  # no partial result left
    scene = accuracy.floor_scene(tmp_path / "slow", 2.0, lamp=lamp((0.0, 0.0, 0.5), 0.2))
    slow = BakeSettings(ab=4, ad=4096, as_=1024, aa=0.0, lw=1e-6)
    with pytest.raises(RadianceError, match=r"ran longer than 0\.3 s"):
        bake_scene(scene, settings=slow, resolution=32, timeout=0.3, processes=1, progress=False)
    folder = scene.parent / "bake" / "radiance"
    assert not (folder / "lamp.total.irr").exists()
    assert not (scene.parent / "lamp.npy").exists()
    assert (folder / "bake.sh").is_file()  # written even when the bake failed


def test_bake_script_reruns_by_hand_to_the_same_result(tmp_path: Path) -> None:
    scene = accuracy.floor_scene(tmp_path / "sh", 2.0, lamp=lamp((0.2, 0.0, 0.6), 0.2))
    bake_scene(scene, settings=DIRECT, resolution=12, processes=1, progress=False)
    folder = scene.parent / "bake" / "radiance"
    first = np.fromfile(folder / "lamp.direct.irr")
    (folder / "lamp.direct.irr").unlink()
    (folder / "lamp.oct").unlink()
    subprocess.run(["sh", str(folder / "bake.sh")], check=True, timeout=120, capture_output=True)
    np.testing.assert_array_equal(np.fromfile(folder / "lamp.direct.irr"), first)
    stored = np.load(scene.parent / "lamp.npy").astype(np.float64)
    samples = bundle_samples(load_bundle(scene), 12, 12)
    np.testing.assert_allclose(
        samples.values_at(stored), 179.0 * first.reshape(-1, 3), rtol=1e-3, atol=1e-3
    )


def test_meshes_compiled_by_obj2mesh_light_like_polygons(tmp_path: Path) -> None:
    scene = accuracy.floor_scene(tmp_path / "mesh", 2.0, box=((-0.2, -0.2, 0.0), (0.2, 0.2, 0.3)))
    geo = load_geometry(load_scene(scene), scene.parent)
    writer = RadianceWriter(tmp_path / "rad")
    mats = writer.materials(load_scene(scene).materials)
    names = ["mat_m", "mat_bg"]
    s = geo.surface
    poly = writer.triangles("poly", s.vertices, s.faces, names, s.face_material, "polygons")
    mesh = writer.triangles("msh", s.vertices, s.faces, names, s.face_material, "mesh")
    assert (writer.folder / "msh.rtm").is_file() and "obj2mesh" in writer.commands[0]
    light = writer.area_light("lamp", *lamp((0.3, 0.1, 1.0), 0.3), emission_rgb(500.0, (1, 1, 1)))
    pts = np.array([[x, y, 1e-4, 0.0, 0.0, 1.0] for x in (-0.6, 0.0, 0.5) for y in (-0.5, 0.4)])
    pts = np.vstack([pts, [[0.2, 0.0, 0.15, 1.0, 0.0, 0.0]]])  # on the box's side
    np.savetxt(writer.folder / "p.pts", pts)
    gi = BakeSettings(ab=1, ad=2048, as_=0, aa=0.0, lw=1e-4)
    values = []
    for geom in (poly, mesh):
        octree = writer.octree(f"o_{geom}", [mats, geom, *light])
        values.append(
            rtrace_irradiance(
                writer.folder, octree, "p.pts", len(pts), DIRECT, output=f"{geom}.irr", processes=1
            )
        )
        gi_values = rtrace_irradiance(
            writer.folder, octree, "p.pts", len(pts), gi, output=f"{geom}.gi.irr", processes=1
        )
        assert np.all(gi_values >= values[-1] - 1e-9)
    np.testing.assert_allclose(values[0], values[1], rtol=1e-6)
    assert values[0][:, 0].min() > 0.0


def test_a_broken_light_mesh_is_reported_before_radiance_runs(tmp_path: Path) -> None:
    scene = two_lamp_scene(tmp_path / "m")
    (scene.parent / "lamp2.ply").write_text("not a mesh")
    with pytest.raises(InputError, match=r"lamp2\.ply"):
        bake_scene(scene, settings=DIRECT, resolution=16, progress=False)


# ---------------------------------------------------------------- the demo and the command


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_demo(tmp_path_factory.mktemp("demo"), lightmap_resolution=24)


def test_demo_lantern_bake_is_added_by_both_relighters_with_live_scale_and_colour(
    demo: Path,
) -> None:
    report = bake_scene(demo, settings=DIRECT, processes=2, progress=False)
    assert [r.job.light_id for r in report.results] == ["lantern"]
    assert report.results[0].width == 24  # the demo's lightmap size is kept
    bundle = load_bundle(demo)
    ref = ReferenceRelighter(bundle)
    from andon.engine.demo import path_pose, view_poses

    rig = bundle.scene.rig("hmd")
    pose = view_poses(rig, path_pose(bundle.scene.camera_paths[0], 0.0))[0]
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.1)
    gb, casters = ref.gbuffer(intr, pose, None)
    origin = np.asarray(pose.position)
    one = ref.delta_e(gb, LightingState(), origin, casters)
    live = LightingState(baked={"lantern": BakedLightState(scale=2.0, color=(1.0, 0.5, 0.2))})
    two = ref.delta_e(gb, live, origin, casters)
    surf = gb.layer == LAYER_SURFACE
    assert one[surf].max() > 10.0
    np.testing.assert_allclose(two[surf], one[surf] * [2.0, 1.0, 0.4], rtol=1e-9)
    # the lantern's body (CG object "lantern") is left out: the emitting mesh stands in
    rad = demo.parent / "bake" / "radiance"
    assert "cg_without_lantern.rad" in (rad / "bake.sh").read_text()
    # the GL engine adds the baked lightmap with the same live scale and colour
    from andon.engine.agreement import compare
    from andon.engine.gl import GlEngine, GpuSettings
    from andon.engine.reference import View

    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
    view = View(ref.capture(intr, pose), intr, pose)
    with GlEngine(bundle, GpuSettings(illum_map=False)) as engine:
        for state in (LightingState(), live):
            out = engine.relight([view], state)[0]
            a = compare(out, ref.relight([view], state)[0], view, state, ref)
            assert a.unexplained == 0 and a.interior_within_1 >= 0.999, a


def test_bake_geometry_is_the_bundle_geometry(demo: Path) -> None:
    bundle = load_bundle(demo)
    geo = load_geometry(bundle.scene, demo.parent)
    np.testing.assert_array_equal(geo.surface.vertices, bundle.surface.vertices)
    np.testing.assert_array_equal(geo.surface.faces, bundle.surface.faces)
    np.testing.assert_array_equal(geo.surface.face_material, bundle.surface.face_material)
    assert bundle.cg is not None and geo.cg is not None
    np.testing.assert_array_equal(geo.cg.vertices, bundle.cg.vertices)
    assert len(geo.kept) == len(np.load(demo.parent / "lightmap_uv.npy"))


def test_demo_lantern_error_falls_with_better_settings(tmp_path: Path) -> None:
    # a coarse lightmap and cheap settings; docs/baking.md has the full study
    scene = accuracy.demo_lantern(tmp_path, 24)
    reference, _, texels = accuracy.bake_lantern(
        scene, BakeSettings(ab=3, ad=256, as_=64, aa=0.2, ar=32, lw=2e-3), 2
    )
    assert texels > 50
    errors = []
    for s in (
        BakeSettings(ab=0),
        BakeSettings(ab=1, ad=64, as_=16, aa=0.25, ar=32, lw=4e-3),
        BakeSettings(ab=2, ad=128, as_=32, aa=0.2, ar=32, lw=2e-3),
    ):
        values, _, _ = accuracy.bake_lantern(scene, s, 2)
        errors.append(accuracy.lightmap_error(values, reference)["rms_of_mean"])
    assert errors[0] > 0.5  # direct light alone misses the bright room's inter-reflection
    assert errors[0] > 1.5 * errors[1] and errors[1] > 1.5 * errors[2], errors


def _run_bake(argv: list[str]) -> int:
    from andon.commands import bake

    parser = argparse.ArgumentParser()
    bake.configure(parser)
    return bake.run(parser.parse_args(argv))


def test_andon_bake_prints_a_json_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene = two_lamp_scene(tmp_path / "cli")
    code = _run_bake([str(scene.parent), "--ab", "0", "--resolution", "16", "--json"])
    assert code == 0
    out: dict[str, Any] = json.loads(capsys.readouterr().out)
    assert out["settings"]["ab"] == 0 and out["settings"]["ad"] == PRESETS["medium"].ad
    assert out["texels"] == 2 * 16 * 16
    assert [(x["light"], x["texels"]) for x in out["lights"]] == [("lamp", 256), ("lamp2", 256)]
    assert all(x["seconds"] > 0 for x in out["lights"])
    code = _run_bake([str(scene), "--ab", "0", "--resolution", "16", "--resume"])
    assert code == 0
    assert "kept (resumed)" in capsys.readouterr().out


def test_andon_bake_rejects_bad_settings(tmp_path: Path) -> None:
    scene = two_lamp_scene(tmp_path / "bad")
    with pytest.raises(InputError, match="-aa: expected in"):
        _run_bake([str(scene), "--aa", "2"])
    with pytest.raises(InputError, match="resolution in"):
        _run_bake([str(scene), "--resolution", "2"])
    geo = load_geometry(load_scene(scene), scene.parent)
    assert geo.surface.n_faces == 2
