"""Chessboard calibration (mono and stereo, pinhole and fisheye), OpenCV YAML camera files and
undistortion maps.

Conventions (DESIGN.md §3): pixel coordinates have (0, 0) at the centre of the top-left pixel,
as OpenCV's. Images come in as (h, w) uint8 grey or (h, w, 3) uint8 RGB; nothing here reads or
writes BGR. Board points lie in the board's z = 0 plane with x along the pattern's columns, in
the unit of `square_size` (metres if it is given in metres), so a stereo translation `T` comes
out in that unit too.

Stereo extrinsics follow OpenCV: a point X_l in the left camera's frame is
X_r = R · X_l + T in the right camera's frame.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
Model = Literal["pinhole", "fisheye"]
MODELS: tuple[Model, ...] = ("pinhole", "fisheye")

# Fewer views than this cannot pin down focal length, principal point and distortion of a
# planar board; OpenCV would still return numbers, just not meaningful ones.
MIN_VIEWS = 3

# Sub-pixel refinement: the half-window is this fraction of the smallest spacing between
# neighbouring corners (so the window never reaches the next corner), clamped to the range
# below. On the OpenCV sample pairs (corner spacing 19–37 px) 0.3 gives a mono RMS of
# 0.18 px where OpenCV's fixed 11 px half-window gives 0.43–0.49 px.
SUBPIX_WINDOW_FRACTION = 0.3
SUBPIX_HALF_WINDOW = (2, 11)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
_SOLVER_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12)

# Lengths of OpenCV pinhole distortion vectors (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [τx τy]]]])
# and of the fisheye one (k1..k4).
_PINHOLE_DIST_LENGTHS = (4, 5, 8, 12, 14)
_FISHEYE_DIST_LENGTH = 4


class CalibrationError(InputError):
    """Calibration could not be done from the given images (board not found, too few views,
    inconsistent sizes, OpenCV's solver failing)."""


def _empty() -> F64:
    return np.zeros(0)


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """Intrinsics and lens distortion of one camera, as OpenCV estimates them.

    K : (3, 3) float64 camera matrix of the *distorted* image, pixels.
    dist : (n,) float64 distortion coefficients: pinhole (k1, k2, p1, p2[, k3, ...]) with n in
        {4, 5, 8, 12, 14}; fisheye (k1, k2, k3, k4).
    image_size : (width, height) in pixels of the images the calibration was made from.
    model : "pinhole" or "fisheye".
    rms : overall RMS reprojection error in pixels (None when a file did not record it).
    per_view_errors : (m,) float64 RMS reprojection error per view in pixels (empty if unknown).
    views : names of the m views used, in order; skipped : names of images without the board.
    """

    K: F64
    dist: F64
    image_size: tuple[int, int]
    model: Model = "pinhole"
    rms: float | None = None
    per_view_errors: F64 = field(default_factory=_empty)
    views: tuple[str, ...] = ()
    skipped: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        k = np.array(self.K, dtype=np.float64)
        d = np.array(self.dist, dtype=np.float64).reshape(-1)
        if self.model not in MODELS:
            raise InputError(f"expected model pinhole or fisheye, got {self.model!r}", "model")
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise InputError(f"expected a finite 3x3 camera matrix, got shape {k.shape}", "K")
        if k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0.0, 0.0, 1.0]):
            raise InputError(
                f"expected a camera matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, "
                f"got {k.tolist()}",
                "K",
            )
        allowed = (_FISHEYE_DIST_LENGTH,) if self.model == "fisheye" else _PINHOLE_DIST_LENGTHS
        if d.size not in allowed or not np.all(np.isfinite(d)):
            raise InputError(
                f"expected {' or '.join(map(str, allowed))} finite {self.model} distortion "
                f"coefficients, got {d.size}",
                "dist",
            )
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise InputError(f"expected a positive image size, got {w}x{h}", "image_size")
        errs = np.array(self.per_view_errors, dtype=np.float64).reshape(-1)
        for a in (k, d, errs):
            a.setflags(write=False)
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "image_size", (w, h))
        object.__setattr__(self, "per_view_errors", errs)


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """Two calibrated cameras and the rigid transform between them.

    R : (3, 3) float64 rotation and T : (3,) float64 translation (unit of square_size) taking
        left-camera-frame points to the right camera's frame: X_r = R · X_l + T.
    rms : RMS reprojection error in pixels of the stereo fit over both cameras (None if a file
        did not record it).
    per_view_errors : (m, 2) float64 RMS error per pair, [left, right] columns, pixels.
    views : the m (left, right) name pairs used; skipped : pairs without the board in both.
    """

    left: CameraCalibration
    right: CameraCalibration
    R: F64
    T: F64
    rms: float | None = None
    per_view_errors: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    views: tuple[tuple[str, str], ...] = ()
    skipped: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        r = np.array(self.R, dtype=np.float64)
        t = np.array(self.T, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise InputError(f"expected a finite 3x3 rotation, got shape {r.shape}", "R")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise InputError("expected a rotation matrix (orthonormal, det +1)", "R")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise InputError(f"expected 3 finite numbers, got shape {t.shape}", "T")
        if self.left.model != self.right.model:
            raise InputError(
                f"expected one lens model for both cameras, got {self.left.model} and "
                f"{self.right.model}",
                "model",
            )
        errs = np.array(self.per_view_errors, dtype=np.float64).reshape(-1, 2)
        for a in (r, t, errs):
            a.setflags(write=False)
        object.__setattr__(self, "R", r)
        object.__setattr__(self, "T", t)
        object.__setattr__(self, "per_view_errors", errs)

    @property
    def model(self) -> Model:
        """The lens model of both cameras."""
        return self.left.model

    @property
    def baseline(self) -> float:
        """|T|, the distance between the optical centres, in the unit of square_size."""
        return float(np.linalg.norm(self.T))


# --- corners ------------------------------------------------------------------------------


def board_points(pattern: tuple[int, int], square_size: float) -> F32:
    """(cols·rows, 3) float32 board corners in the board frame, row by row (x fastest), z = 0,
    in the unit of `square_size` — the order `find_corners` returns image corners in."""
    cols, rows = _check_pattern(pattern)
    if not (math.isfinite(square_size) and square_size > 0):
        raise InputError(f"expected a positive square size, got {square_size}", "square_size")
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * np.float32(square_size)
    return grid


def _check_pattern(pattern: tuple[int, int]) -> tuple[int, int]:
    cols, rows = (int(v) for v in pattern)
    if cols < 2 or rows < 2:
        raise InputError(
            f"expected at least 2x2 inner corners, got {cols}x{rows}", "pattern (cols, rows)"
        )
    return cols, rows


def _grey(image: ArrayLike, what: str) -> NDArray[np.uint8]:
    img = np.asarray(image)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3))):
        raise InputError(
            f"expected an (h, w) or (h, w, 3) uint8 image, got {img.shape} {img.dtype}", what
        )
    if img.ndim == 3 and img.shape[2] == 3:
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))
    return np.ascontiguousarray(img.reshape(img.shape[0], img.shape[1]))


