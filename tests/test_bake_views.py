"""The seed's view-image path: Radiance views and pictures, re-projection into the lightmap
with a depth test, against the direct bake."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from andon.engine.bake import accuracy
from andon.engine.bake.lightmap_bake import BakeSettings, bake_scene, bundle_samples
from andon.engine.bake.radiance import RadianceError, radiance_environment, radiance_tool
from andon.engine.bake.views import (
    PinholeCamera,
    RadianceView,
    load_view_image,
    parse_view,
    pinhole_view,
    project_views,
    read_radiance_picture,
)
from andon.engine.bundle import load_bundle
from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics, look_at
from andon.engine.raycast import RayCaster


def vwrays(view: RadianceView, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Radiance's own pixel rays of a view (origins, unit directions), row 0 at the top."""
    import subprocess

    out = subprocess.run(
        [
            str(radiance_tool("vwrays")),
            "-fd",
            *("-x", str(width), "-y", str(height), "-pa", "0"),
            *view.options().split(),
        ],
        capture_output=True,
        env=radiance_environment(),
        timeout=60,
        check=True,
    ).stdout
    rays = np.frombuffer(out, dtype=np.float64).reshape(height, width, 6)
    d = rays[..., 3:]
    return rays[..., :3], d / np.linalg.norm(d, axis=-1, keepdims=True)


@pytest.mark.parametrize(
    "options",
    [
        "-vtv -vp 0.5 -2 1.5 -vd -0.2 1 -0.6 -vu 0 0 1 -vh 50 -vv 40 -vs 0.1 -vl -0.05",
        "-vtv -vp 0 0 3 -vd 0 0 -1 -vu 0 1 0 -vh 90 -vv 60",
        "-vtl -vp 0 -2 1 -vd 0 1 -0.3 -vu 0 0 1 -vh 2 -vv 1.5 -vs -0.2",
        "-vtv -vp 0 0 1 -vd 0 1 0 -vu 0 0 1 -vh 60 -vv 40 -vo 0.5",
        "-vtl -vp 0 0 1 -vd 0 1 0 -vu 0 0 1 -vh 2 -vv 1 -vo 0.5",
    ],
)
def test_view_rays_and_projection_match_radiance_vwrays(options: str) -> None:
    view = parse_view(options)
    origins, dirs = view.pixel_rays(40, 30)
    ref_o, ref_d = vwrays(view, 40, 30)
    assert np.abs(origins - ref_o).max() < 1e-9
    assert np.abs(dirs - ref_d).max() < 1e-9
    points = (origins + 2.5 * dirs).reshape(-1, 3)
    pix, starts, footprint = view.project(points, 40, 30)
    cols, rows = np.meshgrid(np.arange(40), np.arange(30))
    assert np.abs(pix - np.stack([cols.ravel(), rows.ravel()], axis=-1)).max() < 1e-9
    assert np.all(footprint > 0)
    # the depth test starts where the pixel's ray starts (on the fore clipping plane)
    assert np.abs(starts - origins.reshape(-1, 3)).max() < 1e-9


def test_parse_view_applies_options_in_order_and_refuses_other_view_types() -> None:
    v = parse_view("-vtv -vp 1 2 3 -vh 60", parse_view("-vd 0 0 -1 -vu 0 1 0 -vh 30 -vv 20"))
    assert v.vp == (1.0, 2.0, 3.0) and v.vd == (0.0, 0.0, -1.0) and (v.vh, v.vv) == (60.0, 20.0)
    with pytest.raises(InputError, match="-vta is not supported"):
        parse_view("-vta -vh 180")
    with pytest.raises(InputError, match="malformed view options"):
        parse_view("-vp 1 2")


def _picture(folder: Path, values: np.ndarray, header: list[str], orientation: str) -> Path:
    """A Radiance picture of `values` (rows top first) through pvalue -r, in `orientation`
    ("-Y" standard, "+Y" bottom-up), with extra header lines."""
    h, w, _ = values.shape
    rows = values if orientation == "-Y" else values[::-1]
    text = "\n".join(" ".join(f"{c:.6g}" for c in px) for px in rows.reshape(-1, 3)) + "\n"
    (folder / "px.txt").write_text(text)
    from andon.engine.bake.radiance import run_radiance

    flag = "-y" if orientation == "-Y" else "+y"
    raw, _ = run_radiance(
        ["pvalue", "-r", "-h", "-d", flag, str(h), "+x", str(w), "px.txt"], cwd=folder
    )
    end = raw.index(b"\n\n")
    body = raw[: end + 1] + "".join(f"{x}\n" for x in header).encode() + raw[end + 1 :]
    path = folder / f"p{orientation}.hdr"
    path.write_bytes(b"#?RADIANCE\n" + body if not body.startswith(b"#?") else body)
    return path


