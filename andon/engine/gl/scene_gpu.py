"""A scene bundle's GPU resources: geometry buffers, material tables, IES textures and
lightmaps, created from the bundle once and released together.

Vertices are stored relative to the scene's anchor (the centre of its bounding box), so
float32 on the GPU only has to resolve the room's own extent even when the room is
kilometres from the world origin (DESIGN.md §3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import Geometry, SceneBundle
from andon.engine.errors import InputError
from andon.engine.gl.cameras import TriangleBounds
from andon.engine.gl.reach import LightReach, split_on_grid
from andon.engine.gl.solids import Solids
from andon.engine.gl.supporting import SupportingFaces
from andon.engine.lightmap import triangle_atlas
from andon.engine.response import LinearResponse, PowerResponse, TableResponse

LAYER_SURFACE = 1.0
LAYER_CG = 2.0


@dataclass(frozen=True)
class GpuSettings:
    """The knobs of the GPU path (each has a measured price in `andon bench`)."""

    lut_size: int = 1024
    ies_theta: int = 721
    ies_psi: int = 360
    shadow_resolution: int = 1024
    shadow_moving_resolution: int = 512  # tiles of a light that moved this frame (0: same)
    shadow_kind: str = "cube"  # "cube" or "paraboloid" for point lights and emitters
    shadow_view_faces: bool = True  # moving lights' cube maps: only the faces in view
    shadow_filter: str = "linear"  # "linear": hardware 2×2 PCF; "nearest": one texel's test
    glare_max_sigma: float = 3.0  # px at the blurred level; larger σ blurs a downsampled layer
    half_float: bool = False
    closed_tables: bool = True  # tables of few knots compiled in as constants (exact)
    cull: bool = True
    paraboloid_edge: float = 0.15  # m, tessellation of the geometry for paraboloid maps
    illum_map: bool = True  # serve still lights from the illuminance map (illum_map.py)
    illum_map_resolution: int = 1024
    cg_map: bool = True  # ... on CG objects too, from a chart per triangle (illum_map.py)
    cg_map_texel: float = 0.004  # m per texel of the CG objects' charts
    forward: bool = True  # shade while rasterising (depth pre-pass) instead of a G-buffer pass
    # forward path: "auto" draws the depth pre-pass only in frames with per-pixel lights,
    # where a hidden fragment shaded costs more than drawing the triangles twice; frames
    # served from the illuminance maps shade in one pass, nearest fragment last drawn at
    # ties ("always": the pre-pass in every frame; docs/engine.md)
    depth_prepass: str = "auto"
    # forward path: the per-pixel (moving) lights' ΔE worked out at 1/live_scale of the
    # frame's resolution in each direction, interpolated per pixel within its own plane (1: at
    # every pixel, exact; 2: a quarter of the pixels, shadow and cone edges blurred,
    # docs/engine.md)
    live_scale: int = 1
    # m: grid pitch on which large surface triangles are split, so that the forward passes
    # evaluate each per-pixel light only on the triangles it can reach (reach.py). 0 (every
    # light on every triangle) by default: on the demo the extra draws and the cut edges'
    # partly covered blocks cost more than the lights left out save (docs/benchmarks.md)
    light_reach: float = 0.0
    profile: bool = False  # wait for the GPU after each stage, so stage times are true

    def __post_init__(self) -> None:
        for name, allowed in (
            ("shadow_kind", ("cube", "paraboloid")),
            ("shadow_filter", ("linear", "nearest")),
            ("depth_prepass", ("auto", "always")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"GpuSettings.{name}: expected one of {allowed}, got {getattr(self, name)!r}"
                )
        if not (isinstance(self.live_scale, int) and 1 <= self.live_scale <= 4):
            raise ValueError(f"GpuSettings.live_scale: expected 1 to 4, got {self.live_scale!r}")


def _unindexed(geom: Geometry, layer: float, anchor: NDArray[np.float64]) -> NDArray[np.float32]:
    """(3·m, 11) float32 rows: position (anchor-relative), face normal, uv, layer, material,
    object: one row per triangle corner."""
    m = geom.n_faces
    pos = geom.vertices[geom.faces].reshape(-1, 3) - anchor
    nrm = np.repeat(geom.face_normals(), 3, axis=0)
    uv = geom.uv.reshape(-1, 2) if geom.uv is not None else np.zeros((3 * m, 2))
    ids = np.column_stack(
        [
            np.full(3 * m, layer),
            np.repeat(geom.face_material, 3).astype(np.float64),
            np.repeat(geom.face_object, 3).astype(np.float64),
        ]
    )
    return np.hstack([pos, nrm, uv, ids]).astype(np.float32)


# the largest CG atlas side (texels): a 1024² float map is 16 MiB per cached light
CG_ATLAS_MAX = 1024

# a table with more knots than this keeps its lookup table (the closed form costs a clamp
# and a multiply-add per knot and pixel)
CLOSED_TABLE_KNOTS = 32


def _closed_table_defines(channels: tuple[Any, ...]) -> dict[str, str] | None:
    """TABLE_F0..2 (response.glsl): each channel's piecewise-linear curve through its knots
    (`TableResponse.knots`, extrapolations included) as y0 + Σ s_i · clamp(E − x_i, 0, w_i),
    float literals, and TABLE_I0..2 its inverse at integer codes (`TableResponse.inverse`),
    piecewise linear too; None when a channel has too many knots."""
    out: dict[str, str] = {}
    for k, ch in enumerate(channels):
        x, y = ch.knots()
        if len(x) > CLOSED_TABLE_KNOTS:
            return None
        out[f"TABLE_F{k}(e)"] = piecewise_linear_glsl("e", x, y)
        out[f"TABLE_I{k}(c)"] = _table_inverse_glsl("c", x, y)
    return out


def _table_inverse_glsl(arg: str, x: NDArray[np.float64], y: NDArray[np.float64]) -> str:
    """GLSL of `TableResponse.inverse` at code `arg` for the curve through knots (x_i, y_i)
    (`TableResponse.knots`: x from 0, y non-decreasing, the last knot the first at the
    maximum): linear between the knots' codes, a flat run of codes jumping from its start
    to its end with its midpoint at the run's own code, 0 at and below the first code, the
    last knot's lux at and above the last code."""
    terms = []
    for i in range(len(x) - 1):
        dx, dy = float(x[i + 1] - x[i]), float(y[i + 1] - y[i])
        if dy > 0.0:
            terms.append(f"{dx / dy!r} * clamp(({arg}) - {float(y[i])!r}, 0.0, {dy!r})")
        elif float(y[i]) == float(y[0]):
            # a flat run at the first code (a dead zone): that code maps to 0
            terms.append(f"{dx!r} * max(sign(({arg}) - {float(y[i])!r}), 0.0)")
        else:
            terms.append(f"{0.5 * dx!r} * (1.0 + sign(({arg}) - {float(y[i])!r}))")
    return "(" + " + ".join(terms or ["0.0"]) + ")"


