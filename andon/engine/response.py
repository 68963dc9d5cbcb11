"""Illuminance–RGB models (DESIGN §1, 照度-RGBモデル).

Per material and colour channel, a monotone non-decreasing map ``c = f(E)`` from the
illuminance E on the surface (lux, ≥ 0) to the camera's 8-bit code value c (a float in
[0, 255]). It folds the surface's reflectance and the camera's response into one curve.
Three kinds, from simple to general:

- :class:`LinearResponse`: ``c = clip(offset + gain·E, 0, 255)``;
- :class:`PowerResponse`: ``c = clip(offset + scale·E**exponent, 0, 255)``;
- :class:`TableResponse`: piecewise linear through measured knots.

Conventions shared by every model:

- ``forward`` takes any array of illuminances; negative and NaN illuminances are treated as 0
  (no light), +inf gives the model's maximum. The result is float64, finite, in [0, 255].
- ``saturation_lux`` is the smallest E at which f reaches its maximum (``max_code``); beyond
  it f is constant. ``black_level`` is f(0).
- ``inverse`` takes codes; they are clipped to [0, 255] first (NaN counts as 0). Codes at or
  below the black level give 0 lux; codes at or above ``max_code`` give ``saturation_lux`` (so
  the inverse of a saturated 255 is the smallest illuminance that saturates). Where f is flat
  over an interval [E_a, E_b] inside its range, f is not invertible there and the inverse of
  that code is defined as the midpoint (E_a + E_b)/2. With these rules
  ``f(f⁻¹(c)) == clip(c, black_level, max_code)`` for every code.

For the GPU, :meth:`to_lut` samples f and f⁻¹ into float32 tables (:class:`ResponseLut`) and
reports the worst error that linear interpolation between their samples makes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from andon.engine.errors import InputError

CODE_MAX = 255.0
"""Largest 8-bit code value."""

FloatArray = NDArray[np.float64]

# Sub-samples per LUT cell added to the exact candidate points when the LUT errors are measured
# (see ResponseLut); they only guard against a mistake in the candidate analysis.
_DENSE_PER_CELL = 8


def _sanitize_lux(lux: ArrayLike) -> FloatArray:
    """Illuminance as float64 with negative and NaN values replaced by 0 (lux)."""
    e = np.asarray(lux, dtype=np.float64)
    return np.where(e > 0.0, e, 0.0)


def _sanitize_code(code: ArrayLike) -> FloatArray:
    """Codes as float64 clipped to [0, 255]; NaN counts as 0."""
    c = np.asarray(code, dtype=np.float64)
    return np.where(c > 0.0, np.minimum(c, CODE_MAX), 0.0)


def _require_finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return value


class _ResponseBase(BaseModel):
    """Shared behaviour; the concrete kinds define the curve."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- to be defined by each kind -------------------------------------------------------
    @property
    def saturation_lux(self) -> float:
        """Smallest illuminance (lux) at which f reaches ``max_code``; f is constant beyond."""
        raise NotImplementedError

    @property
    def black_level(self) -> float:
        """f(0), the code value with no light (code value, in [0, 255))."""
        raise NotImplementedError

    @property
    def max_code(self) -> float:
        """The largest code value f reaches (255, or less for a table with a flat top)."""
        raise NotImplementedError

    def _forward_below_saturation(self, lux: FloatArray) -> FloatArray:
        """f on illuminances already limited to [0, saturation_lux]."""
        raise NotImplementedError

    def inverse(self, code: ArrayLike) -> FloatArray:
        """Illuminance (lux, ≥ 0) for code values; see the module docstring for the rules."""
        raise NotImplementedError

    @property
    def _lut_warp(self) -> float:
        """Exponent w of the forward LUT's grid, u = (E / E_max)**w (see ResponseLut)."""
        raise NotImplementedError

    def _forward_error_candidates(self, lut: ResponseLut) -> FloatArray:
        """Illuminances where |lut.lookup_forward − f| can have a local maximum, besides the
        LUT nodes (lux)."""
        return np.zeros(0)

    def _roundtrip_error_candidates(self, lut: ResponseLut) -> FloatArray:
        """Codes where |f(lut.lookup_inverse(c)) − c| can have a local maximum, besides the
        LUT nodes."""
        return np.zeros(0)

    # --- common ----------------------------------------------------------------------------
    def forward(self, lux: ArrayLike) -> FloatArray:
        """Code values for illuminances.

        lux : array (any shape), lux; negative and NaN values count as 0, +inf is allowed.
        Returns float64 codes of the same shape, finite, in [black_level, max_code] ⊂ [0, 255].
        """
        e = _sanitize_lux(lux)
        sat = self.saturation_lux
        below = np.minimum(e, sat)
        with np.errstate(over="ignore"):
            c = self._forward_below_saturation(below)
        c = np.clip(c, self.black_level, self.max_code)
        return np.where(e >= sat, self.max_code, c)

    def to_lut(self, size: int = 1024) -> ResponseLut:
        """Sample f and f⁻¹ into float32 tables for the GPU and measure their errors.

        size : number of samples in each table (≥ 2).
        """
        if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 2:
            raise InputError(f"expected an integer ≥ 2, got {size!r}", "size")
        n = int(size)
        e_max = self.saturation_lux
        if not e_max <= float(np.finfo(np.float32).max):
            raise InputError(
                f"expected a saturation illuminance within float32 range for a GPU table, got "
                f"{e_max!r} lux",
                "saturation_lux",
            )
        warp = self._lut_warp
        u = np.linspace(0.0, 1.0, n)
        nodes_lux = _lux_at_u(u, e_max, warp)
        forward_table = self.forward(nodes_lux).astype(np.float32)
        codes = np.linspace(0.0, CODE_MAX, n)
        inverse_table = self.inverse(codes).astype(np.float32)
        forward_table.setflags(write=False)
        inverse_table.setflags(write=False)
        lut = ResponseLut(
            e_max=e_max,
            warp=warp,
            forward=forward_table,
            inverse=inverse_table,
            black_level=self.black_level,
            max_code=self.max_code,
            forward_max_error=math.nan,
            roundtrip_max_error=math.nan,
        )
        return _with_measured_errors(self, lut)


