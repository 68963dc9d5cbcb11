"""The GL engine held to the float64 reference on llvmpipe (or a GPU), with stated
tolerances: at least 99.9 % of pixels within one code value, and every pixel further off
explained as a geometric edge or a shadow-map edge (`andon.engine.agreement`)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from andon.engine.agreement import compare
from andon.engine.bundle import load_bundle
from andon.engine.geometry import Intrinsics, Pose, look_at
from andon.engine.gl import GlContext, GlEngine, GpuSettings
from andon.engine.gl.glare_pass import glare_plan
from andon.engine.glare import sigma_pixels
from andon.engine.lighting import (
    BakedLightState,
    Emitter,
    Glare,
    LightingState,
    PointLight,
    SpotLight,
)
from andon.engine.photometry import axial_ies_text
from andon.engine.reference import ReferenceRelighter, View
from tests.conftest import BundleMaker, box, linear_material, plane

INTR = Intrinsics(fx=70.0, fy=70.0, cx=47.5, cy=35.5, width=96, height=72)
DOWN = look_at([0.0, -0.5, 3.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])


@pytest.fixture(scope="module")
def gl() -> Iterator[GlContext]:
    """One context for the module; a machine without one fails here (never skips)."""
    with GlContext() as context:
        assert context.ctx.error == "GL_NO_ERROR"
        yield context


@pytest.fixture(autouse=True)
def _gl_errors(gl: GlContext) -> Iterator[None]:
    assert gl.ctx.error == "GL_NO_ERROR"
    yield
    assert gl.ctx.error == "GL_NO_ERROR"


def run_both(
    gl: GlContext,
    scene: Path,
    state: LightingState,
    poses: list[Pose] | None = None,
    intr: Intrinsics = INTR,
    settings: GpuSettings | None = None,
    image: np.ndarray | None = None,
) -> list[tuple[np.ndarray, object, View]]:
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    poses = poses or [DOWN]
    views = []
    for p in poses:
        img = image if image is not None else np.full((intr.height, intr.width, 3), 90, np.uint8)
        views.append(View(img, intr, p))
    with GlEngine(bundle, settings, context=gl) as engine:
        out = engine.relight(views, state)
    refs = ref.relight(views, state)
    return [(o, compare(o, r, v, state, ref), v) for o, r, v in zip(out, refs, views, strict=True)]


def _demo_views(folder: Path) -> tuple[Any, ReferenceRelighter, list[View]]:
    """The demo scene (lightmaps at 96²) built under `folder`, its reference, and both eyes'
    captures at 1 s along its camera path, at a quarter of the rig's resolution."""
    from andon.engine.demo import build_demo, path_pose, view_poses

    bundle = load_bundle(build_demo(folder / "demo", lightmap_resolution=96))
    rig = bundle.scene.rig("hmd")
    poses = view_poses(rig, path_pose(bundle.scene.camera_paths[0], 1.0))
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
    ref = ReferenceRelighter(bundle)
    return bundle, ref, [View(ref.capture(intr, p), intr, p) for p in poses]


def assert_agrees(results: list[tuple[np.ndarray, object, View]], within: float = 0.999) -> None:
    for _, a, _ in results:
        assert a.unexplained == 0, a  # type: ignore[attr-defined]
        assert a.within_1 >= within or a.off_pixels <= 2, a  # type: ignore[attr-defined]
        assert a.interior_max <= 1, a  # type: ignore[attr-defined]


def test_every_shader_variant_compiles(gl: GlContext) -> None:
    from andon.engine.gl.shaders import SHADER_DIR, build_program

    flags = ["HAS_TABLE", "HAS_IES", "HAS_SHADOWS", "GLARE"]
    base = {
        "N_VIEWS": 2,
        "N_LIGHTS": 2,
        "N_LIVE": 1,
        "N_MAT": 3,
        "N_CG": 1,
        "N_BAKED": 1,
        "N_CACHED": 1,
        "N_TABLE_ROWS": 3,
        "LUT_SIZE": 64,
    }
    slots = {"SLOT_KINDS": "1, 2", "SLOT_SHADOWS": "1, 2", "SLOT_IES": "1, 0"}
    for k in range(len(flags) + 1):
        defines = dict(base, **{f: True for f in flags[:k]})
        build_program(gl.ctx, "relight.glsl", defines).release()
        build_program(gl.ctx, "relight.glsl", dict(defines, **slots)).release()
        for layer in (1, 2):
            build_program(gl.ctx, "forward.glsl", dict(defines, LAYER=layer, **slots)).release()
            moving = dict(defines, LAYER=layer, SLOT_SHADOW_MOVING="1, 0", **slots)
            build_program(gl.ctx, "forward.glsl", moving).release()
            live = dict(defines, LAYER=layer, **slots)
            build_program(gl.ctx, "forward.glsl", dict(live, LIVE_REDUCED=True)).release()
            build_program(gl.ctx, "live.glsl", dict(live, LIVE_PASS=True)).release()
        if defines.get("HAS_TABLE"):
            build_program(
                gl.ctx, "forward.glsl", dict(defines, LAYER=1, ONLY_TABLES=True)
            ).release()
        build_program(gl.ctx, "shell.glsl", dict(defines, FORWARD=True, **slots)).release()
        shell = dict(defines, FORWARD=True, GLARE_LAYER=True, **slots)
        build_program(gl.ctx, "shell.glsl", shell).release()
        build_program(gl.ctx, "shell.glsl", dict(shell, MESH=True)).release()
        build_program(gl.ctx, "background.glsl", defines).release()
    build_program(
        gl.ctx, "relight.glsl", dict(base, N_LIGHTS=0, N_LIVE=0, N_CG=0, N_BAKED=0, N_CACHED=0)
    ).release()
    for name in ("gbuffer.glsl", "shell.glsl", "depth.glsl", "copy.glsl"):
        build_program(gl.ctx, name).release()
    build_program(gl.ctx, "shell.glsl", {"MESH": True}).release()
    for levels in (1, 2, 3):
        for views in (1, 2):
            build_program(gl.ctx, "downsample.glsl", {"LEVELS": levels, "VIEWS": views}).release()
    build_program(gl.ctx, "shadow.glsl", {"PARABOLOID": True}).release()
    build_program(gl.ctx, "shadow.glsl").release()
    build_program(gl.ctx, "glare.glsl", {"TAPS": 5}).release()
    build_program(gl.ctx, "glare.glsl", {"TAPS": 1, "COMPOSITE": True}).release()
    for dimmed in (1, 2):  # lights read from their own maps while their dimmers move
        read = dict(base, CACHED_CG=True, N_DIMMED=dimmed, N_DIMMED_CG=dimmed)
        build_program(gl.ctx, "relight.glsl", read).release()
        build_program(gl.ctx, "forward.glsl", dict(read, LAYER=1)).release()
        build_program(gl.ctx, "forward.glsl", dict(read, LAYER=2)).release()
    for maps in range(9):  # the illuminance map's sums
        build_program(gl.ctx, "texels_sum.glsl", {"N_MAPS": maps, "N_BAKED": 2}).release()
        if maps:
            build_program(gl.ctx, "texels_sum.glsl", {"N_MAPS": maps}).release()
    assert {p.name for p in SHADER_DIR.glob("*.glsl")} >= {"relight.glsl", "lights.glsl"}


def test_shader_errors_name_the_file(gl: GlContext) -> None:
    from andon.engine.gl.context import GlError
    from andon.engine.gl.shaders import build_program

    with pytest.raises(
        GlError,
        match=r"(?s)relight.glsl .*N_MAT.*files: 0 = relight.glsl, 1 = fullscreen.glsl, "
        r"2 = shade.glsl, 3 = response.glsl",
    ):
        build_program(gl.ctx, "relight.glsl", {"N_LIGHTS": 1})  # N_MAT missing


