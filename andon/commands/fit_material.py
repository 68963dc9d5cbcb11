"""`andon fit-material FILE.csv`: fit illuminance–RGB models from lux/RGB measurements.

The CSV has the header ``material,lux,r,g,b``, one measurement per row (lux on the surface,
8-bit codes). Per material and channel the simplest kind (linear, power, table) whose held-out
error is within the tolerance wins; see :mod:`andon.engine.fitting`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from andon.engine.fitting import (
    CHANNELS,
    KINDS,
    FitOptions,
    MaterialFit,
    fit_measurements,
    read_measurements_csv,
)


def _nonnegative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"expected a finite number ≥ 0, got {text!r}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's arguments."""
    defaults = FitOptions()
    parser.add_argument("file", type=Path, metavar="FILE.csv", help="measurements CSV")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument(
        "--tolerance",
        type=_nonnegative,
        default=defaults.tolerance_abs,
        metavar="X",
        help="held-out RMS in code values under which the simplest kind suffices "
        f"(default {defaults.tolerance_abs:g})",
    )
    parser.add_argument(
        "--tolerance-rel",
        type=_nonnegative,
        default=defaults.tolerance_rel,
        metavar="R",
        help="a simpler kind also wins within (1 + R) × the best held-out RMS "
        f"(default {defaults.tolerance_rel:g})",
    )

    parser.add_argument(
        "--saturated-code",
        type=_nonnegative,
        default=defaults.saturated_code,
        metavar="C",
        help=f"exclude samples with a code ≥ C as saturated (default {defaults.saturated_code:g})",
    )
    parser.add_argument(
        "--black-code",
        type=_nonnegative,
        default=defaults.black_code,
        metavar="C",
        help=f"exclude samples with a code ≤ C as clipped black (default {defaults.black_code:g})",
    )


def run(args: argparse.Namespace) -> int:
    """Fit the file's materials and print the result; returns the exit code."""
    rows = read_measurements_csv(args.file)
    options = FitOptions(
        tolerance_abs=args.tolerance,
        tolerance_rel=args.tolerance_rel,
        saturated_code=args.saturated_code,
        black_code=args.black_code,
    )
    fits = fit_measurements(rows, options)
    if args.json:
        doc = {"materials": {name: fit.to_dict() for name, fit in fits.items()}}
        print(json.dumps(doc, indent=2, ensure_ascii=False, allow_nan=False))
    else:
        print(format_table(fits))
    return 0


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _parameters(model: Any) -> str:
    doc = model.model_dump()
    if doc["kind"] == "table":
        return f"{len(doc['lux'])} knots, {doc['lux'][0]:g}…{doc['lux'][-1]:g} lux"
    return ", ".join(f"{k}={v:.4g}" for k, v in doc.items() if k != "kind")


def format_table(fits: dict[str, MaterialFit]) -> str:
    """The fits as a readable text table, one row per material and channel, then reasons."""
    header = [
        "material",
        "ch",
        "kind",
        "held-out RMS",
        "max",
        "samples",
        "saturated",
        "black",
        *(f"{k} RMS" for k in KINDS),
        "parameters",
    ]
    rows: list[list[str]] = []
    reasons: list[str] = []
    for name, fit in fits.items():
        for ch in CHANNELS:
            c = getattr(fit, ch)
            rows.append(
                [
                    name,
                    ch,
                    c.kind,
                    _num(c.heldout_rms),
                    _num(c.heldout_max),
                    str(c.n_samples),
                    str(c.n_saturated),
                    str(c.n_black),
                    *(_num(c.candidates[k]) for k in KINDS),
                    _parameters(c.model),
                ]
            )
            reasons.append(f"{name} {ch}: {c.reason}")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = [
        "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip()
        for r in [header, *rows]
    ]
    return "\n".join([*lines, "", *reasons])