def _lux_at_u(u: FloatArray, e_max: float, warp: float) -> FloatArray:
    """Illuminance of forward-LUT coordinate u ∈ [0, 1]: E = e_max · u**(1/warp) (lux)."""
    with np.errstate(under="ignore"):
        return np.asarray(e_max * np.power(u, 1.0 / warp), dtype=np.float64)


def _dense_grid(nodes: FloatArray) -> FloatArray:
    """_DENSE_PER_CELL points inside every cell between consecutive nodes."""
    t = (np.arange(1, _DENSE_PER_CELL + 1) / (_DENSE_PER_CELL + 1))[None, :]
    return (nodes[:-1, None] + t * np.diff(nodes)[:, None]).ravel()


def _with_measured_errors(model: _ResponseBase, lut: ResponseLut) -> ResponseLut:
    n = lut.size
    # forward: the LUT nodes, a dense grid in u, the model's own critical points, and points
    # beyond e_max where the lookup clamps.
    u_nodes = np.linspace(0.0, 1.0, n)
    lux = np.concatenate(
        [
            _lux_at_u(u_nodes, lut.e_max, lut.warp),
            _lux_at_u(_dense_grid(u_nodes), lut.e_max, lut.warp),
            model._forward_error_candidates(lut),
            np.array([lut.e_max * 1.5, lut.e_max * 1e6, math.inf]),
        ]
    )
    forward_err = float(np.max(np.abs(lut.lookup_forward(lux) - model.forward(lux))))
    # roundtrip: codes in [black_level, max_code], where f(f⁻¹(c)) = c holds exactly.
    c_nodes = np.linspace(0.0, CODE_MAX, n)
    codes = np.concatenate(
        [
            c_nodes,
            _dense_grid(c_nodes),
            model._roundtrip_error_candidates(lut),
            np.array([lut.black_level, lut.max_code]),
        ]
    )
    codes = codes[(codes >= lut.black_level) & (codes <= lut.max_code)]
    roundtrip = np.abs(model.forward(lut.lookup_inverse(codes)) - codes)
    roundtrip_err = float(np.max(roundtrip)) if roundtrip.size else 0.0
    return ResponseLut(
        e_max=lut.e_max,
        warp=lut.warp,
        forward=lut.forward,
        inverse=lut.inverse,
        black_level=lut.black_level,
        max_code=lut.max_code,
        forward_max_error=forward_err,
        roundtrip_max_error=roundtrip_err,
    )


