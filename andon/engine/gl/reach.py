"""Which lights can reach which surface triangles: a light mask per triangle and frame.

llvmpipe runs every light's code at every pixel a draw covers (a branch saves no work), so a
light that adds nothing to a triangle still costs its whole term there. The forward passes
therefore draw the surface model's triangles grouped by the set of per-pixel lights that
can reach them, each group with a shader that evaluates only those (lights.glsl,
SLOT_MASK). A light's bit is cleared for a triangle only where its term is exactly zero on
the whole triangle, or below the culling bound (culling.py):

- the light lies behind the triangle's plane (N · (L − p) ≤ 0 at every corner, so the
  cosine factor is never positive on it);
- a spot's outer cone misses the triangle's bounding sphere (its smoothstep is 0 there);
- the light's IES distribution is zero over the band of polar angles that sphere subtends
  (the shader's table texels there, and their filter neighbours, are all zero);
- c_max · I_max(band) · t / max(d_min², r²) is below the negligible ΔE of the materials.

Large triangles would keep a light they barely touch, so connected parts of the surface
model with triangles larger than a grid cell are split on a grid of that pitch at load
(`split_on_grid`). The split is conforming: both triangles of a shared edge cut it at the
same points (computed from the edge's endpoints in a fixed order), so the rasteriser's
shared-edge rule still leaves no pixel uncovered or covered twice.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from andon.engine.geometry import photometric_frame
from andon.engine.lighting import Emitter, PointLight, SpotLight

AnyLight = PointLight | SpotLight | Emitter

# light masks cover the slots written out one by one in lights.glsl (lights_fixed)
MASK_SLOTS = 8
# angles (radians) and plane distances (metres) within these of a boundary count as
# reaching: the shader's float32 arithmetic near a cone edge or a grazing plane
ANGLE_MARGIN = 1e-4
PLANE_MARGIN = 1e-5


def components(tri: NDArray[np.float32]) -> NDArray[np.int64]:
    """Label of each triangle's edge-connected part (edges matched by exact positions)."""
    m = len(tri)
    ends = np.stack([tri, np.roll(tri, -1, axis=1)], axis=2)  # (m, 3 edges, 2 ends, 3)
    flat = ends.reshape(m * 3, 2, 3)
    a, b = flat[:, 0], flat[:, 1]
    # an edge's key: its two endpoints in lexicographic order
    gt = a[:, 0] > b[:, 0]
    eq = a[:, 0] == b[:, 0]
    gt |= eq & (a[:, 1] > b[:, 1])
    gt |= eq & (a[:, 1] == b[:, 1]) & (a[:, 2] > b[:, 2])
    lo = np.where(gt[:, None], b, a)
    hi = np.where(gt[:, None], a, b)
    keys = np.ascontiguousarray(np.concatenate([lo, hi], axis=1)).view(np.void(24)).ravel()
    _, edge_id = np.unique(keys, return_inverse=True)
    owner = np.repeat(np.arange(m), 3)
    graph = coo_matrix(
        (np.ones(m * 3), (owner, edge_id.ravel() + m)), shape=(m + edge_id.max() + 1,) * 2
    )
    _, labels = connected_components(graph, directed=False)
    return np.asarray(labels[:m], dtype=np.int64)


def _cut(
    a: NDArray[np.float64], b: NDArray[np.float64], axis: int, c: float
) -> NDArray[np.float64]:
    """The point of edge (a, b) (positions first, then attributes) at coordinate c."""
    if tuple(a[:3]) > tuple(b[:3]):  # the same point from either triangle of the edge
        a, b = b, a
    t = (c - a[axis]) / (b[axis] - a[axis])
    p = a + t * (b - a)
    p[axis] = c
    return p


