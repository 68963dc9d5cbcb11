"""Lightmaps over the surface model: uv atlases, texel centres, sampling and dilation.

A lightmap is a (height, width, 3) array of illuminance (lux) per texel. uv (0, 0) is the
outer corner of texel (row 0, column 0); u runs along columns, v along rows; texel (i, j)
has its centre at uv ((j + 0.5)/width, (i + 0.5)/height).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


def sample_bilinear(lightmap: NDArray[np.float64], uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """Bilinearly filtered lightmap values (..., 3) at uv (..., 2), clamped at the edges
    (what a GL texture with CLAMP_TO_EDGE and LINEAR filtering returns)."""
    h, w = lightmap.shape[:2]
    x = np.clip(uv[..., 0] * w - 0.5, 0.0, w - 1.0)
    y = np.clip(uv[..., 1] * h - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 1)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 1)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    top = lightmap[y0, x0] * (1 - fx) + lightmap[y0, x1] * fx
    bottom = lightmap[y1, x0] * (1 - fx) + lightmap[y1, x1] * fx
    return np.asarray(top * (1 - fy) + bottom * fy)


@dataclass(frozen=True)
class Texels:
    """The lightmap texels whose centres lie on a surface triangle.

    rows, cols : (k,) int64 texel indices; triangle : (k,) int64 face index;
    barycentric : (k, 3) float64 weights of the face's corners at the texel centre.
    """

    rows: NDArray[np.int64]
    cols: NDArray[np.int64]
    triangle: NDArray[np.int64]
    barycentric: NDArray[np.float64]


def barycentric_2d(
    a: NDArray[np.float64], b: NDArray[np.float64], c: NDArray[np.float64], p: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Weights (..., 3) of the corners a, b, c (..., 2) at points p (..., 2), all
    broadcast together; not clipped (a point outside has a negative weight); NaN where the
    triangle has no area."""
    det = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (
        b[..., 1] - a[..., 1]
    )
    det = np.where(det != 0.0, det, np.nan)
    w1 = (
        (p[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
        - (c[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1])
    ) / det
    w2 = (
        (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1])
        - (p[..., 0] - a[..., 0]) * (b[..., 1] - a[..., 1])
    ) / det
    return np.stack([1.0 - w1 - w2, w1, w2], axis=-1)


def rasterize_texels(uv: NDArray[np.float64], width: int, height: int) -> Texels:
    """Texel centres covered by each triangle of the atlas uv (m, 3, 2); a texel covered by
    several (chart borders) keeps the first."""
    owner = np.full((height, width), -1, dtype=np.int64)
    bary = np.zeros((height, width, 3))
    for f, tri in enumerate(uv):
        px = tri * [width, height] - 0.5  # texel-centre coordinates
        lo = np.maximum(np.floor(px.min(axis=0)).astype(int), 0)
        hi = np.minimum(np.ceil(px.max(axis=0)).astype(int), [width - 1, height - 1])
        if np.any(hi < lo):
            continue
        xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        p = np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(np.float64)
        a, b, c = px
        det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
        if abs(det) < 1e-12:  # a chart triangle of no area in uv covers no texel
            continue
        w = barycentric_2d(a, b, c, p)
        inside = (w >= -1e-9).all(axis=1)
        r = ys.ravel()[inside]
        q = xs.ravel()[inside]
        free = owner[r, q] < 0
        owner[r[free], q[free]] = f
        bary[r[free], q[free]] = w[inside][free]
    rows, cols = np.nonzero(owner >= 0)
    return Texels(rows, cols, owner[rows, cols], np.clip(bary[rows, cols], 0.0, 1.0))


def dilate(
    lightmap: NDArray[np.float64], covered: NDArray[np.bool_], passes: int = 4
) -> NDArray[np.float64]:
    """Fill uncovered texels next to covered ones with the mean of their covered neighbours,
    `passes` times, so bilinear filtering at chart seams does not pull in black."""
    out = np.array(lightmap, dtype=np.float64)
    mask = np.array(covered, dtype=bool)
    h, w = mask.shape
    for _ in range(passes):
        acc = np.zeros_like(out)
        cnt = np.zeros((h, w))
        for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)):
            src = np.zeros((h, w), dtype=bool)
            val = np.zeros_like(out)
            ys = slice(max(dy, 0), h + min(dy, 0))
            yd = slice(max(-dy, 0), h + min(-dy, 0))
            xs = slice(max(dx, 0), w + min(dx, 0))
            xd = slice(max(-dx, 0), w + min(-dx, 0))
            src[yd, xd] = mask[ys, xs]
            val[yd, xd] = out[ys, xs]
            acc += val * src[..., None]
            cnt += src
        grow = (~mask) & (cnt > 0)
        out[grow] = acc[grow] / cnt[grow][:, None]
        mask = mask | grow
    return out


