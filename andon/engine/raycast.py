"""First-hit ray casting for the float64 reference (trimesh over Embree).

Embree works in float32; hits are refined in float64 against the hit triangle's plane, so
the reference keeps float64 accuracy along the ray. Callers pass camera-relative vertices
(DESIGN.md §3) so that float32 inside Embree only has to resolve the scene's own extent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# Rays are cast in chunks to bound the memory Embree's result arrays take.
_CHUNK = 1 << 18


@dataclass(frozen=True)
class Hits:
    """First hits of n rays.

    triangle : (n,) int64, hit triangle index, −1 for a miss.
    distance : (n,) float64, metres along the (unit) ray direction; inf for a miss.
    barycentric : (n, 3) float64 weights of the hit triangle's corners (0 for a miss).
    """

    triangle: NDArray[np.int64]
    distance: NDArray[np.float64]
    barycentric: NDArray[np.float64]


class RayCaster:
    """First hits against a fixed triangle set.

    vertices : (n, 3) float64 metres (camera-relative for precision); faces : (m, 3) int.
    """

    def __init__(self, vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> None:
        import trimesh

        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self._triangles = self.vertices[self.faces]
        e1 = self._triangles[:, 1] - self._triangles[:, 0]
        e2 = self._triangles[:, 2] - self._triangles[:, 0]
        self._normals = np.cross(e1, e2)
        self._empty = len(self.faces) == 0
        if not self._empty:
            mesh = trimesh.Trimesh(self.vertices, self.faces, process=False, validate=False)
            self._intersector = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh)

    def first_hits(self, origins: NDArray[np.float64], directions: NDArray[np.float64]) -> Hits:
        """First hit of each ray (origins (n, 3), unit directions (n, 3)); hits at distance
        ≤ 0 are not counted."""
        n = len(origins)
        tri = np.full(n, -1, dtype=np.int64)
        dist = np.full(n, np.inf)
        bary = np.zeros((n, 3))
        if self._empty or n == 0:
            return Hits(tri, dist, bary)
        for start in range(0, n, _CHUNK):
            sl = slice(start, min(start + _CHUNK, n))
            idx_tri, idx_ray = self._intersector.intersects_id(
                origins[sl], directions[sl], multiple_hits=False, return_locations=False
            )
            tri[start + idx_ray] = idx_tri
        hit = np.flatnonzero(tri >= 0)
        if len(hit) == 0:
            return Hits(tri, dist, bary)
        t_, o, d = self._triangles[tri[hit]], origins[hit], directions[hit]
        nrm = self._normals[tri[hit]]
        denom = np.einsum("ij,ij->i", d, nrm)
        # Embree reported a hit, so the ray is not parallel to the plane; the guard only keeps
        # numerically parallel rays (|cos| < 1e-12 of the area vector) from dividing by ~0.
        ok = np.abs(denom) > 1e-12 * np.linalg.norm(nrm, axis=1)
        tt = np.einsum("ij,ij->i", t_[:, 0] - o, nrm) / np.where(ok, denom, 1.0)
        p = o + tt[:, None] * d
        w = _barycentric(t_, p)
        valid = ok & (tt > 0)
        tri[hit[~valid]] = -1
        dist[hit[valid]] = tt[valid]
        bary[hit[valid]] = w[valid]
        return Hits(tri, dist, bary)


def _barycentric(tri: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Barycentric weights (k, 3) of points p (k, 3) in triangles (k, 3, 3), clipped to the
    triangle and renormalised (the point lies on it up to rounding)."""
    v0 = tri[:, 1] - tri[:, 0]
    v1 = tri[:, 2] - tri[:, 0]
    v2 = p - tri[:, 0]
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    # The Gram determinant is |v0 × v1|² > 0 for the non-degenerate triangles meshes keep.
    det = d00 * d11 - d01 * d01
    b1 = (d11 * d20 - d01 * d21) / det
    b2 = (d00 * d21 - d01 * d20) / det
    w = np.clip(np.stack([1.0 - b1 - b2, b1, b2], axis=-1), 0.0, 1.0)
    return w / w.sum(axis=1, keepdims=True)
