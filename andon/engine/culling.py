"""Which lights a frame can skip: an analytic bound on what a light can change.

A light adds at most ΔE_max = c_max · I_max · t / max(d_min², r²) lux anywhere, where d_min
is the least distance from the light to any point it could light (the scene's bounding box,
and its own shell), I_max its peak intensity, c_max its largest colour channel and t its
transparency (emitters). A material's code value then moves by at most
ω_f(ΔE_max) = max_E f(E + ΔE_max) − f(E) (the curve's modulus of continuity, exact for
every kind of illuminance–RGB model). A light whose ω is below half a code value for every
material cannot change any rounded pixel by more than that, and is skipped. Since every
curve is non-decreasing, ω grows with ΔE: the engine finds once, per scene, the ΔE below
which ω stays under half a code value (`negligible_below_lux`) and compares each light's
bound with it, with no curve evaluated per frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from andon.engine.response import LinearResponse, PowerResponse, RgbResponse, TableResponse

CULL_CODE_THRESHOLD = 0.5


def max_increase(model: LinearResponse | PowerResponse | TableResponse, delta: float) -> float:
    """max over E ≥ 0 of f(E + delta) − f(E), in code values, for delta ≥ 0 lux."""
    if delta <= 0.0:
        return 0.0
    if isinstance(model, LinearResponse):
        return float(min(model.gain * delta, model.max_code - model.black_level))
    if isinstance(model, PowerResponse):
        sat = model.saturation_lux
        # concave curves rise fastest at 0, convex ones just below saturation
        e = 0.0 if model.exponent <= 1.0 else max(sat - delta, 0.0)
        return float(model.forward(np.array([e + delta]))[0] - model.forward(np.array([e]))[0])
    # piecewise linear: the window [E, E + δ] of largest rise starts or ends at a knot
    knots = np.asarray(model.lux, dtype=np.float64)
    starts = np.concatenate([[0.0], knots, np.maximum(knots - delta, 0.0)])
    rise = model.forward(starts + delta) - model.forward(starts)
    return float(rise.max())


def code_bound(responses: list[RgbResponse], delta: float) -> float:
    """The most any material's code value can move when `delta` lux is added."""
    return max(max_increase(ch, delta) for r in responses for ch in (r.r, r.g, r.b))


def light_bound_lux(
    light_position: NDArray[np.float64],
    radius: float,
    peak_cd: float,
    bbox: tuple[NDArray[np.float64], NDArray[np.float64]],
    shell_radius: float | None = None,
) -> float:
    """Upper bound (lux) of what a light adds at any point of `bbox` (or of its shell)."""
    lo, hi = bbox
    nearest = np.clip(light_position, lo, hi)
    d = float(np.linalg.norm(light_position - nearest))
    if shell_radius is not None:
        d = min(d, shell_radius)
    return peak_cd / max(d * d, radius * radius)


def negligible_below_lux(
    responses: list[RgbResponse], threshold: float = CULL_CODE_THRESHOLD
) -> float:
    """A ΔE (lux) below which no material's code moves by `threshold` or more.

    Every model is non-decreasing, so the largest rise over a window of δ lux grows with δ
    and `code_bound(responses, δ) < threshold` holds for all δ below the value returned (found
    by bisection and checked there): a light whose `light_bound_lux` lies below it is
    negligible, with no curve evaluated per frame. Slightly conservative: it may keep a light
    that `negligible` would skip.
    """
    lo, hi = 0.0, 1.0
    while code_bound(responses, hi) < threshold and hi < 1e12:
        lo, hi = hi, hi * 16.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if code_bound(responses, mid) < threshold:
            lo = mid
        else:
            hi = mid
    return lo