def find_corners(image: ArrayLike, pattern: tuple[int, int]) -> F32 | None:
    """The inner corners of a chessboard with `pattern` = (cols, rows) inner corners, refined to
    sub-pixel precision, or None when the whole board is not found.

    image : (h, w) uint8 grey or (h, w, 3) uint8 RGB.
    Returns (cols·rows, 2) float32 pixel coordinates [u, v], row by row as `board_points`. Of
    the two orders OpenCV may report a board in (turned by 180°), the one whose last corner
    lies right of the first (or, if level, below it) is returned, so that the two cameras of a
    stereo rig number a board alike.
    """
    cols, rows = _check_pattern(pattern)
    grey = _grey(image, "image")
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, (cols, rows), flags=flags)
    if not found or corners is None or len(corners) != cols * rows:
        return None
    grid = corners.reshape(rows, cols, 2)
    spacing = min(
        float(np.linalg.norm(np.diff(grid, axis=1), axis=-1).min()),
        float(np.linalg.norm(np.diff(grid, axis=0), axis=-1).min()),
    )
    lo, hi = SUBPIX_HALF_WINDOW
    half = int(np.clip(round(SUBPIX_WINDOW_FRACTION * spacing), lo, hi))
    refined = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    pts = np.ascontiguousarray(refined.reshape(-1, 2), dtype=np.float32)
    d = pts[-1] - pts[0]
    if d[0] < 0 or (d[0] == 0 and d[1] < 0):
        pts = np.ascontiguousarray(pts[::-1])
    return pts


def row_straightness(corners: ArrayLike, pattern: tuple[int, int]) -> float:
    """RMS distance in pixels of chessboard corners from the straight line fitted (total least
    squares) to each row of the pattern: 0 for a perfect pinhole image of a flat board.

    corners : (cols·rows, 2) pixel coordinates, row by row (as `find_corners` returns them).
    """
    cols, rows = _check_pattern(pattern)
    pts = np.asarray(corners, dtype=np.float64).reshape(rows, cols, 2)
    residuals = []
    for row in pts:
        centred = row - row.mean(axis=0)
        normal = np.linalg.svd(centred)[2][1]  # direction of least spread
        residuals.append(centred @ normal)
    return float(np.sqrt(np.mean(np.square(np.concatenate(residuals)))))


# --- calibration --------------------------------------------------------------------------


