"""Per-frame camera matrices of the views and the draws every path shares: geometry
uniforms and the exact emitter spheres (shell.glsl). Positions are relative to the frame
origin (the first view's camera), vertices relative to the scene anchor (DESIGN.md §3)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.geometry import box_corners, gl_projection
from andon.engine.gl.shaders import members
from andon.engine.lighting import Emitter, PointLight, SpotLight
from andon.engine.reference import View

AnyLight = PointLight | SpotLight | Emitter
Rect = tuple[int, int, int, int]


@dataclass(frozen=True)
class Camera:
    """One view's matrices for a frame (positions relative to the frame origin, metres)."""

    view: View
    origin: NDArray[np.float64]
    clip_from_origin: NDArray[np.float64]
    clip_from_anchor: NDArray[np.float64]
    anchor_rel: NDArray[np.float64]
    eye_rel: NDArray[np.float64]
    forward: NDArray[np.float64]
    near: float
    far: float
    # the matrices as the shaders take them (float32, column-major), made once per frame
    # rather than once per draw
    clip_from_anchor_f32: bytes
    clip_from_origin_f32: bytes


def _gl_matrix(m: NDArray[np.float64]) -> bytes:
    return m.T.astype(np.float32).tobytes()


# the near plane is never set further than this (m): 24-bit depth then resolves 0.03 mm at
# 5 m, against 15 mm with a fixed 0.1 mm near plane
NEAR_MAX = 0.05


@dataclass(frozen=True)
class TriangleBounds:
    """What bounds each triangle's distance from below (world metres): its bounding sphere
    (centres, radii) and its plane (unit normals, offsets n·x)."""

    centres: NDArray[np.float64]
    radii: NDArray[np.float64]
    normals: NDArray[np.float64]
    offsets: NDArray[np.float64]

    @staticmethod
    def of(corners: NDArray[np.float64]) -> TriangleBounds:
        """Bounds of triangles given as (m, 3, 3) world corners."""
        c = corners.mean(axis=1)
        r = np.linalg.norm(corners - c[:, None], axis=2).max(axis=1)
        n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 0, n / np.maximum(length, 1e-300), 0.0)  # no plane: sphere only
        return TriangleBounds(c, r, n, np.einsum("ij,ij->i", n, corners[:, 0]))

    def min_distance(self, p: NDArray[np.float64]) -> float:
        """A lower bound of the distance from `p` to the nearest triangle (m)."""
        plane = np.abs(self.normals @ p - self.offsets)
        sphere = np.linalg.norm(self.centres - p, axis=1) - self.radii
        return float(np.maximum(plane, sphere).min(initial=np.inf))


def depth_range(
    bbox: tuple[NDArray[np.float64], NDArray[np.float64]],
    views: Sequence[View],
    bounds: TriangleBounds | None = None,
    spheres: Sequence[tuple[NDArray[np.float64], float]] = (),
) -> tuple[float, float]:
    """Near and far planes (m) that hold the whole scene `bbox` for every view. With the
    scene's triangle `bounds` (and the emitter shells, `spheres` of centre and radius),
    the near plane is as far as it can be without clipping anything inside a view's field
    (up to NEAR_MAX), for depth precision."""
    corners = box_corners(*bbox)
    far = max(float(np.linalg.norm(corners - v.pose.position, axis=1).max()) for v in views)
    far = far * 1.05 + 1.0
    floor = max(far * 1e-6, 1e-4)
    if bounds is None:
        return floor, far
    near = NEAR_MAX
    for v in views:
        intr = v.intrinsics
        # a point at distance d inside the field of view is at depth ≥ d · cos(corner angle)
        half = np.hypot(
            max(intr.cx, intr.width - intr.cx) / intr.fx,
            max(intr.cy, intr.height - intr.cy) / intr.fy,
        )
        cos_corner = 1.0 / math.sqrt(1.0 + half * half)
        eye = np.asarray(v.pose.position, dtype=np.float64)
        d = bounds.min_distance(eye)
        for centre, radius in spheres:
            d = min(d, float(np.linalg.norm(eye - centre)) - radius)
        near = min(near, 0.5 * d * cos_corner)
    return max(near, floor), far


