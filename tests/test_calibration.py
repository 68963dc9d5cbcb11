"""Chessboard calibration, camera files and undistortion, on OpenCV's own stereo sample pairs
(../shared/data/opencv-stereo: 10 pairs, 640x480, 9x6 inner corners; square size 0.025 m as
in OpenCV's stored calibration of these images).

Measured on these pairs (OpenCV 5.1, see docs/calibration.md), bounds below with margin:
- mono RMS 0.179 px (left), 0.183 px (right); fisheye model 0.189 / 0.186 px;
- stereo RMS 0.199 px (fisheye 0.210), |T| = 0.0832 m, R 0.42° from identity (fisheye 0.49°);
- row straightness on held-out views: 0.84 → 0.091 px (left), 1.08 → 0.088 px (right).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from andon.client.calibration import (
    CalibrationError,
    CameraCalibration,
    StereoCalibration,
    Undistorter,
    board_points,
    calibrate_mono,
    calibrate_stereo,
    find_corners,
    load_calibration,
    radial_limit,
    row_straightness,
    save_calibration,
)
from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics

ROOT = Path(__file__).resolve().parents[1]
PATTERN = (9, 6)
SQUARE = 0.025  # metres


@pytest.fixture(scope="module")
def pair_files(shared_data: Path) -> tuple[list[Path], list[Path]]:
    folder = shared_data / "opencv-stereo"
    left = sorted(folder.glob("left*.jpg"))
    right = sorted(folder.glob("right*.jpg"))
    assert len(left) == len(right) == 10, f"expected 10 pairs in {folder}"
    return left, right


@pytest.fixture(scope="module")
def images(pair_files: tuple[list[Path], list[Path]]) -> dict[str, list[np.ndarray]]:
    out = {}
    for side, files in zip(("left", "right"), pair_files, strict=True):
        imgs = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
        assert all(img is not None and img.shape == (480, 640) for img in imgs)
        out[side] = [np.asarray(img) for img in imgs]
    return out


@pytest.fixture(scope="module")
def stereo(images: dict[str, list[np.ndarray]]) -> StereoCalibration:
    return calibrate_stereo(images["left"], images["right"], PATTERN, SQUARE)


@pytest.fixture(scope="module")
def stereo_fisheye(images: dict[str, list[np.ndarray]]) -> StereoCalibration:
    return calibrate_stereo(images["left"], images["right"], PATTERN, SQUARE, fisheye=True)


def _corners(image: np.ndarray) -> np.ndarray:
    c = find_corners(image, PATTERN)
    assert c is not None, "chessboard not found"
    return c


def _rotation_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(r)[0])))


# --- corners ------------------------------------------------------------------------------


def test_find_corners_finds_every_corner_of_every_sample_image(
    images: dict[str, list[np.ndarray]],
) -> None:
    for side in ("left", "right"):
        for img in images[side]:
            c = find_corners(img, PATTERN)
            assert c is not None
            assert c.shape == (54, 2) and c.dtype == np.float32
            assert np.all((c >= 0) & (c <= [639, 479]))
            assert c[-1, 0] > c[0, 0]  # the canonical one of the two orders


def test_find_corners_takes_rgb_and_grey_alike(images: dict[str, list[np.ndarray]]) -> None:
    grey = images["left"][0]
    rgb = np.repeat(grey[:, :, None], 3, axis=2)
    a, b = find_corners(grey, PATTERN), find_corners(rgb, PATTERN)
    assert a is not None and b is not None
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_find_corners_returns_none_without_a_board(images: dict[str, list[np.ndarray]]) -> None:
    assert find_corners(np.full((480, 640), 128, np.uint8), PATTERN) is None
    assert find_corners(images["left"][0], (10, 6)) is None  # more corners than printed
    with pytest.raises(InputError, match="uint8"):
        find_corners(np.zeros((10, 10), np.float32), PATTERN)


def test_board_points_are_row_by_row_in_square_units() -> None:
    p = board_points((3, 2), 0.5)
    expected = [[0, 0, 0], [0.5, 0, 0], [1, 0, 0], [0, 0.5, 0], [0.5, 0.5, 0], [1, 0.5, 0]]
    np.testing.assert_array_equal(p, np.array(expected, np.float32))
    with pytest.raises(InputError, match="positive square size"):
        board_points((9, 6), 0.0)


def test_row_straightness_of_known_rows() -> None:
    grid = board_points(PATTERN, 10.0)[:, :2].astype(np.float64)
    assert row_straightness(grid, PATTERN) < 1e-9
    # Rotating the board changes nothing; bowing one row's middle corner by d does:
    # that row's fitted line moves d/9 towards it, residuals 8 × (d/9) and 8d/9.
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    assert row_straightness(grid @ rot.T, PATTERN) < 1e-9
    bowed = grid.copy()
    d = 0.9
    bowed[2 * 9 + 4, 1] += d
    expected = np.sqrt((8 * (d / 9) ** 2 + (8 * d / 9) ** 2) / 54)
    assert row_straightness(bowed, PATTERN) == pytest.approx(expected, rel=1e-9)


# --- calibration --------------------------------------------------------------------------


def test_mono_calibration_converges_on_both_cameras(stereo: StereoCalibration) -> None:
    # Measured 0.179 / 0.183 px; OpenCV's samples (11 px sub-pixel window) report 0.4-0.5.
    for cam in (stereo.left, stereo.right):
        assert cam.model == "pinhole" and cam.dist.shape == (5,)
        assert cam.image_size == (640, 480)
        assert cam.rms is not None and cam.rms < 0.25
        assert cam.per_view_errors.shape == (10,)
        assert np.all(cam.per_view_errors < 0.35)  # worst view 0.24 px
        assert cam.rms == pytest.approx(np.sqrt(np.mean(cam.per_view_errors**2)), rel=1e-9)
        fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
        assert 500 < fx < 570 and abs(fx - fy) < 0.01 * fx  # measured 533 / 537
        assert abs(cx - 319.5) < 30 and abs(cy - 239.5) < 30
        assert cam.dist[0] < -0.2  # strong barrel distortion (k1 = -0.29 / -0.31)


def test_mono_calibration_matches_opencv_directly(
    images: dict[str, list[np.ndarray]], stereo: StereoCalibration
) -> None:
    corners = [_corners(img) for img in images["left"]]
    obj = [board_points(PATTERN, SQUARE)] * len(corners)
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, corners, (640, 480), None, None)
    assert stereo.left.rms == pytest.approx(rms, rel=1e-6)
    np.testing.assert_allclose(stereo.left.K, K, rtol=1e-9)
    np.testing.assert_allclose(stereo.left.dist, dist.ravel(), rtol=1e-9, atol=1e-12)


def test_stereo_calibration_baseline_and_rotation(
    images: dict[str, list[np.ndarray]], stereo: StereoCalibration
) -> None:
    # Measured |T| = 0.0832 m (3.33 squares), T ≈ (-0.0832, 0.0009, 0.0001), R 0.42° off I.
    assert 0.078 < stereo.baseline < 0.088
    assert stereo.T[0] < 0 and abs(stereo.T[0]) > 0.99 * stereo.baseline  # right is at +x
    assert _rotation_deg(stereo.R) < 1.0
    assert stereo.rms is not None and stereo.rms < 0.3  # measured 0.199 px
    assert stereo.per_view_errors.shape == (10, 2)
    assert len(stereo.views) == 10 and stereo.skipped == ()
    # Intrinsics were held at the mono results.
    mono = calibrate_mono(images["left"], PATTERN, SQUARE)
    np.testing.assert_allclose(stereo.left.K, mono.K, rtol=1e-12)


def test_stereo_rms_and_extrinsics_match_opencv_directly(
    images: dict[str, list[np.ndarray]], stereo: StereoCalibration
) -> None:
    lc = [_corners(img) for img in images["left"]]
    rc = [_corners(img) for img in images["right"]]
    obj = [board_points(PATTERN, SQUARE)] * len(lc)
    out = cv2.stereoCalibrate(
        obj,
        lc,
        rc,
        stereo.left.K.copy(),
        stereo.left.dist.copy(),
        stereo.right.K.copy(),
        stereo.right.dist.copy(),
        (640, 480),
        flags=cv2.CALIB_FIX_INTRINSIC,
    )
    assert stereo.rms == pytest.approx(out[0], rel=1e-4)
    np.testing.assert_allclose(stereo.R, out[5], atol=1e-6)
    np.testing.assert_allclose(stereo.T, out[6].ravel(), atol=1e-7)


@pytest.mark.parametrize("fisheye", [False, True])
def test_stereo_corners_satisfy_the_epipolar_constraint(
    images: dict[str, list[np.ndarray]],
    stereo: StereoCalibration,
    stereo_fisheye: StereoCalibration,
    fisheye: bool,
) -> None:
    """An independent check of R, T and their convention: undistorted right corners lie on
    the epipolar lines E·x_l of the left ones (measured RMS 0.14 px, fisheye 0.17 px)."""
    s = stereo_fisheye if fisheye else stereo
    ul, ur = Undistorter(s.left), Undistorter(s.right)
    t = s.T
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ s.R
    dists = []
    for a, b in zip(images["left"], images["right"], strict=True):
        ca, cb = _corners(a), _corners(b)
        na = np.linalg.inv(ul.new_camera_matrix) @ np.vstack(
            [ul.undistort_points(ca).T, np.ones(54)]
        )
        nb = np.linalg.inv(ur.new_camera_matrix) @ np.vstack(
            [ur.undistort_points(cb).T, np.ones(54)]
        )
        lines = E @ na
        d = np.abs(np.sum(nb * lines, axis=0)) / np.hypot(lines[0], lines[1])
        dists.append(d * ur.new_camera_matrix[0, 0])
    d = np.concatenate(dists)
    assert np.sqrt(np.mean(d**2)) < 0.25
    assert d.max() < 1.0  # measured 0.60 / 0.77 px


def test_fisheye_model_converges_on_the_same_images(stereo_fisheye: StereoCalibration) -> None:
    # The lens is not a fisheye, but the Kannala-Brandt model fits it as well:
    # measured 0.189 / 0.186 px mono, 0.210 px stereo, |T| 0.0832 m, R 0.49°.
    s = stereo_fisheye
    assert s.model == "fisheye"
    for cam in (s.left, s.right):
        assert cam.model == "fisheye" and cam.dist.shape == (4,)
        assert cam.rms is not None and cam.rms < 0.25
    assert s.rms is not None and s.rms < 0.3
    assert 0.078 < s.baseline < 0.088
    assert _rotation_deg(s.R) < 1.0


def test_calibration_names_the_images_without_a_board(
    images: dict[str, list[np.ndarray]],
) -> None:
    blank = np.full((480, 640), 200, np.uint8)
    with pytest.raises(CalibrationError, match=r"none of: a\.png, b\.png, c\.png"):
        calibrate_mono([blank] * 3, PATTERN, SQUARE, names=["a.png", "b.png", "c.png"])
    with pytest.raises(CalibrationError, match=r"got it in 2 .*not found in: blank\.png"):
        calibrate_mono(
            [*images["left"][:2], blank], PATTERN, SQUARE, names=["l1", "l2", "blank.png"]
        )
    cam = calibrate_mono([*images["left"][:4], blank], PATTERN, SQUARE, names=[*"abcd", "e"])
    assert cam.views == ("a", "b", "c", "d") and cam.skipped == ("e",)


def test_calibration_rejects_inconsistent_inputs(images: dict[str, list[np.ndarray]]) -> None:
    small = np.zeros((240, 320), np.uint8)
    with pytest.raises(CalibrationError, match=r"expected every image 640x480 .* got 320x240"):
        calibrate_mono([*images["left"][:3], small], PATTERN, SQUARE)
    with pytest.raises(CalibrationError, match="got 10 left and 9 right"):
        calibrate_stereo(images["left"], images["right"][:9], PATTERN, SQUARE)


# --- camera files -------------------------------------------------------------------------


@pytest.mark.parametrize("fisheye", [False, True])
def test_stereo_file_round_trips(
    tmp_path: Path,
    stereo: StereoCalibration,
    stereo_fisheye: StereoCalibration,
    fisheye: bool,
) -> None:
    s = stereo_fisheye if fisheye else stereo
    path = tmp_path / "rig.yaml"
    save_calibration(path, s)
    assert path.read_text().startswith("%YAML")
    back = load_calibration(path)
    assert isinstance(back, StereoCalibration)
    assert back.model == s.model
    for a, b in ((back.left, s.left), (back.right, s.right)):
        np.testing.assert_allclose(a.K, b.K, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.dist, b.dist, rtol=0, atol=1e-9)
        assert a.image_size == b.image_size and a.rms == pytest.approx(b.rms, abs=1e-12)
        np.testing.assert_allclose(a.per_view_errors, b.per_view_errors, atol=1e-12)
    np.testing.assert_allclose(back.R, s.R, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.T, s.T, rtol=0, atol=1e-9)
    assert back.rms == pytest.approx(s.rms, abs=1e-12)
    np.testing.assert_allclose(back.per_view_errors, s.per_view_errors, atol=1e-12)


def test_mono_file_round_trips_and_uses_opencv_keys(
    tmp_path: Path, stereo: StereoCalibration
) -> None:
    path = tmp_path / "left.yaml"
    save_calibration(path, stereo.left)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert fs.getNode("image_width").real() == 640
        assert fs.getNode("image_height").real() == 480
        np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), stereo.left.K, atol=1e-9)
        assert fs.getNode("distortion_coefficients").mat().shape == (5, 1)
        assert fs.getNode("model").string() == "pinhole"
    finally:
        fs.release()
    back = load_calibration(path)
    assert isinstance(back, CameraCalibration)
    np.testing.assert_allclose(back.K, stereo.left.K, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.dist, stereo.left.dist, rtol=0, atol=1e-9)


def test_xml_files_and_unwritable_paths(tmp_path: Path, stereo: StereoCalibration) -> None:
    path = tmp_path / "left.xml"
    save_calibration(path, stereo.left)
    assert path.read_text().startswith("<?xml")
    back = load_calibration(path)
    assert isinstance(back, CameraCalibration)
    np.testing.assert_allclose(back.K, stereo.left.K, rtol=0, atol=1e-9)
    with pytest.raises(InputError, match=r"c\.yaml: expected a writable file"):
        save_calibration(tmp_path / "missing" / "c.yaml", stereo.left)


# What OpenCV's samples/cpp/calibration.cpp writes (keys and layout; numbers made up).
OPENCV_SAMPLE_FILE = """%YAML:1.0
---
calibration_time: "Tue 12 Mar 2024 10:00:00 CET"
nr_of_frames: 13
image_width: 640
image_height: 480
board_width: 9
board_height: 6
square_size: 2.5000000372529030e-02
flags: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 5.3648e+02, 0., 3.4238e+02, 0., 5.3590e+02, 2.3552e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -2.6508e-01, -4.6728e-02, 1.8317e-03, -3.1525e-04, 2.5202e-01 ]
avg_reprojection_error: 3.9279e-01
per_view_reprojection_errors: !!opencv-matrix
   rows: 2
   cols: 1
   dt: f
   data: [ 4.1e-01, 3.7e-01 ]
