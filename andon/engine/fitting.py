"""Fitting illuminance–RGB models (DESIGN §1) from measurements.

A measurement is one light level on one material: the illuminance E on the surface (lux, from a
lux meter) and the captured code values (R, G, B, each in [0, 255]). Per material and channel:

1. Samples at or above ``saturated_code`` (default 254.5) and at or below ``black_code``
   (default 0.5) are excluded: a clipped code only bounds f, it does not measure it. They are
   counted in the result.
2. Each kind is fitted, in order of simplicity:

   - ``linear``: least squares for offset and gain with gain > 0 and offset ≥ 0 (if the
     unconstrained offset is negative the line through the origin is taken; a fit whose
     gain would be ≤ 0 is not fittable);
   - ``power``: for each exponent in a geometric grid over [0.05, 20] the same constrained
     least squares in (offset, scale), then a golden-section refinement of the exponent
     around the best grid point; needs 3 distinct lux values;
   - ``table``: isotonic regression by pool-adjacent-violators over the distinct lux values
     (duplicates merged into their mean, weighted by count), knots at the ends of each pooled
     block (flat runs allowed). No further smoothing: pooling is the only regularisation,
     and cross-validation decides whether that is enough against the simpler kinds.

   Duplicate lux values are kept as separate samples for the least-squares kinds (each sample
   weighs the same) and merged for the table.
3. Held-out error: k-fold cross-validation over the distinct lux values (all samples of one
   lux value are held out together, so duplicates never leak), k = min(5, number of distinct
   lux values) — leave-one-level-out for 5 or fewer. Folds interleave: sorted by lux, every
   k-th value goes to the same fold, starting from a seeded random offset, so a fold never
   holds out a whole stretch of the curve. The held-out levels include the lowest and highest,
   so the score also measures extrapolation a little beyond the measured range. Reported:
   the RMS and the max of |predicted − measured| (code values) over all held-out samples. A
   kind that cannot be fitted on some training fold has no held-out error (``None``).
4. The simplest kind whose held-out RMS ≤ ``max(tolerance_abs, (1 + tolerance_rel)·best)``
   wins (defaults 1.0 code value and 0.1); it is refitted on all samples. With only 2
   distinct lux values nothing can be cross-validated: the linear fit through them is taken.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import ValidationError

from andon.engine.errors import InputError
from andon.engine.response import (
    CODE_MAX,
    LinearResponse,
    PowerResponse,
    RgbResponse,
    TableResponse,
)

Kind = Literal["linear", "power", "table"]
KINDS: tuple[Kind, ...] = ("linear", "power", "table")
"""The candidate kinds, simplest first."""

CHANNELS = ("r", "g", "b")
CSV_HEADER = ("material", "lux", "r", "g", "b")

FloatArray = NDArray[np.float64]
AnyResponse = LinearResponse | PowerResponse | TableResponse

_EXPONENT_RANGE = (0.05, 20.0)
_EXPONENT_GRID = 61
_MIN_LEVELS: dict[Kind, int] = {"linear": 2, "power": 3, "table": 2}


@dataclass(frozen=True)
class FitOptions:
    """Settings of the fit.

    saturated_code : samples with code ≥ this are excluded as saturated (code value).
    black_code : samples with code ≤ this are excluded as clipped black (code value).
    tolerance_abs : held-out RMS (code values) below which the simplest kind always suffices.
    tolerance_rel : a simpler kind wins when its held-out RMS ≤ (1 + this)·the best one.
    folds : the most cross-validation folds (≥ 2); fewer when there are fewer lux values.
    seed : seed of the fold assignment.
    """

    saturated_code: float = 254.5
    black_code: float = 0.5
    tolerance_abs: float = 1.0
    tolerance_rel: float = 0.1
    folds: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("saturated_code", "black_code", "tolerance_abs", "tolerance_rel"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise InputError(f"expected a finite number, got {value!r}", name)
        for name in ("tolerance_abs", "tolerance_rel"):
            if getattr(self, name) < 0:
                raise InputError(f"expected a number ≥ 0, got {getattr(self, name)!r}", name)
        if not 0.0 <= self.black_code < self.saturated_code <= CODE_MAX:
            raise InputError(
                "expected 0 ≤ black_code < saturated_code ≤ 255, got "
                f"{self.black_code!r} and {self.saturated_code!r}",
                "black_code, saturated_code",
            )
        if isinstance(self.folds, bool) or not isinstance(self.folds, int) or self.folds < 2:
            raise InputError(f"expected an integer ≥ 2, got {self.folds!r}", "folds")


@dataclass(frozen=True)
class ChannelFit:
    """The fitted model of one material's channel and how it was chosen.

    kind, model : the winning kind and its model, refitted on all used samples.
    heldout_rms, heldout_max : the winner's cross-validated RMS and max |error| (code
        values); None when there were too few lux values to cross-validate.
    candidates : held-out RMS of every kind (code values), None where not fittable.
    n_samples : samples used (after exclusion); n_levels : their distinct lux values.
    n_saturated, n_black : samples excluded as saturated / clipped black.
    reason : why this kind won, in words.
    """

    kind: Kind
    model: AnyResponse
    heldout_rms: float | None
    heldout_max: float | None
    candidates: dict[str, float | None]
    n_samples: int
    n_levels: int
    n_saturated: int
    n_black: int
    reason: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: kind, parameters (the model's JSON), errors, counts, reason."""
        return {
            "kind": self.kind,
            "parameters": self.model.model_dump(mode="json"),
            "heldout_rms": self.heldout_rms,
            "heldout_max": self.heldout_max,
            "candidates": dict(self.candidates),
            "n_samples": self.n_samples,
            "n_levels": self.n_levels,
            "excluded": {"saturated": self.n_saturated, "black": self.n_black},
            "reason": self.reason,
        }