def _image_size(images: Sequence[ArrayLike], names: Sequence[str]) -> tuple[int, int]:
    size: tuple[int, int] | None = None
    for img, name in zip(images, names, strict=True):
        shape = np.shape(img)
        s = (int(shape[1]), int(shape[0]))
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(
                f"expected every image {size[0]}x{size[1]} like {names[0]}, got {s[0]}x{s[1]}",
                name,
            )
    if size is None:
        raise CalibrationError("expected at least one image, got none", "images")
    return size


def _names(names: Sequence[str] | None, n: int, prefix: str) -> list[str]:
    if names is None:
        return [f"{prefix} {i}" for i in range(n)]
    if len(names) != n:
        raise InputError(f"expected {n} names, got {len(names)}", "names")
    return [str(v) for v in names]


def _project(
    obj: F32, rvec: F64, tvec: F64, K: F64, dist: F64, model: Model
) -> NDArray[np.float64]:
    if model == "fisheye":
        pts, _ = cv2.fisheye.projectPoints(
            obj.reshape(-1, 1, 3).astype(np.float64),
            rvec.reshape(3, 1),
            tvec.reshape(3, 1),
            K,
            dist,
        )
    else:
        pts, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _view_sq_errors(
    obj: F32,
    image_points: Sequence[F32],
    rvecs: Sequence[F64],
    tvecs: Sequence[F64],
    K: F64,
    dist: F64,
    model: Model,
) -> F64:
    """(m,) sums of squared reprojection errors per view."""
    out = []
    for pts, rvec, tvec in zip(image_points, rvecs, tvecs, strict=True):
        proj = _project(obj, np.asarray(rvec), np.asarray(tvec), K, dist, model)
        out.append(float(np.sum(np.square(proj - pts))))
    return np.array(out)


def _calibrate_points(
    obj: F32, image_points: Sequence[F32], size: tuple[int, int], model: Model
) -> tuple[F64, F64, list[F64], list[F64]]:
    """K, dist, rvecs, tvecs from board points and detected corners (OpenCV's solvers)."""
    n = len(image_points)
    try:
        if model == "fisheye":
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            _, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(
                [obj.reshape(-1, 1, 3).astype(np.float64)] * n,
                [p.reshape(-1, 1, 2).astype(np.float64) for p in image_points],
                size,
                np.eye(3),
                np.zeros(4),
                flags=flags,
                criteria=_SOLVER_CRITERIA,
            )
        else:
            _, K, dist, rvecs, tvecs = cv2.calibrateCamera(
                [obj] * n, list(image_points), size, None, None
            )
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV's {model} calibration failed: {exc.err}") from exc
    return (
        np.asarray(K, np.float64),
        np.asarray(dist, np.float64).reshape(-1),
        [np.asarray(r, np.float64).reshape(3) for r in rvecs],
        [np.asarray(t, np.float64).reshape(3) for t in tvecs],
    )


def _detect(
    images: Sequence[ArrayLike], names: Sequence[str], pattern: tuple[int, int]
) -> list[F32 | None]:
    return [
        find_corners(_grey(img, name), pattern) for img, name in zip(images, names, strict=True)
    ]


def _not_found_message(pattern: tuple[int, int], names: Sequence[str]) -> str:
    return (
        f"expected a {pattern[0]}x{pattern[1]} chessboard (inner corners) in at least "
        f"{MIN_VIEWS} images, got it in none of: {', '.join(names)}"
    )


def _mono_from_corners(
    corners: Sequence[F32 | None],
    names: Sequence[str],
    size: tuple[int, int],
    pattern: tuple[int, int],
    square_size: float,
    model: Model,
) -> CameraCalibration:
    obj = board_points(pattern, square_size)
    used = [i for i, c in enumerate(corners) if c is not None]
    skipped = tuple(names[i] for i in range(len(names)) if corners[i] is None)
    if not used:
        raise CalibrationError(_not_found_message(pattern, names))
    if len(used) < MIN_VIEWS:
        raise CalibrationError(
            f"expected the chessboard in at least {MIN_VIEWS} images, got it in {len(used)} "
            f"({', '.join(names[i] for i in used)}); not found in: {', '.join(skipped)}"
        )
    pts = [c for c in corners if c is not None]
    K, dist, rvecs, tvecs = _calibrate_points(obj, pts, size, model)
    sq = _view_sq_errors(obj, pts, rvecs, tvecs, K, dist, model)
    n_pts = len(obj)
    return CameraCalibration(
        K=K,
        dist=dist,
        image_size=size,
        model=model,
        rms=float(np.sqrt(sq.sum() / (n_pts * len(pts)))),
        per_view_errors=np.sqrt(sq / n_pts),
        views=tuple(names[i] for i in used),
        skipped=skipped,
    )