def test_rasterised_pixels_land_within_0_1_px_of_cv2_project_points(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    scene = make_bundle({"floor.ply": plane(20.0), "wall.ply": box((-1, 1, 0), (1, 1.2, 2))})
    rng = np.random.default_rng(5)
    bundle = load_bundle(scene)
    with GlEngine(bundle, context=gl) as engine:
        for _ in range(5):
            intr = Intrinsics(
                float(rng.uniform(50, 120)),
                float(rng.uniform(50, 120)),
                float(rng.uniform(20, 70)),
                float(rng.uniform(15, 50)),
                96,
                72,
            )
            pose = look_at(rng.uniform([-2, -4, 1], [2, -2, 3]), rng.uniform([-1, 0, 0], [1, 1, 1]))
            img = np.zeros((72, 96, 3), np.uint8)
            engine.relight([View(img, intr, pose)], LightingState())
            g0 = engine.gbuffer()[0]
            hit = g0[..., 3] > 0
            world = g0[..., :3][hit].astype(np.float64) + pose.position
            view = pose.inverse_matrix()
            rvec, _ = cv2.Rodrigues(view[:3, :3])
            uv, _ = cv2.projectPoints(world, rvec, view[:3, 3], intr.matrix, None)
            vv, uu = np.nonzero(hit)
            err = np.abs(uv[:, 0, :] - np.column_stack([uu, vv]))
            assert hit.sum() > 1000
            assert err.max() < 0.1


def test_point_spot_and_tone_agree(gl: GlContext, make_bundle: BundleMaker) -> None:
    mats = [linear_material("m", 0.6, 5.0), linear_material("bg", 1.5)]
    scene = make_bundle({"floor.ply": plane(6.0)}, materials=mats)
    state = LightingState(
        lights=(
            PointLight(id="p", position=(0.4, 0.2, 1.0), intensity=60.0, color=(1, 0.7, 0.4)),
            SpotLight(
                id="s",
                position=(-0.5, 0.0, 1.5),
                direction=(0.2, 0.1, -1),
                intensity=300,
                inner_angle=10,
                outer_angle=25,
            ),
        ),
        tone=(0.5, 0.6, 0.7),
    )
    assert_agrees(run_both(gl, scene, state))


def test_table_and_power_materials_agree(gl: GlContext, make_bundle: BundleMaker) -> None:
    table = {"kind": "table", "lux": [0, 20, 50, 120, 400], "code": [3, 60, 110, 180, 250]}
    power = {"kind": "power", "scale": 18.0, "exponent": 0.45, "offset": 2.0}
    mats = [
        {"id": "m", "response": {"r": table, "g": power, "b": table}},
        {"id": "bg", "response": {"r": power, "g": table, "b": power}},
    ]
    scene = make_bundle({"floor.ply": plane(3.0)}, materials=mats)
    state = LightingState(
        lights=(PointLight(id="p", position=(0, 0, 0.8), intensity=40.0),), tone=(0.4, 0.4, 0.4)
    )
    rng = np.random.default_rng(2)
    image = rng.integers(0, 256, (INTR.height, INTR.width, 3), dtype=np.uint8)
    assert_agrees(run_both(gl, scene, state, image=image))


def test_tables_of_few_knots_are_compiled_in_exactly(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """A material whose channels are all tables of few knots is drawn with its curves and
    their inverses as constants: the expressions equal the curve (float64) at and between
    its knots and its inverse at every integer code (flat runs, a dead zone and the
    saturated top included), and the frame agrees with the reference with the constants
    and with the lookup tables alike."""
    from andon.engine.gl.scene_gpu import _closed_table_defines
    from andon.engine.response import TableResponse

    chans = (
        TableResponse(lux=[5, 20, 50, 120, 400], code=[3, 60, 110, 180, 250]),
        TableResponse(lux=[0, 30, 90], code=[10, 100, 230]),
        TableResponse(lux=[10, 40, 80, 200], code=[0, 50, 50, 200]),  # dead zone, flat run
    )
    defines = _closed_table_defines(chans)
    assert defines is not None
    e = np.concatenate([np.linspace(-5.0, 600.0, 2001), [5, 20, 50, 120, 400, 30, 90]])
    for k, ch in enumerate(chans):
        expr = defines[f"TABLE_F{k}(e)"].replace("clamp", "np.clip")
        np.testing.assert_allclose(eval(expr, {"np": np, "e": e}), ch.forward(e), atol=1e-9)
        glsl = {"clamp": np.clip, "sign": np.sign, "max": np.maximum}
        codes = np.arange(256.0)
        inverse = eval(defines[f"TABLE_I{k}(c)"], glsl, {"c": codes})
        np.testing.assert_allclose(inverse, ch.inverse(codes), rtol=1e-12, atol=1e-9)
    many = TableResponse(lux=list(np.linspace(0.0, 400.0, 40)), code=list(np.linspace(0, 250, 40)))
    assert _closed_table_defines((many, many, many)) is None  # keeps its lookup table

    docs = [c.model_dump() for c in chans]
    mats = [
        {"id": "m", "response": {"r": docs[0], "g": docs[1], "b": docs[2]}},
        {"id": "bg", "response": {"r": docs[1], "g": docs[2], "b": docs[0]}},
    ]
    scene = make_bundle({"floor.ply": plane(3.0)}, materials=mats)
    state = LightingState(
        lights=(PointLight(id="p", position=(0, 0, 0.8), intensity=40.0),), tone=(0.4, 0.4, 0.4)
    )
    image = np.random.default_rng(4).integers(0, 256, (INTR.height, INTR.width, 3), np.uint8)
    for closed in (True, False):
        settings = GpuSettings(closed_tables=closed)
        with GlEngine(load_bundle(scene), settings, context=gl) as engine:
            assert any(m >= 0 for _, _, m in engine.gpu.draws) == closed
        assert_agrees(run_both(gl, scene, state, settings=settings, image=image))


def test_emitter_shell_and_glare_agree(gl: GlContext, make_bundle: BundleMaker) -> None:
    mats = [linear_material("m"), linear_material("bg"), linear_material("emitter", 0.02)]
    scene = make_bundle({"floor.ply": plane(6.0)}, materials=mats)
    for sigma, max_sigma in ((0.0, 3.0), (1.5, 30.0), (1.5, 3.0)):
        state = LightingState(
            lights=(
                Emitter(
                    id="e",
                    position=(0.1, 0.1, 0.8),
                    intensity=20.0,
                    shell_radius=0.15,
                    transparency=0.4,
                    shadows=False,
                ),
            ),
            glare=Glare(sigma=sigma, strength=0.7),
        )
        results = run_both(gl, scene, state, settings=GpuSettings(glare_max_sigma=max_sigma))
        if max_sigma >= 30.0 or sigma == 0.0:
            assert_agrees(results)
        else:
            # σ = 1.83 px blurred on a half-resolution layer: the documented approximation
            for _, a, _ in results:
                assert a.within_1 >= 0.99 and a.max_diff <= 6, a  # type: ignore[attr-defined]


@pytest.mark.parametrize("forward", [True, False])
def test_emitter_with_a_shell_mesh_agrees(
    gl: GlContext, make_bundle: BundleMaker, forward: bool
) -> None:
    """An emitter whose shell is a mesh of the bundle (an octahedron and a box, scaled by
    shell_radius about the light; a sphere beside them) is drawn as that mesh, lit from
    inside with its interpolated vertex normals, hiding what lies behind it and feeding the
    glare: the frame agrees with the reference (it was drawn as a sphere)."""
    from andon.engine.meshes import write_ply

    mats = [linear_material("m"), linear_material("bg"), linear_material("emitter", 0.02)]
    scene = make_bundle({"floor.ply": plane(6.0)}, materials=mats)
    octa = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    faces = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    write_ply(scene.parent / "octa.ply", octa, np.array(faces))
    write_ply(scene.parent / "box.ply", *box((-1.0, -0.5, -0.7), (1.0, 0.5, 0.7)))
    lights = (
        Emitter(
            id="o",
            position=(0.15, 0.1, 0.8),
            intensity=20.0,
            shell_radius=0.25,
            shell_mesh="octa.ply",
            transparency=0.4,
            shadows=False,
        ),
        Emitter(
            id="b",
            position=(-0.5, -0.3, 0.5),
            intensity=8.0,
            shell_radius=0.2,
            shell_mesh="box.ply",
            transparency=0.6,
            shadows=False,
        ),
        Emitter(  # a sphere beside them
            id="s",
            position=(0.6, -0.5, 0.4),
            intensity=5.0,
            shell_radius=0.1,
            shadows=False,
        ),
    )
    for glare in (Glare(sigma=0.0, strength=0.0), Glare(sigma=1.5, strength=0.7)):
        state = LightingState(lights=lights, glare=glare)
        settings = GpuSettings(forward=forward, glare_max_sigma=30.0)
        assert_agrees(run_both(gl, scene, state, settings=settings))


@pytest.mark.parametrize("max_sigma", [30.0, 1.0])
def test_glare_layer_left_by_earlier_frames_reads_as_zero(
    gl: GlContext, make_bundle: BundleMaker, max_sigma: float
) -> None:
    """Each frame clears the glare layer only where its own shells can be (downsampled:
    their rectangle; at full resolution: all the blur reads), the rest is read as zero: a
    frame after others whose emitter stood elsewhere in view equals that frame from a fresh
    engine, pixel for pixel — with the GL's texture barrier and with the wait instead."""
    mats = [linear_material("m"), linear_material("bg"), linear_material("emitter", 0.02)]
    scene = make_bundle({"floor.ply": plane(6.0)}, materials=mats)
    bundle = load_bundle(scene)
    views = [View(np.full((INTR.height, INTR.width, 3), 90, np.uint8), INTR, DOWN)]

    def state(x: float) -> LightingState:
        emitter = Emitter(
            id="e", position=(x, 0.1, 0.8), intensity=20.0, shell_radius=0.15, shadows=False
        )
        return LightingState(lights=(emitter,), glare=Glare(sigma=1.5, strength=0.7))

    settings = GpuSettings(glare_max_sigma=max_sigma)
    levels, _, _ = glare_plan(sigma_pixels(1.5, INTR)[0], INTR.width, INTR.height, max_sigma)
    assert (levels > 0) == (max_sigma < 30.0)
    assert gl.has_texture_barrier  # OpenGL 4.5: llvmpipe, and every current GPU driver
    with GlEngine(bundle, settings, context=gl) as fresh:
        want = fresh.relight(views, state(0.1))
    for barrier in (True, False):
        with GlEngine(bundle, settings, context=gl) as engine:
            if not barrier:
                engine.glare._barrier = gl.wait
            for x in (-0.3, 0.35, -0.05):  # the shell elsewhere, then overlapping it
                engine.relight(views, state(x))
            got = engine.relight(views, state(0.1))
        assert engine.stats.glare
        np.testing.assert_array_equal(got[0], want[0])


@pytest.mark.parametrize("levels", [1, 2, 3])
def test_glare_downsampling_is_the_mean_of_each_block(gl: GlContext, levels: int) -> None:
    """One pass of filtered fetches averages each 2^k × 2^k block exactly (float32), and
    blocks outside each view's lit rectangle (what the frame's shells may have written)
    come out zero whatever the layer holds there."""
    from andon.engine.gl.shaders import build_program

    ctx = gl.ctx
    rng = np.random.default_rng(7)
    w, h = 48, 40  # two views of 24 × 40
    layer = (rng.random((h, w, 4)) * 255.0).astype(np.float32)
    src = ctx.texture((w, h), 4, layer.tobytes(), dtype="f4")
    src.filter = (ctx.LINEAR, ctx.LINEAR)
    n = 2**levels
    dst = ctx.texture((w // n, h // n), 4, dtype="f4")
    fbo = ctx.framebuffer([dst])
    prog = build_program(ctx, "downsample.glsl", {"LEVELS": levels, "VIEWS": 2})
    vao = ctx.vertex_array(prog, [])
    ew = 24 // n
    # view 0: the whole view; view 1: low-resolution texels x 1..ew-2, y 1..2 (of its own)
    lit = np.array([[0, 0, ew, h // n], [ew + 1, 1, 2 * ew - 1, 3]], dtype=np.float32)
    try:
        src.use(0)
        prog["u_source"].value = 0
        prog["u_eye_width"].value = ew
        prog["u_lit"].write(lit.tobytes())
        fbo.use()
        fbo.viewport = (0, 0, w // n, h // n)
        vao.render(vertices=3)
        got = np.frombuffer(dst.read(), np.float32).reshape(h // n, w // n, 4)[..., :3]
    finally:
        gl.park()
        for obj in (vao, prog, fbo, dst, src):
            obj.release()
    blocks = layer[: h // n * n, : w // n * n, :3].reshape(h // n, n, w // n, n, 3)
    want = blocks.mean(axis=(1, 3))
    inside = np.zeros(want.shape[:2], dtype=bool)
    inside[:, :ew] = True
    inside[1:3, ew + 1 : 2 * ew - 1] = True
    want[~inside] = 0.0
    assert want[inside].min() > 0.0  # the layer is non-zero everywhere: the mask shows
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-3)


def test_ies_light_and_baked_lightmap_agree(
    gl: GlContext, make_bundle: BundleMaker, shared_data: Path, tmp_path: Path
) -> None:
    import shutil

    v, f = plane(4.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float32)
    scene = make_bundle(
        {"floor.ply": (v, f)},
        lightmap_uv="uv.npy",
        baked_lights=[{"id": "lamp", "lightmap": "lamp.npy"}],
    )
    root = scene.parent
    np.save(root / "uv.npy", uv)
    yy, xx = np.mgrid[0:16, 0:16]
    lm = np.stack([xx * 3.0, yy * 2.0, (xx + yy) * 1.0], -1).astype(np.float32)
    np.save(root / "lamp.npy", lm)
    shutil.copy(shared_data / "ies" / "luxcore_ASA_15M_R2.ies", root / "asa.ies")
    state = LightingState(
        lights=(
            PointLight(
                id="ies",
                position=(0.3, 0.0, 1.0),
                direction=(0.2, 0.1, -1),
                roll=30.0,
                intensity=200.0,
                ies="asa.ies",
            ),
        ),
        baked={"lamp": BakedLightState(scale=0.8, color=(1.0, 0.5, 0.9))},
    )
    assert_agrees(run_both(gl, scene, state))


def test_an_ies_files_tilt_scales_the_light_as_the_luminaire_is_mounted(
    gl: GlContext, make_bundle: BundleMaker, shared_data: Path
) -> None:
    """A file with TILT=INCLUDE (lamp output against the luminaire's tilt): the light is
    scaled by its factor at the light's tilt, as ies2rad does in the bake — the reference's
    illuminance is the distribution's times 0.9 aimed 45° from down and 0.75 aimed
    sideways (the file's factors), and the GL frame agrees with it, per pixel and from the
    illuminance map (the tilt was ignored by both)."""
    import shutil

    from andon.engine.geometry import photometric_frame

    scene = make_bundle({"floor.ply": plane(6.0)})
    shutil.copy(shared_data / "ies" / "photompy_tilt_include_v19.ies", scene.parent / "t.ies")
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    phot = bundle.photometry("t.ies")
    pts = np.array([[0.4, -0.3, 0.0], [-0.2, 0.5, 0.0], [1.0, 0.2, 0.0]])
    normals = np.tile([0.0, 0.0, 1.0], (3, 1))
    for direction, factor in (((0, 0, -1), 1.0), ((1, 0, -1), 0.9), ((1, 0, 0), 0.75)):
        light = PointLight(
            id="t", position=(0.0, 0.0, 1.2), direction=direction, intensity=None, ies="t.ies"
        )
        lit = ref.light_illuminance(light, pts, normals, np.zeros(3), None)
        d = pts - np.asarray(light.position)
        dist = np.linalg.norm(d, axis=1)
        local = (d / dist[:, None]) @ photometric_frame(light.direction, light.roll)
        expected = phot.intensity_local(local) * (-d[:, 2] / dist) / dist**2 * factor
        np.testing.assert_allclose(lit, expected, rtol=1e-12)
        state = LightingState(lights=(light.model_copy(update={"shadows": False}),))
        for settings in (GpuSettings(illum_map=False), GpuSettings(illum_map_resolution=256)):
            assert_agrees(run_both(gl, scene, state, settings=settings), 0.99)


def test_axial_ies_with_few_angles_is_compiled_in_and_agrees(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """An axially symmetric file with few polar angles is evaluated as its own
    piecewise-linear curve in θ (no texture: SLOT_IES 3), zero past its last angle, and
    agrees with the reference; a file with more angles keeps the texture."""
    v, f = plane(4.0)
    scene = make_bundle({"floor.ply": (v, f)})
    # polar angles 90–180°: dark up to 90°, lit (and not zero) from it on
    angles = np.arange(90.0, 181.0, 15.0)
    cd = [200.0, 260.0, 330.0, 400.0, 450.0, 490.0, 500.0]
    (scene.parent / "few.ies").write_text(axial_ies_text(angles, cd), newline="")
    state = LightingState(
        lights=(
            PointLight(
                id="few", position=(0.2, 0.1, 0.8), direction=(1.0, 0.0, 0.4), ies="few.ies"
            ),
        )
    )
    results = run_both(gl, scene, state)
    assert_agrees(results)
    image = results[0][0].astype(int)
    assert image.max() - image.min() > 40  # the cut at 90° and the rise are in view
    bundle = load_bundle(scene)
    with GlEngine(bundle, context=gl) as engine:
        engine.relight([View(np.full((72, 96, 3), 90, np.uint8), INTR, DOWN)], state)
        assert engine.stats.variant["SLOT_IES"] == "3"


def _baked_plane(make_bundle: BundleMaker, lightmap: np.ndarray) -> Path:
    """A 4 m floor whose two triangles map the whole lightmap atlas, with one baked light
    ("lamp") whose lightmap is `lightmap` (h, w, 3) lux."""
    v, f = plane(4.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float32)
    scene = make_bundle(
        {"floor.ply": (v, f)},
        lightmap_uv="uv.npy",
        baked_lights=[{"id": "lamp", "lightmap": "lamp.npy"}],
    )
    np.save(scene.parent / "uv.npy", uv)
    np.save(scene.parent / "lamp.npy", lightmap.astype(np.float32))
    return scene


def test_still_baked_lightmaps_fold_into_the_illuminance_map(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """Once its keyframe time is still, a baked light is read from the illuminance map's sum
    (resampled at its texels) instead of its own lightmap; while its gains change (a
    dimmer drag) the sum keeps its gains and the pass samples the lightmap times the
    change, which joins the sum once the gains stand (by difference, or afresh when a gain
    falls below a quarter): every frame agrees with the reference."""
    yy, xx = np.mgrid[0:16, 0:16]
    # a bright spot on a smooth ramp: a curvature the resampling must keep
    lm = np.stack([xx * 3.0, yy * 2.0, 40.0 * np.exp(-((xx - 7) ** 2 + (yy - 9) ** 2) / 6.0)], -1)
    bundle = load_bundle(_baked_plane(make_bundle, lm))
    ref = ReferenceRelighter(bundle)
    view = View(np.full((INTR.height, INTR.width, 3), 90, np.uint8), INTR, DOWN)
    state = LightingState(baked={"lamp": BakedLightState(scale=0.8, color=(1.0, 0.5, 0.9))})
    dimmed = state.model_copy(
        update={"baked": {"lamp": BakedLightState(scale=0.3, color=(1.0, 0.5, 0.9))}}
    )
    dark = state.model_copy(
        update={"baked": {"lamp": BakedLightState(scale=0.1, color=(1.0, 0.5, 0.9))}}
    )
    with GlEngine(bundle, GpuSettings(illum_map_resolution=256), context=gl) as engine:
        folded, sampled = [], []
        for k, s in enumerate([state] * 3 + [dimmed] * 8 + [dark] * 18):
            out = engine.relight([view], s.model_copy(update={"version": k}))[0]
            folded.append(engine.stats.baked_folded)
            sampled.append(engine.stats.variant["N_BAKED"] > 0)
            assert_agrees([(out, compare(out, ref.relight([view], s)[0], view, s, ref), view)])
    assert folded == [False] + [True] * 28
    # edits three and eight frames apart count as steps of one movement (settle.py): each
    # gain is read from the lightmaps until it has stood twice as long, then summed
    assert sampled == [True] + [False] * 2 + [True] * 5 + [False] * 3 + [True] * 15 + [False] * 3


def test_a_baked_light_at_scale_zero_joins_the_sum_and_leaves_it(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """A baked light whose dimmer stands at zero while its keyframe time is still joins the
    sum at zero gain (it failed every frame: its peak was never recorded), then rises and
    falls to zero again: every frame agrees with the reference."""
    yy, xx = np.mgrid[0:16, 0:16]
    bundle = load_bundle(_baked_plane(make_bundle, np.stack([xx * 3.0, yy * 2.0, xx + yy], -1)))
    ref = ReferenceRelighter(bundle)
    view = View(np.full((INTR.height, INTR.width, 3), 90, np.uint8), INTR, DOWN)

    def at(scale: float) -> LightingState:
        return LightingState(baked={"lamp": BakedLightState(scale=scale, color=(1.0, 0.5, 0.9))})

    with GlEngine(bundle, GpuSettings(illum_map_resolution=256), context=gl) as engine:
        for k, s in enumerate([at(0.0)] * 5 + [at(0.6)] * 6 + [at(0.0)] * 6):
            out = engine.relight([view], s.model_copy(update={"version": k}))[0]
            assert_agrees([(out, compare(out, ref.relight([view], s)[0], view, s, ref), view)])
        assert engine.stats.baked_folded


def test_shadows_agree_away_from_shadow_edges(gl: GlContext, make_bundle: BundleMaker) -> None:
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))}
    )
    for kind, filtering in (("cube", "linear"), ("paraboloid", "linear"), ("cube", "nearest")):
        state = LightingState(
            lights=(
                PointLight(id="p", position=(0.1, 0.0, 1.5), intensity=80.0),
                SpotLight(
                    id="s",
                    position=(-1.0, -0.5, 1.8),
                    direction=(1, 0.5, -1.5),
                    intensity=200,
                    outer_angle=40,
                    inner_angle=30,
                ),
            )
        )
        settings = GpuSettings(shadow_kind=kind, shadow_filter=filtering)
        assert_agrees(run_both(gl, scene, state, settings=settings), 0.99)


def test_shadow_tiles_keep_their_place_and_give_way_when_room_is_needed(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """Atlas tiles stay with their light while it casts shadows; a light switched off keeps
    its tiles until a new light needs the room, and when the present lights' runs leave no
    room they are laid out afresh: every step settles (no tile rendered) to a frame that
    agrees with the reference, and switching a light off renders no tile."""
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))}
    )
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    view = View(np.full((INTR.height, INTR.width, 3), 90, np.uint8), INTR, DOWN)

    def point(i: int) -> PointLight:
        return PointLight(id=f"p{i}", position=(0.4 * i - 0.6, 0.1, 1.4 + 0.1 * i), intensity=30.0)

    def spot(i: int) -> SpotLight:
        return SpotLight(
            id=f"s{i}",
            position=(0.5 * i - 0.5, -0.6, 1.6),
            direction=(0.0, 0.4, -1.0),
            intensity=60.0,
            outer_angle=35,
            inner_angle=25,
        )

    def lit(*lights: PointLight | SpotLight) -> LightingState:
        return LightingState(lights=lights)

    p0, p1, p2, p3, p4 = (point(i) for i in range(5))
    s0, s1, s2 = spot(0), spot(1), spot(2)
    off = p0.model_copy(update={"enabled": False})
    runs = [
        [
            lit(p0, p1, p2, p3),  # 24 tiles in a 5 × 5 atlas
            lit(off, p1, p2, p3),  # p0 keeps its six
            lit(off, p1, p2, p3, p4),  # p4 needs them: p0 gives way
            lit(p0, p1, p2, p3, p4),  # 30 tiles: a larger atlas, laid out afresh
        ],
        [
            lit(p1, s0, p2, s1, p3, s2),  # 21 tiles in a 5 × 5 atlas, whose free cells ...
            lit(p1, p2, p3, p4),  # ... with the spots gone hold no run of six
        ],
    ]
    for steps, cells in zip(runs, (30, 25), strict=True):
        with GlEngine(bundle, context=gl) as engine:
            for i, state in enumerate(steps):
                for k in range(8):  # one light a frame reaches full resolution
                    out = engine.relight([view], state.model_copy(update={"version": 10 * i + k}))
                    if state is steps[1] and cells == 30:  # p0 switched off
                        assert engine.stats.shadow_tiles_rendered == 0
                assert engine.stats.shadow_tiles_rendered == 0  # settled: no tiles fight
                a = compare(out[0], ref.relight([view], state)[0], view, state, ref)
                assert_agrees([(out[0], a, view)], 0.99)
            assert engine.shadows.cols * engine.shadows.rows == cells


def test_a_light_added_past_the_atlas_renders_only_its_own_tiles(
    gl: GlContext, tmp_path: Path
) -> None:
    """A light added past the atlas's size makes a larger atlas that holds the other lights'
    tiles as they were: they are not rendered again and their lights stay in the
    illuminance maps, and the settled frame agrees with the reference as the demo's does."""
    from andon.engine.demo import demo_state

    bundle, ref, views = _demo_views(tmp_path)
    base = demo_state(1.0)
    lamp = PointLight(id="added", position=(0.6, 0.4, 1.9), intensity=40.0)
    added = base.model_copy(update={"lights": (*base.lights, lamp)})
    with GlEngine(bundle, context=gl) as engine:
        for k in range(10):
            engine.relight(views, base.model_copy(update={"version": k}))
        cells = engine.shadows.cols * engine.shadows.rows
        assert cells < 13 + 6  # the demo's tiles and the new cube do not fit
        for k in range(6):
            out = engine.relight(views, added.model_copy(update={"version": 10 + k}))
            # the new light's cube alone: faces in view while it is new, then all six
            assert engine.stats.shadow_tiles_rendered <= 6
            assert engine.stats.lights_cached >= 3  # the demo's lights stay in the maps
        assert engine.shadows.cols * engine.shadows.rows > cells
        assert engine.stats.lights_cached == 4 and engine.stats.shadow_tiles_rendered == 0
    for o, r, v in zip(out, ref.relight(views, added), views, strict=True):
        a = compare(o, r, v, added, ref)
        assert a.unexplained <= 0.0005 * o.shape[0] * o.shape[1], a
        assert a.interior_within_1 >= 0.999, a


def test_textures_are_copied_as_memory_where_asked(gl: GlContext) -> None:
    """The copy that clears atlas tiles: all of the source at the offset, nothing else."""
    ctx = gl.ctx
    src, dst = ctx.depth_texture((8, 4)), ctx.depth_texture((32, 16))
    a, b = ctx.framebuffer(depth_attachment=src), ctx.framebuffer(depth_attachment=dst)
    try:
        a.clear(depth=1.0)
        a.clear(depth=0.5, viewport=(4, 0, 4, 4))
        b.clear(depth=0.25)
        assert gl.copy_texture(src, dst, 16, 8)  # OpenGL 4.5 here: the fast path is in use
        assert gl.copy_texture(src, dst, 2, 1, (4, 0, 3, 2))  # part of it
        got = np.frombuffer(dst.read(), np.float32).reshape(16, 32)
    finally:
        gl.park()
        for x in (a, b, src, dst):
            x.release()
    want = np.full((16, 32), 0.25, np.float32)
    want[8:12, 16:24] = 1.0
    want[8:12, 20:24] = 0.5
    want[1:3, 2:5] = 0.5
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_a_shadow_tile_taken_over_by_another_light_holds_nothing_of_the_first(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """Atlas tiles go to the lights in order: when the first leaves, the next one's
    full-resolution tiles are cleared before it draws into them (by copying a cleared tile
    over them), so its frame is that of an engine that never saw the first."""
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))}
    )
    bundle = load_bundle(scene)
    view = View(np.full((INTR.height, INTR.width, 3), 90, np.uint8), INTR, DOWN)
    first = PointLight(id="a", position=(-0.3, 0.2, 1.4), intensity=80.0)
    second = PointLight(id="b", position=(0.3, -0.1, 1.6), intensity=80.0)
    with GlEngine(bundle, context=gl) as seen, GlEngine(bundle, context=gl) as fresh:
        for version in range(4):  # the first light settles at full resolution
            seen.relight([view], LightingState(lights=(first,), version=version))
        for version in range(4, 8):  # the second takes its tiles and settles there
            state = LightingState(lights=(second,), version=version)
            got = seen.relight([view], state)[0]
            want = fresh.relight([view], state)[0]
        assert seen.stats.shadow_tiles_rendered == 0  # at full resolution by now
        np.testing.assert_array_equal(got, want)
    # and both are right: the shadows of the second light alone
    ref = ReferenceRelighter(bundle)
    (exact,) = ref.relight([view], state)
    assert_agrees([(got, compare(got, exact, view, state, ref), view)], 0.99)


@pytest.mark.parametrize("scale", [0.01, 100.0])
def test_shadow_acne_and_leaks_at_1_cm_and_100_m(
    gl: GlContext, make_bundle: BundleMaker, scale: float
) -> None:
    pv, pf = plane(6.0)
    bv, bf = box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))
    scene = make_bundle(
        {"floor.ply": (pv * scale, pf), "block.ply": (bv * scale, bf)}, folder=f"s{scale}"
    )
    cam = look_at(np.array([0.0, -0.5, 3.0]) * scale, [0.0, 0.0, 0.0], up=[0, 1, 0])
    light = PointLight(
        id="p",
        position=tuple(np.array([0.3, 0.1, 1.5]) * scale),
        intensity=80.0 * scale * scale,
        radius=1e-4,
    )
    assert_agrees(run_both(gl, scene, LightingState(lights=(light,)), poses=[cam]), 0.99)