@dataclass(frozen=True)
class MaterialFit:
    """The fits of one material's three channels."""

    name: str
    r: ChannelFit
    g: ChannelFit
    b: ChannelFit

    def response(self) -> RgbResponse:
        """The fitted models as an :class:`RgbResponse` (for the scene file)."""
        return RgbResponse(r=self.r.model, g=self.g.model, b=self.b.model)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary of the three channels, keyed r, g, b."""
        return {"r": self.r.to_dict(), "g": self.g.to_dict(), "b": self.b.to_dict()}


class Measurement(NamedTuple):
    """One light level on one material: lux on the surface and the captured code values."""

    material: str
    lux: float
    r: float
    g: float
    b: float


# --- the three fitters ------------------------------------------------------------------


def _line_fit(x: FloatArray, y: FloatArray) -> tuple[float, float, float] | None:
    """Least squares y ≈ a + b·x with b > 0 and 0 ≤ a < 255; (a, b, sse) or None."""
    xm = float(np.mean(x))
    dx = x - xm
    sxx = float(np.dot(dx, dx))
    if not sxx > 0.0:
        return None
    b = float(np.dot(dx, y - np.mean(y))) / sxx
    if not b > 0.0:
        return None
    a = float(np.mean(y)) - b * xm
    if a < 0.0:
        a, b = 0.0, float(np.dot(x, y) / np.dot(x, x))
    if not (0.0 <= a < CODE_MAX and b > 0.0 and math.isfinite(b)):
        return None
    r = a + b * x - y
    return a, b, float(np.dot(r, r))


def fit_linear(lux: ArrayLike, code: ArrayLike) -> LinearResponse | None:
    """Constrained least-squares line (gain > 0, offset in [0, 255)); None if not fittable.

    lux : (n,) lux; code : (n,) code values, unclipped samples only.
    """
    x, y = np.asarray(lux, dtype=np.float64), np.asarray(code, dtype=np.float64)
    fit = _line_fit(x, y)
    if fit is None:
        return None
    try:
        return LinearResponse(gain=fit[1], offset=fit[0])
    except ValidationError:
        return None


def fit_power(lux: ArrayLike, code: ArrayLike) -> PowerResponse | None:
    """Least-squares ``offset + scale·E**exponent`` (offset ≥ 0, scale > 0, exponent in
    [0.05, 20]); None if not fittable (fewer than 3 distinct lux values, no rise).

    lux : (n,) lux; code : (n,) code values, unclipped samples only.
    """
    e, y = np.asarray(lux, dtype=np.float64), np.asarray(code, dtype=np.float64)
    if np.unique(e).size < _MIN_LEVELS["power"]:
        return None
    e_ref = float(np.max(e))
    x = e / e_ref

    def sse(log_p: float) -> float:
        with np.errstate(under="ignore"):
            fit = _line_fit(np.power(x, math.exp(log_p)), y)
        return math.inf if fit is None else fit[2]

    grid = np.linspace(math.log(_EXPONENT_RANGE[0]), math.log(_EXPONENT_RANGE[1]), _EXPONENT_GRID)
    values = [sse(g) for g in grid]
    best = int(np.argmin(values))
    if not math.isfinite(values[best]):
        return None
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    log_p = _golden_min(sse, lo, hi, best_x=grid[best], best_f=values[best])
    p = math.exp(log_p)
    with np.errstate(under="ignore"):
        fit = _line_fit(np.power(x, p), y)
    if fit is None:
        return None
    offset, b, _ = fit
    # c = offset + b·(E/e_ref)**p  ⇒  scale = b / e_ref**p
    scale = math.exp(math.log(b) - p * math.log(e_ref))
    try:
        model = PowerResponse(scale=scale, exponent=p, offset=offset)
    except ValidationError:
        return None
    # a saturation beyond float32 could not be put in a GPU table
    return model if model.saturation_lux <= float(np.finfo(np.float32).max) else None


def _golden_min(
    fn: Any, lo: float, hi: float, *, best_x: float, best_f: float, tol: float = 1e-5
) -> float:
    """Golden-section search for a minimum of fn on [lo, hi]; never worse than best_x."""
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = fn(c), fn(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = fn(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = fn(d)
    x, fx = (c, fc) if fc < fd else (d, fd)
    return x if fx < best_f else best_x


def isotonic_regression(y: ArrayLike, weights: ArrayLike | None = None) -> FloatArray:
    """Pool-adjacent-violators: the non-decreasing sequence closest to y in weighted least
    squares.

    y : (n,) values in the order of the independent variable; weights : (n,) > 0 (default 1).
    Returns (n,) float64; equal neighbours are not pooled, only decreasing ones.
    """
    values = np.asarray(y, dtype=np.float64)
    w = np.ones_like(values) if weights is None else np.asarray(weights, dtype=np.float64)
    # each block: [weighted sum, weight, number of values]
    sums: list[float] = []
    mass: list[float] = []
    count: list[int] = []
    for v, wt in zip(values, w, strict=True):
        sums.append(float(v * wt))
        mass.append(float(wt))
        count.append(1)
        while len(sums) > 1 and sums[-2] / mass[-2] > sums[-1] / mass[-1]:
            s, m, k = sums.pop(), mass.pop(), count.pop()
            sums[-1] += s
            mass[-1] += m
            count[-1] += k
    return np.repeat(np.array(sums) / np.array(mass), count)


def fit_table(lux: ArrayLike, code: ArrayLike) -> TableResponse | None:
    """Monotone piecewise-linear table by isotonic regression; None if the fit does not rise.

    lux : (n,) lux, duplicates allowed (merged into their mean, weighted by count);
    code : (n,) code values, unclipped samples only.
    """
    e, y = np.asarray(lux, dtype=np.float64), np.asarray(code, dtype=np.float64)
    levels, inverse, counts = np.unique(e, return_inverse=True, return_counts=True)
    if levels.size < _MIN_LEVELS["table"]:
        return None
    means = np.bincount(inverse, weights=y) / counts
    fitted = np.clip(isotonic_regression(means, counts), 0.0, CODE_MAX)
    # keep the ends of each pooled block (a flat run), drop interior knots of the run
    same_prev = np.concatenate([[False], fitted[1:] == fitted[:-1]])
    same_next = np.concatenate([fitted[:-1] == fitted[1:], [False]])
    keep = ~(same_prev & same_next)
    try:
        return TableResponse(lux=levels[keep].tolist(), code=fitted[keep].tolist())
    except ValidationError:
        return None


_FITTERS = {"linear": fit_linear, "power": fit_power, "table": fit_table}


# --- cross-validation and selection ------------------------------------------------------


def _fold_of_level(n_levels: int, options: FitOptions) -> NDArray[np.intp]:
    """Fold of each distinct lux value (in increasing order): every k-th value, from a seeded
    random start, so each fold's held-out values are spread over the range."""
    k = min(options.folds, n_levels)
    start = int(np.random.default_rng(options.seed).integers(k))
    return np.asarray((np.arange(n_levels) + start) % k, dtype=np.intp)


