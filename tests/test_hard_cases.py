"""DESIGN.md §4 hard cases for the scene loader and the float64 reference: each checks no
NaN/Inf, output codes within [0, 255], and a bounded error against the closed form."""

from __future__ import annotations

import numpy as np
import pytest

from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics, Pose, look_at, quaternion_from_euler_zyx
from andon.engine.lighting import MIN_LIGHT_RADIUS, LightingState, PointLight
from andon.engine.reference import LAYER_SURFACE, RelitView
from tests.conftest import BundleMaker, box, linear_material, plane
from tests.test_reference import DOWN, INTR, point_light_on_plane, render, world_points


def assert_sane(out: RelitView) -> None:
    assert np.all(np.isfinite(out.codes)) and np.all(np.isfinite(out.delta_e))
    assert out.codes.min() >= 0.0 and out.codes.max() <= 255.0
    assert out.image.dtype == np.uint8


def test_light_on_the_surface_and_inside_its_radius_is_bounded_by_i_over_r2(
    make_bundle: BundleMaker,
) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    for z in (0.0, 1e-9, 0.005):  # on the surface, just above, inside a 1 cm radius
        light = PointLight(id="p", position=(0.0, 0.0, z), intensity=5.0, radius=0.01)
        out = render(scene, LightingState(lights=(light,)))
        assert_sane(out)
        assert out.delta_e.max() <= 5.0 / 0.01**2 * (1 + 1e-12)
        p = world_points(out, DOWN)
        v = np.array([0, 0, z]) - p
        d2 = (v * v).sum(-1)
        expected = (
            5.0 * np.maximum(v[..., 2], 0) / np.sqrt(np.maximum(d2, 1e-300)) / np.maximum(d2, 1e-4)
        )
        far = d2 > 1e-6  # away from the singular point the closed form is well defined
        np.testing.assert_allclose(out.delta_e[far][:, 0], expected[far], rtol=1e-9, atol=1e-9)


def test_light_radius_has_a_floor_so_one_over_d2_is_bounded() -> None:
    with pytest.raises(ValueError, match=r"greater than or equal to 0\.0001"):
        PointLight(id="p", position=(0, 0, 1), radius=0.0)
    assert MIN_LIGHT_RADIUS == 1e-4


def test_light_in_the_surface_plane_and_below_it_add_nothing(make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    for z in (0.0, -0.5):
        light = PointLight(id="p", position=(5.0, 0.0, z), intensity=1e3, radius=1e-3)
        out = render(scene, LightingState(lights=(light,)))
        assert_sane(out)
        # in the plane the cosine is zero up to the rounding of the hit points (~1e-16 m):
        # what is left is many orders below a code value
        assert out.delta_e.max() < 1e-9 if z == 0.0 else np.all(out.delta_e == 0.0)


def test_grazing_incidence_tends_to_zero_without_acne(make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(200.0)})
    lp = np.array([-90.0, 0.0, 0.05])  # 0.03° above the horizon seen from 90 m away
    light = PointLight(id="p", position=tuple(lp), intensity=1e6, radius=1e-3)
    out = render(scene, LightingState(lights=(light,)))
    assert_sane(out)
    p = world_points(out, DOWN)
    np.testing.assert_allclose(out.delta_e[..., 0], point_light_on_plane(p, lp, 1e6), rtol=1e-9)


def test_back_facing_surfaces_get_no_light(make_bundle: BundleMaker) -> None:
    # the floor faces down (flipped winding), lit from above: no light
    v, f = plane(6.0)
    scene = make_bundle({"floor.ply": (v, f[:, ::-1])})
    out = render(
        scene, LightingState(lights=(PointLight(id="p", position=(0, 0, 1), intensity=100.0),))
    )
    assert_sane(out)
    assert np.all(out.delta_e == 0.0)


def test_degenerate_triangles_are_dropped_and_reported(make_bundle: BundleMaker) -> None:
    v, f = plane(6.0)
    v = np.vstack([v, [[1, 1, 0], [1, 1, 0], [2, 2, 0]]])  # a zero-area and a collinear face
    f = np.vstack([f, [[4, 5, 6], [0, 2, 0]]])
    scene = make_bundle({"floor.ply": (v, f)})
    from andon.engine.bundle import load_bundle

    bundle = load_bundle(scene)
    assert bundle.surface.n_faces == 2
    assert "dropped 2 degenerate triangle(s): 2, 3" in bundle.report[0]
    assert np.all(np.isfinite(bundle.surface.face_normals()))
    out = render(
        scene, LightingState(lights=(PointLight(id="p", position=(0, 0, 1), intensity=9.0),))
    )
    assert_sane(out)