def test_near_plane_moves_out_without_clipping_what_is_in_view(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """The near plane goes as far as the nearest geometry allows (depth precision): far
    from everything it reaches NEAR_MAX; 2 cm from a wall it stays short of the wall, and
    every pixel still sees the wall."""
    from andon.engine.gl.cameras import NEAR_MAX, TriangleBounds, depth_range

    wall_v, wall_f = plane(4.0)
    scene = make_bundle({"wall.ply": (wall_v, wall_f)})
    bundle = load_bundle(scene)
    corners = np.asarray(bundle.surface.vertices)[np.asarray(bundle.surface.faces)]
    bounds = TriangleBounds.of(corners)
    bbox = (corners.reshape(-1, 3).min(0), corners.reshape(-1, 3).max(0))
    far_pose = look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
    near_pose = look_at([0.3, 0.2, 0.02], [0.3, 0.2, 0.0], up=[0.0, 1.0, 0.0])
    img = np.full((INTR.height, INTR.width, 3), 90, np.uint8)
    assert depth_range(bbox, [View(img, INTR, far_pose)], bounds)[0] == NEAR_MAX
    close = View(img, INTR, near_pose)
    near, _ = depth_range(bbox, [close], bounds)
    assert 1e-4 < near < 0.02
    state = LightingState(lights=(PointLight(id="p", position=(0.3, 0.2, 0.5), intensity=5.0),))
    with GlEngine(bundle, context=gl) as engine:
        out = engine.relight([close], state)[0]
        assert (engine.gbuffer()[0][..., 3] == 1.0).all()  # the wall in every pixel
    ref = ReferenceRelighter(bundle)
    assert_agrees([(out, compare(out, ref.relight([close], state)[0], close, state, ref), close)])


def test_scene_10_km_from_origin_agrees(gl: GlContext, make_bundle: BundleMaker) -> None:
    off = np.array([10_000.0, -10_000.0, 0.0])
    pv, pf = plane(6.0)
    bv, bf = box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))
    scene = make_bundle({"floor.ply": (pv + off, pf), "block.ply": (bv + off, bf)})
    cam = Pose.from_values(DOWN.position + off, DOWN.quaternion)
    light = PointLight(id="p", position=tuple(np.array([0.3, 0.1, 1.5]) + off), intensity=80.0)
    assert_agrees(run_both(gl, scene, LightingState(lights=(light,)), poses=[cam]), 0.99)