def piecewise_linear_glsl(arg: str, x: NDArray[np.float64], y: NDArray[np.float64]) -> str:
    """GLSL of the curve through (x_i, y_i) (x increasing) at `arg`, held at y_0 below x_0
    and at the last value above the last knot: y0 + Σ s_i · clamp(arg − x_i, 0, w_i)."""
    terms = [repr(float(y[0]))]
    for i in range(len(x) - 1):
        w = float(x[i + 1] - x[i])
        s = float(y[i + 1] - y[i]) / w
        if s != 0.0:
            terms.append(f"{s!r} * clamp(({arg}) - {float(x[i])!r}, 0.0, {w!r})")
    return "(" + " + ".join(terms) + ")"


def tessellate(vertices: NDArray[np.float64], max_edge: float) -> NDArray[np.float64]:
    """Split unindexed triangles (3·m, 3) until no edge is longer than `max_edge` metres
    (each pass halves the longest edges' triangles into four)."""
    tri = vertices.reshape(-1, 3, 3)
    for _ in range(12):
        e = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2).max(axis=1)
        big = e > max_edge
        if not big.any():
            break
        t = tri[big]
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        split = np.concatenate(
            [
                np.stack([a, ab, ca], 1),
                np.stack([ab, b, bc], 1),
                np.stack([ca, bc, c], 1),
                np.stack([ab, bc, ca], 1),
            ]
        )
        tri = np.concatenate([tri[~big], split])
    return tri.reshape(-1, 3)