class LinearResponse(_ResponseBase):
    """``c = clip(offset + gain·E, 0, 255)``.

    gain : code values per lux, finite, > 0.
    offset : black level, code value in [0, 255).
    """

    kind: Literal["linear"] = "linear"
    gain: float
    offset: float = 0.0

    @field_validator("gain")
    @classmethod
    def _check_gain(cls, value: float) -> float:
        _require_finite("gain", value)
        if not value > 0.0:
            raise ValueError(f"gain: expected a number > 0 (code values per lux), got {value!r}")
        return value

    @field_validator("offset")
    @classmethod
    def _check_offset(cls, value: float) -> float:
        _require_finite("offset", value)
        if not 0.0 <= value < CODE_MAX:
            raise ValueError(f"offset: expected a code value in [0, 255), got {value!r}")
        return value

    @model_validator(mode="after")
    def _check_saturation(self) -> LinearResponse:
        _check_saturation_finite(self)
        return self

    @property
    def saturation_lux(self) -> float:
        return (CODE_MAX - self.offset) / self.gain

    @property
    def black_level(self) -> float:
        return self.offset

    @property
    def max_code(self) -> float:
        return CODE_MAX

    @property
    def _lut_warp(self) -> float:
        # f is linear in E: a uniform grid is exact.
        return 1.0

    def _forward_below_saturation(self, lux: FloatArray) -> FloatArray:
        return self.offset + self.gain * lux

    def inverse(self, code: ArrayLike) -> FloatArray:
        c = _sanitize_code(code)
        e = (c - self.offset) / self.gain
        return np.clip(e, 0.0, self.saturation_lux)