def calibrate_mono(
    images: Sequence[ArrayLike],
    pattern: tuple[int, int],
    square_size: float,
    fisheye: bool = False,
    names: Sequence[str] | None = None,
) -> CameraCalibration:
    """Calibrate one camera from chessboard views.

    images : (h, w) uint8 grey or (h, w, 3) uint8 RGB, all the same size.
    pattern : (cols, rows) inner corners; square_size : side of a square (metres, say).
    fisheye : the Kannala–Brandt model of cv2.fisheye instead of OpenCV's pinhole one
        (k1, k2, p1, p2, k3).
    names : one per image for messages and `views` (default "image 0", ...).
    Images in which the board is not found are skipped (listed in `skipped`); fewer than
    MIN_VIEWS views is a CalibrationError naming the images.
    """
    labels = _names(names, len(images), "image")
    size = _image_size(images, labels)
    corners = _detect(images, labels, pattern)
    model: Model = "fisheye" if fisheye else "pinhole"
    return _mono_from_corners(corners, labels, size, pattern, square_size, model)


def calibrate_stereo(
    left_images: Sequence[ArrayLike],
    right_images: Sequence[ArrayLike],
    pattern: tuple[int, int],
    square_size: float,
    fisheye: bool = False,
    left_names: Sequence[str] | None = None,
    right_names: Sequence[str] | None = None,
) -> StereoCalibration:
    """Calibrate a stereo rig from synchronised chessboard pairs (left_images[i] taken at the
    same moment as right_images[i]).

    Each camera is first calibrated alone from every image in which it sees the board; then
    cv2.stereoCalibrate (or cv2.fisheye.stereoCalibrate) estimates R, T from the pairs in which
    both see it, with those intrinsics held fixed. T is in the unit of `square_size`.
    Both cameras must have the same image size.
    """
    if len(left_images) != len(right_images):
        raise CalibrationError(
            f"expected as many right images as left ones, got {len(left_images)} left and "
            f"{len(right_images)} right"
        )
    lnames = _names(left_names, len(left_images), "left")
    rnames = _names(right_names, len(right_images), "right")
    lsize = _image_size(left_images, lnames)
    rsize = _image_size(right_images, rnames)
    if lsize != rsize:
        raise CalibrationError(
            f"expected both cameras' images the same size, got {lsize[0]}x{lsize[1]} left "
            f"and {rsize[0]}x{rsize[1]} right"
        )
    model: Model = "fisheye" if fisheye else "pinhole"
    lc = _detect(left_images, lnames, pattern)
    rc = _detect(right_images, rnames, pattern)
    left = _mono_from_corners(lc, lnames, lsize, pattern, square_size, model)
    right = _mono_from_corners(rc, rnames, rsize, pattern, square_size, model)

    both = [i for i in range(len(lc)) if lc[i] is not None and rc[i] is not None]
    skipped = tuple((lnames[i], rnames[i]) for i in range(len(lc)) if i not in both)
    if len(both) < MIN_VIEWS:
        raise CalibrationError(
            f"expected the chessboard in both images of at least {MIN_VIEWS} pairs, got "
            f"{len(both)}; not in both: {', '.join(f'{a} + {b}' for a, b in skipped)}"
        )
    obj = board_points(pattern, square_size)
    lp = [c for i, c in enumerate(lc) if c is not None and i in both]
    rp = [c for i, c in enumerate(rc) if c is not None and i in both]
    R, T, rvecs, tvecs = _stereo_extrinsics(obj, lp, rp, left, right)

    # Per-view errors from the left poses of the stereo fit and the rig transform.
    r_rig = R
    lsq, rsq = [], []
    for pl, pr, rvec, tvec in zip(lp, rp, rvecs, tvecs, strict=True):
        rot = cv2.Rodrigues(rvec)[0]
        rvec_r = np.asarray(cv2.Rodrigues(r_rig @ rot)[0], np.float64).reshape(3)
        tvec_r = r_rig @ tvec + T
        lsq.append(np.sum(np.square(_project(obj, rvec, tvec, left.K, left.dist, model) - pl)))
        rsq.append(
            np.sum(np.square(_project(obj, rvec_r, tvec_r, right.K, right.dist, model) - pr))
        )
    sq = np.column_stack([lsq, rsq])
    n_pts = len(obj)
    return StereoCalibration(
        left=left,
        right=right,
        R=R,
        T=T,
        rms=float(np.sqrt(sq.sum() / (2 * n_pts * len(both)))),
        per_view_errors=np.sqrt(sq / n_pts),
        views=tuple((lnames[i], rnames[i]) for i in both),
        skipped=skipped,
    )