def test_hard_cases_stay_finite_and_agree(gl: GlContext, make_bundle: BundleMaker) -> None:
    scene = make_bundle({"floor.ply": plane(6.0)})
    cases = [
        PointLight(id="on", position=(0.0, 0.0, 0.0), intensity=5.0, radius=0.01),
        PointLight(id="inside", position=(0.2, 0.0, 0.004), intensity=5.0, radius=0.01),
        PointLight(id="plane", position=(3.0, 0.0, 0.0), intensity=1e3),
        PointLight(id="below", position=(0.0, 0.0, -1.0), intensity=1e3),
        PointLight(id="tiny", position=(0.0, 0.0, 1.0), intensity=1e-6),
        PointLight(id="huge", position=(0.0, 0.0, 1.0), intensity=1e9),
    ]
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    img[:, : INTR.width // 2] = 255  # saturated and black input pixels
    for light in cases:
        results = run_both(gl, scene, LightingState(lights=(light,)), image=img)
        for out, _, _ in results:
            assert out.dtype == np.uint8
        assert_agrees(results)


def test_stereo_pair_in_one_submission_matches_single_views(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))}
    )
    left = look_at([-0.032, -0.5, 3.0], [-0.032, 0.0, 0.0], up=[0, 1, 0])
    right = look_at([0.032, -0.5, 3.0], [0.032, 0.0, 0.0], up=[0, 1, 0])
    state = LightingState(
        lights=(
            PointLight(id="p", position=(0.1, 0.0, 1.5), intensity=80.0),
            Emitter(id="e", position=(0.5, 0.3, 0.8), intensity=9.0, shell_material="m"),
        )
    )
    bundle = load_bundle(scene)
    img = np.full((INTR.height, INTR.width, 3), 70, np.uint8)
    with GlEngine(bundle, context=gl) as engine:
        for _ in range(3):  # from here on every light is still, its shadow tiles settled
            engine.relight([View(img, INTR, left)], state)
        pair = engine.relight([View(img, INTR, left), View(img, INTR, right)], state)
        single = [engine.relight([View(img, INTR, p)], state)[0] for p in (left, right)]
    for a, b in zip(pair, single, strict=True):
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_still_lights_reuse_their_shadow_tiles(gl: GlContext, make_bundle: BundleMaker) -> None:
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))}
    )
    bundle = load_bundle(scene)
    img = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    point = PointLight(id="p", position=(0.1, 0.0, 1.5), intensity=80.0)
    spot = SpotLight(id="s", position=(-1.0, 0.0, 1.5), direction=(1, 0, -1), intensity=90.0)
    with GlEngine(bundle, context=gl) as engine:
        engine.relight([View(img, INTR, DOWN)], LightingState(lights=(point, spot)))
        assert engine.stats.shadow_tiles_rendered == 7  # a cube map and a spot tile
        for version in (1, 2):  # still now: full resolution, one light a frame
            engine.relight(
                [View(img, INTR, DOWN)], LightingState(lights=(point, spot), version=version)
            )
        engine.relight([View(img, INTR, DOWN)], LightingState(lights=(point, spot), version=3))
        assert engine.stats.shadow_tiles_rendered == 0
        moved = spot.model_copy(update={"position": (-1.0, 0.1, 1.5)})
        engine.relight([View(img, INTR, DOWN)], LightingState(lights=(point, moved), version=4))
        assert engine.stats.shadow_tiles_rendered == 1
        assert engine.stats.variant["HAS_SHADOWS"] is True
        engine.relight(
            [View(img, INTR, DOWN)],
            LightingState(lights=(point.model_copy(update={"shadows": False}),)),
        )
        assert engine.stats.variant["HAS_SHADOWS"] is False
        assert engine.stats.glare is False
    # two lights stopping together get their full-resolution tiles on successive frames
    with GlEngine(bundle, context=gl) as engine:
        for version, tiles in ((0, 7), (1, 6), (2, 1), (3, 0)):
            state = LightingState(lights=(point, spot), version=version)
            engine.relight([View(img, INTR, DOWN)], state)
            assert engine.stats.shadow_tiles_rendered == tiles
    settings = GpuSettings(shadow_moving_resolution=0)  # moving lights at full resolution
    with GlEngine(bundle, settings, context=gl) as engine:
        for version, tiles in ((0, 7), (1, 0)):
            engine.relight(
                [View(img, INTR, DOWN)], LightingState(lights=(point, spot), version=version)
            )
            assert engine.stats.shadow_tiles_rendered == tiles