class PowerResponse(_ResponseBase):
    """``c = clip(offset + scale·E**exponent, 0, 255)``.

    scale : code values per lux**exponent, finite, > 0.
    exponent : finite, > 0 (< 1: concave, like a gamma-encoded camera).
    offset : black level, code value in [0, 255).
    """

    kind: Literal["power"] = "power"
    scale: float
    exponent: float
    offset: float = 0.0

    @field_validator("scale", "exponent")
    @classmethod
    def _check_positive(cls, value: float, info: ValidationInfo) -> float:
        _require_finite(str(info.field_name), value)
        if not value > 0.0:
            raise ValueError(f"{info.field_name}: expected a number > 0, got {value!r}")
        return value

    @field_validator("offset")
    @classmethod
    def _check_offset(cls, value: float) -> float:
        _require_finite("offset", value)
        if not 0.0 <= value < CODE_MAX:
            raise ValueError(f"offset: expected a code value in [0, 255), got {value!r}")
        return value

    @model_validator(mode="after")
    def _check_saturation(self) -> PowerResponse:
        _check_saturation_finite(self)
        return self

    @property
    def saturation_lux(self) -> float:
        log_e = (math.log(CODE_MAX - self.offset) - math.log(self.scale)) / self.exponent
        return math.exp(log_e) if log_e < 709.0 else math.inf

    @property
    def black_level(self) -> float:
        return self.offset

    @property
    def max_code(self) -> float:
        return CODE_MAX

    @property
    def _lut_warp(self) -> float:
        # With u = (E/E_max)**exponent, f = offset + (255 − offset)·u is linear in u, so the
        # table is exact even where f is infinitely steep (E → 0 with exponent < 1).
        return self.exponent

    def _forward_below_saturation(self, lux: FloatArray) -> FloatArray:
        with np.errstate(under="ignore"):
            return self.offset + self.scale * np.power(lux, self.exponent)

    def inverse(self, code: ArrayLike) -> FloatArray:
        c = _sanitize_code(code)
        ratio = np.maximum(c - self.offset, 0.0) / self.scale
        with np.errstate(over="ignore", under="ignore"):
            e = np.power(ratio, 1.0 / self.exponent)
        return np.clip(e, 0.0, self.saturation_lux)

    def _roundtrip_error_candidates(self, lut: ResponseLut) -> FloatArray:
        # Within an inverse cell the lookup is linear in c, E(c) = E_i + (c − c_i)·ΔE/h, so
        # g = f(E(c)) − c has its extremum where f'(E) = h/ΔE:
        # E* = (h / (ΔE·scale·exponent))**(1/(exponent − 1)).
        if self.exponent == 1.0:
            return np.zeros(0)
        e_nodes = lut.inverse.astype(np.float64)
        h = CODE_MAX / (lut.size - 1)
        d_e = np.diff(e_nodes)
        ok = d_e > 0
        with np.errstate(over="ignore", under="ignore", divide="ignore"):
            e_star = np.power(h / (d_e[ok] * self.scale * self.exponent), 1 / (self.exponent - 1))
        lo, hi = e_nodes[:-1][ok], e_nodes[1:][ok]
        inside = np.isfinite(e_star) & (e_star > lo) & (e_star < hi)
        c_lo = np.linspace(0.0, CODE_MAX, lut.size)[:-1][ok]
        return c_lo[inside] + (e_star[inside] - lo[inside]) / (hi - lo)[inside] * h


def _check_saturation_finite(model: _ResponseBase) -> None:
    sat = model.saturation_lux
    if not (math.isfinite(sat) and sat > 0.0):
        raise ValueError(
            f"the parameters give a saturation illuminance of {sat!r} lux; "
            "expected a finite number > 0"
        )


