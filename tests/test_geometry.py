"""Poses, rotations and the OpenCV → GL projection, held to cv2.projectPoints."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from andon.engine.errors import InputError
from andon.engine.geometry import (
    Intrinsics,
    Pose,
    gl_projection,
    look_at,
    matrix_to_quaternion,
    ndc_to_pixel,
    normalize_quaternion,
    quaternion_from_euler_zyx,
    quaternion_to_matrix,
)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_to_matrix(q / np.linalg.norm(q))


def test_gl_projection_matches_cv2_project_points_within_0_1_px() -> None:
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(50):
        width, height = int(rng.integers(64, 2000)), int(rng.integers(64, 1500))
        intr = Intrinsics(
            fx=float(rng.uniform(200, 2000)),
            fy=float(rng.uniform(200, 2000)),
            # principal points well off centre
            cx=float(rng.uniform(0.2, 0.8) * width),
            cy=float(rng.uniform(0.2, 0.8) * height),
            width=width,
            height=height,
        )
        pose = Pose.from_matrix(_pose_matrix(rng))
        pts_cam = np.column_stack(
            [rng.uniform(-2, 2, 200), rng.uniform(-2, 2, 200), rng.uniform(0.2, 20, 200)]
        )
        pts_world = pose.to_world(pts_cam)
        view = pose.inverse_matrix()
        rvec, _ = cv2.Rodrigues(view[:3, :3])
        expected, _ = cv2.projectPoints(pts_world, rvec, view[:3, 3], intr.matrix, None)
        proj = gl_projection(intr, 0.1, 50.0)
        clip = np.column_stack([pose.to_camera(pts_world), np.ones(len(pts_world))]) @ proj.T
        got = ndc_to_pixel(clip[:, :2] / clip[:, 3:4], intr)
        worst = max(worst, float(np.abs(got - expected[:, 0, :]).max()))
    assert worst < 0.1


def _pose_matrix(rng: np.random.Generator) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = _random_rotation(rng)
    m[:3, 3] = rng.uniform(-5, 5, 3)
    return m


def test_projection_depth_maps_near_and_far_to_ndc_bounds() -> None:
    intr = Intrinsics(500, 500, 320, 240, 640, 480)
    proj = gl_projection(intr, 0.05, 80.0)
    for z, expected in ((0.05, -1.0), (80.0, 1.0)):
        clip = proj @ np.array([0.1, -0.2, z, 1.0])
        assert clip[2] / clip[3] == pytest.approx(expected, abs=1e-12)


def test_pixel_centres_land_on_half_integer_window_coordinates() -> None:
    intr = Intrinsics(400, 420, 10.0, 7.0, 32, 24)
    proj = gl_projection(intr, 0.1, 10.0)
    # the principal point pixel (10, 7) sits at window x = 10.5, y = 7.5 (row 0 at the top)
    clip = proj @ np.array([0.0, 0.0, 2.0, 1.0])
    ndc = clip[:2] / clip[3]
    window = (ndc + 1.0) * 0.5 * np.array([32, 24])
    np.testing.assert_allclose(window, [10.5, 7.5], atol=1e-12)


def test_projection_rejects_bad_planes() -> None:
    intr = Intrinsics(500, 500, 320, 240, 640, 480)
    with pytest.raises(InputError, match="near"):
        gl_projection(intr, 0.0, 10.0)
    with pytest.raises(InputError, match="near"):
        gl_projection(intr, 5.0, 1.0)


def test_quaternion_matrix_round_trip_including_half_turns() -> None:
    rng = np.random.default_rng(3)
    rotations = [_random_rotation(rng) for _ in range(200)]
    # 180° turns about each axis: the trace form of the conversion would divide by ~0 here
    rotations += [
        np.diag([1.0, -1.0, -1.0]),
        np.diag([-1.0, 1.0, -1.0]),
        np.diag([-1.0, -1.0, 1.0]),
    ]
    for r in rotations:
        q = matrix_to_quaternion(r)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(quaternion_to_matrix(q), r, atol=1e-12)


def test_unnormalised_quaternion_renormalised_within_tolerance_rejected_beyond() -> None:
    q = normalize_quaternion([1.0005, 0.0, 0.0, 0.0])
    assert q.tolist() == [1.0, 0.0, 0.0, 0.0]
    with pytest.raises(InputError, match=r"\|q\| = 1.01"):
        normalize_quaternion([1.01, 0.0, 0.0, 0.0], "frame.views[0].pose.quaternion")
    with pytest.raises(InputError, match="finite"):
        Pose.from_values([0.0, float("nan"), 0.0], [1, 0, 0, 0])
    with pytest.raises(InputError, match="4 numbers"):
        normalize_quaternion([1.0, 0.0, 0.0])


def test_euler_zyx_matches_composed_matrices_through_gimbal_lock() -> None:
    def rz(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    def ry(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def rx(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    for az, el, roll in [(30, 20, -10), (170, 89.999, 45), (-60, 90, 30), (10, -90, -80)]:
        q = quaternion_from_euler_zyx(az, el, roll)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        expected = rz(np.radians(az)) @ ry(np.radians(el)) @ rx(np.radians(roll))
        np.testing.assert_allclose(quaternion_to_matrix(q), expected, atol=1e-12)


def test_camera_relative_transform_keeps_precision_10_km_from_origin() -> None:
    offset = np.array([10_000.0, -10_000.0, 50.0])
    pose = look_at(offset + [0.0, -2.0, 1.5], offset + [0.0, 0.0, 1.0])
    target = offset + np.array([0.001, 0.0, 1.0])
    cam = pose.to_camera(target).astype(np.float32)
    # float32 camera-relative coordinates keep the 1 mm offset to far better than 1 µm
    exact = pose.to_camera(target)
    assert np.abs(cam - exact).max() < 1e-6
    np.testing.assert_allclose(pose.to_world(exact), target, atol=1e-9)


def test_look_at_points_optical_axis_at_target_with_image_up_along_world_up() -> None:
    pose = look_at([1.0, 2.0, 1.5], [1.0, 5.0, 1.5])
    r = pose.rotation
    np.testing.assert_allclose(r[:, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)  # image y (down) = −Z
    with pytest.raises(InputError, match="parallel"):
        look_at([0, 0, 0], [0, 0, 5])


def test_light_frame_of_a_tuple_aim_is_computed_once_and_never_shared() -> None:
    from andon.engine.geometry import photometric_frame

    aim = (0.3, -0.2, -0.9)
    first = photometric_frame(aim, 15.0)
    exact = photometric_frame(np.array(aim), 15.0)  # arrays take the uncached path
    np.testing.assert_array_equal(first, exact)
    np.testing.assert_allclose(first.T @ first, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(first[:, 2], np.array(aim) / np.linalg.norm(aim), atol=1e-12)
    first[:] = 0.0  # a caller's change stays its own
    np.testing.assert_array_equal(photometric_frame(aim, 15.0), exact)
    for bad in ((0.0, 0.0, 0.0), (float("nan"), 0.0, 1.0)):
        with pytest.raises(InputError):
            photometric_frame(bad)
