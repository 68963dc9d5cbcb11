"""The seed's view-image path: irradiance pictures from known views, re-projected into the
lightmap.

The paper rendered images of the baked light from several views and projected them back
onto the surface model. `project_views` does that for every lightmap texel sample:

1. each view's camera projects the texel's point into its image; the texel counts for that
   view when it faces the camera, lies inside the image (and between Radiance's fore and
   aft clipping planes), and a ray from the camera to it hits nothing closer (the depth test
   against the surface model, the CG objects and the light's own mesh, by Embree);
2. its value is the bilinear sample of the four pixels around its projection, using only
   the pixels whose own surface point (ray-cast once per view) lies on the texel's surface —
   so a texel beside a silhouette does not pick up the object in front of it;
3. views that see a texel are averaged with weight cos θ / (pixel footprint)², the density of
   pixels on the surface there: the views that see it closest and most squarely count most;
4. texels no view sees are reported (`ViewProjection.seen`), not invented.

Inputs (`ViewImage`):

- Radiance pictures rendered with `rpict -i` (irradiance at the surface each pixel sees,
  W/m² per channel): `read_radiance_picture` takes the view from the header's `VIEW=` lines,
  the size and orientation from its resolution string, and the pixels through Radiance's
  `pvalue -o` (exposure undone); lux = 179 × value. Perspective (`-vtv`) and parallel
  (`-vtl`) views.
- any float image of illuminance with an OpenCV pinhole camera (`pinhole_view`, or a JSON
  side file read by `load_view_image`).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from andon.engine.bake.radiance import RADIANCE_EFFICACY, RadianceError, run_radiance
from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics, Pose
from andon.engine.raycast import RayCaster

F64 = NDArray[np.float64]

VIEW_IMAGE_FORMAT = "andon.view-image/1"
# A neighbour pixel is on the texel's surface when its hit point is within this many pixel
# footprints of the texel's plane and its normal within ~25° of the texel's.
PLANE_TOLERANCE_PIXELS = 2.0
NORMAL_COSINE = 0.9
MIN_FACING = 0.02  # cos θ below which a view sees a texel too obliquely to use


class Camera(Protocol):
    """What `project_views` needs of a view's camera (world frame, metres)."""

    def pixel_rays(self, width: int, height: int) -> tuple[F64, F64]:
        """Origins and unit directions (height, width, 3) through the pixel centres, row 0
        at the top of the image."""
        ...

    def project(self, points: F64, width: int, height: int) -> tuple[F64, F64, F64]:
        """Pixel coordinates (k, 2) [column, row from the top, (0, 0) = centre of the
        top-left pixel], the ray origin (k, 3) that sees each point, and the pixel
        footprint (k,) in metres at the point (NaN where the point is behind the camera
        or outside the clipping planes)."""
        ...