def test_the_moving_texture_holds_only_the_moving_lights_tiles(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """Its whole clear costs by its size: one light dragged while the others stand clears
    that light's tiles, and the frame agrees with the reference, reading both textures."""
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))}
    )
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    view = View(np.full((INTR.height, INTR.width, 3), 90, np.uint8), INTR, DOWN)
    point = PointLight(id="p", position=(0.1, 0.0, 1.5), intensity=80.0)
    spot = SpotLight(id="s", position=(-1.0, -0.5, 1.8), direction=(1, 0.5, -1.5), intensity=200.0)
    res = GpuSettings().shadow_moving_resolution
    with GlEngine(bundle, context=gl) as engine:
        engine.relight([view], LightingState(lights=(point, spot)))
        assert engine.shadows.moving_texture.size == (7 * res, res)  # a cube map and a spot
        for version in (1, 2, 3):  # standing: both get full-resolution tiles
            engine.relight([view], LightingState(lights=(point, spot), version=version))
        for step in (1, 2):  # the spot dragged, the point light standing
            moved = spot.model_copy(update={"position": (-1.0, -0.5 + 0.05 * step, 1.8)})
            state = LightingState(lights=(point, moved), version=3 + step)
            (out,) = engine.relight([view], state)
            assert engine.shadows.moving_texture.size == (res, res)
            assert engine.stats.variant["SLOT_SHADOW_MOVING"] == "0, 1"
            (want,) = ref.relight([view], state)
            assert_agrees([(out, compare(out, want, view, state, ref), view)], 0.99)
        # both dragged: side by side again
        lights = (
            point.model_copy(update={"position": (0.1, 0.05, 1.5)}),
            moved.model_copy(update={"position": (-1.0, -0.3, 1.8)}),
        )
        engine.relight([view], LightingState(lights=lights, version=6))
        assert engine.shadows.moving_texture.size == (7 * res, res)


def test_culled_lights_provably_change_nothing(gl: GlContext, make_bundle: BundleMaker) -> None:
    mats = [linear_material("m", 2.0), linear_material("bg", 2.0)]
    scene = make_bundle({"floor.ply": plane(6.0)}, materials=mats)
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    img = np.full((INTR.height, INTR.width, 3), 100, np.uint8)
    base = PointLight(id="base", position=(0.0, 0.0, 1.0), intensity=20.0)
    rng = np.random.default_rng(9)
    culled = 0
    with GlEngine(bundle, context=gl) as engine:
        for k in range(12):
            extra = PointLight(
                id="x",
                position=tuple(rng.uniform([-20, -20, 0.5], [20, 20, 20])),
                intensity=float(10 ** rng.uniform(-3, 1.5)),
            )
            with_extra = LightingState(lights=(base, extra))
            engine.relight([View(img, INTR, DOWN)], with_extra)
            if engine.stats.lights_culled:
                culled += 1
                a = ref.relight_view(View(img, INTR, DOWN), with_extra).codes
                b = ref.relight_view(View(img, INTR, DOWN), LightingState(lights=(base,))).codes
                assert np.abs(a - b).max() < 0.5, k
    assert culled >= 3  # the random draw culls some; each culled one changes < ½ code


def test_the_culling_threshold_is_the_bound_of_every_curve(tmp_path: Path) -> None:
    """Below `negligible_below_lux` no channel of the demo's curves (power, table, linear)
    rises by half a code value; just above it one does (the threshold is tight)."""
    from andon.engine.culling import code_bound, negligible_below_lux
    from andon.engine.demo import build_demo

    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=24))
    curves = [m.response for m in bundle.scene.materials]
    t = negligible_below_lux(curves)
    assert 0.0 < t < 1.0  # gamma curves rise steeply from black
    for delta in np.geomspace(t * 1e-6, t, 25):
        assert code_bound(curves, float(delta)) < 0.5
    assert code_bound(curves, t * 1.001) >= 0.5


def test_demo_scene_agrees_for_both_eyes(gl: GlContext, tmp_path: Path) -> None:
    from andon.engine.demo import build_demo, demo_state, path_pose, view_poses

    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=96))
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    path = bundle.scene.camera_paths[0]
    # the exact per-pixel path; the illuminance map's own error is tested below
    with GlEngine(bundle, GpuSettings(illum_map=False), context=gl) as engine:
        for t in (0.0, 2.0):
            poses = view_poses(rig, path_pose(path, t))
            intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
            views = [View(ref.capture(intr, p), intr, p) for p in poses]
            state = demo_state(t)
            out = engine.relight(views, state)
            for o, r, v in zip(out, ref.relight(views, state), views, strict=True):
                a = compare(o, r, v, state, ref)
                assert a.unexplained <= 0.0005 * o.shape[0] * o.shape[1], a
                assert a.interior_within_1 >= 0.999, a


def test_demo_scene_agrees_at_the_rigs_resolution(gl: GlContext, tmp_path: Path) -> None:
    """Both eyes at the rig's own 640×480, lights still (the bench's default frame): the
    per-pixel path meets the aim (interior ≥ 99.9 % within one code value, unexplained ≤
    0.05 %; measured 99.97 %, 0.02 %); the illuminance map at its default 1024² is the
    documented price — its texels, larger than these pixels, blur shadow edges past the
    two pixels the classification allows (measured 99.42 % interior, 0.47 % unexplained),
    and at 2048² it meets the aim too (99.93 %, 0.05 %)."""
    from andon.engine.demo import build_demo, demo_state, path_pose, view_poses

    bundle = load_bundle(build_demo(tmp_path / "demo"))
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    intr = rig.views[0].intrinsics.to_intrinsics()
    views = [
        View(ref.capture(intr, p), intr, p)
        for p in view_poses(rig, path_pose(bundle.scene.camera_paths[0], 1.0))
    ]
    state = demo_state(1.0)
    refs = ref.relight(views, state)
    pixels = intr.width * intr.height
    for settings, interior, unexplained in (
        (GpuSettings(illum_map=False), 0.999, 0.0005),
        (GpuSettings(), 0.992, 0.006),
    ):
        with GlEngine(bundle, settings, context=gl) as engine:
            for k in range(8):  # the lights stop and enter the maps
                out = engine.relight(views, state.model_copy(update={"version": k}))
            assert engine.stats.lights_cached == (3 if settings.illum_map else 0)
        for o, r, v in zip(out, refs, views, strict=True):
            a = compare(o, r, v, state, ref)
            assert a.interior_within_1 >= interior and a.unexplained <= unexplained * pixels, a


def test_forward_and_deferred_paths_agree_on_every_pixel(gl: GlContext, tmp_path: Path) -> None:
    """The forward path (depth pre-pass, shading while rasterising, glare only around the
    emitters) and the G-buffer path compute the same formula: within 1 code everywhere but
    on a few silhouette pixels of closed parts, on
    the demo scene with every feature — table and power materials, CG objects, the shell and
    its glare, IES, shadows, the baked lantern, the illuminance map — still and moving."""
    from andon.engine.demo import build_demo, demo_state, path_pose, view_poses

    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=96))
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    path = bundle.scene.camera_paths[0]
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
    forward = GlEngine(bundle, GpuSettings(forward=True), context=gl)
    deferred = GlEngine(bundle, GpuSettings(forward=False), context=gl)
    with forward, deferred:
        for k, t in enumerate((1.0, 1.0, 1.0, 1.5, 2.0)):
            poses = view_poses(rig, path_pose(path, t))
            views = [View(ref.capture(intr, p), intr, p) for p in poses]
            state = demo_state(t, version=k)
            a = forward.relight(views, state)
            b = deferred.relight(views, state)
            assert forward.stats.glare, "the fairy's glare is in view"
            for x, y, v, r in zip(a, b, views, ref.relight(views, state), strict=True):
                # the forward passes leave out the back faces of closed parts (solids.py):
                # a pixel centre exactly on such a part's silhouette, which the fill rule
                # gives to the back face, may then show what lies behind — an edge pixel
                agree = compare(x, replace(r, image=y), v, state, ref)
                assert agree.off_pixels == agree.geometric_edge_off, agree
                assert agree.off_pixels <= 2e-4 * x.shape[0] * x.shape[1], agree
                assert agree.interior_max <= 1, agree