@pytest.mark.parametrize("orientation", ["-Y", "+Y"])
def test_pictures_are_read_with_their_view_orientation_and_exposure(
    tmp_path: Path, orientation: str
) -> None:
    values = np.arange(1, 2 * 3 * 3 + 1, dtype=np.float64).reshape(2, 3, 3) / 10.0
    header = ["VIEW= -vtv -vp 0 0 1 -vd 0 1 0 -vh 40 -vv 30", "EXPOSURE=2"]
    pic = read_radiance_picture(_picture(tmp_path, values, header, orientation))
    assert isinstance(pic.camera, RadianceView) and pic.camera.vh == 40.0
    # the exposure is undone (pvalue -o) and the values become lux (× 179); RGBE keeps ~1 %
    np.testing.assert_allclose(pic.irradiance, 179.0 * values / 2.0, rtol=0.01)


def test_a_picture_without_a_view_or_not_a_picture_is_refused(tmp_path: Path) -> None:
    bare = _picture(tmp_path, np.ones((2, 2, 3)), [], "-Y")
    with pytest.raises(InputError, match="no VIEW= line"):
        read_radiance_picture(bare)
    (tmp_path / "x.hdr").write_text("hello")
    with pytest.raises(InputError, match="not a Radiance picture"):
        read_radiance_picture(tmp_path / "x.hdr")
    good = tmp_path / "g.hdr"
    good.write_bytes(b"#?RADIANCE\nVIEW= -vtv\nFORMAT=32-bit_rle_rgbe\n\n-Y 2 +X 2\n\x00")
    with pytest.raises(RadianceError, match="pvalue"):
        read_radiance_picture(good)


def test_view_images_match_the_direct_bake_and_report_what_no_view_saw(tmp_path: Path) -> None:
    r = accuracy.view_path_agreement(tmp_path, resolution=32, image=(200, 150))
    assert r["median_relative_error"] < 0.01
    assert r["p95_relative_error"] < 0.03
    # the floor under the box is seen by no view, and nothing else is missing
    assert r["uncovered_under_box"] == r["under_box"] > 0
    assert r["uncovered"] == r["under_box"]
    # each view alone misses texels the other one fills
    assert all(n < r["seen"] for n in r["seen_by_one_view"])


def test_pinhole_float_images_are_reprojected_with_a_depth_test(tmp_path: Path) -> None:
    scene = accuracy.floor_scene(
        tmp_path / "p", 2.0, box=((-0.2, -0.2, 0.0), (0.2, 0.2, 0.3)), lamp=None
    )
    doc = json.loads(scene.read_text())
    doc.pop("lightmap_uv")
    scene.write_text(json.dumps(doc))
    from andon.engine.bake.lightmap_bake import load_geometry
    from andon.engine.lightmap import atlas_uv
    from andon.engine.scene import load_scene

    geo = load_geometry(load_scene(scene), scene.parent)
    uv = atlas_uv(geo.surface.vertices, geo.surface.faces, 32)
    from andon.engine.bake.lightmap_bake import texel_samples

    samples = texel_samples(geo.surface, uv, 32, 32)
    intr = Intrinsics(150.0, 150.0, 99.5, 74.5, 200, 150)
    pose = look_at((1.6, -1.4, 1.8), (0.0, 0.0, 0.0))
    cam = PinholeCamera(intr, pose)
    # an irradiance field linear in x and y, "rendered" at each pixel's surface point
    origins, dirs = cam.pixel_rays(200, 150)
    caster = RayCaster(geo.surface.vertices, geo.surface.faces)
    hits = caster.first_hits(origins.reshape(-1, 3), dirs.reshape(-1, 3))
    p = (
        origins.reshape(-1, 3)
        + dirs.reshape(-1, 3) * np.where(np.isfinite(hits.distance), hits.distance, 0.0)[:, None]
    )

    def field(q: np.ndarray) -> np.ndarray:
        return np.stack([100 + 20 * q[:, 0], 80 + 10 * q[:, 1], 60 + 5 * q[:, 2]], axis=-1)

    image = np.where((hits.triangle >= 0)[:, None], field(p), 0.0).reshape(150, 200, 3)
    view = pinhole_view(image, intr, pose)
    proj = project_views(
        samples.points, samples.normals, [view], (geo.surface.vertices, geo.surface.faces)
    )
    seen = proj.seen
    assert seen.sum() > 0.5 * samples.count
    rel = np.abs(proj.values[seen] / field(samples.points[seen]) - 1.0)
    assert rel.max() < 0.01  # bilinear in the image of a field linear on the surface
    # the depth test: texels whose sight line crosses the box (shrunk by 1 cm) are not seen,
    # floor texels whose sight line misses it (grown by 1 cm) are
    t = np.linspace(0.0, 1.0, 400)[None, :, None]
    line = pose.position + t * (samples.points[:, None, :] - pose.position)

    def crosses(margin: float) -> np.ndarray:
        inside = (np.abs(line[..., 0]) < 0.2 + margin) & (np.abs(line[..., 1]) < 0.2 + margin)
        inside &= (line[..., 2] > 0.0) & (line[..., 2] < 0.3 + margin)
        return np.asarray(inside[:, :-2].any(axis=1))

    pix, _, _ = cam.project(samples.points, 200, 150)
    framed = (pix[:, 0] > 1) & (pix[:, 0] < 198) & (pix[:, 1] > 1) & (pix[:, 1] < 148)
    floor = (samples.points[:, 2] < 0.01) & framed
    hidden = floor & crosses(-0.01)
    clear = floor & ~crosses(0.01)
    assert hidden.sum() > 10 and clear.sum() > 100
    assert not seen[hidden].any()
    assert seen[clear].all()
    with pytest.raises(InputError, match="expected a 200x150 image"):
        cam.project(samples.points, 100, 100)