@dataclass(frozen=True)
class RadianceView:
    """A Radiance view: type `v` (perspective) or `l` (parallel), as in `-vt`.

    vp : view point (m). vd : unit view direction. vu : up vector. vh, vv : full horizontal
    and vertical angles (degrees; metres for parallel views). vo, va : fore and aft clipping
    distances (m, 0 = none). vs, vl : view shift and lift (fractions of the image).
    """

    type: Literal["v", "l"] = "v"
    vp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vd: tuple[float, float, float] = (0.0, 1.0, 0.0)
    vu: tuple[float, float, float] = (0.0, 0.0, 1.0)
    vh: float = 45.0
    vv: float = 45.0
    vo: float = 0.0
    va: float = 0.0
    vs: float = 0.0
    vl: float = 0.0

    def _frame(self) -> tuple[F64, F64, F64, float, float]:
        d = np.asarray(self.vd, dtype=np.float64)
        d = d / np.linalg.norm(d)
        h = np.cross(d, np.asarray(self.vu, dtype=np.float64))
        if np.linalg.norm(h) < 1e-9:
            raise InputError("view up vector is parallel to the view direction", "VIEW")
        h /= np.linalg.norm(h)
        v = np.cross(h, d)
        if self.type == "v":
            hn, vn = (
                2.0 * math.tan(math.radians(self.vh) / 2),
                2.0 * math.tan(math.radians(self.vv) / 2),
            )
        else:
            hn, vn = float(self.vh), float(self.vv)
        return d, h, v, hn, vn

    def options(self) -> str:
        """The view as Radiance options."""
        f = " ".join
        return (
            f"-vt{self.type} -vp {f(f'{x:.10g}' for x in self.vp)} "
            f"-vd {f(f'{x:.10g}' for x in self.vd)} -vu {f(f'{x:.10g}' for x in self.vu)} "
            f"-vh {self.vh:.10g} -vv {self.vv:.10g} -vo {self.vo:.10g} -va {self.va:.10g} "
            f"-vs {self.vs:.10g} -vl {self.vl:.10g}"
        )

    def pixel_rays(self, width: int, height: int) -> tuple[F64, F64]:
        d, h, v, hn, vn = self._frame()
        x = (np.arange(width) + 0.5) / width + self.vs - 0.5
        y = (np.arange(height)[::-1] + 0.5) / height + self.vl - 0.5  # row 0 = top
        xx, yy = np.meshgrid(x, y)
        vp = np.asarray(self.vp, dtype=np.float64)
        if self.type == "v":
            raw = d + xx[..., None] * hn * h + yy[..., None] * vn * v
            origins = vp + self.vo * raw  # the fore clipping plane, as Radiance's viewray
            dirs = raw / np.linalg.norm(raw, axis=-1, keepdims=True)
        else:
            dirs = np.broadcast_to(d, (height, width, 3)).copy()
            origins = vp + xx[..., None] * hn * h + yy[..., None] * vn * v + self.vo * d
        return origins, dirs

    def project(self, points: F64, width: int, height: int) -> tuple[F64, F64, F64]:
        d, h, v, hn, vn = self._frame()
        vp = np.asarray(self.vp, dtype=np.float64)
        q = np.asarray(points, dtype=np.float64) - vp
        z = q @ d
        if self.type == "v":
            zs = np.where(z > 0, z, 1.0)
            x = (q @ h) / (zs * hn)
            y = (q @ v) / (zs * vn)
            dist = np.linalg.norm(q, axis=1)
            unit = q / np.where(dist > 0, dist, 1.0)[:, None]
            # rays start on the fore clipping plane (the view point when vo = 0)
            cos = np.where(z > 0, z / np.where(dist > 0, dist, 1.0), 1.0)
            origins = vp + unit * (self.vo / cos)[:, None]
            footprint = dist * hn / width  # ≈ metres per pixel across the ray
            front = z > 0
        else:
            x = (q @ h) / hn
            y = (q @ v) / vn
            origins = vp + np.outer(q @ h, h) + np.outer(q @ v, v) + self.vo * d
            dist = z
            footprint = np.full(len(q), hn / width)
            front = np.ones(len(q), dtype=bool)
        front &= z > self.vo  # clipping planes lie across the view direction
        if self.va > 0:
            front &= z < self.va
        col = (x + 0.5 - self.vs) * width - 0.5
        row = height - 1 - ((y + 0.5 - self.vl) * height - 0.5)
        pix = np.stack([col, row], axis=-1)
        pix[~front] = np.nan
        return pix, origins, np.where(front, footprint, np.nan)


_VIEW_OPTION = re.compile(r"^-v([tpduhvoasl])(.*)$")


def parse_view(text: str, base: RadianceView | None = None) -> RadianceView:
    """Apply Radiance view options (`-vtv -vp x y z -vd ... -vh 60 ...`, as on a `VIEW=`
    line) over `base` (default: Radiance's default view)."""
    fields = dict((base or RadianceView()).__dict__)
    words = shlex.split(text)
    i = 0
    vectors = {"p": "vp", "d": "vd", "u": "vu"}
    scalars = {"h": "vh", "v": "vv", "o": "vo", "a": "va", "s": "vs", "l": "vl"}
    try:
        while i < len(words):
            m = _VIEW_OPTION.match(words[i])
            if m is None:
                i += 1  # other options (-vf file, rpict's own) are not view parameters
                continue
            key, rest = m.group(1), m.group(2)
            if key == "t":
                if rest not in ("v", "l"):
                    raise InputError(
                        f"view type -vt{rest} is not supported (expected -vtv or -vtl)", "VIEW"
                    )
                fields["type"] = rest
                i += 1
            elif key in vectors:
                fields[vectors[key]] = tuple(float(w) for w in words[i + 1 : i + 4])
                if len(fields[vectors[key]]) != 3:
                    raise ValueError(words[i])
                i += 4
            else:
                fields[scalars[key]] = float(words[i + 1])
                i += 2
    except InputError:
        raise
    except (ValueError, IndexError):
        raise InputError(f"malformed view options: {text!r}", "VIEW") from None
    return RadianceView(**fields)


