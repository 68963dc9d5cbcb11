"""Closed parts of the scene, whose back faces no viewpoint outside them can see.

The engine keeps back faces, as the reference does (a wall seen from behind is still a
wall). But a part that is closed and consistently oriented — every edge shared by exactly
two of its triangles, in opposite directions — is the boundary of a solid: a ray from a
point outside the solid meets a front face of it before any of its back faces, so for such
a viewpoint its back faces are never the nearest surface and drawing them changes no pixel.
On a software rasteriser each triangle's set-up costs whether or not a pixel of it
survives the depth test (the demo's ball alone: ≈ 0.7 ms of a stereo frame), so the passes
leave those triangles out. A viewpoint inside a part's bounding box keeps all of it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from andon.engine.gl.reach import components

# a triangle counts as back-facing only this far (relative to its size) behind its plane
BACK_MARGIN = 1e-6


class Solids:
    """The closed parts of triangles (m, 3, 3) (anchor-relative metres, float32 as drawn)."""

    def __init__(self, corners: NDArray[np.float32]) -> None:
        m = len(corners)
        labels = components(corners)
        flat = np.ascontiguousarray(corners).reshape(m * 3, 3)
        _, vid = np.unique(flat.view(np.void(12)).ravel(), return_inverse=True)
        vid = vid.ravel().reshape(m, 3).astype(np.int64)
        a, b = vid, np.roll(vid, -1, axis=1)
        n_v = int(vid.max()) + 1 if m else 1
        directed = (a * n_v + b).ravel()
        reverse = (b * n_v + a).ravel()
        uniq, counts = np.unique(directed, return_counts=True)
        once = counts[np.searchsorted(uniq, directed)] == 1
        paired = np.isin(reverse, directed)
        edge_ok = (once & paired).reshape(m, 3).all(axis=1)
        n_c = int(labels.max()) + 1 if m else 0
        bad = np.zeros(n_c, dtype=bool)
        np.logical_or.at(bad, labels, ~edge_ok)
        c64 = corners.astype(np.float64)
        winding = np.cross(c64[:, 1] - c64[:, 0], c64[:, 2] - c64[:, 0])
        # the solid's side: the sign of its volume (about its own centre, for precision)
        centre = np.zeros((n_c, 3))
        np.add.at(centre, labels, c64.mean(axis=1))
        centre /= np.maximum(np.bincount(labels, minlength=n_c), 1)[:, None]
        rel = c64 - centre[labels][:, None]
        det = np.einsum("ij,ij->i", rel[:, 0], np.cross(rel[:, 1], rel[:, 2]))
        volume = np.zeros(n_c)
        np.add.at(volume, labels, det)
        closed = ~bad & (volume != 0.0)
        self.part = np.where(closed[labels], labels, -1)  # (m,) closed part or -1
        self.outward = winding * np.sign(volume)[labels][:, None]  # (m, 3)
        self.offset = np.einsum("ij,ij->i", self.outward, c64[:, 0])
        twice_area = np.linalg.norm(winding, axis=1)
        self.scale = twice_area * np.sqrt(twice_area)  # |N| · size: `side`'s units (m³)
        lo = np.full((n_c, 3), np.inf)
        hi = np.full((n_c, 3), -np.inf)
        np.minimum.at(lo, labels, c64.min(axis=1))
        np.maximum.at(hi, labels, c64.max(axis=1))
        self.boxes = (lo, hi)
        self.any = bool((self.part >= 0).any())

    def hidden(self, eye: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which triangles a viewpoint `eye` (anchor-relative) cannot see as the nearest
        surface: back faces of closed parts whose bounding box it is outside."""
        if not self.any:
            return np.zeros(len(self.part), dtype=bool)
        lo, hi = self.boxes
        outside = np.asarray(((eye < lo) | (eye > hi)).any(axis=1))
        side = self.outward @ eye - self.offset
        back = side < -BACK_MARGIN * self.scale
        part = np.maximum(self.part, 0)
        return np.asarray((self.part >= 0) & outside[part] & back)