def test_frames_served_from_the_maps_skip_the_pre_pass_and_match_it(
    gl: GlContext, tmp_path: Path
) -> None:
    """Once every light is in the illuminance maps, the forward path shades in one pass
    (less-or-equal, depth written, the reverse order): the same pixels as with the depth
    pre-pass, ties included — on the demo (table and power materials, the ball over the
    table, the shoji lattice 1 cm in front of its paper, glare), both eyes; frames with
    per-pixel lights keep the pre-pass."""
    from andon.engine.demo import build_demo, demo_state, path_pose, view_poses

    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=96))
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.5)
    poses = view_poses(rig, path_pose(bundle.scene.camera_paths[0], 1.0))
    views = [View(ref.capture(intr, p), intr, p) for p in poses]
    state = demo_state(1.0)
    one = GlEngine(bundle, context=gl)
    two = GlEngine(bundle, GpuSettings(depth_prepass="always"), context=gl)
    with one, two:
        prepassed = []
        for k in range(8):  # the lights enter the maps one a frame
            s = state.model_copy(update={"version": k})
            a, b = one.relight(views, s), two.relight(views, s)
            prepassed.append(one.stats.depth_prepass)
            assert two.stats.depth_prepass
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(x, y)
        assert prepassed[0] and not prepassed[-1], prepassed
        assert one.stats.lights_cached == one.stats.lights_used == 3
        assert one.stats.glare


def test_forward_frames_make_no_gbuffer_until_asked(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """The forward path's frames draw into no G-buffer, so none exists until `gbuffer()`
    renders it; then it holds the frame's positions (the plane at z = 0, 3 m below)."""
    bundle = load_bundle(make_bundle({"floor.ply": plane(6.0)}))
    view = View(np.full((72, 96, 3), 90, np.uint8), INTR, DOWN)
    state = LightingState(lights=(PointLight(id="p", position=(0, 0, 1), intensity=50.0),))
    with GlEngine(bundle, context=gl) as engine:
        engine.relight([view], state)
        assert engine._last_target is not None and "gfbo" not in engine._last_target
        position = engine.gbuffer()[0]
        covered = position[..., 3] == 1.0  # layer 1: the real surface
        assert covered.mean() > 0.9
        z = position[covered, 2] + DOWN.position[2]  # relative to the view: back to world
        assert np.abs(z).max() < 1e-4


def test_close_is_idempotent_and_thread_checked(gl: GlContext, make_bundle: BundleMaker) -> None:
    import threading

    from andon.engine.gl.context import GlError

    bundle = load_bundle(make_bundle({"floor.ply": plane(2.0)}))
    engine = GlEngine(bundle, context=gl)
    errors: list[BaseException] = []

    def other() -> None:
        try:
            engine.relight([View(np.zeros((72, 96, 3), np.uint8), INTR, DOWN)], LightingState())
        except GlError as exc:
            errors.append(exc)

    th = threading.Thread(target=other)
    th.start()
    th.join()
    assert len(errors) == 1 and "does not own it" in str(errors[0])
    engine.close()
    engine.close()
    with pytest.raises(RuntimeError, match="closed"):
        engine.relight([], LightingState())


def test_gl_info_command_reports_the_context() -> None:
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [sys.executable, "-m", "andon", "gl-info", "--json"],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["version_code"] >= 330 and info["renderer"]
    assert info["max_texture_size"] >= 4096


def test_illuminance_map_serves_still_lights_and_moving_ones_per_pixel(
    gl: GlContext, tmp_path: Path
) -> None:
    from andon.engine.demo import demo_state

    bundle, _ref, views = _demo_views(tmp_path)
    exact = GlEngine(bundle, GpuSettings(illum_map=False), context=gl)
    cached = GlEngine(bundle, GpuSettings(illum_map_resolution=1024), context=gl)
    with exact, cached:
        for k, t in enumerate((1.0, 1.1, 1.2, 1.3)):  # the fairy moves, the rest stand still
            state = demo_state(t, version=k)
            fast = cached.relight(views, state)
            stats = cached.stats
            slow = exact.relight(views, state)
        assert stats.lights_cached == 2  # the spot and the downlight, not the moving fairy
        assert stats.illum_map_renders == 0  # still lights are not rendered again
        for a, b in zip(fast, slow, strict=True):
            d = np.abs(a.astype(int) - b.astype(int)).max(-1)
            # 1024² texels (~7 mm) blur shadow and cone edges, at 160×120 mostly the lattice's
            # contact shadows: measured 0.945 of pixels within 1 code value
            assert (d <= 1).mean() >= 0.93 and d.mean() < 0.6
        moved = demo_state(1.4, version=9)  # the fairy moves on too
        spot = moved.light("table-spot")
        spot = spot.model_copy(
            update={"position": (spot.position[0], spot.position[1] + 0.01, spot.position[2])}
        )
        lights = tuple(spot if x.id == "table-spot" else x for x in moved.lights)
        cached.relight(views, moved.model_copy(update={"lights": lights}))
        assert cached.stats.lights_cached == 1  # the moved spot went back to per pixel


def _with_gains(state: LightingState, gains: dict[str, tuple[float, Any]]) -> LightingState:
    """`state` with the lights of `gains` given (intensity in cd, colour or None)."""
    lights = []
    for x in state.lights:
        if x.id in gains:
            intensity, color = gains[x.id]
            update: dict[str, Any] = {"intensity": intensity}
            if color is not None:
                update["color"] = color
            x = x.model_copy(update=update)
        lights.append(x)
    return state.model_copy(update={"lights": tuple(lights)})


@pytest.mark.parametrize("forward", [True, False])
def test_a_dimmer_drag_keeps_the_light_in_the_maps(
    gl: GlContext, tmp_path: Path, forward: bool
) -> None:
    """Lights whose intensity or colour changes stay in the illuminance maps (held at unit
    gain): no map is rendered again, the pass reads up to DIMMED_MAX of them from their own
    maps times the change and the sum takes the others' changes (and theirs once they stop);
    every frame equals, within float rounding, an engine that rendered the maps for the new
    gains afresh. A gain lowered to a tenth, and a drag longer than FOLDS_MAX, re-sum."""
    from andon.engine.demo import demo_state
    from andon.engine.gl.engine import DIMMED_MAX
    from andon.engine.gl.illum_map import FOLDS_MAX

    bundle, _ref, views = _demo_views(tmp_path)
    base = demo_state(1.0)
    ids = [x.id for x in base.lights]
    peak = {
        x.id: x.intensity or bundle.photometry(x.ies).max_candela  # type: ignore[arg-type]
        for x in base.lights
    }
    assert len(ids) == 3 > DIMMED_MAX  # one light beyond the pass's share folds every frame

    def settled(state: LightingState) -> list[NDArray[np.uint8]]:
        with GlEngine(bundle, settings, context=gl) as fresh:
            for k in range(10):
                out = fresh.relight(views, state.model_copy(update={"version": k}))
            assert fresh.stats.lights_cached == 3
        return out

    def same(a: list[NDArray[np.uint8]], b: list[NDArray[np.uint8]]) -> None:
        for x, y in zip(a, b, strict=True):
            d = np.abs(x.astype(int) - y.astype(int)).max(-1)
            # the same sums in another order: float rounding moves a pixel by one code at most
            assert d.max() <= 1 and (d == 0).mean() >= 0.999, (d.max(), (d == 0).mean())

    def drag(k: int) -> LightingState:
        f = 1.02 + 0.02 * (k % 40)  # never the base gain; within FOLD_MIN_RATIO of its peak
        tint = (1.0, 0.9 + 0.002 * (k % 40), 0.8)
        a, b, c = (peak[i] for i in ids)
        return _with_gains(
            base, {ids[0]: (a * f, tint), ids[1]: (b * f, None), ids[2]: (c * (2.0 - f), None)}
        )

    settings = GpuSettings(forward=forward)
    with GlEngine(bundle, settings, context=gl) as engine:
        for k in range(10):
            engine.relight(views, base.model_copy(update={"version": k}))
        assert engine.stats.lights_cached == 3
        renders = engine.illum.renders  # type: ignore[union-attr]
        for k in range(1, FOLDS_MAX + 8):  # every gain changes every frame
            out = engine.relight(views, drag(k).model_copy(update={"version": 100 + k}))
            assert engine.stats.lights_cached == 3 and engine.stats.lights_dimmed == DIMMED_MAX, k
            if k in (1, 2, FOLDS_MAX + 7):
                same(out, settled(drag(k)))
        stop = drag(FOLDS_MAX + 7)
        for k in range(3):  # the drag stops: the read gains fold into the sum
            out = engine.relight(views, stop.model_copy(update={"version": 200 + k}))
        assert engine.stats.lights_dimmed == 0
        same(out, settled(stop))
        low = _with_gains(
            base, {ids[1]: (0.1 * peak[ids[1]], None)}
        )  # below FOLD_MIN_RATIO: a re-sum
        for k in range(3):
            out = engine.relight(views, low.model_copy(update={"version": 300 + k}))
        same(out, settled(low))
        assert engine.illum.renders == renders  # type: ignore[union-attr]


def test_a_light_moved_step_by_step_stays_on_the_moving_path_until_it_stops(
    gl: GlContext, tmp_path: Path
) -> None:
    """A light moved every third frame (the page sends a dragged light's position about ten
    times a second) gets no full-resolution tiles and no maps between its steps, which the
    next step would drop; it keeps its moving tile, and once it has stood for twice its step
    it settles: full-resolution tiles, then its maps, and the frame of an engine that lit the
    final state afresh."""
    from andon.engine.bench import moving_state
    from andon.engine.demo import demo_state

    bundle, _ref, views = _demo_views(tmp_path)
    base = demo_state(1.0)
    with GlEngine(bundle, context=gl) as engine:
        for k in range(10):
            engine.relight(views, base.model_copy(update={"version": k}))
        assert engine.stats.lights_cached == 3
        tiles = maps = 0
        for k in range(24):  # eight steps of three frames
            state = moving_state(base, k // 3 + 1, "table-spot")
            engine.relight(views, state.model_copy(update={"version": 100 + k}))
            if k >= 3:
                assert engine.stats.lights_cached == 2  # the spot stays per pixel
                tiles += engine.stats.shadow_tiles_rendered
                maps += engine.stats.illum_map_renders
        assert maps == 0 and tiles == 7  # one moving tile a step, none between the steps
        for k in range(8):  # the last step stands
            out = engine.relight(views, state.model_copy(update={"version": 200 + k}))
        assert engine.stats.lights_cached == 3
    with GlEngine(bundle, context=gl) as fresh:
        for k in range(10):
            expected = fresh.relight(views, state.model_copy(update={"version": k}))
    for x, y in zip(out, expected, strict=True):
        d = np.abs(x.astype(int) - y.astype(int)).max(-1)
        assert d.max() <= 1 and (d == 0).mean() >= 0.999, (d.max(), (d == 0).mean())


def test_switching_a_light_off_and_on_renders_nothing_again(gl: GlContext, tmp_path: Path) -> None:
    """A light switched off keeps its shadow tiles and illuminance maps (out of the sums)
    and leaves the other lights' tiles where they are: switched on again it is served from
    the maps that same frame; no tile or map is rendered in either direction, and the frames
    equal (within float rounding of the sums) an engine that lit the same states afresh."""
    from andon.engine.demo import demo_state

    bundle, _ref, views = _demo_views(tmp_path)
    base = demo_state(1.0)

    def switched(state: LightingState, light_id: str, on: bool) -> LightingState:
        lights = tuple(
            x.model_copy(update={"enabled": on}) if x.id == light_id else x for x in state.lights
        )
        return state.model_copy(update={"lights": lights})

    def settled(state: LightingState) -> list[NDArray[np.uint8]]:
        with GlEngine(bundle, context=gl) as fresh:
            for k in range(10):
                out = fresh.relight(views, state.model_copy(update={"version": k}))
        return out

    def same(a: list[NDArray[np.uint8]], b: list[NDArray[np.uint8]]) -> None:
        for x, y in zip(a, b, strict=True):
            d = np.abs(x.astype(int) - y.astype(int)).max(-1)
            assert d.max() <= 1 and (d == 0).mean() >= 0.999, (d.max(), (d == 0).mean())

    with GlEngine(bundle, context=gl) as engine:
        for k in range(10):
            engine.relight(views, base.model_copy(update={"version": k}))
        assert engine.stats.lights_cached == 3
        version = 10
        for light_id in [x.id for x in base.lights]:
            for on in (False, True):
                state = switched(base, light_id, on)
                for k in range(2):
                    out = engine.relight(views, state.model_copy(update={"version": version}))
                    version += 1
                    stats = engine.stats
                    assert stats.shadow_tiles_rendered == 0 and stats.illum_map_renders == 0
                    assert stats.lights_cached == (3 if on else 2), (light_id, on, k)
                same(out, settled(state))


def test_lights_that_stop_together_settle_to_full_resolution_shadows_and_maps(
    gl: GlContext, tmp_path: Path
) -> None:
    """After a move every light gets full-resolution shadow tiles (one light a frame) and its
    illuminance map is rendered again with them: the settled frame is the frame of an engine
    that renders every shadow tile at full resolution."""
    from andon.engine.bench import moving_state
    from andon.engine.demo import demo_state

    bundle, _ref, views = _demo_views(tmp_path)
    final = moving_state(demo_state(1.0), 3)
    moved = GlEngine(bundle, context=gl)
    still = GlEngine(bundle, GpuSettings(shadow_moving_resolution=0), context=gl)
    with moved, still:
        for k in (1, 2, 3):  # every light moves, then all stop at once
            moved.relight(views, moving_state(demo_state(1.0), k))
        for k in range(10):
            a = moved.relight(views, final.model_copy(update={"version": 10 + k}))
            b = still.relight(views, final.model_copy(update={"version": 10 + k}))
        assert moved.stats.shadow_tiles_rendered == 0 and moved.stats.illum_map_renders == 0
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x, y)


def test_cube_faces_out_of_view_are_left_out() -> None:
    from andon.engine.gl.shadows import CUBE_FACES, visible_faces

    light = np.zeros(3)
    # a box of points ahead along +x, within 30° of the axis: only the +x face sees it
    box_pts = np.array([[x, y, z] for x in (2.0, 3.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    assert visible_faces(light, [box_pts]) == {0}
    assert CUBE_FACES[0][0] == (1, 0, 0)
    # straddling the +x/+y edge: both faces; around the light: all six
    edge = box_pts + np.array([0.0, 2.5, 0.0])
    assert visible_faces(light, [edge]) == {0, 2}
    around = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    assert visible_faces(light, [around]) == set(range(6))
    assert visible_faces(light, [box_pts, -box_pts]) == {0, 1}


def test_receiver_constants_reproduce_the_tiles_window_depth_and_texel() -> None:
    """What lights.glsl computes a receiver's shadow lookup with equals what the tiles were
    rendered with: window depth of `_perspective` at (1 − texel_k/2) of the axial distance,
    a texel's size at distance 1, the spot's field; paraboloid tiles: distance / far."""
    from andon.engine.gl.shadows import (
        SHADOW_CUBE,
        SHADOW_PARABOLOID,
        SHADOW_SPOT,
        ShadowSlot,
        _perspective,
    )

    for kind, tan_half in ((SHADOW_SPOT, 0.7), (SHADOW_CUBE, 1.0)):
        slot = ShadowSlot(3, kind, far=9.0, tan_half=tan_half, resolution=512, near=0.009)
        a, b, texel_k, st_scale, half, lo, hi = slot.receiver_constants(1024)
        assert texel_k == pytest.approx(2.0 * tan_half / 512) and st_scale == 1.0 / tan_half
        proj = _perspective(tan_half, slot.near, slot.far)
        for axial in (0.05, 1.0, 8.9):
            z = proj @ np.array([0.0, 0.0, axial * (1.0 - 0.5 * texel_k), 1.0])
            assert a - b / axial == pytest.approx(0.5 * z[2] / z[3] + 0.5, abs=1e-12)
        # the 2×2 footprint stays inside the tile's 512 texels of its 1024-texel cell
        assert (half, lo, hi) == (256 / 1024, 0.5 / 1024, 511.5 / 1024)
    slot = ShadowSlot(0, SHADOW_PARABOLOID, far=9.0, tan_half=1.0, resolution=256, near=0.0)
    assert slot.receiver_constants(256)[:3] == (1.0 / 9.0, 0.0, 4.0 / 256)


def test_moving_tiles_cleared_together_are_drawn_again(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """Moving lights' tiles share a texture cleared whole when any is drawn: a light
    waiting for its turn at full resolution while another moves draws its tile again, and
    every frame's shadows still agree with the reference."""
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.3), (0.2, 0.2, 0.4))}
    )
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    view = View(np.full((INTR.height, INTR.width, 3), 90, np.uint8), INTR, DOWN)

    def spot(sid: str, x: float, y: float) -> SpotLight:
        return SpotLight(
            id=sid,
            position=(x, y, 1.4),
            direction=(-x, -y, -1.4),
            intensity=40.0,
            outer_angle=40,
            inner_angle=30,
        )

    a, b = spot("a", -0.6, 0.0), spot("b", 0.6, 0.0)
    c = [spot("c", 0.0, y) for y in (0.6, 0.65)]
    frames = (((a, b, c[0]), 3), ((a, b, c[1]), 3), ((a, b, c[1]), 1), ((a, b, c[1]), 1))
    with GlEngine(bundle, context=gl) as engine:
        for k, (lights, tiles) in enumerate(frames):
            # frame 1: a gets full resolution, b waits but c moves, so b is drawn again
            state = LightingState(lights=lights, version=k)
            (out,) = engine.relight([view], state)
            assert engine.stats.shadow_tiles_rendered == tiles, k
            (r,) = ref.relight([view], state)
            agree = compare(out, r, view, state, ref)
            assert agree.unexplained == 0 and agree.interior_max <= 1, (k, agree)


def test_moving_cube_maps_render_only_faces_in_view_and_change_nothing(
    gl: GlContext, tmp_path: Path
) -> None:
    """While lights move and the views turn, cube maps hold only the faces in view: every
    frame equals an engine that renders all six, with fewer tiles rendered."""
    from andon.engine.bench import moving_state
    from andon.engine.demo import build_demo, demo_state, path_pose, view_poses

    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=96))
    rig = bundle.scene.rig("hmd")
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
    ref = ReferenceRelighter(bundle)
    path = bundle.scene.camera_paths[0]
    some = GlEngine(bundle, context=gl)
    every = GlEngine(bundle, GpuSettings(shadow_view_faces=False), context=gl)
    with some, every:
        tiles = [0, 0]
        for k in range(8):  # moving for 5 frames, then standing; the camera walks on
            poses = view_poses(rig, path_pose(path, 0.5 + 0.6 * k))
            views = [View(ref.capture(intr, p), intr, p) for p in poses]
            state = moving_state(demo_state(1.0), min(k, 4) + 1).model_copy(update={"version": k})
            a = some.relight(views, state)
            b = every.relight(views, state)
            tiles[0] += some.stats.shadow_tiles_rendered
            tiles[1] += every.stats.shadow_tiles_rendered
            for x, y in zip(a, b, strict=True):
                assert np.array_equal(x, y), k
    assert tiles[0] < tiles[1]


