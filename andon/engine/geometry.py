"""Poses, rotations, camera intrinsics and the OpenCV → OpenGL projection.

Conventions (DESIGN.md §3): world frame right-handed, Z up, metres. Camera frame as OpenCV:
x right, y down, z forward. A pose is the camera-to-world rigid transform: position (3,) and
unit quaternion [w, x, y, z]. Angles are degrees at interfaces and radians inside.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from andon.engine.errors import InputError

# A quaternion whose norm is further than this from 1 is rejected rather than renormalised:
# such drift means a bug or a corrupt record upstream, not rounding (DESIGN.md §3).
QUATERNION_NORM_TOLERANCE = 1e-3

F64 = NDArray[np.float64]


# The largest coordinate (m) a position may have: a thousand times the 10 km of the far
# scene DESIGN.md §4 holds to. Camera-relative float32 keeps about 1 m there; far beyond,
# float32 overflows (past 3.4e38) and every pixel a light or a view touches turns NaN.
COORD_MAX = 1e7


def _finite_vector(value: ArrayLike, n: int, what: str) -> F64:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise InputError(f"expected {n} numbers, got shape {arr.shape}", what)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"expected finite numbers, got {arr.tolist()}", what)
    return arr


def normalize_quaternion(q: ArrayLike, what: str = "quaternion") -> F64:
    """Return the unit quaternion [w, x, y, z] for `q`.

    Raises InputError if `q` is not finite or its norm is off 1 by more than
    QUATERNION_NORM_TOLERANCE; smaller drift is renormalised. The sign is made canonical
    (w ≥ 0) so that equal rotations compare equal.
    """
    arr = _finite_vector(q, 4, what)
    norm = float(np.linalg.norm(arr))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise InputError(
            f"expected a unit quaternion [w, x, y, z] (|q| within {QUATERNION_NORM_TOLERANCE} "
            f"of 1), got |q| = {norm:.6g}",
            what,
        )
    arr = arr / norm
    return -arr if arr[0] < 0 else arr


def quaternion_to_matrix(q: ArrayLike) -> F64:
    """(3, 3) rotation matrix of the unit quaternion [w, x, y, z] (renormalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(r: ArrayLike) -> F64:
    """Unit quaternion [w, x, y, z] (w ≥ 0) of a (3, 3) rotation matrix.

    Uses the largest-diagonal branch (Shepperd's method) so that it stays accurate for
    rotations near 180°, where the trace form divides by a vanishing number.
    """
    m = np.asarray(r, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    diag = (trace, m[0, 0], m[1, 1], m[2, 2])
    k = int(np.argmax(diag))
    # Each branch divides by s = 2·sqrt(1 + largest of diag terms) ≥ 1 for a rotation matrix,
    # so the division is bounded.
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(max(1.0 - m[0, 0] + m[1, 1] - m[2, 2], 0.0))
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 - m[0, 0] - m[1, 1] + m[2, 2], 0.0))
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    arr = np.array(q)
    arr /= np.linalg.norm(arr)
    return -arr if arr[0] < 0 else arr


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> F64:
    """Hamilton product a·b of quaternions [w, x, y, z] (rotation b first, then a)."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quaternion_from_axis_angle(axis: ArrayLike, angle_deg: float) -> F64:
    """Unit quaternion rotating by `angle_deg` degrees about `axis` (any non-zero length)."""
    a = _finite_vector(axis, 3, "axis")
    n = float(np.linalg.norm(a))
    if n == 0.0:
        raise InputError("expected a non-zero rotation axis, got [0, 0, 0]", "axis")
    half = math.radians(angle_deg) / 2.0
    return np.concatenate([[math.cos(half)], math.sin(half) * a / n])


def quaternion_from_euler_zyx(azimuth_deg: float, elevation_deg: float, roll_deg: float) -> F64:
    """Unit quaternion of intrinsic Z-Y-X Euler angles in degrees (azimuth about Z, then
    elevation about the new Y, then roll about the new X), the order trackers such as the
    Polhemus Fastrak report. Well defined at elevation ±90° (gimbal lock), where azimuth
    and roll act about the same axis.
    """
    qz = quaternion_from_axis_angle([0, 0, 1], azimuth_deg)
    qy = quaternion_from_axis_angle([0, 1, 0], elevation_deg)
    qx = quaternion_from_axis_angle([1, 0, 0], roll_deg)
    return normalize_quaternion(quaternion_multiply(quaternion_multiply(qz, qy), qx))


@dataclass(frozen=True)
class Pose:
    """A camera-to-world (or object-to-world) rigid transform.

    position : (3,) float64, metres, world frame.
    quaternion : (4,) float64, unit, [w, x, y, z], w ≥ 0; rotates camera-frame vectors into
        the world frame.
    """

    position: F64
    quaternion: F64

    @classmethod
    def from_values(cls, position: ArrayLike, quaternion: ArrayLike, what: str = "pose") -> Pose:
        """Validate and build a pose (finite position, unit quaternion within tolerance)."""
        p = _finite_vector(position, 3, f"{what}.position")
        if np.abs(p).max() > COORD_MAX:
            raise InputError(
                f"expected coordinates within ±{COORD_MAX:g} m, got {p.tolist()}",
                f"{what}.position",
            )
        q = normalize_quaternion(quaternion, f"{what}.quaternion")
        p.setflags(write=False)
        q.setflags(write=False)
        return cls(p, q)

    @classmethod
    def from_matrix(cls, matrix: ArrayLike) -> Pose:
        """Pose of a (4, 4) world-from-camera rigid matrix."""
        m = np.asarray(matrix, dtype=np.float64)
        return cls.from_values(m[:3, 3], matrix_to_quaternion(m[:3, :3]))

    @property
    def rotation(self) -> F64:
        """(3, 3) world-from-camera rotation."""
        return quaternion_to_matrix(self.quaternion)

    def matrix(self) -> F64:
        """(4, 4) float64 world-from-camera transform."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.position
        return m

    def inverse_matrix(self) -> F64:
        """(4, 4) float64 camera-from-world transform (the view matrix, OpenCV axes)."""
        r = self.rotation
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ self.position
        return m

    def to_camera(self, points_world: ArrayLike) -> F64:
        """Points (..., 3) in the world frame → (..., 3) in this camera's frame.

        The position is subtracted before rotating, so a scene far from the origin keeps its
        precision relative to the camera (DESIGN.md §3).
        """
        p = np.asarray(points_world, dtype=np.float64) - self.position
        return p @ self.rotation

    def to_world(self, points_camera: ArrayLike) -> F64:
        """Points (..., 3) in this camera's frame → (..., 3) in the world frame."""
        return np.asarray(points_camera, dtype=np.float64) @ self.rotation.T + self.position