class TableResponse(_ResponseBase):
    """Piecewise linear through the knots ``(lux[i], code[i])``.

    lux : knot illuminances (lux), finite, ≥ 0, strictly increasing, at least 2.
    code : knot code values, finite, in [0, 255], non-decreasing, ``code[-1] > code[0]``.

    Below the first knot the first segment is extended down to E = 0 and clipped to
    [0, code[0]] (so it may reach 0 before E = 0: a dead zone). Above the last knot the last
    segment's slope continues until 255; if that slope is 0 (or the last code is already 255)
    f stays at code[-1]. Flat runs are allowed; their inverse is the midpoint of the run.
    """

    kind: Literal["table"] = "table"
    lux: list[float]
    code: list[float]

    def __hash__(self) -> int:
        # frozen, but the lists themselves are not hashable; do not mutate them
        return hash((self.kind, tuple(self.lux), tuple(self.code)))

    @field_validator("lux")
    @classmethod
    def _check_lux(cls, value: list[float]) -> list[float]:
        if len(value) < 2:
            raise ValueError(f"lux: expected at least 2 knots, got {len(value)}")
        for i, x in enumerate(value):
            _require_finite(f"lux[{i}]", x)
            if x < 0.0:
                raise ValueError(f"lux[{i}]: expected an illuminance ≥ 0, got {x!r}")
            if i and not x > value[i - 1]:
                raise ValueError(
                    f"lux[{i}]: expected values strictly increasing, got {x!r} after "
                    f"{value[i - 1]!r}"
                )
        return value

    @field_validator("code")
    @classmethod
    def _check_code(cls, value: list[float]) -> list[float]:
        if len(value) < 2:
            raise ValueError(f"code: expected at least 2 knots, got {len(value)}")
        for i, c in enumerate(value):
            _require_finite(f"code[{i}]", c)
            if not 0.0 <= c <= CODE_MAX:
                raise ValueError(f"code[{i}]: expected a code value in [0, 255], got {c!r}")
            if i and c < value[i - 1]:
                raise ValueError(
                    f"code[{i}]: expected values non-decreasing, got {c!r} after {value[i - 1]!r}"
                )
        return value

    @model_validator(mode="after")
    def _check_shape(self) -> TableResponse:
        if len(self.lux) != len(self.code):
            raise ValueError(
                f"lux and code: expected the same number of knots, got {len(self.lux)} and "
                f"{len(self.code)}"
            )
        if not self.code[-1] > self.code[0]:
            raise ValueError(
                f"code: expected the last code to exceed the first (a response that rises), "
                f"got {self.code[0]!r} … {self.code[-1]!r}"
            )
        _check_saturation_finite(self)
        return self

    def knots(self) -> tuple[FloatArray, FloatArray]:
        """The curve as knots from E = 0 to saturation_lux, extrapolations included.

        Returns (lux, code), float64, lux strictly increasing from 0; f is linear between them
        and equals code[-1] beyond the last, which is the first knot reaching the maximum.
        """
        x = np.asarray(self.lux, dtype=np.float64)
        y = np.asarray(self.code, dtype=np.float64)
        if x[0] > 0.0:
            slope0 = (y[1] - y[0]) / (x[1] - x[0])
            at_zero = y[0] - slope0 * x[0]
            if at_zero >= 0.0:
                head_x, head_y = [0.0], [at_zero]
            else:
                # the first segment reaches 0 at e0 ∈ (0, x[0]]: a dead zone [0, e0]
                e0 = x[0] - y[0] / slope0
                head_x, head_y = ([0.0, e0], [0.0, 0.0]) if e0 < x[0] else ([0.0], [0.0])
            x = np.concatenate([head_x, x])
            y = np.concatenate([head_y, y])
        slope1 = (y[-1] - y[-2]) / (x[-1] - x[-2])
        if slope1 > 0.0 and y[-1] < CODE_MAX:
            x = np.append(x, x[-1] + (CODE_MAX - y[-1]) / slope1)
            y = np.append(y, CODE_MAX)
        else:
            first_max = int(np.argmax(y >= y[-1]))
            x, y = x[: first_max + 1], y[: first_max + 1]
        return x, y

    @property
    def saturation_lux(self) -> float:
        return float(self.knots()[0][-1])

    @property
    def black_level(self) -> float:
        return float(self.knots()[1][0])

    @property
    def max_code(self) -> float:
        return float(self.knots()[1][-1])

    @property
    def _lut_warp(self) -> float:
        # u = sqrt(E/E_max) puts more samples at low illuminance, where measured knots crowd
        # (light levels are usually spaced geometrically) and the first segments are steepest.
        return 0.5

    def _forward_below_saturation(self, lux: FloatArray) -> FloatArray:
        x, y = self.knots()
        return np.interp(lux, x, y)

    def inverse(self, code: ArrayLike) -> FloatArray:
        x, y = self.knots()
        c = _sanitize_code(code)
        j = np.clip(np.searchsorted(y, c, side="right") - 1, 0, len(y) - 2)
        # first index of the flat run that knot j belongs to
        run_start = np.maximum.accumulate(
            np.where(np.concatenate([[True], y[1:] != y[:-1]]), np.arange(len(y)), 0)
        )
        on_knot = y[j] == c
        dy = y[j + 1] - y[j]
        with np.errstate(divide="ignore", invalid="ignore"):
            between = x[j] + (c - y[j]) / dy * (x[j + 1] - x[j])
        e = np.where(on_knot, 0.5 * (x[run_start[j]] + x[j]), between)
        e = np.where(c <= y[0], 0.0, e)
        return np.where(c >= y[-1], x[-1], e)

    def _forward_error_candidates(self, lut: ResponseLut) -> FloatArray:
        # The knots (kinks of f); and inside each LUT cell, on each segment f = a + b·E with
        # E = e_max·u², the error (linear in u) − (quadratic in u) peaks at u* = B/(2·b·e_max),
        # B being the cell's slope dLUT/du.
        x, y = self.knots()
        n = lut.size
        u_nodes = np.linspace(0.0, 1.0, n)
        cell_slope = np.diff(lut.forward.astype(np.float64)) * (n - 1)
        seg_slope = np.diff(y) / np.diff(x)
        found = [x]
        for k in np.nonzero(seg_slope > 0)[0]:
            u_star = cell_slope / (2.0 * seg_slope[k] * lut.e_max)
            u_lo = max(float(np.sqrt(x[k] / lut.e_max)), 0.0)
            u_hi = min(float(np.sqrt(x[k + 1] / lut.e_max)), 1.0)
            inside = (
                (u_star >= u_nodes[:-1])
                & (u_star <= u_nodes[1:])
                & (u_star >= u_lo)
                & (u_star <= u_hi)
            )
            found.append(lut.e_max * u_star[inside] ** 2)
        return np.concatenate(found)

    def _roundtrip_error_candidates(self, lut: ResponseLut) -> FloatArray:
        # f is piecewise linear in E and the lookup linear in c inside a cell: the error's
        # extrema are at the cell ends (nodes) or where the looked-up E crosses a knot.
        x, _ = self.knots()
        e_nodes = lut.inverse.astype(np.float64)
        c_nodes = np.linspace(0.0, CODE_MAX, lut.size)
        i = np.clip(np.searchsorted(e_nodes, x, side="right") - 1, 0, lut.size - 2)
        d_e = e_nodes[i + 1] - e_nodes[i]
        ok = (d_e > 0) & (x >= e_nodes[i]) & (x <= e_nodes[i + 1])
        t = (x[ok] - e_nodes[i][ok]) / d_e[ok]
        return c_nodes[i][ok] + t * (c_nodes[1] - c_nodes[0])