@dataclass(frozen=True)
class PinholeCamera:
    """An OpenCV pinhole camera (DESIGN.md §3) of an undistorted image."""

    intrinsics: Intrinsics
    pose: Pose

    def pixel_rays(self, width: int, height: int) -> tuple[F64, F64]:
        self._check(width, height)
        rays = self.intrinsics.pixel_rays() @ self.pose.rotation.T
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return np.broadcast_to(self.pose.position, rays.shape).copy(), rays

    def project(self, points: F64, width: int, height: int) -> tuple[F64, F64, F64]:
        self._check(width, height)
        cam = self.pose.to_camera(points)
        front = cam[:, 2] > 0
        z = np.where(front, cam[:, 2], 1.0)
        pix = self.intrinsics.project(np.column_stack([cam[:, :2], z]))
        pix[~front] = np.nan
        dist = np.linalg.norm(cam, axis=1)
        f = 0.5 * (self.intrinsics.fx + self.intrinsics.fy)
        origins = np.broadcast_to(self.pose.position, cam.shape).copy()
        return pix, origins, np.where(front, dist / f, np.nan)

    def _check(self, width: int, height: int) -> None:
        if (width, height) != (self.intrinsics.width, self.intrinsics.height):
            raise InputError(
                f"expected a {self.intrinsics.width}x{self.intrinsics.height} image, "
                f"got {width}x{height}",
                "view image",
            )


@dataclass(frozen=True)
class ViewImage:
    """Illuminance seen from one camera.

    irradiance : (h, w, 3) float64 lux per channel at the surface each pixel sees (row 0 at
    the top). camera : a `RadianceView` or `PinholeCamera`. name : for reports.
    """

    name: str
    irradiance: F64
    camera: RadianceView | PinholeCamera

    def __post_init__(self) -> None:
        a = self.irradiance
        if a.ndim != 3 or a.shape[2] != 3 or min(a.shape[:2]) < 1:
            raise InputError(f"expected a (height, width, 3) image, got {a.shape}", self.name)
        if not np.all(np.isfinite(a)) or a.min() < 0:
            raise InputError("expected finite illuminance ≥ 0", self.name)

    @property
    def width(self) -> int:
        return int(self.irradiance.shape[1])

    @property
    def height(self) -> int:
        return int(self.irradiance.shape[0])

    def fingerprint(self) -> str:
        """A hash of the pixels and the camera (the bake's resume key uses it)."""
        h = hashlib.sha256(np.ascontiguousarray(self.irradiance).tobytes())
        h.update(repr(self.camera).encode())
        return h.hexdigest()


def pinhole_view(
    irradiance: ArrayLike,
    intrinsics: Intrinsics,
    pose: Pose,
    units: Literal["lux", "radiance"] = "lux",
    name: str = "view",
) -> ViewImage:
    """A float image (h, w, 3) of illuminance (lux, or Radiance W/m² with units="radiance")
    from an OpenCV pinhole camera."""
    a = np.asarray(irradiance, dtype=np.float64)
    if units == "radiance":
        a = RADIANCE_EFFICACY * a
    return ViewImage(name, a, PinholeCamera(intrinsics, pose))


def _header(data: bytes, where: str) -> tuple[list[str], str, int]:
    """Header lines, resolution string and the offset of the pixels of a Radiance picture."""
    if not data.startswith(b"#?"):
        raise InputError("not a Radiance picture (no '#?' magic)", where)
    end = data.find(b"\n\n")
    if end < 0:
        raise InputError("Radiance picture has no end of header", where)
    lines = data[:end].decode(errors="replace").splitlines()
    res_end = data.find(b"\n", end + 2)
    resolution = data[end + 2 : res_end].decode(errors="replace").strip()
    return lines, resolution, res_end + 1