def _stereo_extrinsics(
    obj: F32,
    lp: Sequence[F32],
    rp: Sequence[F32],
    left: CameraCalibration,
    right: CameraCalibration,
) -> tuple[F64, F64, list[F64], list[F64]]:
    """R, T and the left camera's per-view board poses (rvecs, tvecs) with intrinsics fixed."""
    size = left.image_size
    n = len(lp)
    try:
        if left.model == "fisheye":
            fish = cv2.fisheye.stereoCalibrate(
                [obj.reshape(-1, 1, 3).astype(np.float64)] * n,
                [p.reshape(-1, 1, 2).astype(np.float64) for p in lp],
                [p.reshape(-1, 1, 2).astype(np.float64) for p in rp],
                left.K.copy(),
                left.dist.copy(),
                right.K.copy(),
                right.dist.copy(),
                size,
                flags=cv2.fisheye.CALIB_FIX_INTRINSIC | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC,
                criteria=_SOLVER_CRITERIA,
            )
            R, T, rvecs, tvecs = fish[5], fish[6], fish[7], fish[8]
        else:
            out = cv2.stereoCalibrateExtended(
                [obj] * n,
                list(lp),
                list(rp),
                left.K.copy(),
                left.dist.copy(),
                right.K.copy(),
                right.dist.copy(),
                size,
                np.eye(3),
                np.zeros((3, 1)),
                flags=cv2.CALIB_FIX_INTRINSIC,
                criteria=_SOLVER_CRITERIA,
            )
            R, T, rvecs, tvecs = out[5], out[6], out[9], out[10]
    except cv2.error as exc:
        raise CalibrationError(
            f"OpenCV's {left.model} stereo calibration failed: {exc.err}"
        ) from exc
    return (
        np.asarray(R, np.float64),
        np.asarray(T, np.float64).reshape(3),
        [np.asarray(r, np.float64).reshape(3) for r in rvecs],
        [np.asarray(t, np.float64).reshape(3) for t in tvecs],
    )


# --- OpenCV YAML camera files -------------------------------------------------------------

# Key names. Mono files use OpenCV's calibration sample keys; stereo files suffix the
# per-camera keys with _left / _right and add R, T.
_MONO_KEYS = ("camera_matrix", "distortion_coefficients")
_SIDES = ("left", "right")


def save_calibration(path: str | Path, calibration: CameraCalibration | StereoCalibration) -> None:
    """Write `calibration` as an OpenCV FileStorage file (YAML unless `path` ends in .xml or
    .json), readable by OpenCV's own tools. Keys are listed in docs/calibration.md."""
    p = Path(path)
    mode = cv2.FILE_STORAGE_WRITE
    if p.suffix.lower() not in (".xml", ".json"):
        mode |= cv2.FILE_STORAGE_FORMAT_YAML
    try:
        fs = cv2.FileStorage(str(p), mode)
        ok = fs.isOpened()
    except cv2.error:
        ok = False
    if not ok:
        raise InputError("expected a writable file, could not open it for writing", str(p))
    try:
        fs.write("calibration_time", time.strftime("%Y-%m-%d %H:%M:%S"))
        cams = (
            [("", calibration)]
            if isinstance(calibration, CameraCalibration)
            else [("_left", calibration.left), ("_right", calibration.right)]
        )
        first = cams[0][1]
        fs.write("model", first.model)
        fs.write("fisheye_model", int(first.model == "fisheye"))  # as camera_calibration.cpp
        fs.write("image_width", int(first.image_size[0]))
        fs.write("image_height", int(first.image_size[1]))
        for suffix, cam in cams:
            fs.write("camera_matrix" + suffix, np.asarray(cam.K, np.float64))
            fs.write("distortion_coefficients" + suffix, cam.dist.reshape(-1, 1).astype(np.float64))
            if cam.rms is not None:
                fs.write("avg_reprojection_error" + suffix, float(cam.rms))
            if cam.per_view_errors.size:
                fs.write(
                    "per_view_reprojection_errors" + suffix, cam.per_view_errors.reshape(-1, 1)
                )
        if isinstance(calibration, StereoCalibration):
            fs.write("R", np.asarray(calibration.R, np.float64))
            fs.write("T", calibration.T.reshape(3, 1).astype(np.float64))
            if calibration.rms is not None:
                fs.write("stereo_avg_reprojection_error", float(calibration.rms))
            if calibration.per_view_errors.size:
                fs.write("stereo_per_view_reprojection_errors", calibration.per_view_errors)
    finally:
        fs.release()