ResponseModel = Annotated[
    LinearResponse | PowerResponse | TableResponse, Field(discriminator="kind")
]
"""Any of the three kinds, told apart by ``kind`` in JSON."""


@dataclass(frozen=True, eq=False)
class ResponseLut:
    """Float32 lookup tables of one channel's f and f⁻¹ for the GPU, with their errors.

    Forward table, ``forward`` : (size,) float32, code values. Texel i holds f(E_i) with
    ``E_i = e_max · (i/(size−1))**(1/warp)``: a uniform grid in ``u = (E/e_max)**warp``.
    A shader computes ``u = pow(clamp(E / e_max, 0, 1), warp)`` and interpolates linearly
    between texels ``floor(u·(size−1))`` and the next (with GL_LINEAR and CLAMP_TO_EDGE:
    texture coordinate ``(u·(size−1) + 0.5)/size``). f is constant beyond e_max =
    saturation_lux, so clamping is exact there. The warp per kind: linear 1 and power its
    exponent (both make f exactly linear in u: the table's only error is float32 rounding);
    table 1/2 (denser samples at low illuminance).

    Inverse table, ``inverse`` : (size,) float32, lux. Texel i holds f⁻¹(255·i/(size−1)), a
    uniform grid in c; look up with ``(c/255·(size−1) + 0.5)/size``.

    Errors, both in code values and both exact maxima (up to float64 rounding), not samples:
    they are evaluated at the nodes, a dense grid of 8 points per cell, and the points where
    the error can peak inside a cell (a table's knots; the closed-form stationary points).

    - ``forward_max_error``: max over E ≥ 0 of |lookup_forward(E) − f(E)|.
    - ``roundtrip_max_error``: max of |f(lookup_inverse(c)) − c| over c in
      [black_level, max_code]. Codes below the black level or above max_code are excluded:
      there f is not invertible at all and f(f⁻¹(c)) is the clipped code by definition. Flat
      runs inside that range are included: the midpoint rule keeps f(f⁻¹(c)) = c there. As f
      is monotone, this error is at most one inverse cell, 255/(size−1).

    The numpy lookups mimic exact linear interpolation in float64 between the float32 texels,
    as a shader doing two texelFetch and a mix computes it. Hardware texture filtering on
    common GPUs quantises the interpolation weight to 8 bits, which can add up to 1/512 of a
    cell's rise; the engine should interpolate in the shader if that matters.
    """

    e_max: float
    warp: float
    forward: NDArray[np.float32]
    inverse: NDArray[np.float32]
    black_level: float
    max_code: float
    forward_max_error: float
    roundtrip_max_error: float

    @property
    def size(self) -> int:
        """Number of samples in each table."""
        return int(self.forward.shape[0])

    def lookup_forward(self, lux: ArrayLike) -> FloatArray:
        """Code values for illuminances (lux; negative and NaN count as 0), as the GPU reads
        the forward table. Returns float64 of the same shape."""
        e = np.minimum(_sanitize_lux(lux), self.e_max)
        u = np.power(e / self.e_max, self.warp)
        return _interp_uniform(self.forward, u)

    def lookup_inverse(self, code: ArrayLike) -> FloatArray:
        """Illuminances (lux) for code values (clipped to [0, 255]; NaN counts as 0), as the
        GPU reads the inverse table. Returns float64 of the same shape."""
        return _interp_uniform(self.inverse, _sanitize_code(code) / CODE_MAX)