def read_radiance_picture(path: str | Path, timeout: float = 120.0) -> ViewImage:
    """A `rpict -i` irradiance picture with its view (see the module docstring)."""
    p = Path(path)
    where = str(p)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read picture: {exc.strerror}", where) from None
    lines, resolution, _ = _header(data, where)
    view = RadianceView()
    seen_view = False
    for line in lines:
        if line.startswith("VIEW="):
            view = parse_view(line[5:], view)
            seen_view = True
        elif line.startswith("FORMAT=") and "rgbe" not in line:
            raise InputError(f"expected an RGB picture, got {line.strip()}", where)
    if not seen_view:
        raise InputError(
            "picture has no VIEW= line: the view it was rendered from is unknown", where
        )
    m = re.fullmatch(r"([-+])([XY])\s+(\d+)\s+([-+])([XY])\s+(\d+)", resolution)
    if m is None or m.group(2) == m.group(5):
        raise InputError(f"unexpected resolution string {resolution!r}", where)
    n1, n2 = int(m.group(3)), int(m.group(6))
    try:
        raw, _err = run_radiance(
            ["pvalue", "-h", "-H", "-df", "-o", p.resolve()],
            cwd=p.resolve().parent,
            timeout=timeout,
        )
    except RadianceError:
        raise
    values = np.frombuffer(raw, dtype=np.float32)
    if values.size != n1 * n2 * 3:
        raise InputError(f"expected {n1 * n2} pixels from pvalue, got {values.size // 3}", where)
    arr = values.reshape(n1, n2, 3).astype(np.float64)
    ysign, xsign = (m.group(1), m.group(4)) if m.group(2) == "Y" else (m.group(4), m.group(1))
    if m.group(2) == "X":
        arr = arr.transpose(1, 0, 2)
    if ysign == "+":  # first scanline at the bottom
        arr = arr[::-1]
    if xsign == "-":
        arr = arr[:, ::-1]
    return ViewImage(p.name, RADIANCE_EFFICACY * np.maximum(arr, 0.0), view)


def load_view_image(path: str | Path) -> ViewImage:
    """A view image file: a Radiance picture (`.hdr`, `.pic`, `.rgbe`), or a JSON side file
    (format `andon.view-image/1`) naming a float image (`.npy`, or a Radiance picture whose
    own view is ignored) with `units` ("lux" or "radiance"), `intrinsics`
    {fx, fy, cx, cy, width, height} and `pose` {position, quaternion [w, x, y, z]}
    (camera-to-world, OpenCV axes)."""
    p = Path(path)
    if p.suffix.lower() != ".json":
        return read_radiance_picture(p)
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"not a readable JSON file: {exc}", str(p)) from None
    if not isinstance(doc, dict) or doc.get("format") != VIEW_IMAGE_FORMAT:
        raise InputError(f"expected format {VIEW_IMAGE_FORMAT!r}", str(p))
    try:
        image = p.parent / str(doc["image"])
        k = doc["intrinsics"]
        intr = Intrinsics(
            float(k["fx"]),
            float(k["fy"]),
            float(k["cx"]),
            float(k["cy"]),
            int(k["width"]),
            int(k["height"]),
        )
        pose = Pose.from_values(doc["pose"]["position"], doc["pose"]["quaternion"], f"{p}: pose")
        units = str(doc.get("units", "lux"))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"missing or malformed field: {exc}", str(p)) from None
    if units not in ("lux", "radiance"):
        raise InputError(f"expected units 'lux' or 'radiance', got {units!r}", str(p))
    if image.suffix.lower() == ".npy":
        try:
            arr = np.load(image, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"not a readable .npy array: {exc}", str(image)) from None
        pix = np.asarray(arr, dtype=np.float64)
    else:
        pix = read_radiance_picture(image).irradiance / RADIANCE_EFFICACY
    return pinhole_view(pix, intr, pose, "radiance" if units == "radiance" else "lux", p.name)


@dataclass(frozen=True)
class ViewProjection:
    """View images re-projected onto texel samples.

    values : (k, 3) lux per channel (0 where unseen). seen : (k,) bool, some view saw it.
    views : (k,) int, how many views saw it. per_view : texels each view saw, in order.
    """

    values: F64
    seen: NDArray[np.bool_]
    views: NDArray[np.int64]
    per_view: tuple[int, ...]

    @property
    def uncovered(self) -> int:
        return int((~self.seen).sum())