def _cross_validate(
    kind: Kind, lux: FloatArray, code: FloatArray, level_index: NDArray[np.intp], fold: Any
) -> tuple[float, float] | None:
    """Held-out (rms, max |error|) in code values, or None if some fold cannot be fitted."""
    sample_fold = fold[level_index]
    errors = np.empty_like(code)
    for f in range(int(fold.max()) + 1):
        test = sample_fold == f
        train = ~test
        if np.unique(lux[train]).size < _MIN_LEVELS[kind]:
            return None
        model = _FITTERS[kind](lux[train], code[train])
        if model is None:
            return None
        errors[test] = model.forward(lux[test]) - code[test]
    return float(np.sqrt(np.mean(errors**2))), float(np.max(np.abs(errors)))


def _validated_samples(
    lux: ArrayLike, code: ArrayLike, where: str
) -> tuple[FloatArray, FloatArray]:
    e = np.asarray(lux, dtype=np.float64)
    c = np.asarray(code, dtype=np.float64)
    if e.ndim != 1 or c.shape != e.shape:
        raise InputError(
            f"expected lux and code as 1-D arrays of equal length, got shapes {e.shape} and "
            f"{c.shape}",
            where,
        )
    for name, a in (("lux", e), ("code", c)):
        bad = np.nonzero(~np.isfinite(a))[0]
        if bad.size:
            raise InputError(
                f"{name}[{bad[0]}]: expected a finite number, got {float(a[bad[0]])!r}", where
            )
    bad = np.nonzero(e < 0)[0]
    if bad.size:
        raise InputError(
            f"lux[{bad[0]}]: expected an illuminance ≥ 0, got {float(e[bad[0]])!r}", where
        )
    bad = np.nonzero((c < 0) | (c > CODE_MAX))[0]
    if bad.size:
        raise InputError(
            f"code[{bad[0]}]: expected a code value in [0, 255], got {float(c[bad[0]])!r}", where
        )
    return e, c