extrinsic_parameters: !!opencv-matrix
   rows: 2
   cols: 6
   dt: d
   data: [ 1., 0., 0., 0.1, 0.2, 0.5, 0., 1., 0., 0.1, 0.2, 0.6 ]
"""


def test_a_file_from_opencvs_calibration_sample_loads(tmp_path: Path) -> None:
    path = tmp_path / "out_camera_data.yml"
    path.write_text(OPENCV_SAMPLE_FILE)
    cam = load_calibration(path)
    assert isinstance(cam, CameraCalibration)
    assert cam.model == "pinhole" and cam.image_size == (640, 480)
    np.testing.assert_array_equal(cam.K[0], [5.3648e02, 0.0, 3.4238e02])
    np.testing.assert_array_equal(
        cam.dist, [-2.6508e-01, -4.6728e-02, 1.8317e-03, -3.1525e-04, 2.5202e-01]
    )
    assert cam.rms == pytest.approx(0.39279)
    np.testing.assert_allclose(cam.per_view_errors, [0.41, 0.37], rtol=1e-6)
    assert Undistorter(cam).intrinsics.width == 640


def test_a_fisheye_file_from_opencvs_tutorial_loads(tmp_path: Path) -> None:
    # camera_calibration.cpp (the tutorial) marks its model with an integer flag.
    text = (
        OPENCV_SAMPLE_FILE.replace("flags: 0\n", "flags: 0\nfisheye_model: 1\n")
        .replace("rows: 5", "rows: 4")
        .replace(", 2.5202e-01 ]", " ]")
    )
    path = tmp_path / "fisheye.yml"
    path.write_text(text)
    cam = load_calibration(path)
    assert isinstance(cam, CameraCalibration)
    assert cam.model == "fisheye" and cam.dist.shape == (4,)


def test_camera_file_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.yaml: expected an existing camera file"):
        load_calibration(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\nfoo: 1\n")
    with pytest.raises(InputError, match=r"bad\.yaml: expected keys camera_matrix"):
        load_calibration(bad)
    no_size = tmp_path / "no_size.yaml"
    no_size.write_text(OPENCV_SAMPLE_FILE.replace("image_width: 640\n", ""))
    with pytest.raises(InputError, match=r"no_size\.yaml: expected an integer image_width"):
        load_calibration(no_size)
    short = tmp_path / "short.yaml"
    short.write_text(
        OPENCV_SAMPLE_FILE.replace("rows: 5", "rows: 3").replace(
            ", -3.1525e-04, 2.5202e-01 ]", " ]"
        )
    )
    with pytest.raises(InputError, match=r"short\.yaml.*expected 4 or 5 or 8 or 12 or 14"):
        load_calibration(short)


# --- undistortion -------------------------------------------------------------------------


@pytest.mark.parametrize("side", ["left", "right"])
def test_undistorted_chessboard_rows_are_straight_on_held_out_views(
    images: dict[str, list[np.ndarray]], side: str
) -> None:
    """Calibrate on 9 views, undistort the 10th (crop to valid pixels), re-detect its corners
    and fit a line to each row. Measured RMS residual: left 0.84 px before → 0.091 px after,
    right 1.08 → 0.088 px; every view improves at least 4.9×."""
    imgs = images[side]
    before, after = [], []
    for i, img in enumerate(imgs):
        cam = calibrate_mono(imgs[:i] + imgs[i + 1 :], PATTERN, SQUARE)
        corners = find_corners(img, PATTERN)
        undistorted = find_corners(Undistorter(cam).apply(img), PATTERN)
        assert corners is not None and undistorted is not None
        before.append(row_straightness(corners, PATTERN))
        after.append(row_straightness(undistorted, PATTERN))
    rms_before = float(np.sqrt(np.mean(np.square(before))))
    rms_after = float(np.sqrt(np.mean(np.square(after))))
    assert rms_before > 0.6  # the lens does bend the rows
    assert rms_after < 0.15
    assert rms_before > 5 * rms_after
    assert max(after) < 0.25  # worst view 0.165 px


@pytest.mark.parametrize("fisheye", [False, True])
@pytest.mark.parametrize("keep_all", [False, True])
def test_undistorted_corner_points_are_straight(
    images: dict[str, list[np.ndarray]],
    stereo: StereoCalibration,
    stereo_fisheye: StereoCalibration,
    fisheye: bool,
    keep_all: bool,
) -> None:
    # Measured 0.07-0.09 px for every combination (calibration views).
    s = stereo_fisheye if fisheye else stereo
    for side, cam in (("left", s.left), ("right", s.right)):
        u = Undistorter(cam, keep_all_pixels=keep_all)
        res = [row_straightness(u.undistort_points(_corners(img)), PATTERN) for img in images[side]]
        assert np.sqrt(np.mean(np.square(res))) < 0.15


def _in_model_range(cam: CameraCalibration) -> Callable[[np.ndarray], np.ndarray]:
    """Which (n, 2) source pixels lie inside the lens model's monotone range (with 0.1%
    margin), i.e. have an undistorted position."""
    _, rho_max = radial_limit(cam)

    def in_range(pts: np.ndarray) -> np.ndarray:
        norm = (pts - cam.K[:2, 2]) / np.diag(cam.K)[:2]
        return np.hypot(norm[:, 0], norm[:, 1]) < 0.999 * rho_max

    return in_range


@pytest.mark.parametrize("fisheye", [False, True])
def test_crop_and_keep_all_intrinsics_differ_as_expected(
    images: dict[str, list[np.ndarray]],
    stereo: StereoCalibration,
    stereo_fisheye: StereoCalibration,
    fisheye: bool,
) -> None:
    s = stereo_fisheye if fisheye else stereo
    for side, cam in (("left", s.left), ("right", s.right)):
        crop = Undistorter(cam, keep_all_pixels=False)
        keep = Undistorter(cam, keep_all_pixels=True)
        # Measured fx: crop 500-504, keep-all 405-428 (the input's 533-537).
        assert crop.intrinsics.fx > 1.1 * keep.intrinsics.fx
        for u in (crop, keep):  # square pixels kept: fy/fx as in K
            assert u.intrinsics.fy / u.intrinsics.fx == pytest.approx(cam.K[1, 1] / cam.K[0, 0])
        # Crop: no invalid output pixel at all.
        assert crop.valid_mask.all()
        # Keep all: black corners, and every source pixel the lens model covers lands inside.
        assert keep.valid_mask.mean() < 0.95  # measured 0.76-0.83
        in_range = _in_model_range(cam)

        ys, xs = np.mgrid[0:480:4, 0:640:4]
        grid = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
        # Source pixels the model covers, measured: pinhole 100% / 99.99%; the fisheye fit
        # turns back earlier, 95.7% / 99.65% (its image corners have no undistortion).
        assert in_range(grid).mean() > (0.94 if fisheye else 0.999)
        border = np.concatenate(
            [np.column_stack([np.arange(640), np.full(640, y)]) for y in (0, 479)]
            + [np.column_stack([np.full(480, x), np.arange(480)]) for x in (0, 639)]
        ).astype(np.float64)
        src = np.concatenate([grid, border])
        covered = src[in_range(src)]
        out = keep.undistort_points(covered)
        assert np.all((out >= -0.01) & (out <= np.array([639.01, 479.01])))
        for img in images[side]:  # every chessboard corner too
            c = keep.undistort_points(_corners(img))
            assert np.all((c >= 0) & (c <= [639, 479]))


def test_the_left_lens_model_covers_its_whole_image(stereo: StereoCalibration) -> None:
    """For the left camera the four image corners are inside the model's monotone range, so
    keep-all keeps them: they land on the output border. (The right camera's k3 turns its
    model back at r = 1.0, just inside its top-left corner: that corner has no undistorted
    position at all, see radial_limit.)"""
    cam = stereo.left
    keep = Undistorter(cam, keep_all_pixels=True)
    corners = np.array([[0, 0], [639, 0], [0, 479], [639, 479]], np.float64)
    out = keep.undistort_points(corners)
    assert np.all((out >= -0.01) & (out <= [639.01, 479.01]))
    assert np.isclose(out, 0.0, atol=0.01).any() or np.isclose(out, [639, 479], atol=0.01).any()
    _, rho_max = radial_limit(stereo.right)
    top_left = np.hypot(*((np.zeros(2) - stereo.right.K[:2, 2]) / np.diag(stereo.right.K)[:2]))
    assert top_left > rho_max


@pytest.mark.parametrize("fisheye", [False, True])
@pytest.mark.parametrize("keep_all", [False, True])
def test_intrinsics_are_those_of_the_undistorted_image(
    images: dict[str, list[np.ndarray]],
    stereo: StereoCalibration,
    stereo_fisheye: StereoCalibration,
    fisheye: bool,
    keep_all: bool,
) -> None:
    """The board pose from the distorted corners, projected with the undistorted image's
    pinhole intrinsics, lands on the corners re-detected in the undistorted image (measured
    RMS 0.15-0.19 px, mean offset < 0.01 px: (0, 0) is the centre of the top-left pixel)."""
    cam = (stereo_fisheye if fisheye else stereo).left
    u = Undistorter(cam, keep_all_pixels=keep_all)
    intr = u.intrinsics
    assert isinstance(intr, Intrinsics) and (intr.width, intr.height) == (640, 480)
    np.testing.assert_array_equal(intr.matrix, u.new_camera_matrix)
    obj = board_points(PATTERN, SQUARE)
    errors, offsets = [], []
    for img in images["left"]:
        c = find_corners(img, PATTERN)
        assert c is not None
        if fisheye:
            norm = cv2.fisheye.undistortPoints(
                c.reshape(-1, 1, 2).astype(np.float64), cam.K, cam.dist
            )
            _, rvec, tvec = cv2.solvePnP(obj, norm, np.eye(3), None)
        else:
            _, rvec, tvec = cv2.solvePnP(obj, c, cam.K, cam.dist)
        pts = (cv2.Rodrigues(rvec)[0] @ obj.T.astype(np.float64) + tvec).T
        found = find_corners(u.apply(img), PATTERN)
        assert found is not None
        d = found - intr.project(pts)
        errors.append(np.linalg.norm(d, axis=1))
        offsets.append(d.mean(axis=0))
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(e**2)) < 0.3
    assert np.all(np.abs(np.mean(offsets, axis=0)) < 0.05)


def test_apply_keeps_rgb_and_blackens_only_invalid_pixels(stereo: StereoCalibration) -> None:
    keep = Undistorter(stereo.right, keep_all_pixels=True)
    frame = np.empty((480, 640, 3), np.uint8)
    frame[:] = (200, 100, 50)
    out = keep.apply(frame)
    assert out.shape == (480, 640, 3) and out.dtype == np.uint8
    kernel = np.ones((3, 3), np.uint8)
    inner = cv2.erode(keep.valid_mask.astype(np.uint8), kernel).astype(bool)
    outer = cv2.dilate(keep.valid_mask.astype(np.uint8), kernel).astype(bool)
    assert np.all(out[inner] == (200, 100, 50))
    assert np.all(out[~outer] == 0)
    with pytest.raises(InputError, match="expected a frame of 640x480 pixels, got 320x240"):
        keep.apply(frame[:240, :320])


def test_undistorter_scales_to_another_frame_size(stereo: StereoCalibration) -> None:
    full = Undistorter(stereo.left).intrinsics
    half = Undistorter(stereo.left, size=(320, 240)).intrinsics
    expected = full.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    assert half.fx == pytest.approx(expected.fx, rel=0.005)
    assert half.cx == pytest.approx(expected.cx, abs=0.5)
    assert half.cy == pytest.approx(expected.cy, abs=0.5)
    with pytest.raises(InputError, match="aspect ratio"):
        Undistorter(stereo.left, size=(640, 360))


# --- andon calibrate ----------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "andon", "calibrate", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_stereo_json(tmp_path: Path, shared_data: Path, stereo: StereoCalibration) -> None:
    folder = shared_data / "opencv-stereo"
    out = tmp_path / "rig.yaml"
    result = _cli(
        "--pattern", "9x6", "--square", "0.025",
        "--left", str(folder / "left*.jpg"), "--right", str(folder / "right*.jpg"),
        "--out", str(out), "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert set(doc) >= {"rms", "cameras", "R", "T", "stereo_rms", "model", "image_size"}
    assert set(doc["cameras"]) == {"left", "right"}
    for side, cam in (("left", stereo.left), ("right", stereo.right)):
        c = doc["cameras"][side]
        np.testing.assert_allclose(c["K"], cam.K, rtol=1e-12)
        np.testing.assert_allclose(c["dist"], cam.dist, rtol=1e-12)
        assert c["rms"] == pytest.approx(cam.rms, rel=1e-12)
        assert len(c["views"]) == 10 and c["skipped"] == []
    np.testing.assert_allclose(doc["R"], stereo.R, rtol=1e-12)
    np.testing.assert_allclose(doc["T"], stereo.T, rtol=1e-12)
    assert doc["stereo_rms"] == pytest.approx(stereo.rms, rel=1e-12)
    # rms: over all views of both mono calibrations (equal corner counts per view).
    both = np.concatenate([stereo.left.per_view_errors, stereo.right.per_view_errors])
    assert doc["rms"] == pytest.approx(np.sqrt(np.mean(both**2)), rel=1e-12)
    assert doc["model"] == "pinhole" and doc["image_size"] == [640, 480]
    back = load_calibration(out)
    assert isinstance(back, StereoCalibration)
    np.testing.assert_allclose(back.T, stereo.T, atol=1e-9)


def test_cli_mono_fisheye_with_files_the_shell_expanded(
    tmp_path: Path, pair_files: tuple[list[Path], list[Path]]
) -> None:
    out = tmp_path / "left.yaml"
    files = [str(f) for f in pair_files[0]]
    result = _cli(
        "--pattern", "9x6", "--square", "0.025", "--left", *files, "--fisheye",
        "--out", str(out), "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    assert set(doc["cameras"]) == {"left"} and "R" not in doc and "stereo_rms" not in doc
    assert doc["model"] == "fisheye" and len(doc["cameras"]["left"]["dist"]) == 4
    assert doc["rms"] == doc["cameras"]["left"]["rms"] < 0.25
    cam = load_calibration(out)
    assert isinstance(cam, CameraCalibration) and cam.model == "fisheye"


def test_cli_human_output(tmp_path: Path, shared_data: Path) -> None:
    folder = shared_data / "opencv-stereo"
    result = _cli(
        "--pattern", "9x6", "--square", "0.025", "--left", str(folder / "left0*.jpg"),
        "--out", str(tmp_path / "c.yaml"),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("left: 9 views, rms 0.")
    assert (tmp_path / "c.yaml").is_file()


def test_cli_errors_exit_2_with_a_message(
    tmp_path: Path, pair_files: tuple[list[Path], list[Path]]
) -> None:
    base = ["--pattern", "9x6", "--square", "0.025", "--out", str(tmp_path / "x.yaml")]
    left = [str(f) for f in pair_files[0]]

    r = _cli(*base, "--left", str(tmp_path / "none*.png"))
    assert r.returncode == 2 and "--left: expected files matching" in r.stderr

    r = _cli(*base, "--left", *left, "--right", *[str(f) for f in pair_files[1][:9]])
    assert r.returncode == 2 and "got 10 left and 9 right" in r.stderr

    for name in ("a.png", "b.png", "c.png"):
        cv2.imwrite(str(tmp_path / name), np.full((48, 64), 90, np.uint8))
    r = _cli(*base, "--left", str(tmp_path / "*.png"))
    assert r.returncode == 2
    assert "in none of:" in r.stderr and "a.png" in r.stderr and "c.png" in r.stderr

    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    r = _cli(*base, "--left", str(tmp_path / "broken.jpg"))
    assert r.returncode == 2 and "broken.jpg: expected a readable image" in r.stderr

    r = _cli("--pattern", "9by6", "--square", "0.025", "--left", *left, "--out", "x.yaml")
    assert r.returncode == 2 and "expected COLSxROWS" in r.stderr
    assert not (tmp_path / "x.yaml").exists()