def test_saturated_and_black_input_pixels(make_bundle: BundleMaker) -> None:
    mats = [linear_material("m", gain=0.8, offset=5.0), linear_material("bg")]
    scene = make_bundle({"floor.ply": plane(6.0)}, materials=mats)
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    img[:, : INTR.width // 2] = 255
    light = PointLight(id="p", position=(0, 0, 1), intensity=20.0, radius=1e-3)
    out = render(scene, LightingState(lights=(light,), tone=(0.5, 0.5, 0.5)), image=img)
    assert_sane(out)
    de = out.delta_e[..., 0]
    # 255 reads back as the saturation illuminance (255 − 5)/0.8; 0 as 0 lux (below black)
    sat = np.clip(5.0 + 0.8 * (0.5 * 250.0 / 0.8 + de[:, : INTR.width // 2]), 0, 255)
    blk = np.clip(5.0 + 0.8 * (0.0 + de[:, INTR.width // 2 :]), 0, 255)
    np.testing.assert_allclose(out.codes[:, : INTR.width // 2, 0], sat, rtol=1e-12)
    np.testing.assert_allclose(out.codes[:, INTR.width // 2 :, 0], blk, rtol=1e-12)


@pytest.mark.parametrize("intensity", [1e-6, 1e-3, 1.0, 1e3, 1e6, 1e9])
def test_intensities_from_a_micro_candela_to_a_giga_candela(
    make_bundle: BundleMaker, intensity: float
) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    lp = np.array([0.2, 0.1, 0.8])
    light = PointLight(id="p", position=tuple(lp), intensity=intensity, radius=1e-3)
    out = render(scene, LightingState(lights=(light,)))
    assert_sane(out)
    expected = point_light_on_plane(world_points(out, DOWN), lp, intensity)
    np.testing.assert_allclose(out.delta_e[..., 0], expected, rtol=1e-9)
    # illuminance far over the response's range saturates instead of overflowing
    assert out.codes.max() == (255.0 if intensity >= 1e3 else pytest.approx(expected.max()))


@pytest.mark.parametrize("scale", [0.01, 1.0, 100.0])
def test_shadows_without_acne_or_leaks_from_1_cm_to_100_m(
    make_bundle: BundleMaker, scale: float
) -> None:
    s = scale
    scene = make_bundle(
        {
            "floor.ply": (plane(6.0)[0] * s, plane(6.0)[1]),
            "block.ply": (
                box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))[0] * s,
                box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))[1],
            ),
        },
        folder=f"scale{scale}",
    )
    lp = np.array([0.0, 0.0, 1.5]) * s
    cam = look_at(np.array([0.0, 0.0, 3.0]) * s, [0.0, 0.0, 0.0], up=[0, 1, 0])
    out = render(
        scene,
        LightingState(
            lights=(PointLight(id="p", position=tuple(lp), intensity=80.0 * s * s, radius=1e-4),)
        ),
        pose=cam,
    )
    assert_sane(out)
    p = world_points(out, cam) / s
    floor = (out.gbuffer.layer == LAYER_SURFACE) & (np.abs(p[..., 2]) < 1e-9)
    half = 0.2 * 1.5 / 0.9
    umbra = floor & (np.abs(p[..., 0]) < half - 1e-4) & (np.abs(p[..., 1]) < half - 1e-4)
    lit = floor & ((np.abs(p[..., 0]) > half + 1e-4) | (np.abs(p[..., 1]) > half + 1e-4))
    assert umbra.sum() > 0 and lit.sum() > 100
    assert np.all(out.delta_e[umbra] == 0.0)  # no light leaks into the umbra
    expected = point_light_on_plane(p[lit], lp / s, 80.0)  # the same illuminance at any scale
    np.testing.assert_allclose(out.delta_e[lit][:, 0], expected, rtol=1e-9)  # no acne


def test_scene_10_km_from_origin_relights_like_the_same_scene_at_origin(
    make_bundle: BundleMaker,
) -> None:
    offset = np.array([10_000.0, -10_000.0, 0.0])
    v, f = plane(6.0)
    bv, bf = box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))
    near = make_bundle({"floor.ply": (v, f), "block.ply": (bv, bf)}, folder="near")
    far = make_bundle({"floor.ply": (v + offset, f), "block.ply": (bv + offset, bf)}, folder="far")
    light = np.array([0.3, 0.1, 1.5])
    cam = look_at([0.5, -2.0, 2.0], [0.0, 0.0, 0.0])
    cam_far = Pose.from_values(cam.position + offset, cam.quaternion)
    a = render(
        near,
        LightingState(lights=(PointLight(id="p", position=tuple(light), intensity=50.0),)),
        pose=cam,
    )
    b = render(
        far,
        LightingState(lights=(PointLight(id="p", position=tuple(light + offset), intensity=50.0),)),
        pose=cam_far,
    )
    assert_sane(b)
    assert np.array_equal(a.gbuffer.layer, b.gbuffer.layer)
    # float64 far from the origin still resolves the relative geometry to ~1e-12 m · 1e4
    np.testing.assert_allclose(b.delta_e, a.delta_e, rtol=1e-7, atol=1e-9)


def test_unnormalised_and_gimbal_locked_poses(make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(60.0)})
    state = LightingState(lights=(PointLight(id="p", position=(0, 0, 1), intensity=10.0),))
    # tracker elevation ±90°: looking straight down or up, azimuth and roll coupled
    for el in (90.0, -90.0, 89.9999):
        q = quaternion_from_euler_zyx(30.0, el, 10.0)
        out = render(scene, state, pose=Pose.from_values([0, 0, 2.0], q))
        assert_sane(out)
    drifted = Pose.from_values(DOWN.position, np.asarray(DOWN.quaternion) * 1.0008)
    a = render(scene, state, pose=drifted)
    b = render(scene, state)
    np.testing.assert_allclose(a.delta_e, b.delta_e, rtol=1e-12)
    with pytest.raises(InputError, match=r"unit quaternion"):
        Pose.from_values(DOWN.position, np.asarray(DOWN.quaternion) * 1.01)


def test_views_reject_mismatched_images() -> None:
    from andon.engine.reference import View

    with pytest.raises(InputError, match=r"view.image: expected a \(60, 80, 3\) uint8"):
        View(np.zeros((10, 10, 3), np.uint8), INTR, DOWN)
    with pytest.raises(InputError, match="float32"):
        View(np.zeros((60, 80, 3), np.float32), INTR, DOWN)  # type: ignore[arg-type]


def test_intrinsics_reject_nonsense() -> None:
    with pytest.raises(InputError, match="positive focal"):
        Intrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(InputError, match="finite"):
        Intrinsics(float("nan"), 1.0, 0.0, 0.0, 10, 10)