def fit_channel(
    lux: ArrayLike,
    code: ArrayLike,
    options: FitOptions | None = None,
    *,
    material: str = "",
    channel: str = "",
) -> ChannelFit:
    """Fit one channel's response and choose its kind by held-out error (module docstring).

    lux : (n,) illuminance of each sample (lux, ≥ 0); duplicates allowed.
    code : (n,) code value of each sample, in [0, 255].
    material, channel : name the channel in error messages.
    Raises InputError (naming material and channel) for bad values, fewer than 2 distinct lux
    values after exclusion, or codes that do not rise with lux.
    """
    opts = options or FitOptions()
    where = f"material {material!r} channel {channel}" if material or channel else "fit"
    e, c = _validated_samples(lux, code, where)
    saturated = c >= opts.saturated_code
    black = c <= opts.black_code
    used = ~saturated & ~black
    n_sat, n_black = int(np.sum(saturated)), int(np.sum(black))
    x, y = e[used], c[used]
    levels, level_index = np.unique(x, return_inverse=True)
    if levels.size < 2:
        raise InputError(
            f"expected at least 2 distinct lux values after excluding {n_sat} saturated "
            f"(code ≥ {opts.saturated_code:g}) and {n_black} black (code ≤ "
            f"{opts.black_code:g}) samples, got {levels.size}",
            where,
        )
    fold = _fold_of_level(levels.size, opts)
    scores: dict[Kind, tuple[float, float] | None] = {
        kind: _cross_validate(kind, x, y, level_index, fold) for kind in KINDS
    }
    candidates: dict[str, float | None] = {
        kind: (None if s is None else s[0]) for kind, s in scores.items()
    }
    for kind, reason in _ranking(scores, opts, levels.size):
        model = _FITTERS[kind](x, y)
        if model is None:
            continue
        score = scores[kind]
        return ChannelFit(
            kind=kind,
            model=model,
            heldout_rms=None if score is None else score[0],
            heldout_max=None if score is None else score[1],
            candidates=candidates,
            n_samples=int(x.size),
            n_levels=int(levels.size),
            n_saturated=n_sat,
            n_black=n_black,
            reason=reason,
        )
    raise InputError(
        f"the codes do not rise with lux (no kind can be fitted to {x.size} samples at "
        f"{levels.size} lux values)",
        where,
    )


def _ranking(
    scores: dict[Kind, tuple[float, float] | None], opts: FitOptions, n_levels: int
) -> list[tuple[Kind, str]]:
    """Kinds in the order to try, each with the reason it would win."""
    scored = {k: s[0] for k, s in scores.items() if s is not None}
    if not scored:
        why = (
            f"only {n_levels} distinct lux values, too few to cross-validate; the simplest "
            "fittable kind was fitted to all samples"
        )
        return [(k, f"{k}: {why}") for k in KINDS]
    best = min(scored.values())
    threshold = max(opts.tolerance_abs, (1.0 + opts.tolerance_rel) * best)
    how = (
        f"tolerance {threshold:.2f}"
        if threshold == opts.tolerance_abs
        else f"tolerance {threshold:.2f} = {1.0 + opts.tolerance_rel:g} × best {best:.2f}"
    )
    ranked: list[tuple[Kind, str]] = []
    passed_over: list[str] = []
    for kind in KINDS:
        rms = scored.get(kind)
        if rms is None:
            passed_over.append(f"{kind} not fittable on every fold")
        elif rms <= threshold:
            reason = f"{kind}: held-out RMS {rms:.2f} ≤ {how}"
            if passed_over:
                reason += "; " + ", ".join(passed_over)
            ranked.append((kind, reason))
        else:
            passed_over.append(f"{kind} {rms:.2f} > tolerance")
    for kind in sorted(scored, key=scored.__getitem__):
        if all(kind != k for k, _ in ranked):
            ranked.append(
                (
                    kind,
                    f"{kind}: held-out RMS {scored[kind]:.2f}, the best kind that "
                    "could be refitted on all samples",
                )
            )
    return ranked


