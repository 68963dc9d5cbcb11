"""`andon ies FILE [--json]`: parse an IES LM-63 file and summarise it.

Imports only the parser and numpy (no GL, web, mesh or OpenCV modules). A malformed or
missing file raises IesError, which `andon.cli` turns into exit code 2 and its message.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from andon.engine.ies import load_ies
from andon.engine.photometry import Photometry


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the `ies` subcommand's arguments."""
    parser.add_argument("file", metavar="FILE", help="IES LM-63 photometric file (.ies)")
    parser.add_argument(
        "--json", action="store_true", help="print a JSON object instead of a text summary"
    )


def summary(phot: Photometry) -> dict[str, Any]:
    """The JSON summary of a parsed file (cd, lm, metres, degrees)."""
    v, h = phot.vertical_angles_deg, phot.horizontal_angles_deg
    efficiency = phot.luminaire_efficiency
    return {
        "file": phot.source,
        "version": phot.version,
        "photometric_type": phot.photometric_type,
        "vertical_angles": len(v),
        "horizontal_angles": len(h),
        "vertical_range_deg": [float(v[0]), float(v[-1])],
        "horizontal_range_deg": [float(h[0]), float(h[-1])],
        "candela_shape": list(phot.candela.shape),
        "symmetry": phot.symmetry,
        "max_candela": phot.max_candela,
        "total_lumens": phot.total_lumens,
        "absolute": phot.is_absolute,
        "n_lamps": phot.n_lamps,
        "lumens_per_lamp": None if phot.is_absolute else phot.lumens_per_lamp,
        "lamp_lumens": phot.lamp_lumens,
        "luminaire_efficiency": efficiency,
        "candela_multiplier": phot.candela_multiplier,
        "ballast_factor": phot.ballast_factor,
        "ballast_lamp_factor": phot.ballast_lamp_factor,
        "candela_scale": phot.candela_scale,
        "file_generation_type": phot.file_generation_type,
        "input_watts": phot.input_watts,
        "units": phot.units,
        "luminous_opening_m": [phot.width_m, phot.length_m, phot.height_m],
        "tilt": phot.tilt_spec,
        "tilt_geometry": None if phot.tilt is None else phot.tilt.geometry,
        "tilt_angles": 0 if phot.tilt is None else len(phot.tilt.angles_deg),
        "keywords": dict(phot.keywords),
    }


def _text(phot: Photometry) -> str:
    s = summary(phot)
    v0, v1 = s["vertical_range_deg"]
    h0, h1 = s["horizontal_range_deg"]
    if phot.is_absolute:
        photometry = "absolute"
    else:
        eff = s["luminaire_efficiency"]
        photometry = (
            f"relative to {phot.n_lamps} x {phot.lumens_per_lamp:g} lm = {s['lamp_lumens']:g} lm"
            f" (luminaire efficiency {eff:.1%})"
        )
    w, length, height = s["luminous_opening_m"]
    lines = [
        f"{s['file']}: {s['version']}, type {s['photometric_type']}, symmetry {s['symmetry']}",
        f"  angles: {s['vertical_angles']} vertical ({v0:g} to {v1:g} deg), "
        f"{s['horizontal_angles']} horizontal ({h0:g} to {h1:g} deg)",
        f"  max intensity {s['max_candela']:.6g} cd, total flux {s['total_lumens']:.6g} lm",
        f"  photometry: {photometry}",
        f"  candela scale {s['candela_scale']:g} (multiplier {s['candela_multiplier']:g}, "
        f"ballast factor {s['ballast_factor']:g}, ballast-lamp factor "
        f"{s['ballast_lamp_factor']:g}); input {s['input_watts']:g} W",
        f"  luminous opening {w:.4g} x {length:.4g} x {height:.4g} m "
        f"(file in {s['units']}); TILT={s['tilt']}",
    ]
    if s["file_generation_type"] is not None:
        lines.append(f"  file generation type {s['file_generation_type']}")
    for key in ("MANUFAC", "LUMCAT", "LUMINAIRE", "LAMP", "TEST", "TESTLAB"):
        if key in phot.keywords:
            first = phot.keywords[key].split("\n")[0]
            lines.append(f"  [{key}] {first}")
    return "\n".join(lines) + "\n"


def _write(text: str) -> None:
    """Write to stdout, replacing characters its encoding cannot show (Latin-1 headers)."""
    encoding = sys.stdout.encoding or "utf-8"
    sys.stdout.write(text.encode(encoding, errors="replace").decode(encoding))


def run(args: argparse.Namespace) -> int:
    """Parse args.file and print its summary; returns 0 (errors raise IesError)."""
    phot = load_ies(args.file)
    if args.json:
        _write(json.dumps(summary(phot), indent=2) + "\n")
    else:
        _write(_text(phot))
    return 0
