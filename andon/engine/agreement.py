"""How far a fast renderer's frame is from the float64 reference, and where.

Pixels are classified so that disagreements can be explained: geometric edges (the 3×3
neighbourhood of a pixel sees more than one surface, object or normal in the reference:
rasterisation and ray casting may pick either side), shadow edges (the reference's
visibility of a shadowing light changes within `shadow_margin` pixels: shadow maps resolve
shadow boundaries only to their texel size), and the interior (everything else).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import maximum_filter, minimum_filter

from andon.engine.lighting import LightingState
from andon.engine.reference import ReferenceRelighter, RelitView, View


@dataclass(frozen=True)
class Agreement:
    """Per-pixel comparison of an 8-bit frame with the reference (max over channels).

    within_1 : share of all pixels within 1 code value.
    interior_within_1 : the same over interior pixels only.
    interior_max : largest difference on an interior pixel (code values).
    unexplained : pixels off by more than 1 that are neither edge kind.
    """

    within_1: float
    interior_within_1: float
    interior_max: int
    max_diff: int
    psnr_db: float
    off_pixels: int
    geometric_edge_off: int
    shadow_edge_off: int
    unexplained: int
    edge_share: float


def _edges(a: NDArray[np.int64], size: int) -> NDArray[np.bool_]:
    return np.asarray(maximum_filter(a, size) != minimum_filter(a, size))


def psnr(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> float:
    """Peak signal-to-noise ratio (dB) of two 8-bit images; inf when equal."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def compare(
    image: NDArray[np.uint8],
    reference: RelitView,
    view: View,
    state: LightingState,
    relighter: ReferenceRelighter,
    shadow_margin: int = 2,
) -> Agreement:
    """Compare `image` (h, w, 3) uint8 with the reference's `reference` for `view`."""
    d = np.abs(image.astype(np.int64) - reference.image.astype(np.int64)).max(axis=-1)
    gb = reference.gbuffer
    key = gb.layer.astype(np.int64) * 1_000_000 + gb.material * 1000 + gb.obj
    normal_key = np.round(gb.normal * 1000).astype(np.int64) @ np.array([1, 4001, 4001**2])
    geometric = _edges(key, 3) | _edges(normal_key, 3)
    shadow = np.zeros(d.shape, dtype=bool)
    casters = None
    origin = np.asarray(view.pose.position, dtype=np.float64)
    pts = gb.position.reshape(-1, 3)
    nrm = gb.normal.reshape(-1, 3)
    for light in state.lights:
        if not (light.enabled and light.shadows):
            continue
        if casters is None:
            casters = relighter._casters(origin, include_cg=True)
        lit = relighter.light_illuminance(light, pts, nrm, origin, casters)
        free = relighter.light_illuminance(light, pts, nrm, origin, None)
        visible = ((lit > 0) | (free == 0)).reshape(d.shape).astype(np.int64)
        shadow |= _edges(visible, 2 * shadow_margin + 1)
    off = d > 1
    interior = ~geometric & ~shadow
    return Agreement(
        within_1=float((~off).mean()),
        interior_within_1=float((~off[interior]).mean()) if interior.any() else 1.0,
        interior_max=int(d[interior].max()) if interior.any() else 0,
        max_diff=int(d.max()),
        psnr_db=psnr(image, reference.image),
        off_pixels=int(off.sum()),
        geometric_edge_off=int((off & geometric).sum()),
        shadow_edge_off=int((off & shadow & ~geometric).sum()),
        unexplained=int((off & interior).sum()),
        edge_share=float((~interior).mean()),
    )
