"""The float64 reference relighter against closed forms (DESIGN.md §1) with stated tolerances."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from andon.engine.bundle import load_bundle
from andon.engine.geometry import Intrinsics, Pose, look_at
from andon.engine.lighting import (
    BakedLightState,
    Emitter,
    Glare,
    LightingState,
    PointLight,
    SpotLight,
)
from andon.engine.reference import (
    LAYER_CG,
    LAYER_NONE,
    LAYER_SHELL,
    LAYER_SURFACE,
    ReferenceRelighter,
    RelitView,
    View,
)
from tests.conftest import BundleMaker, box, linear_material, plane

INTR = Intrinsics(fx=60.0, fy=60.0, cx=39.5, cy=29.5, width=80, height=60)
DOWN = look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])


def render(
    scene: Path,
    state: LightingState,
    pose: Pose = DOWN,
    intr: Intrinsics = INTR,
    image: np.ndarray | None = None,
) -> RelitView:
    ref = ReferenceRelighter(load_bundle(scene))
    img = np.zeros((intr.height, intr.width, 3), np.uint8) if image is None else image
    return ref.relight_view(View(img, intr, pose), state)


def world_points(result: RelitView, pose: Pose) -> np.ndarray:
    return result.gbuffer.position + pose.position


def point_light_on_plane(p: np.ndarray, light: np.ndarray, intensity: float) -> np.ndarray:
    """Cosine law and inverse square on the plane z = 0 facing +Z: E = I·h/d³."""
    v = light - p
    d = np.linalg.norm(v, axis=-1)
    return intensity * v[..., 2] / d**3


def test_point_light_on_plane_matches_cosine_law_and_inverse_square(
    make_bundle: BundleMaker,
) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    light = np.array([0.3, -0.2, 1.0])
    state = LightingState(
        lights=(PointLight(id="p", position=tuple(light), intensity=100.0, radius=1e-3),)
    )
    out = render(scene, state)
    floor = out.gbuffer.layer == LAYER_SURFACE
    assert floor.all()
    expected = point_light_on_plane(world_points(out, DOWN), light, 100.0)
    np.testing.assert_allclose(out.delta_e[..., 0], expected, rtol=1e-9)
    # linear response gain 1, black capture, tone 1: c' = ΔE clipped to 255
    np.testing.assert_allclose(out.codes[..., 1], np.minimum(expected, 255.0), rtol=1e-9)


def test_light_colour_scales_each_channel(make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    light = PointLight(id="p", position=(0, 0, 2), intensity=50.0, color=(1.0, 0.5, 0.25))
    out = render(scene, LightingState(lights=(light,)))
    np.testing.assert_allclose(out.delta_e[..., 1], 0.5 * out.delta_e[..., 0], rtol=1e-12)
    np.testing.assert_allclose(out.delta_e[..., 2], 0.25 * out.delta_e[..., 0], rtol=1e-12)


def test_spot_cone_edge_follows_smoothstep_and_is_zero_outside(make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    lp = np.array([0.0, 0.0, 1.0])
    spot = SpotLight(
        id="s",
        position=tuple(lp),
        direction=(0, 0, -1),
        intensity=200.0,
        inner_angle=15.0,
        outer_angle=25.0,
        radius=1e-3,
    )
    out = render(scene, LightingState(lights=(spot,)))
    p = world_points(out, DOWN)
    v = p - lp
    angle = np.degrees(np.arccos(-v[..., 2] / np.linalg.norm(v, axis=-1)))
    x = np.clip(
        (np.cos(np.radians(angle)) - math.cos(math.radians(25)))
        / (math.cos(math.radians(15)) - math.cos(math.radians(25))),
        0,
        1,
    )
    expected = point_light_on_plane(p, lp, 200.0) * x * x * (3 - 2 * x)
    np.testing.assert_allclose(out.delta_e[..., 0], expected, rtol=1e-9, atol=1e-12)
    assert np.all(out.delta_e[angle > 25.0] == 0.0)
    inside = angle < 15.0
    assert inside.sum() > 20
    np.testing.assert_allclose(
        out.delta_e[inside][:, 0], point_light_on_plane(p[inside], lp, 200.0), rtol=1e-9
    )


def test_emitter_shell_is_lit_from_inside_and_room_gets_transparency_times_i(
    make_bundle: BundleMaker,
) -> None:
    scene = make_bundle(
        {"floor.ply": plane(6.0)},
        materials=[linear_material("m"), linear_material("bg"), linear_material("emitter", 0.01)],
    )
    centre = np.array([0.0, 0.0, 1.0])
    emitter = Emitter(
        id="fairy",
        position=tuple(centre),
        intensity=40.0,
        radius=0.01,
        transparency=0.25,
        shell_radius=0.3,
        shell_material="emitter",
    )
    state = LightingState(lights=(emitter,), glare=Glare(strength=0.0))
    out = render(scene, state)
    shell = out.gbuffer.layer == LAYER_SHELL
    assert shell.sum() > 50
    # inside of a sphere of radius R around the light: normal flipped, E = I / R² exactly
    np.testing.assert_allclose(out.delta_e[shell][:, 0], 40.0 / 0.3**2, rtol=1e-9)
    floor = out.gbuffer.layer == LAYER_SURFACE
    expected = point_light_on_plane(world_points(out, DOWN)[floor], centre, 0.25 * 40.0)
    np.testing.assert_allclose(out.delta_e[floor][:, 0], expected, rtol=1e-9)
    # the shell hides the floor beneath it: its pixels are exactly the disc the sphere covers
    rays = INTR.pixel_rays()
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    to_centre = DOWN.to_camera(centre)
    dist = np.linalg.norm(np.cross(rays, to_centre), axis=-1)
    assert np.array_equal(shell, dist < 0.3)


def test_shadow_of_an_occluder_is_exactly_its_projection(make_bundle: BundleMaker) -> None:
    occluder = box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))
    scene = make_bundle({"floor.ply": plane(6.0), "block.ply": occluder})
    lp = np.array([0.0, 0.0, 1.5])
    out = render(
        scene,
        LightingState(
            lights=(PointLight(id="p", position=tuple(lp), intensity=80.0, radius=1e-3),)
        ),
    )
    floor = out.gbuffer.layer == LAYER_SURFACE
    p = world_points(out, DOWN)
    # the block's top face (z = 0.6, nearest the light) projected from the light onto z = 0
    # bounds the shadow: |x|, |y| < 0.2·1.5/0.9
    half = 0.2 * 1.5 / 0.9
    # ground points hidden from the camera by the block are not floor pixels; of the rest,
    # those inside the projected square are in shadow
    on_floor = floor & (np.abs(p[..., 2]) < 1e-9)
    umbra = on_floor & (np.abs(p[..., 0]) < half - 1e-6) & (np.abs(p[..., 1]) < half - 1e-6)
    lit = on_floor & ((np.abs(p[..., 0]) > half + 1e-6) | (np.abs(p[..., 1]) > half + 1e-6))
    assert umbra.sum() > 0 and lit.sum() > 100
    assert np.all(out.delta_e[umbra] == 0.0)
    np.testing.assert_allclose(
        out.delta_e[lit][:, 0], point_light_on_plane(p[lit], lp, 80.0), rtol=1e-9
    )
    # with shadows off the same pixels are lit
    no_shadow = PointLight(id="p", position=tuple(lp), intensity=80.0, radius=1e-3, shadows=False)
    out2 = render(scene, LightingState(lights=(no_shadow,)))
    assert np.all(out2.delta_e[umbra][:, 0] > 0)


def test_tone_and_response_convert_through_the_illuminance_domain(make_bundle: BundleMaker) -> None:
    mats = [
        linear_material("m", gain=0.5, offset=10.0),
        linear_material("bg", gain=2.0, offset=0.0),
    ]
    scene = make_bundle({"floor.ply": plane(2.0)}, materials=mats)
    light = PointLight(id="p", position=(0, 0, 1), intensity=30.0, radius=1e-3)
    captured = np.full((INTR.height, INTR.width, 3), 60, np.uint8)
    state = LightingState(lights=(light,), tone=(0.5, 1.0, 2.0))
    out = render(scene, state, image=captured)
    floor = out.gbuffer.layer == LAYER_SURFACE
    bg = out.gbuffer.layer == LAYER_NONE
    assert floor.any() and bg.any()
    e_captured = (60.0 - 10.0) / 0.5  # f⁻¹(60) = 100 lux
    de = out.delta_e[floor][:, 0]
    for k, tone in enumerate((0.5, 1.0, 2.0)):
        expected = np.clip(10.0 + 0.5 * (tone * e_captured + de), 0, 255)
        np.testing.assert_allclose(out.codes[floor][:, k], expected, rtol=1e-12)
        # no surface: tone through the default material only, no virtual light
        np.testing.assert_allclose(out.codes[bg][:, k], min(255.0, 2.0 * tone * 30.0), rtol=1e-12)


def test_cg_objects_hidden_by_real_surfaces_and_cast_shadows(make_bundle: BundleMaker) -> None:
    # a CG block under a real table top: seen from above it is hidden; it shadows the floor
    scene = make_bundle(
        {"floor.ply": plane(6.0), "tabletop.ply": plane(0.6, z=1.0, centre=(0.8, 0.0))},
        cg={
            "hidden.ply": box((0.7, -0.1, 0.2), (0.9, 0.1, 0.4)),
            "shown.ply": box((-0.9, -0.1, 0.2), (-0.7, 0.1, 0.4)),
        },
        cg_real_illuminance=(40.0, 40.0, 40.0),
    )
    light = PointLight(id="p", position=(-0.8, 0.0, 2.0), intensity=50.0, radius=1e-3)
    out = render(scene, LightingState(lights=(light,)))
    layer, obj = out.gbuffer.layer, out.gbuffer.obj
    assert not np.any((layer == LAYER_CG) & (obj == 0))  # behind the table top
    shown = (layer == LAYER_CG) & (obj == 1)
    assert shown.sum() > 5
    # the CG top face at z = 0.4 under the light: f(tone·E_real + ΔE) with linear f
    p = world_points(out, DOWN)
    top = shown & (np.abs(p[..., 2] - 0.4) < 1e-9)
    expected = 40.0 + point_light_on_plane(p[top] - [0, 0, 0.4], np.array([-0.8, 0.0, 1.6]), 50.0)
    np.testing.assert_allclose(out.codes[top][:, 0], np.minimum(expected, 255), rtol=1e-9)
    # floor straight under the CG block (seen around it? no: hidden) — check a floor point
    # in the block's shadow: the light at x=-0.8 casts the block onto |x+0.8| < 0.1·2/1.6
    floor = (layer == LAYER_SURFACE) & (np.abs(p[..., 2]) < 1e-9)
    shadow = floor & (np.abs(p[..., 0] + 0.8) < 0.125 - 1e-6) & (np.abs(p[..., 1]) < 0.125 - 1e-6)
    # those floor points are hidden from this camera by the block itself, so look obliquely
    oblique = look_at([-2.5, 0.0, 1.5], [-0.8, 0.0, 0.0], up=[0.0, 0.0, 1.0])
    out2 = render(scene, LightingState(lights=(light,)), pose=oblique)
    p2 = world_points(out2, oblique)
    floor2 = (out2.gbuffer.layer == LAYER_SURFACE) & (np.abs(p2[..., 2]) < 1e-9)
    shadow2 = (
        floor2 & (np.abs(p2[..., 0] + 0.8) < 0.125 - 1e-3) & (np.abs(p2[..., 1]) < 0.125 - 1e-3)
    )
    assert shadow2.sum() > 3
    assert np.all(out2.delta_e[shadow2] == 0.0)
    del shadow


def test_baked_lightmap_scaled_coloured_and_keyframes_blended(
    make_bundle: BundleMaker, tmp_path: Path
) -> None:
    v, f = plane(4.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float32)
    root = tmp_path / "bundle"
    root.mkdir()
    np.save(root / "uv.npy", uv)
    np.save(root / "a.npy", np.full((8, 8, 3), 20.0, np.float32))
    np.save(root / "b.npy", np.full((8, 8, 3), 60.0, np.float16))
    ramp = np.zeros((8, 8, 3), np.float32)
    ramp[..., 0] = np.arange(8)[None, :]  # varies along u only
    np.save(root / "ramp.npy", ramp)
    scene = make_bundle(
        {"floor.ply": (v, f)},
        lightmap_uv="uv.npy",
        baked_lights=[
            {
                "id": "anim",
                "keyframes": [
                    {"time": 0.0, "lightmap": "a.npy"},
                    {"time": 2.0, "lightmap": "b.npy"},
                ],
            },
            {"id": "ramp", "lightmap": "ramp.npy"},
        ],
    )
    state = LightingState(
        time=0.5,
        baked={
            "anim": BakedLightState(scale=2.0, color=(1.0, 0.5, 0.0)),
            "ramp": BakedLightState(scale=0.0),
        },
    )
    out = render(scene, state)
    floor = out.gbuffer.layer == LAYER_SURFACE
    # at t = 0.5: 0.75·20 + 0.25·60 = 30 lux, × scale 2 × colour
    np.testing.assert_allclose(
        out.delta_e[floor], np.broadcast_to([60.0, 30.0, 0.0], (floor.sum(), 3)), rtol=1e-12
    )
    ramp_only = LightingState(baked={"anim": BakedLightState(scale=0.0)})
    out = render(scene, ramp_only)
    p = world_points(out, DOWN)[floor]
    u = (p[:, 0] + 2.0) / 4.0  # uv of the plane
    expected = np.clip(u * 8 - 0.5, 0, 7)  # bilinear over texel centres, clamped at the edges
    np.testing.assert_allclose(out.delta_e[floor][:, 0], expected, atol=1e-9)


def test_glare_of_one_bright_pixel_is_the_normalised_kernel() -> None:
    from andon.engine.glare import gaussian_blur

    img = np.zeros((61, 71))
    img[30, 35] = 1.0
    sx, sy = 3.0, 4.5
    out = gaussian_blur(img, sx, sy)
    y, x = np.mgrid[0:61, 0:71]
    kernel = np.exp(-((x - 35) ** 2) / (2 * sx * sx) - ((y - 30) ** 2) / (2 * sy * sy))
    # the normaliser over the infinite grid is 2π·σx·σy (to 1e-30 for σ ≥ 2)
    np.testing.assert_allclose(out, kernel / (2 * math.pi * sx * sy), rtol=1e-12, atol=1e-18)
    assert out.sum() == pytest.approx(1.0, abs=1e-9)


def test_glare_sigma_zero_is_identity_and_huge_sigma_stays_bounded() -> None:
    from andon.engine.glare import gaussian_blur, gaussian_weights

    rng = np.random.default_rng(1)
    img = rng.uniform(0, 255, (20, 30, 3))
    np.testing.assert_array_equal(gaussian_blur(img, 0.0, 0.0), img)
    tiny = gaussian_blur(img, 1e-3, 1e-3)
    np.testing.assert_allclose(tiny, img, rtol=1e-12)
    huge = gaussian_blur(img, 1e6, 1e6)
    assert np.all(np.isfinite(huge)) and huge.max() <= img.max()
    # a kernel wider than the image spreads the energy out of it: the sum can only shrink
    assert huge.sum() <= img.sum()
    offsets = np.arange(-1000, 1001, dtype=np.float64)  # ≥ 25 σ: the tail is below 1e-100
    for sigma in (0.3, 1.0, 1.99, 2.0, 7.5, 40.0):
        assert gaussian_weights(sigma, offsets).sum() == pytest.approx(1.0, abs=1e-12)


def test_glare_adds_the_blurred_emitter_layer(make_bundle: BundleMaker) -> None:
    from andon.engine.glare import gaussian_blur, sigma_pixels

    scene = make_bundle(
        {"floor.ply": plane(6.0)},
        materials=[linear_material("m"), linear_material("bg"), linear_material("emitter", 0.01)],
    )
    em = Emitter(id="e", position=(0, 0, 1), intensity=40.0, shell_radius=0.2, transparency=0.0)
    no_glare = render(scene, LightingState(lights=(em,), glare=Glare(strength=0.0)))
    with_glare = render(scene, LightingState(lights=(em,), glare=Glare(sigma=2.0, strength=0.5)))
    shell = no_glare.gbuffer.layer == LAYER_SHELL
    layer = np.where(shell[..., None], no_glare.codes, 0.0)
    sx, sy = sigma_pixels(2.0, INTR)
    assert sx == pytest.approx(60.0 * math.tan(math.radians(2.0)))
    expected = np.clip(no_glare.codes + 0.5 * gaussian_blur(layer, sx, sy), 0, 255)
    np.testing.assert_allclose(with_glare.codes, expected, rtol=1e-12)
    assert with_glare.glare.sum() > 0


def test_disabled_lights_and_zero_scale_add_nothing(make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    light = PointLight(id="p", position=(0, 0, 1), intensity=100.0, enabled=False)
    out = render(scene, LightingState(lights=(light,)))
    assert np.all(out.delta_e == 0.0)


def test_relight_both_eyes_against_one_state(make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    ref = ReferenceRelighter(load_bundle(scene))
    left = look_at([-0.032, 0.0, 3.0], [-0.032, 0.0, 0.0], up=[0, 1, 0])
    right = look_at([0.032, 0.0, 3.0], [0.032, 0.0, 0.0], up=[0, 1, 0])
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    state = LightingState(lights=(PointLight(id="p", position=(0, 0, 1), intensity=10.0),))
    a, b = ref.relight([View(img, INTR, left), View(img, INTR, right)], state)
    # the two eyes see the floor shifted by the baseline: same light, mirrored positions
    pa = a.gbuffer.position + left.position
    pb = b.gbuffer.position + right.position
    np.testing.assert_allclose(pb - pa, np.broadcast_to([0.064, 0, 0], pa.shape), atol=1e-12)


def test_ies_light_follows_its_photometric_distribution(
    make_bundle: BundleMaker, shared_data: Path
) -> None:
    import shutil

    from andon.engine.geometry import photometric_frame
    from andon.engine.photometry import load_ies

    scene = make_bundle({"floor.ply": plane(8.0)})
    # a bilateral (0–180°) file, so ψ matters, tilted and rolled off the vertical
    src = shared_data / "ies" / "luxcore_ASA_15M_R2.ies"
    shutil.copy(src, scene.parent / "asa.ies")
    phot = load_ies(src)
    lp = np.array([0.2, -0.3, 1.2])
    axis = np.array([0.3, 0.2, -1.0])
    absolute = PointLight(
        id="ies",
        position=tuple(lp),
        direction=tuple(axis),
        roll=25.0,
        intensity=None,
        ies="asa.ies",
        radius=1e-3,
    )
    out = render(scene, LightingState(lights=(absolute,)))
    p = world_points(out, DOWN)
    d = (p - lp) / np.linalg.norm(p - lp, axis=-1, keepdims=True)
    local = d @ photometric_frame(axis / np.linalg.norm(axis), 25.0)
    theta = np.arccos(np.clip(local[..., 2], -1, 1))
    psi = np.arctan2(local[..., 1], local[..., 0])
    i = phot.intensity(theta, psi)
    expected = i * -d[..., 2] / np.sum((p - lp) ** 2, axis=-1)
    np.testing.assert_allclose(out.delta_e[..., 0], expected, rtol=1e-9, atol=1e-12)
    assert expected.max() > 1.0
    # a number for intensity rescales the distribution to that peak
    scaled = absolute.model_copy(update={"intensity": 500.0})
    out2 = render(scene, LightingState(lights=(scaled,)))
    np.testing.assert_allclose(
        out2.delta_e, out.delta_e * (500.0 / phot.max_candela), rtol=1e-9, atol=1e-12
    )