def atlas_uv(
    vertices: NDArray[np.float64], faces: NDArray[np.int64], resolution: int, padding: int = 2
) -> NDArray[np.float64]:
    """Lightmap uv (m, 3, 2) per face corner from an xatlas chart packing, in the faces'
    order, with `padding` texels between charts against bleeding."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = resolution
    pack.padding = padding
    pack.bilinear = True
    atlas.generate(pack_options=pack)
    _vmapping, indices, uvs = atlas[0]
    return np.asarray(uvs, dtype=np.float64)[np.asarray(indices)]


# a triangle's chart sits this many texels inside its cell, so every bilinear lookup inside
# the triangle reads texels of its own cell (filled by `dilate` around the triangle)
TRIANGLE_CHART_MARGIN = 1.5


def triangle_atlas(
    triangles: NDArray[np.float64],
    texel: float,
    min_cell: int = 8,
    max_cell: int = 64,
    max_size: int = 8192,
) -> tuple[NDArray[np.float64], tuple[int, int]]:
    """An atlas with one chart per triangle, for geometry that has no uv of its own.

    triangles : (m, 3, 3) corners, metres. Each triangle maps affinely onto a right triangle
    in its own square cell, `TRIANGLE_CHART_MARGIN` texels from the cell's border; a cell is
    the power of two of texels that gives the triangle's longest edge about `texel` metres
    per texel, clamped to [min_cell, max_cell]. Cells are packed in shelves, largest first,
    across a power-of-two width. Returns (uv (m, 3, 2) in [0, 1], (width, height) in
    texels). Raises ValueError when a side would exceed `max_size` texels.
    """
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    m = len(tri)
    if m == 0:
        return np.zeros((0, 3, 2)), (0, 0)
    edge = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2).max(axis=1)
    want = np.ceil(edge / texel) + 2.0 * TRIANGLE_CHART_MARGIN + 1.0
    cells = np.clip(2 ** np.ceil(np.log2(np.maximum(want, 1.0))), min_cell, max_cell)
    cells = cells.astype(np.int64)
    width = int(max(2 ** np.ceil(np.log2(np.sqrt(float((cells**2).sum())))), max_cell))
    corner = np.zeros((m, 2), dtype=np.int64)
    x = y = row_height = 0
    # power-of-two cells in decreasing size fill each shelf of a power-of-two width exactly
    for k in np.argsort(-cells, kind="stable"):
        c = int(cells[k])
        if x + c > width:
            x, y, row_height = 0, y + row_height, 0
        corner[k] = (x, y)
        row_height = max(row_height, c)
        x += c
    height = y + row_height
    if width > max_size or height > max_size:
        raise ValueError(f"a chart per triangle needs an atlas over {max_size} texels a side")
    lo = TRIANGLE_CHART_MARGIN
    hi = cells.astype(np.float64) - TRIANGLE_CHART_MARGIN
    px = np.empty((m, 3, 2))
    px[:, 0] = corner + lo
    px[:, 1, 0], px[:, 1, 1] = corner[:, 0] + hi, corner[:, 1] + lo
    px[:, 2, 0], px[:, 2, 1] = corner[:, 0] + lo, corner[:, 1] + hi
    return px / [width, height], (width, height)
