"""The per-pixel lights' ΔE from a reduced-resolution pass (GpuSettings.live_scale), held to
the float64 reference: it interpolates only among texels of each pixel's own plane, so what
it adds to the exact path's error lies at geometric and shadow edges, with a stated bound."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from andon.engine.agreement import compare
from andon.engine.bundle import load_bundle
from andon.engine.geometry import Intrinsics, look_at
from andon.engine.gl import GlContext, GlEngine, GpuSettings
from andon.engine.lighting import Emitter, LightingState, PointLight, SpotLight
from andon.engine.reference import ReferenceRelighter, View
from tests.conftest import BundleMaker, box, plane


@pytest.fixture(scope="module")
def gl() -> Iterator[GlContext]:
    with GlContext() as context:
        yield context


def test_demo_scene_agrees_with_half_resolution_live_lights(gl: GlContext, tmp_path: Path) -> None:
    """Every light per pixel (no illuminance map) at 160×120 per eye, its ΔE worked out on
    80×60. Measured: 11–40 unexplained pixels of 19 200 (0.06–0.21 %), interior 99.65–99.9 %
    within one code, interior at most 8 codes off; interpolating across planes (plain
    bilinear) gives 135–164, 98.6–98.9 % and 20, and fails each bound."""
    from andon.engine.demo import build_demo, demo_state, path_pose, view_poses

    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=96))
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    path = bundle.scene.camera_paths[0]
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
    reduced = GlEngine(bundle, GpuSettings(illum_map=False, live_scale=2), context=gl)
    exact = GlEngine(bundle, GpuSettings(illum_map=False), context=gl)
    with reduced, exact:
        for t in (1.0, 2.0):
            poses = view_poses(rig, path_pose(path, t))
            views = [View(ref.capture(intr, p), intr, p) for p in poses]
            state = demo_state(t)
            out = reduced.relight(views, state)
            assert reduced.stats.variant["LIVE_REDUCED"]
            base = exact.relight(views, state)
            assert not exact.stats.variant["LIVE_REDUCED"]
            for o, b, r, v in zip(out, base, ref.relight(views, state), views, strict=True):
                a = compare(o, r, v, state, ref)
                e = compare(b, r, v, state, ref)
                assert a.unexplained <= 0.003 * o.shape[0] * o.shape[1], a
                assert a.interior_within_1 >= 0.995, a
                assert a.interior_max <= 10, a
                assert a.psnr_db >= e.psnr_db - 2.5, (a, e)


def test_still_lights_need_no_reduced_pass(gl: GlContext, tmp_path: Path) -> None:
    """Only the per-pixel lights go through the reduced pass: once every light is in the
    illuminance map the frame has no such pass, and the output is the default path's."""
    from andon.engine.demo import build_demo, demo_state, path_pose, view_poses

    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=96))
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    poses = view_poses(rig, path_pose(bundle.scene.camera_paths[0], 1.0))
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
    views = [View(ref.capture(intr, p), intr, p) for p in poses]
    # without the fairy (an emitter: per pixel by the engine's rule), every light still
    base = demo_state(1.0)
    state = base.model_copy(
        update={"lights": tuple(x for x in base.lights if not isinstance(x, Emitter))}
    )
    reduced = GlEngine(bundle, GpuSettings(live_scale=2), context=gl)
    default = GlEngine(bundle, GpuSettings(), context=gl)
    with reduced, default:
        for k in range(3):
            a = reduced.relight(views, state.model_copy(update={"version": k}))
            b = default.relight(views, state.model_copy(update={"version": k}))
        assert reduced.stats.lights_cached == reduced.stats.lights_used > 0
        assert not reduced.stats.variant["LIVE_REDUCED"]
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x, y)


@pytest.mark.parametrize("scale", [2, 3])
def test_odd_sizes_and_the_seam_between_eyes(
    gl: GlContext, make_bundle: BundleMaker, scale: int
) -> None:
    """Views whose size the scale does not divide (95×71 on ⌈95/s⌉×⌈71/s⌉), side by side:
    the columns at each eye's borders (the floor, lit smoothly) within one code of the
    reference in both eyes, so neither eye reads the other's texels at the seam; elsewhere
    the coarser ΔE blurs the block's shadow and the cone's edge."""
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.0), (0.2, 0.2, 0.3))}
    )
    state = LightingState(
        lights=(
            PointLight(id="p", position=(0.6, 0.2, 1.2), intensity=60.0),
            SpotLight(
                id="s",
                position=(-1.0, -0.5, 1.8),
                direction=(1, 0.5, -1.5),
                intensity=150,
                outer_angle=45,
                inner_angle=35,
            ),
        )
    )
    intr = Intrinsics(fx=70.0, fy=70.0, cx=47.0, cy=35.0, width=95, height=71)
    poses = [look_at([x, -0.6, 2.5], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0]) for x in (-0.05, 0.05)]
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    views = [View(np.full((71, 95, 3), 90, np.uint8), intr, p) for p in poses]
    settings = GpuSettings(illum_map=False, live_scale=scale)
    with GlEngine(bundle, settings, context=gl) as engine:
        out = engine.relight(views, state)
        assert engine.stats.variant["LIVE_REDUCED"]
    for o, r, v in zip(out, ref.relight(views, state), views, strict=True):
        d = np.abs(o.astype(int) - r.image.astype(int)).max(-1)
        assert d[:, :3].max() <= 1 and d[:, -3:].max() <= 1
        a = compare(o, r, v, state, ref)
        # the blurred band grows with the scale: measured 0.18 % (s = 2) and 1.8 % (s = 3)
        assert a.unexplained <= 0.003 * scale**2 * o.shape[0] * o.shape[1], a


def test_live_scale_is_checked() -> None:
    for bad in (0, 5, 1.5):
        with pytest.raises(ValueError, match="live_scale"):
            GpuSettings(live_scale=bad)  # type: ignore[arg-type]