def _split_polygon(
    poly: list[NDArray[np.float64]], axis: int, c: float
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    below: list[NDArray[np.float64]] = []
    above: list[NDArray[np.float64]] = []
    for i, a in enumerate(poly):
        b = poly[(i + 1) % len(poly)]
        sa, sb = a[axis] - c, b[axis] - c
        if sa <= 0.0:
            below.append(a)
        if sa >= 0.0:
            above.append(a)
        if (sa < 0.0 < sb) or (sb < 0.0 < sa):
            p = _cut(a, b, axis, c)
            below.append(p)
            above.append(p)
    return below, above


def split_on_grid(rows: NDArray[np.float32], cell: float, layer: float) -> NDArray[np.float32]:
    """The unindexed vertex rows (3m, k: position first, then the face normal, uv, ids) with
    every triangle of layer `layer` cut on the planes x, y, z = j · `cell` metres, in each
    edge-connected part that holds a triangle larger than half a cell square. Positions and
    uv are interpolated linearly; every other column (normal, ids) is the triangle's own.
    The order of triangles is kept (a split triangle's pieces take its place)."""
    k = rows.shape[1]
    tri = rows.reshape(-1, 3, k)
    mine = np.flatnonzero(tri[:, 0, 8] == layer)
    if len(mine) == 0 or cell <= 0.0:
        return rows
    pos = tri[mine, :, :3].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0]), axis=1)
    labels = components(np.ascontiguousarray(tri[mine, :, :3]))
    big_parts = np.unique(labels[area > 0.5 * cell * cell])
    lo, hi = pos.min(axis=1), pos.max(axis=1)
    split = np.isin(labels, big_parts) & ((hi - lo) > cell).any(axis=1)
    if not split.any():
        return rows
    pieces: list[NDArray[np.float32] | None] = [None] * len(tri)
    for j in np.flatnonzero(split):
        t = mine[j]
        # carry position and uv through the cuts; the rest is constant per triangle
        polys = [
            [np.concatenate([tri[t, v, :3], tri[t, v, 6:8]]).astype(np.float64) for v in range(3)]
        ]
        for axis in range(3):
            first = math.floor(lo[j, axis] / cell) + 1
            last = math.ceil(hi[j, axis] / cell) - 1
            for g in range(first, last + 1):
                c = g * cell
                nxt = []
                for p in polys:
                    nxt += [q for q in _split_polygon(p, axis, c) if len(q) >= 3]
                polys = nxt
        out = []
        for p in polys:
            for f in range(1, len(p) - 1):
                corners = np.stack([p[0], p[f], p[f + 1]])
                edges = corners[1:, :3] - corners[0, :3]
                if np.linalg.norm(np.cross(edges[0], edges[1])) <= 1e-12:
                    continue  # a sliver of no area covers no pixel
                r = np.repeat(tri[t, 2:3].astype(np.float64), 3, axis=0)
                r[:, :3] = corners[:, :3]
                r[:, 6:8] = corners[:, 3:5]
                out.append(r)
        if out:
            pieces[t] = np.concatenate(out).astype(np.float32)
    parts: list[NDArray[np.float32]] = [
        tri[i] if (piece := pieces[i]) is None else piece for i in range(len(tri))
    ]
    return np.ascontiguousarray(np.concatenate(parts).reshape(-1, k))


