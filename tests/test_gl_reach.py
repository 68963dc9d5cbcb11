"""Light masks per surface triangle (andon/engine/gl/reach.py): the grid split is conforming
and keeps the surface, a cleared bit is a light that adds nothing there (checked against
the float64 reference's per-point illuminance), and frames drawn with masks equal frames
drawn without but on the lines where two unwelded parts meet."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from andon.engine.agreement import compare
from andon.engine.bundle import load_bundle
from andon.engine.demo import build_demo, demo_state, path_pose, view_poses
from andon.engine.gl import GlContext, GlEngine, GpuSettings
from andon.engine.gl.reach import group_order, split_on_grid
from andon.engine.reference import ReferenceRelighter, View


@pytest.fixture(scope="module")
def gl() -> Iterator[GlContext]:
    with GlContext() as context:
        yield context


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_demo(tmp_path_factory.mktemp("demo") / "demo", lightmap_resolution=96)


def _rows(tri: np.ndarray, layer: float = 1.0) -> np.ndarray:
    """Vertex rows (reach.split_on_grid's layout) of triangles (m, 3, 3), uv = (x, y)."""
    m = len(tri)
    rows = np.zeros((m, 3, 11), dtype=np.float32)
    rows[:, :, :3] = tri
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    rows[:, :, 3:6] = (n / np.linalg.norm(n, axis=1, keepdims=True))[:, None]
    rows[:, :, 6:8] = 0.25 * tri[:, :, :2] + 0.1
    rows[:, :, 8] = layer
    rows[:, :, 9] = np.arange(m)[:, None]  # material: which parent
    return rows.reshape(-1, 11)


def _area(t: np.ndarray) -> np.ndarray:
    t = t.astype(np.float64)
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def test_grid_split_is_conforming_and_interpolates_uv() -> None:
    # a 2 m × 1.4 m quad (two triangles on a diagonal) and a triangle on its right edge,
    # off the grid's planes; a small triangle elsewhere stays whole
    a, b, c, d = [0.05, 0.07, 0.3], [2.05, 0.07, 0.3], [2.05, 1.47, 0.9], [0.05, 1.47, 0.9]
    e = [2.9, 0.8, 1.1]
    small = [[3.5, 3.5, 0.0], [3.6, 3.5, 0.0], [3.5, 3.6, 0.0]]
    tri = np.array([[a, b, c], [a, c, d], [b, e, c], small], dtype=np.float32)
    rows = _rows(tri)
    out = split_on_grid(rows, 0.5, 1.0).reshape(-1, 3, 11)
    parent = out[:, 0, 9].astype(int)
    assert len(out) > 20
    assert (parent == 3).sum() == 1  # its part has no triangle larger than half a cell²
    # the surface is kept, piece by parent
    for k in range(3):
        assert _area(out[parent == k, :, :3]).sum() == pytest.approx(
            _area(tri[k : k + 1])[0], rel=1e-5
        )
    # each piece lies in one grid cell
    pos = out[:, :, :3].astype(np.float64)
    extent = pos.max(axis=1) - pos.min(axis=1)
    assert extent.max() <= 0.5 + 1e-6
    # every piece keeps its parent's normal; uv is the parent's affine map of the position
    assert np.allclose(out[:, :, 3:6], rows.reshape(-1, 3, 11)[parent][:, :, 3:6])
    assert np.allclose(out[:, :, 6:8], 0.25 * out[:, :, :2] + 0.1, atol=1e-6)
    # conforming: every edge inside the surface is shared by exactly two pieces, and no
    # piece's corner lies inside another piece's edge (a T-junction would leave cracks)
    verts = np.unique(pos.reshape(-1, 3), axis=0)
    edges: dict[tuple[tuple[float, ...], ...], int] = {}
    for t in pos:
        for i in range(3):
            key = tuple(sorted((tuple(t[i]), tuple(t[(i + 1) % 3]))))
            edges[key] = edges.get(key, 0) + 1
    for (p, q), count in edges.items():
        p, q = np.array(p), np.array(q)
        s = (verts - p) @ (q - p) / ((q - p) @ (q - p))
        off = np.linalg.norm(verts - p - s[:, None] * (q - p), axis=1)
        inside = (s > 1e-6) & (s < 1 - 1e-6) & (off < 1e-6)
        assert not inside.any(), (p, q, verts[inside])
        assert count in (1, 2)
    boundary = sum(1 for count in edges.values() if count == 1)
    # the outline: the quad's three outer sides, the triangle's two, and the small one
    outline = [(a, b), (c, d), (d, a), (b, e), (e, c)]
    length = sum(np.linalg.norm(np.subtract(q, p)) for p, q in outline)
    assert boundary >= 5 + 3 and boundary <= 8 + int(length / 0.5) * 3 + 3


def test_cleared_bits_are_lights_that_add_nothing(gl: GlContext, demo: Path) -> None:
    bundle = load_bundle(demo)
    ref = ReferenceRelighter(bundle)
    state = demo_state(1.0)
    with GlEngine(bundle, GpuSettings(light_reach=0.5), context=gl) as engine:
        gpu = engine.gpu
        lights = list(state.lights)
        assert gpu.reach is not None
        masks = gpu.reach.masks(
            lights,
            gpu.anchor,
            engine._peak,  # the bound the engine itself uses
            engine._ies_band,
            engine._cull_lux,
        )
        reach = gpu.reach
        floor = engine._cull_lux
    # barycentric samples on every triangle, corners and edges included
    w = np.array([[i, j, 6 - i - j] for i in range(7) for j in range(7 - i)], dtype=np.float64) / 6
    points = np.einsum("sv,mvj->msj", w, reach.corners) + gpu.anchor  # world metres
    normals = np.repeat(reach.normals[:, None], len(w), axis=1)
    origin = np.zeros(3)
    cleared = 0
    for i, light in enumerate(lights):
        off = (masks >> i) & 1 == 0
        cleared += int(off.sum())
        if not off.any():
            continue
        e = ref.light_illuminance(
            light, points[off].reshape(-1, 3), normals[off].reshape(-1, 3), origin, None
        )
        assert (e * max(light.color) < floor).all(), (light.id, float(e.max()))
    spot = next(i for i, x in enumerate(lights) if x.kind == "spot")
    # the narrow spot misses most of the room's triangles: the masks do leave lights out
    assert ((masks >> spot) & 1 == 0).mean() > 0.3
    assert cleared > 0.3 * len(masks)


def test_frames_with_light_masks_equal_frames_without(gl: GlContext, demo: Path) -> None:
    bundle = load_bundle(demo)
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    intr = rig.views[0].intrinsics.to_intrinsics().scaled(0.25)
    masked = GlEngine(bundle, GpuSettings(light_reach=0.5), context=gl)
    plain = GlEngine(bundle, GpuSettings(), context=gl)
    with masked, plain:
        for k, t in enumerate((1.0, 1.25, 1.5)):  # every light moves: all per pixel
            poses = view_poses(rig, path_pose(bundle.scene.camera_paths[0], t))
            views = [View(ref.capture(intr, p), intr, p) for p in poses]
            state = demo_state(t, version=k)
            a = masked.relight(views, state)
            b = plain.relight(views, state)
            runs = masked.forward._runs  # the draws this frame made
            assert any(0 <= m < 7 for _, m, _, _ in runs), runs  # some light left out
            for x, y, v, r in zip(a, b, views, ref.relight(views, state), strict=True):
                # the plain frame in the reference's place: the split triangles may cover a
                # pixel on a line where two parts meet differently, nothing else may differ
                agree = compare(x, replace(r, image=y), v, state, ref)
                assert agree.off_pixels == agree.geometric_edge_off, agree
                assert agree.off_pixels <= 0.002 * x.shape[0] * x.shape[1], agree
                assert agree.interior_max <= 1, agree


def test_group_order_sorts_the_flagged_triangles_last_in_runs_of_their_own() -> None:
    group = np.array([1, 0, 1, 0, 1, 0])
    mask = np.array([-1, -1, -1, 3, -1, -1])
    order, runs = group_order(group, mask)
    assert list(order) == [1, 5, 3, 0, 2, 4]
    assert runs == [(0, -1, 0, 2), (0, 3, 2, 1), (1, -1, 3, 3)]
    last = np.array([False, True, True, False, False, False])
    order, runs = group_order(group, mask, last)
    assert list(order) == [5, 3, 0, 4, 1, 2]  # the flagged ones after all the others
    assert runs == [(0, -1, 0, 1), (0, 3, 1, 1), (1, -1, 2, 2), (0, -1, 4, 1), (1, -1, 5, 1)]