def project_views(
    points: ArrayLike,
    normals: ArrayLike,
    views: Sequence[ViewImage],
    occluders: tuple[F64, NDArray[np.int64]],
) -> ViewProjection:
    """Re-project `views` onto texel samples at world `points` (k, 3) with unit `normals`
    (k, 3), with a depth test against the `occluders` (world vertices (n, 3), faces (m, 3));
    see the module docstring."""
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    k = len(points)
    acc = np.zeros((k, 3))
    wsum = np.zeros(k)
    count = np.zeros(k, dtype=np.int64)
    per_view = []
    verts, faces = occluders
    for view in views:
        w, h = view.width, view.height
        pix, origins, footprint = view.camera.project(points, w, h)
        ok = np.isfinite(pix).all(axis=1)
        ok &= (
            (pix[:, 0] > -0.5) & (pix[:, 0] < w - 0.5) & (pix[:, 1] > -0.5) & (pix[:, 1] < h - 0.5)
        )
        to_cam = origins - points
        dist = np.linalg.norm(to_cam, axis=1)
        facing = np.einsum("ij,ij->i", normals, to_cam) / np.where(dist > 0, dist, 1.0)
        ok &= facing > MIN_FACING
        # one caster per view, vertices relative to the view's centre for float32 Embree
        centre = np.asarray(origins[ok].mean(axis=0) if ok.any() else points.mean(axis=0))
        caster = RayCaster(verts - centre, faces)
        idx = np.flatnonzero(ok)
        if len(idx):
            dirs = -to_cam[idx] / dist[idx, None]
            hits = caster.first_hits(origins[idx] - centre, dirs)
            bias = 1e-4 * dist[idx] + 1e-5
            visible = hits.distance >= dist[idx] - bias
            ok[idx[~visible]] = False
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            per_view.append(0)
            continue
        # where every pixel's own ray lands, to keep only neighbours on the texel's surface
        o_pix, d_pix = view.camera.pixel_rays(w, h)
        o_flat, d_flat = o_pix.reshape(-1, 3) - centre, d_pix.reshape(-1, 3)
        ph = caster.first_hits(o_flat, d_flat)
        hit_point = o_flat + d_flat * np.where(np.isfinite(ph.distance), ph.distance, 0.0)[:, None]
        tri = caster.vertices[caster.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        hit_normal = np.where((ph.triangle >= 0)[:, None], fn[np.maximum(ph.triangle, 0)], 0.0)
        x, y = pix[idx, 0], pix[idx, 1]
        x0 = np.floor(x).astype(np.int64)
        y0 = np.floor(y).astype(np.int64)
        fx, fy = x - x0, y - y0
        value = np.zeros((len(idx), 3))
        weight = np.zeros(len(idx))
        p_rel = points[idx] - centre
        tol = PLANE_TOLERANCE_PIXELS * footprint[idx] + 1e-4 * dist[idx]
        img = view.irradiance.reshape(-1, 3)
        for dx, dy, wb in (
            (0, 0, (1 - fx) * (1 - fy)),
            (1, 0, fx * (1 - fy)),
            (0, 1, (1 - fx) * fy),
            (1, 1, fx * fy),
        ):
            cx = np.clip(x0 + dx, 0, w - 1)
            cy = np.clip(y0 + dy, 0, h - 1)
            flat = cy * w + cx
            hp = hit_point[flat]
            off = np.abs(np.einsum("ij,ij->i", hp - p_rel, normals[idx]))
            same = (ph.triangle[flat] >= 0) & (off <= tol)
            same &= np.einsum("ij,ij->i", hit_normal[flat], normals[idx]) > NORMAL_COSINE
            wb = np.where(same, wb, 0.0)
            value += wb[:, None] * img[flat]
            weight += wb
        good = weight > 1e-9
        sel = idx[good]
        sample = value[good] / weight[good][:, None]
        density = facing[sel] / footprint[sel] ** 2
        acc[sel] += density[:, None] * sample
        wsum[sel] += density
        count[sel] += 1
        per_view.append(len(sel))
    seen = wsum > 0
    values = np.zeros((k, 3))
    values[seen] = acc[seen] / wsum[seen][:, None]
    return ViewProjection(values, seen, count, tuple(per_view))


def render_view_picture(
    folder: Path,
    octree: str,
    view: RadianceView,
    width: int,
    height: int,
    options: list[str],
    output: str,
    timeout: float = 3600.0,
) -> Path:
    """Render an irradiance picture `rpict -i` of `octree` in `folder` (pixel centres, no
    jitter, no adaptive sampling: `-ps 1 -pj 0 -pa 0`); returns its path."""
    args = [
        "rpict",
        "-i",
        *options,
        *shlex.split(view.options()),
        *("-x", str(width), "-y", str(height), "-pa", "0", "-ps", "1", "-pj", "0"),
        octree,
    ]
    run_radiance(args, cwd=folder, timeout=timeout, stdout=Path(output))
    return folder / output