def _interp_uniform(table: NDArray[np.float32], u: FloatArray) -> FloatArray:
    """Linear interpolation in a table sampled uniformly over u ∈ [0, 1] (clamped)."""
    n = table.shape[0]
    pos = np.clip(u, 0.0, 1.0) * (n - 1)
    i = np.minimum(np.floor(pos).astype(np.intp), n - 2)
    t = pos - i
    values = table.astype(np.float64)
    return np.asarray((1.0 - t) * values[i] + t * values[i + 1], dtype=np.float64)


class RgbResponse(BaseModel):
    """One material's response: a model per colour channel (R, G, B)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    r: ResponseModel
    g: ResponseModel
    b: ResponseModel

    @property
    def channels(self) -> tuple[ResponseModel, ResponseModel, ResponseModel]:
        """The (r, g, b) models."""
        return (self.r, self.g, self.b)

    def forward(self, lux: ArrayLike) -> FloatArray:
        """Codes for per-channel illuminances.

        lux : (..., 3) array, lux per channel (R, G, B). Returns (..., 3) float64 codes in
        [0, 255].
        """
        e = _last_axis_rgb(lux, "lux")
        return np.stack([m.forward(e[..., k]) for k, m in enumerate(self.channels)], axis=-1)

    def inverse(self, code: ArrayLike) -> FloatArray:
        """Per-channel illuminances for codes.

        code : (..., 3) array of code values (R, G, B). Returns (..., 3) float64, lux ≥ 0.
        """
        c = _last_axis_rgb(code, "code")
        return np.stack([m.inverse(c[..., k]) for k, m in enumerate(self.channels)], axis=-1)

    def to_luts(self, size: int = 1024) -> tuple[ResponseLut, ResponseLut, ResponseLut]:
        """The (r, g, b) lookup tables; see :meth:`LinearResponse.to_lut`."""
        return (self.r.to_lut(size), self.g.to_lut(size), self.b.to_lut(size))


def _last_axis_rgb(values: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(values, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"{name}: expected an array of shape (..., 3), got shape {a.shape}")
    return a