def test_illuminance_map_of_a_smooth_light_matches_per_pixel(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    v, f = plane(4.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float32)
    scene = make_bundle({"floor.ply": (v, f)}, lightmap_uv="uv.npy")
    np.save(scene.parent / "uv.npy", uv)
    bundle = load_bundle(scene)
    state = LightingState(lights=(PointLight(id="p", position=(0.2, 0.1, 1.2), intensity=90.0),))
    img = np.full((INTR.height, INTR.width, 3), 60, np.uint8)
    view = View(img, INTR, DOWN)
    with GlEngine(bundle, GpuSettings(illum_map_resolution=512), context=gl) as engine:
        first = engine.relight([view], state)[0]
        assert engine.stats.lights_cached == 0
        second = engine.relight([view], state.model_copy(update={"version": 1}))[0]
        assert engine.stats.lights_cached == 1
    d = np.abs(first.astype(int) - second.astype(int))
    assert (d.max(-1) <= 1).mean() >= 0.999 and d.max() <= 2


def test_lights_without_shadows_enter_the_maps(gl: GlContext, tmp_path: Path) -> None:
    """Each demo light with its shadows switched off (a box on the operator page) enters
    the illuminance maps like the others: the texels program of such a light reads fewer
    rows of its uniforms (the compiler drops the shadow rows), which were written whole and
    failed the frame. The frames match the per-pixel path as the demo's maps do."""
    from andon.engine.demo import demo_state

    bundle, _ref, views = _demo_views(tmp_path)
    base = demo_state(1.0)
    for light_id in [x.id for x in base.lights]:
        lights = tuple(
            x.model_copy(update={"shadows": False}) if x.id == light_id else x for x in base.lights
        )
        state = base.model_copy(update={"lights": lights})
        exact = GlEngine(bundle, GpuSettings(illum_map=False), context=gl)
        cached = GlEngine(bundle, context=gl)
        with exact, cached:
            for k in range(6):
                fast = cached.relight(views, state.model_copy(update={"version": k}))
            assert cached.stats.lights_cached == 3, light_id
            slow = exact.relight(views, state)
        for a, b in zip(fast, slow, strict=True):
            d = np.abs(a.astype(int) - b.astype(int)).max(-1)
            # as the demo's maps (measured ≥ 0.944 within one code); the unshadowed fairy
            # lights every bar of the lattice, whose edges the texels blur: mean 0.60
            assert (d <= 1).mean() >= 0.93 and d.mean() < 0.7, light_id


def test_sums_of_more_maps_than_one_pass_reads_match_per_pixel(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """Ten smooth lights in the illuminance map: the sum is made in passes of MAPS_PER_PASS
    maps (the first written, the rest added), when lights join one by one, when one leaves
    and the rest are summed afresh, and when one dims below a quarter; every frame matches
    the per-pixel path as one light's map does."""
    from andon.engine.gl.illum_map import MAPS_PER_PASS

    v, f = plane(4.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float32)
    scene = make_bundle({"floor.ply": (v, f)}, lightmap_uv="uv.npy")
    np.save(scene.parent / "uv.npy", uv)
    bundle = load_bundle(scene)
    lights = tuple(
        PointLight(
            id=f"p{i}",
            position=(0.5 * np.cos(i), 0.4 * np.sin(i), 1.0 + 0.05 * i),
            intensity=12.0,
            color=(1.0, 0.6 + 0.04 * i, 0.9),
            shadows=False,
        )
        for i in range(10)
    )
    assert len(lights) > MAPS_PER_PASS
    state = LightingState(lights=lights)
    off = state.model_copy(
        update={"lights": (lights[0].model_copy(update={"enabled": False}), *lights[1:])}
    )
    dim = off.model_copy(
        update={
            "lights": (
                *off.lights[:5],
                lights[5].model_copy(update={"intensity": 1.0}),
                *off.lights[6:],
            )
        }
    )
    view = View(np.full((INTR.height, INTR.width, 3), 40, np.uint8), INTR, DOWN)
    exact = GlEngine(bundle, GpuSettings(illum_map=False), context=gl)
    cached = GlEngine(bundle, GpuSettings(illum_map_resolution=512), context=gl)
    with exact, cached:
        version = 0
        for s, frames, held in ((state, 12, 10), (off, 3, 9), (dim, 4, 9)):
            want = exact.relight([view], s)[0]
            for _ in range(frames):
                got = cached.relight([view], s.model_copy(update={"version": version}))[0]
                version += 1
            assert cached.stats.lights_cached == held
            d = np.abs(got.astype(int) - want.astype(int))
            assert (d.max(-1) <= 1).mean() >= 0.999 and d.max() <= 2, (d.max(), held)


def test_a_chart_per_triangle_keeps_cells_apart_and_corners_inside() -> None:
    from andon.engine.lightmap import TRIANGLE_CHART_MARGIN, triangle_atlas

    rng = np.random.default_rng(3)
    tri = rng.random((300, 3, 3)) * rng.choice([0.01, 0.05, 0.4], size=(300, 1, 1))
    uv, (w, h) = triangle_atlas(tri, texel=0.004)
    px = uv * [w, h]
    # each triangle's cell: the square its corners span, grown by the margin
    lo = px.min(axis=1) - TRIANGLE_CHART_MARGIN
    hi = px.max(axis=1) + TRIANGLE_CHART_MARGIN
    assert (lo >= -1e-9).all() and (hi[:, 0] <= w + 1e-9).all() and (hi[:, 1] <= h + 1e-9).all()
    side = hi - lo
    assert np.allclose(side[:, 0], side[:, 1]) and set(np.round(side[:, 0])) <= {8, 16, 32, 64}
    # no two cells overlap
    over = (lo[:, None] < hi[None] - 1e-9) & (lo[None] < hi[:, None] - 1e-9)
    both = over.all(axis=2)
    np.fill_diagonal(both, False)
    assert not both.any()
    # a longer edge gets at least as many texels
    edge = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2).max(axis=1)
    order = np.argsort(edge)
    assert (np.diff(side[order, 0]) >= 0).all()


def test_padding_grows_each_chart_triangle_along_its_own_plane() -> None:
    from andon.engine.gl.illum_map import PAD_TEXELS, padded_rows

    rng = np.random.default_rng(5)
    m = 50
    rows = np.zeros((3 * m, 11), dtype=np.float32)
    rows[:, 0:3] = rng.normal(size=(3 * m, 3))
    rows[:, 6:8] = rng.random((3 * m, 2))
    grown = padded_rows(rows, (256, 128)).reshape(m, 3, 11).astype(np.float64)
    tri = rows.reshape(m, 3, 11).astype(np.float64)
    size = np.array([256.0, 128.0])
    for t, g in zip(tri, grown, strict=True):
        p, q = t[:, 6:8] * size, g[:, 6:8] * size
        # the affine map uv -> position of the original holds at the grown corners
        a = np.column_stack([p, np.ones(3)])
        coef = np.linalg.solve(a, t[:, 0:3])
        np.testing.assert_allclose(np.column_stack([q, np.ones(3)]) @ coef, g[:, 0:3], atol=1e-4)
        # the grown triangle holds the original with a margin of PAD_TEXELS (or less at
        # corners sharper than the miter limit): every original corner lies inside it
        for k in range(3):
            e = q[(k + 1) % 3] - q[k]
            cross = e[0] * (p[:, 1] - q[k][1]) - e[1] * (p[:, 0] - q[k][0])
            area = (q[1] - q[0])[0] * (q[2] - q[0])[1] - (q[1] - q[0])[1] * (q[2] - q[0])[0]
            assert (np.sign(area) * cross >= -1e-6).all()
    # a right isosceles triangle: its long edge moves out by exactly the pad
    rows = np.zeros((3, 11), dtype=np.float32)
    rows[:, 6:8] = [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75]]
    g = padded_rows(rows, (100, 100))[:, 6:8].astype(np.float64) * 100
    hyp = (g[1] - g[2]) / np.linalg.norm(g[1] - g[2])
    normal = np.array([hyp[1], -hyp[0]]) * -1.0
    offset = np.dot(g[1] - np.array([75.0, 25.0]), normal)
    assert abs(abs(offset) - PAD_TEXELS) < 1e-4


