"""Faces in the scene's supporting planes, which shadow nothing from a light inside them.

A triangle whose plane has the whole scene on one side of it — a room's walls, floor and
ceiling seen from inside — cannot come between a light on that side and any point of the
scene: the segment from the light to a point on that side (or on the plane) stays on that
side. So its shadow tiles leave it out, and what the receivers behind it compare with is the
cleared far depth (lit), as it would be with it drawn. Those faces are most of a room's
area, and a software rasteriser pays for every covered texel of a tile (the demo's moving
cube faces: ≈ 1.8 ms a frame). Receivers off the scene's geometry are the emitters' shells,
which move: a face is left out only while every shell lies on its inner side too.

For the same reason nothing of the scene lies behind a supporting face seen from a point
inside all their planes (`inside`): the ray from there leaves every plane's inner side where
it meets the face and never comes back. The forward path draws them after everything else
from such an eye, so the depth test rejects their hidden pixels before they are shaded.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

# how far (relative to the scene's size) a vertex may lie past a plane that still counts as
# supporting, and how far inside a light must be: float32 geometry and the shadow maps'
# bias (half a texel and more) resolve nothing finer
SUPPORT_TOLERANCE = 1e-5
# each triangle's plane is tested against every vertex of the scene's convex hull: a room has
# a few, but a scene whose hull has very many (a large convex object) would take seconds at
# load, so beyond this many tests it gets no supporting faces (only an optimisation is lost)
MAX_SUPPORT_TESTS = 200_000_000
# hull vertices × triangles tested at a time (memory)
SUPPORT_CHUNK = 1 << 22


class SupportingFaces:
    """The triangles (m, 3, 3) (anchor-relative metres) that lie in a supporting plane of
    the scene: `index` into them, with each plane's inner unit normal and offset.
    `extreme`: the vertices of the convex hull of the same points (`extreme` of another
    instance over the same scene), so that it is not found twice."""

    def __init__(
        self, corners: NDArray[np.float32], extreme: NDArray[np.float64] | None = None
    ) -> None:
        tri = np.asarray(corners, dtype=np.float64).reshape(-1, 3, 3)
        points = tri.reshape(-1, 3)
        size = float(np.linalg.norm(np.ptp(points, axis=0))) if len(points) else 0.0
        self.tolerance = SUPPORT_TOLERANCE * size
        self.index = np.zeros(0, dtype=np.int64)
        self.normal = np.zeros((0, 3))
        self.offset = np.zeros(0)
        self.extreme = np.zeros((0, 3))
        if extreme is None:
            try:
                extreme = points[ConvexHull(points).vertices]
            except (QhullError, ValueError):
                return  # a flat (or empty) scene: no triangle can come between a light and it
        if not len(extreme):
            return
        self.extreme = extreme
        if len(extreme) * len(tri) > MAX_SUPPORT_TESTS:
            return
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(cross, axis=1)
        keep = length > 0.0
        unit = np.zeros_like(cross)
        unit[keep] = cross[keep] / length[keep, None]
        offset = np.einsum("ij,ij->i", unit, tri[:, 0])
        lo = np.empty(len(tri))
        hi = np.empty(len(tri))
        step = max(1, SUPPORT_CHUNK // len(extreme))
        for a in range(0, len(tri), step):
            side = extreme @ unit[a : a + step].T - offset[a : a + step]  # (h, chunk)
            lo[a : a + step] = side.min(axis=0)
            hi[a : a + step] = side.max(axis=0)
        tol = self.tolerance
        front = keep & (lo >= -tol)  # the scene before the face's normal
        back = keep & ~front & (hi <= tol)  # ... or behind it
        self.index = np.flatnonzero(front | back)
        sign = np.where(front, 1.0, -1.0)[self.index]
        self.normal = sign[:, None] * unit[self.index]
        self.offset = sign * offset[self.index]

    @property
    def any(self) -> bool:
        return len(self.index) > 0

    def inside(self, point: NDArray[np.float64]) -> bool:
        """Whether `point` (anchor-relative metres) lies inside every face's plane by more
        than the tolerance — seen from it, no part of the scene lies behind any of the
        faces (False where there are none)."""
        return self.any and bool(self.idle(point, []).all())

    def idle(
        self, light: NDArray[np.float64], shells: list[tuple[NDArray[np.float64], float]]
    ) -> NDArray[np.bool_]:
        """(len(index),) which of the faces shadow nothing from a light at `light`: it lies
        inside their plane, and so does every shell sphere (centre, radius), all
        anchor-relative metres."""
        tol = self.tolerance
        ok = self.normal @ light - self.offset > tol
        for centre, radius in shells:
            ok &= self.normal @ centre - self.offset >= radius - tol
        return np.asarray(ok)