class SceneGpu:
    """GPU copies of one bundle's static data. Owned by the engine; `release()` frees all."""

    def __init__(self, ctx: Any, bundle: SceneBundle, settings: GpuSettings) -> None:
        self.ctx = ctx
        self.bundle = bundle
        self.settings = settings
        scene = bundle.scene
        layers = [(bundle.surface, LAYER_SURFACE)]
        if bundle.cg is not None:
            layers.append((bundle.cg, LAYER_CG))
        all_v = np.concatenate([g.vertices for g, _ in layers])
        self.bbox = (all_v.min(axis=0), all_v.max(axis=0))
        self.anchor = 0.5 * (self.bbox[0] + self.bbox[1])
        self.extent = float(np.linalg.norm(self.bbox[1] - self.bbox[0]))
        rows = np.concatenate([_unindexed(g, layer, self.anchor) for g, layer in layers])
        # shadow maps need no split triangles: their positions are taken before the split
        shadow_positions = np.ascontiguousarray(rows[:, :3])
        if settings.forward and settings.light_reach > 0:
            rows = split_on_grid(rows, settings.light_reach, LAYER_SURFACE)
        # CG objects have no lightmap: their uv is a chart per triangle, for the CG map
        self.cg_atlas_size: tuple[int, int] | None = None  # (width, height) texels
        if bundle.cg is not None and settings.cg_map:
            cg = rows[:, 8] == LAYER_CG
            corners = rows[cg, :3].astype(np.float64).reshape(-1, 3, 3)
            # each cached light holds a map of this size: coarser texels before a map over
            # CG_ATLAS_MAX texels a side; too many triangles even so: CG lit per pixel only
            for texel in settings.cg_map_texel * 2.0 ** np.arange(4):
                try:
                    uv, self.cg_atlas_size = triangle_atlas(corners, texel, max_size=CG_ATLAS_MAX)
                except ValueError:
                    continue
                rows[cg, 6:8] = uv.reshape(-1, 2)
                break
        # triangles grouped by (layer, table material, closed table) so the forward path can
        # draw each group with its own shader variant: table lookups only where a table
        # model is, and a material whose channels are all tables of few knots in a group of
        # its own, with its curves compiled in as constants (no lookups at all)
        table_channels: NDArray[np.bool_] = np.array(
            [[isinstance(ch, TableResponse) for ch in m.response.channels] for m in scene.materials]
        ).reshape(-1, 3)
        table_mat: NDArray[np.bool_] = np.any(table_channels, axis=1)
        all_table: NDArray[np.bool_] = np.all(table_channels, axis=1)
        self._table_materials = table_mat
        self._closed: dict[int, dict[str, str]] = {}
        for m, mat in enumerate(scene.materials):
            if all_table[m] and settings.closed_tables:
                closed = _closed_table_defines(mat.response.channels)
                if closed is not None:
                    self._closed[m] = closed
        mat_of = rows[::3, 9].astype(int)
        closed_of = np.array([m if m in self._closed else -1 for m in mat_of])
        group = np.stack([rows[::3, 8], table_mat[mat_of], closed_of], axis=1)
        order = np.lexsort((group[:, 2], group[:, 1], group[:, 0]))
        rows = rows.reshape(-1, 3, rows.shape[1])[order].reshape(-1, rows.shape[1])
        group = group[order]
        # (layer, table materials, the closed-table material or -1) -> (first vertex, count)
        self.draws: dict[tuple[int, bool, int], tuple[int, int]] = {}
        # groups of table materials whose every channel is a table need no closed forms
        self.only_tables: dict[tuple[int, bool, int], bool] = {}
        # each triangle's group: its index in `draws` (groups are contiguous, in order)
        self.triangle_group = np.zeros(len(group), dtype=np.int64)
        for g in np.unique(group, axis=0):
            idx = np.flatnonzero((group == g).all(axis=1))
            key = (int(g[0]), bool(g[1]), int(g[2]))
            self.triangle_group[idx] = len(self.draws)
            self.draws[key] = (3 * int(idx[0]), 3 * len(idx))
            mats = np.unique(rows[3 * idx, 9].astype(int))
            self.only_tables[key] = key[1] and bool(all_table[mats].all())
        self._objects: list[Any] = []
        self.rows = rows  # (n_vertices, 11) float32, as in `vbo`
        world = rows[:, :3].astype(np.float64).reshape(-1, 3, 3) + self.anchor
        self.triangle_bounds = TriangleBounds.of(world)
        self.vbo = self._keep(ctx.buffer(rows.tobytes()))
        self.n_vertices = len(rows)
        self.shadow_vbo = self._keep(ctx.buffer(shadow_positions.tobytes()))
        # closed parts, whose back faces a viewpoint outside them cannot see (solids.py):
        # of the drawn triangles, and of the shadow maps' (a light is a viewpoint too)
        self.solids = Solids(np.ascontiguousarray(rows[:, :3]).reshape(-1, 3, 3))
        self.shadow_solids = Solids(shadow_positions.reshape(-1, 3, 3))
        # faces in the scene's supporting planes shadow nothing from a light inside them
        self.shadow_supporting = SupportingFaces(shadow_positions.reshape(-1, 3, 3))
        # ... and of the drawn ones, which the forward path draws last from an eye inside
        # them (the same points, but for the grid split's, which lie on their triangles)
        self.hull = SupportingFaces(
            np.ascontiguousarray(rows[:, :3]).reshape(-1, 3, 3),
            extreme=self.shadow_supporting.extreme,
        )
        self.triangle_hull = np.zeros(len(rows) // 3, dtype=bool)  # per drawn triangle
        self.triangle_hull[self.hull.index] = True
        # which per-pixel lights can reach each surface triangle (reach.py), when asked for
        first, count = self.layer_range(int(LAYER_SURFACE))
        self.surface_triangles = (first // 3, count // 3)  # (first triangle, count)
        self.reach: LightReach | None = None
        if settings.forward and settings.light_reach > 0:
            surface = rows[first : first + count].reshape(-1, 3, rows.shape[1]).astype(np.float64)
            self.reach = LightReach(surface[:, :, :3], surface[:, 0, 3:6])
        self._paraboloid_vbo: Any = None
        self.materials = [m.response for m in scene.materials]
        self.response_uniform, lut_rows = self._responses()
        self.lut: Any = None
        self.inverse: Any = None
        if lut_rows:
            table = np.stack(lut_rows).astype(np.float32)
            self.lut = self._keep(
                ctx.texture((table.shape[1], table.shape[0]), 1, table.tobytes(), dtype="f4")
            )
            self.lut.filter = (ctx.NEAREST, ctx.NEAREST)  # interpolated by hand (response.glsl)
            self.lut.repeat_x = self.lut.repeat_y = False
            # f⁻¹ at the 256 integer codes a captured pixel can hold: exact, no interpolation
            codes = np.arange(256, dtype=np.float64)
            inverse = np.stack(
                [
                    ch.inverse(codes)
                    for r in self.materials
                    for ch in (r.r, r.g, r.b)
                    if isinstance(ch, TableResponse)
                ]
            ).astype(np.float32)
            self.inverse = self._keep(
                ctx.texture((256, inverse.shape[0]), 1, inverse.tobytes(), dtype="f4")
            )
            self.inverse.filter = (ctx.NEAREST, ctx.NEAREST)
        self.cube = self._keep(ctx.buffer(_CUBE.tobytes()))
        self.baked_ids = [b.id for b in scene.baked_lights]
        self.baked = None
        self._baked_time: float | None = None
        if self.baked_ids:
            shapes = {bundle.lightmaps[b][0][1].shape for b in self.baked_ids}
            if len(shapes) != 1:
                raise InputError(
                    f"the GL engine needs every lightmap at one resolution, got {sorted(shapes)}",
                    "baked_lights",
                )
            h, w, _ = shapes.pop()
            # RGBA: llvmpipe filters four-channel float textures faster than three
            self.baked = self._keep(ctx.texture_array((w, h, len(self.baked_ids)), 4, dtype="f4"))
            self.baked.filter = (ctx.LINEAR, ctx.LINEAR)
            self.baked.repeat_x = self.baked.repeat_y = False
        self._ies_layers: dict[str, int] = {}
        self.ies: Any = None

    def _keep(self, obj: Any) -> Any:
        self._objects.append(obj)
        return obj

    def _responses(self) -> tuple[NDArray[np.float32], list[NDArray[np.float32]]]:
        """The uniform rows of every material channel (response.glsl) and the forward
        tables of the table channels, in the order of their `row`."""
        out = np.zeros((len(self.materials) * 6, 4), dtype=np.float32)
        channels = [ch for resp in self.materials for ch in (resp.r, resp.g, resp.b)]
        rows: list[NDArray[np.float32]] = []
        for i, ch in enumerate(channels):
            if isinstance(ch, TableResponse):
                lut = ch.to_lut(self.settings.lut_size)
                out[2 * i] = (2.0, 0.0, 0.0, lut.warp)
                out[2 * i + 1] = (lut.e_max, lut.black_level, lut.max_code, float(len(rows)))
                rows.append(lut.forward)
            elif isinstance(ch, LinearResponse):
                out[2 * i] = (0.0, ch.gain, ch.offset, 1.0)
                out[2 * i + 1] = (ch.saturation_lux, ch.black_level, ch.max_code, -1.0)
            else:
                assert isinstance(ch, PowerResponse)
                out[2 * i] = (1.0, ch.scale, ch.offset, ch.exponent)
                out[2 * i + 1] = (ch.saturation_lux, ch.black_level, ch.max_code, -1.0)
        return out, rows

    def layer_range(self, layer: int) -> tuple[int, int]:
        """(first vertex, count) of the triangles of `layer` (1 surface, 2 CG): the draw
        groups are ordered by layer, so each layer's are contiguous."""
        spans = [span for (lay, _, _), span in self.draws.items() if lay == layer]
        if not spans:
            return 0, 0
        first = min(f for f, _ in spans)
        return first, sum(c for _, c in spans)

    def closed_table(self, material: int) -> dict[str, str]:
        """The shader defines of a material's curves in closed form (response.glsl)."""
        return self._closed[material]

    @property
    def has_table(self) -> bool:
        return self.lut is not None

    def is_table_material(self, index: int) -> bool:
        """Whether material `index` has a table model in any channel."""
        return bool(self._table_materials[index])

    @property
    def table_rows(self) -> int:
        """Rows of the lookup tables: one per table channel (0 without table models)."""
        return 0 if self.lut is None else int(self.lut.size[1])

    def paraboloid_vbo(self) -> Any:
        """Positions tessellated finely enough for paraboloid projection (made on first use)."""
        if self._paraboloid_vbo is None:
            pos = np.frombuffer(self.shadow_vbo.read(), dtype=np.float32).reshape(-1, 3)
            fine = tessellate(pos.astype(np.float64), self.settings.paraboloid_edge)
            self._paraboloid_vbo = self._keep(self.ctx.buffer(fine.astype(np.float32).tobytes()))
        return self._paraboloid_vbo

    def ies_layer(self, relpath: str) -> int:
        """Texture-array layer of an IES file, uploading every file used so far on change."""
        if relpath not in self._ies_layers:
            self._ies_layers[relpath] = len(self._ies_layers)
            if self.ies is not None:
                self._objects.remove(self.ies)
                self.ies.release()
            n_t, n_p = self.settings.ies_theta, self.settings.ies_psi
            tables = []
            for path in self._ies_layers:
                phot = self.bundle.photometry(path)
                peak = float(phot.max_candela)
                values = phot.to_table(n_t, n_p).values
                tables.append(values / peak if peak > 0 else values * 0.0)
            data = np.stack(tables).astype(np.float32)
            self.ies = self._keep(
                self.ctx.texture_array((n_t, n_p, len(tables)), 1, data.tobytes(), dtype="f4")
            )
            self.ies.filter = (self.ctx.LINEAR, self.ctx.LINEAR)
            self.ies.repeat_x = False
            self.ies.repeat_y = True
        return self._ies_layers[relpath]

    def update_baked(self, time: float) -> None:
        """Upload the lightmaps at `time` (blending keyframes) when the time changed."""
        if self.baked is None or self._baked_time == time:
            return
        maps = np.stack([self.bundle.lightmap(b, time) for b in self.baked_ids])
        rgba = np.zeros(maps.shape[:-1] + (4,), dtype=np.float32)
        rgba[..., :3] = maps
        self.baked.write(rgba.tobytes())
        self._baked_time = time

    def release(self) -> None:
        for obj in reversed(self._objects):
            obj.release()
        self._objects.clear()


# a unit cube as 12 triangles, the proxy over which shells are ray-cast
_CUBE = np.array(
    [
        [x, y, z]
        for face in (
            [(-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, -1, -1), (1, 1, -1), (-1, 1, -1)],
            [(-1, -1, 1), (1, 1, 1), (1, -1, 1), (-1, -1, 1), (-1, 1, 1), (1, 1, 1)],
            [(-1, -1, -1), (-1, 1, 1), (-1, 1, -1), (-1, -1, -1), (-1, -1, 1), (-1, 1, 1)],
            [(1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, -1), (1, 1, 1), (1, -1, 1)],
            [(-1, -1, -1), (1, -1, 1), (1, -1, -1), (-1, -1, -1), (-1, -1, 1), (1, -1, 1)],
            [(-1, 1, -1), (1, 1, -1), (1, 1, 1), (-1, 1, -1), (1, 1, 1), (-1, 1, 1)],
        )
        for (x, y, z) in face
    ],
    dtype=np.float32,
)