class LightReach:
    """Per-triangle light masks of a run of triangles (anchor-relative corners (m, 3, 3)
    and unit face normals (m, 3)); `masks` runs per frame on the CPU, in float64."""

    def __init__(self, corners: NDArray[np.float64], normals: NDArray[np.float64]) -> None:
        self.corners = corners
        self.normals = normals
        self.centres = corners.mean(axis=1)
        self.radii = np.linalg.norm(corners - self.centres[:, None], axis=2).max(axis=1)
        self.n_dot_p = np.einsum("mj,mvj->mv", normals, corners)  # (m, 3): N · corner

    def reaches(
        self,
        light: AnyLight,
        light_rel: NDArray[np.float64],
        peak_cd: float,
        ies_rows: NDArray[np.float64] | None,
        negligible_lux: float,
    ) -> NDArray[np.bool_]:
        """Whether `light` (at `light_rel`, anchor-relative metres) can add anything to
        each triangle: False only where its term is zero or negligible on all of it.
        `ies_rows`: `band_maxima` of the light's IES table as the shader's texture holds
        it, None without IES; `peak_cd` the largest intensity (cd) before colour."""
        facing = (self.normals @ light_rel)[:, None] - self.n_dot_p  # N · (L − corner)
        keep = facing.max(axis=1) > -PLANE_MARGIN
        to = self.centres - light_rel
        dist = np.linalg.norm(to, axis=1)
        inside = dist <= self.radii
        half = np.arcsin(np.clip(self.radii / np.maximum(dist, 1e-30), 0.0, 1.0))
        half = np.where(inside, math.pi, half)
        basis = photometric_frame(light.direction, light.roll)
        cos_axis = np.clip((to @ basis[:, 2]) / np.maximum(dist, 1e-30), -1.0, 1.0)
        theta = np.arccos(cos_axis)  # polar angle of each centre from the light's axis
        if isinstance(light, SpotLight):
            keep &= theta - half <= math.radians(light.outer_angle) + ANGLE_MARGIN
        scale = np.ones(len(dist))
        if ies_rows is not None:
            n_t = ies_rows.shape[0]
            step = math.pi / (n_t - 1)
            lo = np.floor(np.maximum(theta - half - ANGLE_MARGIN, 0.0) / step).astype(np.int64)
            hi = np.ceil(np.minimum(theta + half + ANGLE_MARGIN, math.pi) / step).astype(np.int64)
            # the largest table value in the band [lo, hi] (filter neighbours included)
            scale = ies_rows[lo, np.minimum(hi, n_t - 1)]
            keep &= scale > 0.0
        t = light.transparency if isinstance(light, Emitter) else 1.0
        near = np.maximum(dist - self.radii, 0.0)
        bound = max(light.color) * peak_cd * scale * t / np.maximum(near * near, light.radius**2)
        keep &= bound >= negligible_lux
        return keep

    def masks(
        self,
        lights: Sequence[AnyLight],
        anchor: NDArray[np.float64],
        peak: Callable[[AnyLight], float],
        ies_rows: Callable[[str], NDArray[np.float64]],
        negligible_lux: float,
    ) -> NDArray[np.int64]:
        """Each triangle's mask: bit i set when slot i (< MASK_SLOTS) of `lights` may
        reach it."""
        mask = np.zeros(len(self.centres), dtype=np.int64)
        for i, light in enumerate(lights[:MASK_SLOTS]):
            rel = np.asarray(light.position, dtype=np.float64) - anchor
            rows = None if light.ies is None else ies_rows(light.ies)
            hit = self.reaches(light, rel, peak(light), rows, negligible_lux)
            mask |= hit.astype(np.int64) << i
        return mask


def group_order(
    group: NDArray[np.int64], mask: NDArray[np.int64], last: NDArray[np.bool_] | None = None
) -> tuple[NDArray[np.int64], list[tuple[int, int, int, int]]]:
    """The triangles sorted by (group, mask, index) — with `last`, those it flags after all
    the others, in runs of their own —, and the runs of that order as (group, mask, first,
    count) in triangles."""
    tail = np.zeros(len(group), dtype=bool) if last is None else np.asarray(last, dtype=bool)
    order = np.lexsort((np.arange(len(group)), mask, group, tail))
    g, m, t = group[order], mask[order], tail[order]
    change = np.flatnonzero((np.diff(g) != 0) | (np.diff(m) != 0) | (np.diff(t) != 0)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(order)]])
    runs = [(int(g[s]), int(m[s]), int(s), int(e - s)) for s, e in zip(starts, ends, strict=True)]
    return order, runs


def band_maxima(table: NDArray[np.float64]) -> NDArray[np.float64]:
    """(n_θ, n_θ): entry [a, b] is the largest value of `table` ((n_θ, n_ψ), polar samples
    from 0 to π) over polar samples a..b and every azimuth (0 where a > b)."""
    rows = table.max(axis=1)
    n = len(rows)
    out = np.zeros((n, n))
    for a in range(n):
        out[a, a:] = np.maximum.accumulate(rows[a:])
    return out