def load_calibration(path: str | Path) -> CameraCalibration | StereoCalibration:
    """Read a camera file written by `save_calibration` or by OpenCV's calibration samples.

    A file with `camera_matrix_left` is a stereo calibration (also needs the _right keys, `R`
    and `T`); one with `camera_matrix` a mono one. Both need `image_width`, `image_height`
    and the distortion coefficients. The model is `model` (pinhole|fisheye) if present, else
    the `fisheye_model` flag of OpenCV's camera_calibration.cpp, else pinhole.
    """
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise InputError("expected an existing camera file (OpenCV YAML/XML), got none", where)
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except cv2.error as exc:
        raise InputError(f"expected an OpenCV YAML/XML/JSON file, got: {exc.err}", where) from exc
    if not ok:
        raise InputError("expected an OpenCV YAML/XML/JSON file, could not parse it", where)
    try:
        keys = set(fs.root().keys())
        model = _read_model(fs, keys, where)
        size = (_read_int(fs, "image_width", where), _read_int(fs, "image_height", where))
        if "camera_matrix_left" in keys:
            left, right = (_read_camera(fs, f"_{s}", model, size, where) for s in _SIDES)
            R = _read_matrix(fs, "R", (3, 3), where)
            T = _read_matrix(fs, "T", (3,), where)
            errs = fs.getNode("stereo_per_view_reprojection_errors")
            try:
                return StereoCalibration(
                    left=left,
                    right=right,
                    R=R,
                    T=T,
                    rms=_read_optional_real(fs, "stereo_avg_reprojection_error"),
                    per_view_errors=np.zeros((0, 2))
                    if errs.empty()
                    else np.asarray(errs.mat(), np.float64),
                )
            except InputError as exc:
                raise InputError(str(exc), where) from exc
        if "camera_matrix" in keys:
            return _read_camera(fs, "", model, size, where)
        raise InputError(
            f"expected keys {' + '.join(_MONO_KEYS)} (mono) or camera_matrix_left/_right "
            f"(stereo), got {sorted(keys)}",
            where,
        )
    finally:
        fs.release()


def _read_model(fs: cv2.FileStorage, keys: set[str], where: str) -> Model:
    if "model" in keys:
        text = fs.getNode("model").string()
        if text not in MODELS:
            raise InputError(f"expected model pinhole or fisheye, got {text!r}", f"{where}: model")
        return "fisheye" if text == "fisheye" else "pinhole"
    if "fisheye_model" in keys:
        return "fisheye" if int(fs.getNode("fisheye_model").real()) else "pinhole"
    return "pinhole"


def _read_int(fs: cv2.FileStorage, key: str, where: str) -> int:
    node = fs.getNode(key)
    if node.empty() or not node.isInt():
        raise InputError(
            f"expected an integer {key}, got {'none' if node.empty() else 'another type'}", where
        )
    return int(node.real())


def _read_optional_real(fs: cv2.FileStorage, key: str) -> float | None:
    node = fs.getNode(key)
    return None if node.empty() or not (node.isReal() or node.isInt()) else float(node.real())


def _read_matrix(fs: cv2.FileStorage, key: str, shape: tuple[int, ...], where: str) -> F64:
    node = fs.getNode(key)
    m = None if node.empty() else node.mat()
    if m is None:
        raise InputError(f"expected a matrix {key} (!!opencv-matrix), got none", where)
    arr = np.asarray(m, np.float64)
    if shape == (3,) and arr.size == 3:
        arr = arr.reshape(3)
    if arr.shape != shape:
        raise InputError(f"expected {key} of shape {shape}, got {arr.shape}", where)
    return arr


def _read_camera(
    fs: cv2.FileStorage, suffix: str, model: Model, size: tuple[int, int], where: str
) -> CameraCalibration:
    K = _read_matrix(fs, "camera_matrix" + suffix, (3, 3), where)
    node = fs.getNode("distortion_coefficients" + suffix)
    dist = None if node.empty() else node.mat()
    if dist is None:
        raise InputError(f"expected a matrix distortion_coefficients{suffix}, got none", where)
    errs = fs.getNode("per_view_reprojection_errors" + suffix)
    try:
        return CameraCalibration(
            K=K,
            dist=np.asarray(dist, np.float64).reshape(-1),
            image_size=size,
            model=model,
            rms=_read_optional_real(fs, "avg_reprojection_error" + suffix),
            per_view_errors=(
                _empty()
                if errs.empty() or errs.mat() is None
                else np.asarray(errs.mat(), np.float64)
            ),
        )
    except InputError as exc:
        raise InputError(str(exc), where) from exc


# --- undistortion -------------------------------------------------------------------------

# Output pixels whose source location lies this far (px) outside the source's outermost pixel
# centres still count as valid: rounding, not missing data.
VALID_TOLERANCE_PX = 1e-3


