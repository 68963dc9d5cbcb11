"""`andon calibrate`: calibrate a mono or stereo camera from chessboard images.

    andon calibrate --pattern 9x6 --square 0.025 --left 'left*.jpg' [--right 'right*.jpg']
                    [--fisheye] --out camera.yaml [--json]

Each of --left/--right takes one or more glob patterns or file names (so a glob the shell
already expanded works too); the matches of each pattern are sorted by name and pair N of a
stereo set is the N-th left file with the N-th right file. The camera file is OpenCV's YAML
format (keys in docs/calibration.md); --json prints the result as one JSON object.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from andon.cli import CommandError
from andon.client.calibration import (
    CameraCalibration,
    calibrate_mono,
    calibrate_stereo,
    save_calibration,
)
from andon.engine.errors import InputError


def _pattern(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected COLSxROWS inner corners such as 9x6, got {text!r}"
        ) from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"expected at least 2x2 inner corners, got {text!r}")
    return cols, rows


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive size, got {text!r}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the subcommand's arguments."""
    parser.add_argument(
        "--pattern",
        type=_pattern,
        required=True,
        metavar="COLSxROWS",
        help="inner corners of the chessboard (squares minus one each way), e.g. 9x6",
    )
    parser.add_argument(
        "--square",
        type=_positive,
        required=True,
        metavar="SIZE",
        help="side of one square, in metres (the stereo translation T comes out in this unit)",
    )
    parser.add_argument(
        "--left",
        nargs="+",
        required=True,
        metavar="GLOB",
        help="images of the (left) camera: glob patterns or files, sorted by name",
    )
    parser.add_argument(
        "--right",
        nargs="+",
        metavar="GLOB",
        help="images of the right camera, as many as --left, taken with them: stereo",
    )
    parser.add_argument(
        "--fisheye", action="store_true", help="the fisheye (Kannala-Brandt) lens model"
    )
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE.yaml", help="camera file to write"
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _expand(patterns: list[str], option: str) -> list[Path]:
    files: list[Path] = []
    for pattern in patterns:
        expanded = str(Path(pattern).expanduser())
        if glob.has_magic(expanded):
            matches = sorted(p for p in glob.glob(expanded, recursive=True) if Path(p).is_file())
        else:
            matches = [expanded] if Path(expanded).is_file() else []
        if not matches:
            raise CommandError(f"{option}: expected files matching {pattern!r}, got none")
        files.extend(Path(m) for m in matches if Path(m) not in files)
    return files


def _read(paths: list[Path]) -> list[np.ndarray]:
    """(h, w) uint8 grey images; calibration needs no colour, so no BGR ever appears."""
    images = []
    for path in paths:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError("expected a readable image, got an unreadable file", str(path))
        images.append(img)
    return images


def _camera_json(cam: CameraCalibration) -> dict[str, Any]:
    return {
        "K": [[float(v) for v in row] for row in cam.K],
        "dist": [float(v) for v in cam.dist],
        "rms": cam.rms,
        "per_view_rms": [float(v) for v in cam.per_view_errors],
        "views": list(cam.views),
        "skipped": list(cam.skipped),
    }


def _combined_rms(cams: list[CameraCalibration]) -> float:
    """RMS over every view of every camera (each view has the same number of corners)."""
    num = sum(float((cam.per_view_errors**2).sum()) for cam in cams)
    den = sum(cam.per_view_errors.size for cam in cams)
    return math.sqrt(num / den)


def run(args: argparse.Namespace) -> int:
    """Calibrate, write the camera file, print the result; returns the exit code."""
    left_files = _expand(args.left, "--left")
    right_files = _expand(args.right, "--right") if args.right else None
    if right_files is not None and len(right_files) != len(left_files):
        raise CommandError(
            f"expected as many --right images as --left ones, got {len(left_files)} left and "
            f"{len(right_files)} right"
        )

    left_images = _read(left_files)
    out: dict[str, Any] = {"model": "fisheye" if args.fisheye else "pinhole"}
    lines: list[str] = []
    if right_files is None:
        cam = calibrate_mono(
            left_images,
            args.pattern,
            args.square,
            fisheye=args.fisheye,
            names=[str(p) for p in left_files],
        )
        save_calibration(args.out, cam)
        out.update(
            image_size=list(cam.image_size),
            rms=cam.rms,
            cameras={"left": _camera_json(cam)},
        )
        cams = [("left", cam)]
    else:
        stereo = calibrate_stereo(
            left_images,
            _read(right_files),
            args.pattern,
            args.square,
            fisheye=args.fisheye,
            left_names=[str(p) for p in left_files],
            right_names=[str(p) for p in right_files],
        )
        save_calibration(args.out, stereo)
        out.update(
            image_size=list(stereo.left.image_size),
            rms=_combined_rms([stereo.left, stereo.right]),
            cameras={"left": _camera_json(stereo.left), "right": _camera_json(stereo.right)},
            R=[[float(v) for v in row] for row in stereo.R],
            T=[float(v) for v in stereo.T],
            stereo_rms=stereo.rms,
            stereo_per_view_rms=[[float(a), float(b)] for a, b in stereo.per_view_errors],
            pairs=len(stereo.views),
            skipped_pairs=[list(p) for p in stereo.skipped],
        )
        cams = [("left", stereo.left), ("right", stereo.right)]
        lines.append(
            f"stereo: {len(stereo.views)} pairs, rms {stereo.rms:.3f} px, baseline "
            f"{stereo.baseline:.5g} (unit of --square), T " + " ".join(f"{v:.5g}" for v in stereo.T)
        )
    out.update(pattern=list(args.pattern), square=args.square, out=str(args.out))

    for name, cam in cams:
        if cam.skipped:
            print(
                f"andon calibrate: {name}: chessboard not found in {len(cam.skipped)} "
                f"image(s), skipped: {', '.join(cam.skipped)}",
                file=sys.stderr,
            )
    if args.json:
        print(json.dumps(out))
        return 0
    for name, cam in cams:
        k = cam.K
        print(
            f"{name}: {len(cam.views)} views, rms {cam.rms:.3f} px, fx {k[0, 0]:.2f} "
            f"fy {k[1, 1]:.2f} cx {k[0, 2]:.2f} cy {k[1, 2]:.2f}, dist "
            + " ".join(f"{v:.5g}" for v in cam.dist)
        )
    for line in lines:
        print(line)
    print(f"wrote {args.out}")
    return 0