def frustum_corners(cam: Camera) -> NDArray[np.float64]:
    """(8, 3) world corners of a camera's view frustum, from the eye (near plane) to the
    far plane: every point the view can see lies in their convex hull."""
    intr, pose = cam.view.intrinsics, cam.view.pose
    eye = np.asarray(pose.position, dtype=np.float64)
    u = (np.array([0.0, 0.0, intr.width, intr.width]) - intr.cx) / intr.fx
    v = (np.array([0.0, intr.height, 0.0, intr.height]) - intr.cy) / intr.fy
    rays = np.column_stack([u, v, np.ones(4)]) @ pose.rotation.T  # (4, 3) world directions
    depth = np.array([cam.near, cam.far])
    return (eye + rays[:, None, :] * depth[None, :, None]).reshape(8, 3)


def frame_cameras(
    views: Sequence[View],
    origin: NDArray[np.float64],
    anchor: NDArray[np.float64],
    bbox: tuple[NDArray[np.float64], NDArray[np.float64]],
    bounds: TriangleBounds | None = None,
    spheres: Sequence[tuple[NDArray[np.float64], float]] = (),
) -> list[Camera]:
    """Each view's matrices for a frame whose origin is `origin` (world, m); `bounds`
    and `spheres` (the scene's triangles, the shells) let the near plane move out for
    depth precision (`depth_range`)."""
    anchor_rel = anchor - origin
    near, far = depth_range(bbox, views, bounds, spheres)
    translate = np.eye(4)
    translate[:3, 3] = anchor_rel
    out = []
    for v in views:
        eye_rel = np.asarray(v.pose.position, dtype=np.float64) - origin
        r = v.pose.rotation
        view = np.eye(4)
        view[:3, :3] = r.T
        view[:3, 3] = -r.T @ eye_rel
        clip_from_origin = gl_projection(v.intrinsics, near, far) @ view
        clip_from_anchor = clip_from_origin @ translate
        out.append(
            Camera(
                view=v,
                origin=origin,
                clip_from_origin=clip_from_origin,
                clip_from_anchor=clip_from_anchor,
                anchor_rel=anchor_rel,
                eye_rel=eye_rel,
                forward=r[:, 2],
                near=near,
                far=far,
                clip_from_anchor_f32=_gl_matrix(clip_from_anchor),
                clip_from_origin_f32=_gl_matrix(clip_from_origin),
            )
        )
    return out


def geometry_uniforms(prog: Any, cam: Camera) -> None:
    """The clip transform of anchor-relative vertices (and the anchor's offset, if used)."""
    prog["u_clip_from_anchor"].write(cam.clip_from_anchor_f32)
    if "u_anchor_to_origin" in members(prog):
        prog["u_anchor_to_origin"].value = tuple(cam.anchor_rel.astype(np.float32))


def draw_shells(
    prog: Any,
    vao: Any,
    cam: Camera,
    slot_lights: Sequence[AnyLight],
    material_index: Callable[[str], int],
    mesh_draw: Callable[[str], tuple[Any, Any]] | None = None,
) -> None:
    """Draw the shell of every emitter among `slot_lights` (its slot is its index): the
    sphere through `prog` and `vao` (shell.glsl), a shell mesh through the program and
    vertex array `mesh_draw(relpath)` gives (its MESH variant)."""
    for slot, light in enumerate(slot_lights):
        if not isinstance(light, Emitter):
            continue
        p, v = (prog, vao) if light.shell_mesh is None else _need(mesh_draw)(light.shell_mesh)
        centre = np.asarray(light.position, dtype=np.float64) - cam.origin
        p["u_sphere"].value = (*centre.astype(np.float32), light.shell_radius)
        p["u_clip_from_origin"].write(cam.clip_from_origin_f32)
        names = members(p)
        if "u_eye" in names:  # the sphere's ray cast
            p["u_eye"].value = tuple(cam.eye_rel.astype(np.float32))
            p["u_forward"].value = tuple(cam.forward.astype(np.float32))
            p["u_depth"].value = (cam.near, cam.far)
        if "u_material" in names:
            p["u_material"].value = float(material_index(light.shell_material))
            p["u_slot"].value = float(slot)
        v.render()