def _scaled_camera_matrix(camera: CameraCalibration, size: tuple[int, int]) -> F64:
    """K for frames of `size` from the same sensor (pixel centres kept aligned)."""
    w0, h0 = camera.image_size
    w, h = size
    sx, sy = w / w0, h / h0
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise InputError(
            f"expected frames with the calibration's aspect ratio ({w0}x{h0}), got {w}x{h}",
            "size",
        )
    K = np.array(camera.K, dtype=np.float64)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def radial_limit(camera: CameraCalibration) -> tuple[float, float]:
    """(r_max, rho_max): the undistorted radius r_max (tan of the angle off the optical axis)
    up to which the lens model's radial distortion still grows with r, and the distorted
    normalised radius rho_max it reaches there.

    A polynomial fitted to the board's views is often only monotone a little beyond them: in
    OpenCV's right sample camera it turns back at r ≈ 1.0, inside the image corners. Source
    pixels beyond rho_max have no undistorted position; output rays beyond r_max would fold
    back into the image. Tangential and thin-prism terms are ignored here (they are small).
    """
    d = camera.dist
    if camera.model == "fisheye":
        theta = np.linspace(0.0, 0.4999 * np.pi, 20001)
        t2 = theta * theta
        rho = theta * (1 + d[0] * t2 + d[1] * t2**2 + d[2] * t2**3 + d[3] * t2**4)
        radius = np.tan(theta)
    else:
        k = np.zeros(8)
        k[: min(8, d.size)] = d[:8]
        radius = np.linspace(0.0, 10.0, 20001)  # up to 84° off axis
        r2 = radius * radius
        num = 1 + k[0] * r2 + k[1] * r2**2 + k[4] * r2**3
        den = 1 + k[5] * r2 + k[6] * r2**2 + k[7] * r2**3
        with np.errstate(divide="ignore", invalid="ignore"):
            rho = radius * num / den
    grows = np.diff(rho) > 0  # NaN (a vanishing denominator) counts as not growing
    stop = int(np.argmin(grows)) if not grows.all() else grows.size
    return float(radius[stop]), float(rho[stop])


def _border_points(size: tuple[int, int], per_edge: int = 256) -> dict[str, F64]:
    """Pixel centres along the four image edges, (per_edge, 2) each."""
    w, h = size
    xs = np.linspace(0.0, w - 1.0, per_edge)
    ys = np.linspace(0.0, h - 1.0, per_edge)
    return {
        "top": np.column_stack([xs, np.zeros_like(xs)]),
        "bottom": np.column_stack([xs, np.full_like(xs, h - 1.0)]),
        "left": np.column_stack([np.zeros_like(ys), ys]),
        "right": np.column_stack([np.full_like(ys, w - 1.0), ys]),
    }