def test_andon_bake_imports_views_from_json_side_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lamp = (
        np.array([[-0.1, -0.1, 1.0], [-0.1, 0.1, 1.0], [0.1, 0.1, 1.0], [0.1, -0.1, 1.0]]),
        np.array([[0, 1, 2], [0, 2, 3]]),
    )
    scene = accuracy.floor_scene(tmp_path / "cli", 2.0, lamp=lamp)
    bake_scene(scene, settings=BakeSettings(ab=0), resolution=16, processes=1, progress=False)
    direct = np.load(scene.parent / "lamp.npy").astype(np.float64)
    bundle = load_bundle(scene)
    samples = bundle_samples(bundle, 16, 16)
    intr = Intrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)
    pose = look_at((0.0, -0.6, 1.2), (0.0, 0.2, 0.0))  # sees part of the floor
    cam = PinholeCamera(intr, pose)
    origins, dirs = cam.pixel_rays(160, 120)
    # the "image": the direct bake's own lightmap sampled where each pixel lands
    from andon.engine.lightmap import sample_bilinear

    gb_caster = RayCaster(bundle.surface.vertices, bundle.surface.faces)
    hits = gb_caster.first_hits(origins.reshape(-1, 3), dirs.reshape(-1, 3))
    assert bundle.surface.uv is not None
    uv = np.einsum("kc,kcj->kj", hits.barycentric, bundle.surface.uv[np.maximum(hits.triangle, 0)])
    image = np.where((hits.triangle >= 0)[:, None], sample_bilinear(direct, uv), 0.0)
    np.save(tmp_path / "view.npy", image.reshape(120, 160, 3))
    side = {
        "format": "andon.view-image/1",
        "image": "view.npy",
        "units": "lux",
        "intrinsics": {
            "fx": 120.0,
            "fy": 120.0,
            "cx": 79.5,
            "cy": 59.5,
            "width": 160,
            "height": 120,
        },
        "pose": {"position": list(pose.position), "quaternion": list(pose.quaternion)},
    }
    (tmp_path / "view.json").write_text(json.dumps(side))
    assert load_view_image(tmp_path / "view.json").width == 160
    from andon.commands import bake

    parser = argparse.ArgumentParser()
    bake.configure(parser)
    args = parser.parse_args(
        [str(scene), "--light", "lamp", "--views", str(tmp_path / "view.json"), "--json"]
    )
    assert bake.run(args) == 0
    out = json.loads(capsys.readouterr().out)
    (light,) = out["lights"]
    assert light["source"] == "views" and 0 < light["uncovered"] < samples.count
    imported = np.load(scene.parent / "lamp.npy").astype(np.float64)
    seen = samples.values_at(imported)[:, 1] > 0
    a = samples.values_at(imported)[seen, 1]
    b = samples.values_at(direct)[seen, 1]
    lit = b > 0.2 * b.max()
    assert lit.sum() > 20
    assert np.median(np.abs(a[lit] / b[lit] - 1.0)) < 0.02
