"""Faces in the scene's supporting planes, left out of shadow tiles of lights inside them
(andon/engine/gl/supporting.py)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from andon.engine.agreement import compare
from andon.engine.bundle import load_bundle
from andon.engine.geometry import Intrinsics, look_at
from andon.engine.gl import GlContext, GlEngine, supporting
from andon.engine.gl.supporting import SupportingFaces
from andon.engine.lighting import Emitter, LightingState, PointLight, SpotLight
from andon.engine.reference import ReferenceRelighter, View
from tests.conftest import BundleMaker, box, plane

ROOM = ((-2.0, -2.0, 0.0), (2.0, 2.0, 3.5))
BLOCK = ((-0.2, -0.2, 0.5), (0.2, 0.2, 0.6))


def _corners(*meshes: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return np.concatenate([v[f] for v, f in meshes]).astype(np.float32)


def _room() -> tuple[np.ndarray, np.ndarray]:
    v, f = box(*ROOM)
    return v, f[:, ::-1]  # facing in, as a room's walls do


def test_a_rooms_walls_are_supporting_and_idle_only_for_lights_and_shells_inside() -> None:
    for room in (_room(), box(*ROOM)):  # either winding: the scene's side decides
        faces = SupportingFaces(_corners(room, box(*BLOCK)))
        assert list(faces.index) == list(range(12))  # the room's, none of the block's
        assert faces.idle(np.array([0.5, 0.3, 2.0]), []).all()
        # beyond the +x wall: that wall (and only it) can shadow the room
        outside = faces.idle(np.array([2.5, 0.0, 1.5]), [])
        tri = _corners(room)
        on_px = (tri[:, :, 0] == 2.0).all(axis=1)
        assert on_px.sum() == 2 and not outside[on_px].any() and outside[~on_px].all()
        # a shell through the -y wall has receivers behind it: that wall stays
        shell = [(np.array([0.0, -1.95, 1.0]), 0.1)]
        on_my = (tri[:, :, 1] == -2.0).all(axis=1)
        idle = faces.idle(np.array([0.5, 0.3, 2.0]), shell)
        assert not idle[on_my].any() and idle[~on_my].all()
        # a light on a wall's plane is not inside it
        assert not faces.idle(np.array([0.0, 0.0, 0.0]), [])[
            (tri[:, :, 2] == 0.0).all(axis=1)
        ].any()


def test_a_flat_scene_has_no_supporting_faces_to_leave_out() -> None:
    faces = SupportingFaces(_corners(plane(2.0), plane(1.0, centre=(3.0, 0.0))))
    assert not faces.any and faces.idle(np.array([0.0, 0.0, 1.0]), []).shape == (0,)


def test_support_tests_in_chunks_find_the_same_faces_and_a_budget_bounds_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    corners = _corners(_room(), box(*BLOCK))
    whole = SupportingFaces(corners)
    monkeypatch.setattr(supporting, "SUPPORT_CHUNK", 8)  # the room's 8 hull vertices: 1 a time
    parts = SupportingFaces(corners)
    assert list(parts.index) == list(whole.index)
    assert np.array_equal(parts.normal, whole.normal)
    assert np.array_equal(parts.offset, whole.offset)
    monkeypatch.setattr(supporting, "MAX_SUPPORT_TESTS", 8 * 24 - 1)  # 8 × 24 triangles
    assert not SupportingFaces(corners).any


@pytest.fixture(scope="module")
def gl() -> Iterator[GlContext]:
    with GlContext() as context:
        yield context


def test_lights_outside_a_closed_room_are_shadowed_by_its_walls(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """A point light and a spot outside a closed room light next to nothing inside it (its
    walls are drawn into their tiles); a light inside casts the block's shadow on the walls
    and floor with the walls left out of its tiles. GL agrees with the reference."""
    scene = make_bundle({"room.ply": _room(), "block.ply": box(*BLOCK)})
    intr = Intrinsics(fx=40.0, fy=40.0, cx=47.5, cy=35.5, width=96, height=72)
    cam = look_at([0.3, -1.2, 2.8], [0.0, 0.3, 0.0], up=[0.0, 0.0, 1.0])
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    view = View(np.full((intr.height, intr.width, 3), 70, np.uint8), intr, cam)
    outside = (
        PointLight(id="px", position=(2.6, 0.2, 1.5), intensity=300.0),
        SpotLight(
            id="s",
            position=(0.0, 2.8, 2.0),
            direction=(0, -1, -0.3),
            intensity=900.0,
            outer_angle=50,
            inner_angle=40,
        ),
    )
    inside = PointLight(id="in", position=(0.6, 0.4, 1.6), intensity=60.0)
    shell = Emitter(
        id="e", position=(-1.0, 1.0, 2.0), intensity=20.0, shell_radius=0.1, shell_material="m"
    )
    with GlEngine(bundle, context=gl) as engine:
        for lights in (outside, (*outside, inside), (inside, shell)):
            state = LightingState(lights=lights)
            out = engine.relight([view], state)[0]
            r = ref.relight([view], state)[0]
            a = compare(out, r, view, state, ref)
            assert a.unexplained == 0 and a.within_1 >= 0.99 and a.interior_max <= 1, a
            if lights == outside:  # nothing from outside reaches in but at the room's
                # corners, where a receiver's bias carries it past the wall (edge pixels)
                base = engine.relight([view], LightingState())[0]
                same = np.abs(out.astype(int) - base.astype(int)).max(-1) <= 1
                assert same.mean() >= 0.99


def test_an_eye_inside_every_supporting_plane_sees_nothing_behind_them() -> None:
    faces = SupportingFaces(_corners(_room(), box(*BLOCK)))
    assert faces.inside(np.array([0.5, -1.0, 2.0]))
    assert not faces.inside(np.array([0.5, -1.0, 3.5]))  # on the ceiling's plane
    assert not faces.inside(np.array([2.4, 0.0, 1.0]))  # beyond the +x wall
    reused = SupportingFaces(_corners(_room(), box(*BLOCK)), extreme=faces.extreme)
    assert list(reused.index) == list(faces.index)
    assert not SupportingFaces(_corners(plane(2.0))).inside(np.array([0.0, 0.0, 1.0]))


def test_walls_drawn_after_the_rest_from_inside_shade_each_pixel_once(
    gl: GlContext, make_bundle: BundleMaker
) -> None:
    """From an eye inside the room its walls, floor and ceiling follow the block (listed
    first, so that drawn in their own place the walls would come first and the block be
    shaded over them): every pixel is shaded exactly once, and the frame agrees with the
    reference. From below the floor's plane the faces are drawn in their place: it agrees
    too."""
    scene = make_bundle({"block.ply": box(*BLOCK), "room.ply": _room()})
    intr = Intrinsics(fx=40.0, fy=40.0, cx=47.5, cy=35.5, width=96, height=72)
    bundle = load_bundle(scene)
    ref = ReferenceRelighter(bundle)
    state = LightingState(lights=(PointLight(id="p", position=(0.6, 0.4, 1.6), intensity=60.0),))
    dark = LightingState()  # no light: the frame is the shading pass alone
    inside = look_at([0.3, -1.5, 1.2], [0.0, 0.0, 0.55], up=[0.0, 0.0, 1.0])
    below = look_at([0.3, -1.0, -0.6], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
    with GlEngine(bundle, context=gl) as engine:
        for pose in (inside, below):
            view = View(np.full((intr.height, intr.width, 3), 70, np.uint8), intr, pose)
            query = gl.ctx.query(samples=True)
            with query:
                engine.relight([view], dark)
            if pose is inside:
                assert query.samples == intr.width * intr.height
            for s in (dark, state):
                out = engine.relight([view], s)[0]
                a = compare(out, ref.relight([view], s)[0], view, s, ref)
                assert a.unexplained == 0 and a.within_1 >= 0.99 and a.interior_max <= 1, a