def _undistort_normalised(pts: F64, K: F64, dist: F64, model: Model) -> F64:
    """(n, 2) distorted pixels → (n, 2) undistorted normalised coordinates (z = 1)."""
    src = np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 1, 2)
    if model == "fisheye":
        out = cv2.fisheye.undistortPoints(src, K, dist, criteria=_UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(src, K, dist, criteria=_UNDISTORT_CRITERIA)
    return np.asarray(out, np.float64).reshape(-1, 2)


def _new_camera_matrix(
    K: F64, camera: CameraCalibration, size: tuple[int, int], keep_all_pixels: bool
) -> F64:
    """Camera matrix of the undistorted output: the rule of cv2.getOptimalNewCameraMatrix
    (alpha 1: the box around the undistorted image border, every source pixel kept; alpha 0:
    the box inside it, only valid pixels) with two changes: the border is undistorted to
    convergence and clamped to the model's monotone range (`radial_limit`), and fy/fx of K
    is kept, so that the output does not stretch one axis against the other."""
    w, h = size
    _, rho_max = radial_limit(camera)
    k_inv = np.linalg.inv(K)
    edges = {}
    for name, pix in _border_points(size).items():
        norm = np.column_stack([pix, np.ones(len(pix))]) @ k_inv.T
        rho = np.hypot(norm[:, 0], norm[:, 1])
        scale = np.minimum(1.0, 0.999 * rho_max / np.maximum(rho, 1e-300))
        norm[:, :2] *= scale[:, None]
        pix = (norm @ K.T)[:, :2]
        edges[name] = _undistort_normalised(pix, K, camera.dist, camera.model)
    if not all(np.all(np.isfinite(e)) & np.all(np.abs(e) < 1e3) for e in edges.values()):
        raise InputError(
            "expected a lens model whose image border undistorts to finite rays", "undistort"
        )
    if keep_all_pixels:
        every = np.concatenate(list(edges.values()))
        x0, y0 = every.min(axis=0)
        x1, y1 = every.max(axis=0)
    else:
        x0, x1 = edges["left"][:, 0].max(), edges["right"][:, 0].min()
        y0, y1 = edges["top"][:, 1].max(), edges["bottom"][:, 1].min()
    if not (x1 > x0 and y1 > y0):
        raise InputError("expected a region of valid pixels in the undistorted image", "undistort")
    aspect = K[1, 1] / K[0, 0]
    fits = ((w - 1.0) / (x1 - x0), (h - 1.0) / ((y1 - y0) * aspect))
    fx = min(fits) if keep_all_pixels else max(fits)
    fy = aspect * fx
    cx = 0.5 * (w - 1.0) - fx * 0.5 * (x0 + x1)
    cy = 0.5 * (h - 1.0) - fy * 0.5 * (y0 + y1)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


class Undistorter:
    """Lens-distortion correction for one camera: maps built once, one cv2.remap per frame.

    camera : the calibration; size : (width, height) of the frames to correct (default the
        calibration's image size; another size of the same aspect ratio scales K).
    keep_all_pixels : True keeps every source pixel (black where none lands, mostly the
        corners); False crops to valid pixels only (a larger focal length, no black, some of
        the border lost). See `_new_camera_matrix` for the rule and how it differs from
        cv2.getOptimalNewCameraMatrix.
    The output has the input's size. `intrinsics` are those of the output image, the ones a
    client sends with its frames; `new_camera_matrix` is the same as a (3, 3) matrix;
    `valid_mask` (h, w) bool marks output pixels that come from inside the source image and
    from the lens model's monotone range.
    """

    def __init__(
        self,
        camera: CameraCalibration,
        size: tuple[int, int] | None = None,
        keep_all_pixels: bool = False,
    ) -> None:
        w, h = (int(v) for v in (size or camera.image_size))
        if w <= 0 or h <= 0:
            raise InputError(f"expected a positive frame size, got {w}x{h}", "size")
        self.camera = camera
        self.size = (w, h)
        self.keep_all_pixels = keep_all_pixels
        K = _scaled_camera_matrix(camera, (w, h))
        self._K = K
        new_k = _new_camera_matrix(K, camera, (w, h), keep_all_pixels)
        if camera.model == "fisheye":
            mx, my = cv2.fisheye.initUndistortRectifyMap(
                K, camera.dist, np.eye(3), new_k, (w, h), cv2.CV_32FC1
            )
        else:
            mx, my = cv2.initUndistortRectifyMap(K, camera.dist, None, new_k, (w, h), cv2.CV_32FC1)
        self.new_camera_matrix: F64 = new_k
        self.new_camera_matrix.setflags(write=False)
        r_max, _ = radial_limit(camera)
        u = (np.arange(w) - new_k[0, 2]) / new_k[0, 0]
        v = (np.arange(h) - new_k[1, 2]) / new_k[1, 1]
        in_range = np.hypot(u[None, :], v[:, None]) <= r_max
        tol = VALID_TOLERANCE_PX
        self.valid_mask: NDArray[np.bool_] = (
            in_range & (mx >= -tol) & (mx <= w - 1 + tol) & (my >= -tol) & (my <= h - 1 + tol)
        )
        self.valid_mask.setflags(write=False)
        # Rays beyond the model's range would fold back onto real pixels: send them (and
        # every other invalid pixel) outside the source, so that they come out black.
        mx[~self.valid_mask] = -16.0
        my[~self.valid_mask] = -16.0
        self._map1, self._map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)

    @property
    def intrinsics(self) -> Intrinsics:
        """Pinhole intrinsics of the undistorted output image (DESIGN.md §3)."""
        k = self.new_camera_matrix
        return Intrinsics(
            fx=float(k[0, 0]),
            fy=float(k[1, 1]),
            cx=float(k[0, 2]),
            cy=float(k[1, 2]),
            width=self.size[0],
            height=self.size[1],
        )

    def apply(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Undistort one frame. frame : (h, w, 3) uint8 RGB (or (h, w) grey) of `size`;
        returns the same shape and dtype, black where no source pixel lands."""
        w, h = self.size
        if frame.shape[:2] != (h, w):
            raise InputError(
                f"expected a frame of {w}x{h} pixels, got {frame.shape[1]}x{frame.shape[0]}",
                "frame",
            )
        out = cv2.remap(
            frame,
            self._map1,
            self._map2,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        return np.asarray(out, dtype=np.uint8)

    def undistort_points(self, points: ArrayLike) -> F64:
        """(n, 2) pixel coordinates in the distorted source → (n, 2) in the undistorted output.
        Points beyond the model's monotone range (`radial_limit`) have no defined result."""
        norm = _undistort_normalised(
            np.asarray(points, np.float64).reshape(-1, 2),
            self._K,
            self.camera.dist,
            self.camera.model,
        )
        k = self.new_camera_matrix
        return np.column_stack([k[0, 0] * norm[:, 0] + k[0, 2], k[1, 1] * norm[:, 1] + k[1, 2]])