def look_at(position: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Pose:
    """Camera pose at `position` whose optical axis (+z) points at `target`, with image-up
    (−y) as close to `up` as possible."""
    p = _finite_vector(position, 3, "position")
    forward = _finite_vector(target, 3, "target") - p
    n = np.linalg.norm(forward)
    if n == 0.0:
        raise InputError("camera position and target coincide", "look_at")
    z = forward / n
    x = np.cross(z, _finite_vector(up, 3, "up"))
    if np.linalg.norm(x) < 1e-9:
        raise InputError("viewing direction is parallel to the up vector", "look_at")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose.from_values(p, matrix_to_quaternion(np.column_stack([x, y, z])))


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an undistorted image, OpenCV convention.

    fx, fy, cx, cy in pixels, (0, 0) = centre of the top-left pixel; width, height in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise InputError(f"expected a finite number, got {v}", f"intrinsics.{name}")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(
                f"expected positive focal lengths, got fx={self.fx}, fy={self.fy}", "intrinsics"
            )
        if self.width <= 0 or self.height <= 0:
            raise InputError(
                f"expected a positive image size, got {self.width}x{self.height}", "intrinsics"
            )

    @property
    def matrix(self) -> F64:
        """(3, 3) camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def pixel_rays(self) -> F64:
        """(height, width, 3) float64 camera-frame ray directions (z = 1) through the pixel
        centres."""
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        uu, vv = np.meshgrid(u, v)
        return np.stack(
            [(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, np.ones_like(uu)], axis=-1
        )

    def project(self, points_camera: ArrayLike) -> F64:
        """Camera-frame points (..., 3), z > 0 → pixel coordinates (..., 2) [u, v]."""
        p = np.asarray(points_camera, dtype=np.float64)
        z = p[..., 2]
        return np.stack([self.fx * p[..., 0] / z + self.cx, self.fy * p[..., 1] / z + self.cy], -1)

    def scaled(self, factor: float) -> Intrinsics:
        """The same camera at `factor` times the resolution (pixel centres kept aligned)."""
        w = max(1, round(self.width * factor))
        h = max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, w, h
        )

    def pixels_per_degree(self) -> float:
        """Pixels per degree of visual angle at the image centre (mean of both axes)."""
        return 0.5 * (self.fx + self.fy) * math.tan(math.radians(1.0))


def gl_projection(intrinsics: Intrinsics, near: float, far: float) -> F64:
    """(4, 4) float64 OpenGL projection that takes OpenCV camera-frame points (x right,
    y down, z forward, metres) straight to clip space.

    Framebuffer row 0 is the image's top row (so a read-back needs no flip), pixel (u, v)'s
    centre lands on window coordinate (u + 0.5, v + 0.5), and depth z = near ↦ −1,
    z = far ↦ +1 in NDC. Because y is not flipped, triangle winding in window space is the
    mirror of GL's usual one: cull with that in mind. Requires 0 < near < far.
    """
    if not (0.0 < near < far) or not math.isfinite(far):
        raise InputError(f"expected 0 < near < far, got near={near}, far={far}", "gl_projection")
    w, h = float(intrinsics.width), float(intrinsics.height)
    return np.array(
        [
            [2.0 * intrinsics.fx / w, 0.0, 2.0 * (intrinsics.cx + 0.5) / w - 1.0, 0.0],
            [0.0, 2.0 * intrinsics.fy / h, 2.0 * (intrinsics.cy + 0.5) / h - 1.0, 0.0],
            [0.0, 0.0, (far + near) / (far - near), -2.0 * far * near / (far - near)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def ndc_to_pixel(ndc_xy: ArrayLike, intrinsics: Intrinsics) -> F64:
    """NDC (..., 2) → pixel coordinates (..., 2) [u, v] with (0, 0) the top-left centre."""
    n = np.asarray(ndc_xy, dtype=np.float64)
    return np.stack(
        [
            (n[..., 0] + 1.0) * 0.5 * intrinsics.width - 0.5,
            (n[..., 1] + 1.0) * 0.5 * intrinsics.height - 0.5,
        ],
        axis=-1,
    )


def box_corners(lo: ArrayLike, hi: ArrayLike) -> F64:
    """(8, 3) float64 corners of the axis-aligned box [lo, hi]."""
    a, b = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return np.array([[x, y, z] for x in (a[0], b[0]) for y in (a[1], b[1]) for z in (a[2], b[2])])


def photometric_frame(axis: ArrayLike, roll_deg: float = 0.0) -> F64:
    """(3, 3) basis of a light whose photometric axis (θ = 0) is `axis`: columns are the
    world directions of ψ = 0 (x), ψ = 90° (y) and θ = 0 (z = axis).

    A direction d in the world has light coordinates `basis.T @ d`, so θ = acos(d_z) and
    ψ = atan2(d_y, d_x). ψ = 0 points along world +X projected off the axis (world +Y when
    the axis is within 2.6° of ±X), and ψ grows counter-clockwise seen from behind the
    light, looking along the axis' opposite: for a downlight (axis −Z) seen from above, from
    +X toward +Y, the IES type C convention (y = x × z; the basis is left-handed).
    `roll_deg` turns ψ = 0 about the axis by that many degrees (counter-clockwise in the same
    sense), to aim a luminaire that is not round.
    """
    if isinstance(axis, tuple):
        try:
            key = (tuple(float(a) for a in axis), float(roll_deg))
        except (TypeError, ValueError):
            key = None
        if key is not None:
            # lights carry their aim as tuples and the engine asks for it several times a
            # frame: the frame of each aim is worked out once (and copied out)
            return _cached_frame(*key).copy()
    return _frame(axis, roll_deg)


@functools.lru_cache(maxsize=256)
def _cached_frame(axis: tuple[float, ...], roll_deg: float) -> F64:
    return _frame(axis, roll_deg)


def _frame(axis: ArrayLike, roll_deg: float) -> F64:
    z = _finite_vector(axis, 3, "axis")
    n = float(np.linalg.norm(z))
    if n == 0.0:
        raise InputError("expected a non-zero light axis", "direction")
    z = z / n
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.999 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(x, z)
    if roll_deg:
        c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
        x, y = c * x + s * y, c * y - s * x
    return np.column_stack([x, y, z])


def slerp(q0: ArrayLike, q1: ArrayLike, w: float) -> F64:
    """Spherical interpolation of unit quaternions [w, x, y, z], w ∈ [0, 1], shortest arc."""
    a = np.asarray(q0, dtype=np.float64)
    b = np.asarray(q1, dtype=np.float64)
    dot = float(a @ b)
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:  # nearly equal: the sine below would vanish; lerp is exact to 1e-7
        out = a + w * (b - a)
    else:
        theta = math.acos(dot)
        out = (math.sin((1 - w) * theta) * a + math.sin(w * theta) * b) / math.sin(theta)
    out /= np.linalg.norm(out)
    return -out if out[0] < 0 else out
