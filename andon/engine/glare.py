"""The exact glare blur of the float64 reference.

The kernel is the normalised Gaussian of DESIGN.md §1, f(x, y) = exp(−(x² + y²)/2σ²)/k,
with k its sum over the whole (infinite) pixel grid, so light blurred past the image border
is lost rather than folded back, and a bright pixel far from the border spreads into a
kernel that sums to 1. σ is given in degrees of visual angle and converted with the view's
focal lengths: σ_x = fx·tan σ, σ_y = fy·tan σ pixels.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from andon.engine.geometry import Intrinsics


def sigma_pixels(sigma_deg: float, intrinsics: Intrinsics) -> tuple[float, float]:
    """(σ_x, σ_y) in pixels of a glare σ in degrees of visual angle (capped below 90°)."""
    t = math.tan(math.radians(min(max(sigma_deg, 0.0), 89.0)))
    return intrinsics.fx * t, intrinsics.fy * t


def gaussian_weights(sigma_px: float, offsets: NDArray[np.float64]) -> NDArray[np.float64]:
    """Normalised 1-D Gaussian weights g(n)/Σ_all g at integer `offsets` (pixels).

    σ = 0 is the identity (a unit impulse). The normaliser sums g over every integer: in
    closed form σ√(2π) for σ ≥ 2 (Poisson summation; the next term is below 1e-34
    relative), directly over |n| ≤ 40 otherwise.
    """
    if sigma_px <= 0.0:
        return (offsets == 0).astype(np.float64)
    if sigma_px >= 2.0:
        norm = sigma_px * math.sqrt(2.0 * math.pi)
    else:
        n = np.arange(-40, 41, dtype=np.float64)
        norm = float(np.exp(-(n * n) / (2.0 * sigma_px * sigma_px)).sum())
    return np.exp(-(offsets * offsets) / (2.0 * sigma_px * sigma_px)) / norm


def _blur_matrix(size: int, sigma_px: float) -> NDArray[np.float64]:
    idx = np.arange(size, dtype=np.float64)
    return gaussian_weights(sigma_px, idx[:, None] - idx[None, :])


def gaussian_blur(
    image: NDArray[np.float64], sigma_x: float, sigma_y: float
) -> NDArray[np.float64]:
    """Exact separable Gaussian blur of (h, w) or (h, w, c) float64 with zero outside.

    Cost is O(h·w·(h + w)) whatever σ: the kernel is applied as a dense matrix, so a
    very large σ costs no more than a small one.
    """
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape[:2]
    out = np.tensordot(_blur_matrix(h, sigma_y), img, axes=(1, 0))  # rows
    out = np.tensordot(out, _blur_matrix(w, sigma_x), axes=(1, 1))  # columns, moved last
    return np.moveaxis(out, -1, 1)