def test_cg_objects_read_still_lights_from_their_chart_per_triangle(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """Still lights reach CG objects through the CG map (a chart per triangle): its pixels
    match per-pixel lighting, and the frame agrees with the reference."""
    v, f = plane(4.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float32)
    bv, bf = box((-0.5, -0.4, 0.0), (0.4, 0.5, 0.6))
    scene = make_bundle({"floor.ply": (v, f)}, cg={"crate.ply": (bv, bf)}, lightmap_uv="uv.npy")
    np.save(scene.parent / "uv.npy", uv)
    bundle = load_bundle(scene)
    state = LightingState(
        lights=(
            PointLight(id="p", position=(0.7, -0.5, 1.1), intensity=60.0),
            SpotLight(
                id="s",
                position=(-0.6, -0.6, 1.4),
                direction=(0.4, 0.4, -1.0),
                intensity=300.0,
                inner_angle=15.0,
                outer_angle=25.0,
            ),
        )
    )
    intr = Intrinsics(fx=140.0, fy=140.0, cx=95.5, cy=71.5, width=192, height=144)
    view = View(np.full((intr.height, intr.width, 3), 70, np.uint8), intr, DOWN)
    ref = ReferenceRelighter(bundle)
    with (
        GlEngine(bundle, context=gl) as cached,
        GlEngine(bundle, GpuSettings(illum_map=False), context=gl) as exact,
    ):
        for k in range(4):
            fast = cached.relight([view], state.model_copy(update={"version": k}))[0]
        assert cached.stats.lights_cached == 2 and cached.stats.variant["CACHED_CG"]
        slow = exact.relight([view], state)[0]
        cg = cached.gbuffer()[0][..., 3] == 2.0
    assert cg.sum() > 2000  # the crate fills a good part of the view
    d = np.abs(fast.astype(int) - slow.astype(int)).max(-1)[cg]
    assert d.max() <= 1, np.bincount(d)  # measured: 96 % equal, the rest one code off
    # the crate's shadow on the floor: 99 % as wherever shadows are involved
    agreement = compare(fast, ref.relight([view], state)[0], view, state, ref)
    assert_agrees([(fast, agreement, view)], 0.99)


def test_dual_paraboloid_seam_through_an_occluder(gl: GlContext, make_bundle: BundleMaker) -> None:
    # the light's axis lies along +X, so the seam between its two paraboloids is the plane
    # x = 0, which cuts through the block and its shadow on the floor
    scene = make_bundle(
        {"floor.ply": plane(6.0), "block.ply": box((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))}
    )
    light = PointLight(id="p", position=(0.0, 0.0, 1.5), direction=(1, 0, 0), intensity=80.0)
    settings = GpuSettings(shadow_kind="paraboloid")
    results = run_both(gl, scene, LightingState(lights=(light,)), settings=settings)
    assert_agrees(results, 0.99)


def test_exposure_scales_the_real_illuminance_only(gl: GlContext, make_bundle: BundleMaker) -> None:
    scene = make_bundle(
        {"floor.ply": plane(6.0)},
        cg={"cube.ply": box((-0.2, -0.2, 0.0), (0.2, 0.2, 0.3))},
        cg_real_illuminance=(40.0, 40.0, 40.0),
    )
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    img = np.full((INTR.height, INTR.width, 3), 100, np.uint8)
    state = LightingState(lights=(PointLight(id="p", position=(0.5, 0, 1), intensity=20.0),))
    bright = View(img, INTR, DOWN, exposure=2.0)
    out = ref.relight_view(bright, state)
    real = out.gbuffer.layer == 1
    cg = out.gbuffer.layer == 2
    assert real.any() and cg.any()
    # linear gain 1: the pixel reads back as 100 / 2 lux; the CG cube keeps its 40 lux
    np.testing.assert_allclose(out.codes[real][:, 0], 50.0 + out.delta_e[real][:, 0], rtol=1e-9)
    np.testing.assert_allclose(out.codes[cg][:, 0], np.minimum(40.0 + out.delta_e[cg][:, 0], 255))
    with GlEngine(bundle, context=gl) as engine:
        both = engine.relight([View(img, INTR, DOWN, exposure=1.0), bright], state)
    a = compare(both[1], out, bright, state, ref)
    assert a.unexplained == 0 and a.interior_max <= 1, a
    assert np.abs(both[0].astype(int) - both[1].astype(int)).max() > 20  # per-view exposure


def test_settings_name_an_unknown_choice() -> None:
    with pytest.raises(ValueError, match=r"shadow_filter.*'bilinear'"):
        GpuSettings(shadow_filter="bilinear")
    with pytest.raises(ValueError, match=r"shadow_kind.*'sphere'"):
        GpuSettings(shadow_kind="sphere")