def _need(mesh_draw: Callable[[str], tuple[Any, Any]] | None) -> Callable[[str], tuple[Any, Any]]:
    if mesh_draw is None:
        raise RuntimeError("a shell mesh to draw, but no program for shell meshes")
    return mesh_draw


def shell_rect(
    cam: Camera,
    slot_lights: Sequence[AnyLight],
    box_of: Callable[[Emitter], tuple[NDArray[np.float64], NDArray[np.float64]]] | None = None,
) -> Rect | None:
    """Pixel rectangle (x0, y0, x1, y1, exclusive ends, within the eye) that holds every
    shell pixel of this view, or None when no shell is in view: the projected corners of
    each shell's box grown by 1 % of its size — `box_of(light)`, its (lo, hi) about the light
    at unit scale, by default the cube that encloses the sphere —; the whole eye when a shell
    reaches behind the camera. Framebuffer rows are image rows (geometry.gl_projection)."""
    intr = cam.view.intrinsics
    w, h = intr.width, intr.height
    box: list[float] | None = None
    for light in slot_lights:
        if not isinstance(light, Emitter):
            continue
        centre = np.asarray(light.position, dtype=np.float64)
        lo, hi = box_of(light) if box_of is not None else (-np.ones(3), np.ones(3))
        pad = 0.01 * max(float(np.abs(lo).max()), float(np.abs(hi).max()))
        r = light.shell_radius
        corners = box_corners(centre + r * (lo - pad), centre + r * (hi + pad))
        c = cam.view.pose.to_camera(corners)
        if (c[:, 2] <= 1e-9).any():
            if (c[:, 2] <= 0).all():
                continue
            return (0, 0, w, h)
        u = intr.fx * c[:, 0] / c[:, 2] + intr.cx
        v = intr.fy * c[:, 1] / c[:, 2] + intr.cy
        x0, x1 = float(u.min()) - 1.0, float(u.max()) + 2.0
        y0, y1 = float(v.min()) - 1.0, float(v.max()) + 2.0
        if x1 < 0 or y1 < 0 or x0 > w or y0 > h:
            continue
        box = (
            [x0, y0, x1, y1]
            if box is None
            else [min(box[0], x0), min(box[1], y0), max(box[2], x1), max(box[3], y1)]
        )
    if box is None:
        return None
    x0, y0 = max(0, math.floor(box[0])), max(0, math.floor(box[1]))
    x1, y1 = min(w, math.ceil(box[2])), min(h, math.ceil(box[3]))
    if x1 <= x0 or y1 <= y0:
        return None
    return (x0, y0, x1, y1)


def grow_rect(rect: Rect, by: int, x_offset: int, w: int, h: int, align: int) -> Rect:
    """`rect` (x0, y0, x1, y1 within one eye of w × h) grown by `by` pixels, clamped to the
    eye, aligned outwards to multiples of `align`, as (x, y, width, height) in the
    side-by-side frame whose eye starts at `x_offset`."""
    x0 = max(0, (rect[0] - by) // align * align)
    y0 = max(0, (rect[1] - by) // align * align)
    x1 = min(w, -(-(rect[2] + by) // align) * align)
    y1 = min(h, -(-(rect[3] + by) // align) * align)
    return (x_offset + x0, y0, x1 - x0, y1 - y0)