# --- measurement sets ----------------------------------------------------------------------


def fit_measurements(
    rows: Iterable[Measurement | Sequence[Any]], options: FitOptions | None = None
) -> dict[str, MaterialFit]:
    """Fit every material in a set of measurements.

    rows : (material, lux, r, g, b) per measurement; lux ≥ 0, codes in [0, 255].
    Returns {material name: MaterialFit}, in order of first appearance.
    """
    grouped: dict[str, list[tuple[float, ...]]] = {}
    for i, row in enumerate(rows):
        if len(row) != 5:
            raise InputError(f"expected (material, lux, r, g, b), got {row!r}", f"row {i}")
        name, *values = row
        try:
            numbers = tuple(float(v) for v in values)
        except (TypeError, ValueError):
            raise InputError(
                f"expected numbers for lux, r, g, b, got {values!r}", f"row {i}"
            ) from None
        grouped.setdefault(str(name), []).append(numbers)
    if not grouped:
        raise InputError("expected at least one measurement, got none", "measurements")
    fits: dict[str, MaterialFit] = {}
    for name, samples in grouped.items():
        a = np.array(samples, dtype=np.float64)
        channel_fits = [
            fit_channel(a[:, 0], a[:, 1 + k], options, material=name, channel=ch)
            for k, ch in enumerate(CHANNELS)
        ]
        fits[name] = MaterialFit(name, *channel_fits)
    return fits


def read_measurements_csv(path: str | Path) -> list[Measurement]:
    """Read a CSV of measurements with the header ``material,lux,r,g,b``.

    Whitespace around cells is ignored and blank lines skipped; lux must be finite and ≥ 0,
    codes finite and in [0, 255]. Errors name the file, line and column.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"cannot read the file: {exc.strerror or exc}", str(p)) from exc
    except UnicodeDecodeError as exc:
        raise InputError(f"expected UTF-8 text: {exc}", str(p)) from exc
    reader = csv.reader(text.splitlines())
    rows: list[Measurement] = []
    header_seen = False
    for cells in reader:
        line = reader.line_num
        stripped = [cell.strip() for cell in cells]
        if not any(stripped):
            continue
        where = f"{p}, line {line}"
        if not header_seen:
            if tuple(stripped) != CSV_HEADER:
                raise InputError(
                    f"expected the header {','.join(CSV_HEADER)!r}, got {','.join(stripped)!r}",
                    where,
                )
            header_seen = True
            continue
        if len(stripped) != len(CSV_HEADER):
            raise InputError(
                f"expected {len(CSV_HEADER)} columns ({','.join(CSV_HEADER)}), got {len(stripped)}",
                where,
            )
        name = stripped[0]
        if not name:
            raise InputError("column 'material': expected a name, got an empty cell", where)
        values = [
            _csv_number(cell, column, where)
            for cell, column in zip(stripped[1:], CSV_HEADER[1:], strict=True)
        ]
        rows.append(Measurement(name, *values))
    if not header_seen:
        raise InputError(f"expected the header {','.join(CSV_HEADER)!r}, got an empty file", str(p))
    if not rows:
        raise InputError("expected at least one measurement after the header, got none", str(p))
    return rows


def _csv_number(cell: str, column: str, where: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise InputError(f"column {column!r}: expected a number, got {cell!r}", where) from None
    if not math.isfinite(value):
        raise InputError(f"column {column!r}: expected a finite number, got {cell!r}", where)
    if column == "lux" and value < 0:
        raise InputError(f"column 'lux': expected an illuminance ≥ 0, got {cell!r}", where)
    if column != "lux" and not 0.0 <= value <= CODE_MAX:
        raise InputError(
            f"column {column!r}: expected a code value in [0, 255], got {cell!r}", where
        )
    return value


__all__ = [
    "CHANNELS",
    "CSV_HEADER",
    "KINDS",
    "ChannelFit",
    "FitOptions",
    "MaterialFit",
    "Measurement",
    "fit_channel",
    "fit_linear",
    "fit_measurements",
    "fit_power",
    "fit_table",
    "isotonic_regression",
    "read_measurements_csv",
]
