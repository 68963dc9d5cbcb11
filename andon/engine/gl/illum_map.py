"""The paper's illuminance map (照度マップ): ΔE of still lights stored per texel, so a frame
whose lights did not move pays one texture fetch per pixel instead of a lighting evaluation.

Two maps exist: the surface model's, in its lightmap atlas, and (when the scene has CG
objects) the CG objects', in an atlas of one chart per triangle (`lightmap.triangle_atlas`).
Each cached light has its own texel map per atlas at unit gain, rendered once when it
becomes still (with its shadows) and kept while it stays still; the shading passes read the
sum of the cached maps times their gains. Baked lightmaps whose keyframe time is still are
added into the surface sum times their gains (scale · colour), sampled bilinearly at its
texel centres, so the pass fetches one texture instead of two; their gains change as a
light's do. Shells always get every light per pixel.

Everything stays on the GPU: a light's map is its texels pass, padded by drawing each
triangle again grown by `PAD_TEXELS` in uv (positions extrapolated along the triangle's own
plane) behind the triangles themselves, so bilinear lookups at chart borders read the light
just outside the border rather than black; sums are additive passes. No read-back, so a
light that stops costs a few milliseconds, not a stall.

The rule (GpuSettings.illum_map): a light is served from the maps once its position, aim,
cone and distribution count as stopped (settle.py: two frames unchanged, or longer for a
light moved step by step), when the scene has a lightmap atlas, at most one light entering
a frame; a light that moves goes back to per-pixel evaluation that same frame. Its gain
(intensity · colour · an emitter's transparency) may change without leaving: maps hold
their light at unit gain and the sum multiplies, so a held light whose gain is changing (a
dimmer drag) stays in the sum at the gain it had and the shading pass adds its own map
times the change (up to engine.DIMMED_MAX lights; further ones add the change to the sum
every frame); once the gain counts as stopped (the same rule) the change is added to the
sum. A light switched off (or culled) leaves the sum but keeps its maps while it stays
where it is (engine.PARKED_MAX of them), so it rejoins without a render. Its price is the
maps' resolution: bilinear texels blur shadow and cone edges (`andon bench` reports the
error against the per-pixel path).
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.gl.scene_gpu import SceneGpu
from andon.engine.gl.shaders import build_program
from andon.engine.lightmap import barycentric_2d

# texels by which each triangle is grown around its chart (covers a bilinear footprint)
PAD_TEXELS = 2.0
# a grown corner moves at most this many pads (sharp corners would otherwise spike)
_MAX_MITER = 3.0

# a held light's gain (intensity · colour) that changes, and a light that joins, is added to
# the sum as the difference, at most FOLDS_MAX times between re-sums and only while no gain
# component in the sum is below FOLD_MIN_RATIO of its peak since the last re-sum: then
# every sum since is at most 1 / FOLD_MIN_RATIO = 4 times the current one (sums of
# non-negative terms), so each add rounds (product, then sum) within 4 ulps of the current
# sum, and the sum stays within 4 · FOLDS_MAX = 256 ulps ≈ 3e-5 of itself summed afresh:
# far below half a code value of any response curve
FOLDS_MAX = 64
FOLD_MIN_RATIO = 0.25
# maps a sum pass reads (texels_sum.glsl), the baked lightmaps on the unit after them
MAPS_PER_PASS = 8
# the baked lightmaps' place among the summed lights (no light id holds a NUL)
_BAKED = "\0baked"

RenderOne = Callable[[str, Any], dict[str, Any]]


def padded_rows(
    rows: NDArray[np.float32], size: tuple[int, int], pad: float = PAD_TEXELS
) -> NDArray[np.float32]:
    """The triangles of `rows` (3·m, 11: position, normal, uv, ids) grown by `pad` texels
    of an atlas of `size` (width, height) texels in uv, each corner's position extrapolated
    affinely from its own triangle (so the padding holds the light on the triangle's plane
    just past the chart's border). Triangles of no area in uv are kept as they are."""
    tri = rows.reshape(-1, 3, rows.shape[1]).astype(np.float64)
    scale = np.asarray(size, dtype=np.float64)
    p = tri[:, :, 6:8] * scale  # texel units
    e = np.roll(p, -1, axis=1) - p  # edge k runs from corner k to k + 1
    area2 = e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0]
    ok = np.abs(area2) > 1e-9
    sign = np.where(area2 >= 0.0, 1.0, -1.0)[:, None]
    length = np.maximum(np.linalg.norm(e, axis=2, keepdims=True), 1e-12)
    # outward unit normal of each edge (counter-clockwise triangles: to the right)
    out = np.stack([e[..., 1], -e[..., 0]], axis=-1) / length * sign[..., None]
    prev = np.roll(out, 1, axis=1)  # the edge ending at corner k
    bis = out + prev
    denom = np.maximum(1.0 + np.sum(out * prev, axis=2, keepdims=True), 1e-6)
    move = pad * bis / denom
    norm = np.linalg.norm(move, axis=2, keepdims=True)
    move *= np.minimum(1.0, _MAX_MITER * pad / np.maximum(norm, 1e-12))
    q = p + np.where(ok[:, None, None], move, 0.0)
    # barycentric coordinates of the grown corners in their own triangle
    w = barycentric_2d(p[:, 0:1], p[:, 1:2], p[:, 2:3], q)  # (m, 3 corners, 3 weights)
    w = np.where(ok[:, None, None], w, np.eye(3))  # no area: the corners stay
    grown = tri.copy()
    grown[:, :, 0:3] = np.einsum("mkj,mjd->mkd", w, tri[:, :, 0:3])
    grown[:, :, 6:8] = q / scale
    return grown.reshape(-1, rows.shape[1]).astype(np.float32)


class IlluminanceMap:
    """Per-light texel maps of one layer's triangles (1 surface, 2 CG) in an atlas of
    `size` (width, height) texels, and their sum. Owned by the engine on its GL thread;
    `release()` frees everything. `wait` (GlContext.wait) runs before each pass that samples
    what was drawn before it (a light's shadow tiles, the maps), and after the last."""

    def __init__(
        self,
        ctx: Any,
        gpu: SceneGpu,
        size: tuple[int, int],
        layer: int,
        wait: Callable[[], None],
    ) -> None:
        self.ctx = ctx
        self._wait = wait
        self.gpu = gpu
        self.size = size
        self.layer = layer
        self._first, self._count = gpu.layer_range(layer)
        rows = gpu.rows[self._first : self._first + self._count]
        self._grown = ctx.buffer(padded_rows(rows, size).tobytes())
        self._maps: dict[str, tuple[Any, Any, Any]] = {}  # id -> (key, texture, fbo)
        self._spare: list[tuple[Any, Any]] = []
        self._programs: dict[tuple[Any, ...], tuple[Any, Any, Any]] = {}
        self._depth = ctx.depth_renderbuffer(size)
        self.sum = self._texture()
        self.sum.filter = (ctx.LINEAR, ctx.LINEAR)
        self._sum_fbo = ctx.framebuffer([self.sum])
        self._sum_fbo.clear(0.0, 0.0, 0.0, 0.0)  # a new texture holds anything
        # each summed light's gain in the sum (the baked term's: (n_baked, 3) under _BAKED)
        self._gains: dict[str, NDArray[np.float32]] = {}
        self._baked_key: Any = None  # the baked term's key in the sum, None: not in it
        self._peaks: dict[str, NDArray[np.float32]] = {}  # their peaks since the last re-sum
        self._folds = 0  # differences added since the last re-sum
        self._readers: dict[int, Any] = {}  # map texture → its bilinear sampler
        self._sums: dict[tuple[int, bool], tuple[Any, Any]] = {}  # (maps, baked) → program
        self.renders = 0

    def _texture(self) -> Any:
        tex = self.ctx.texture(self.size, 4, dtype="f4")
        tex.filter = (self.ctx.NEAREST, self.ctx.NEAREST)
        tex.repeat_x = tex.repeat_y = False
        return tex

    def _program(self, defines: dict[str, Any]) -> tuple[Any, Any, Any]:
        key = tuple(sorted(defines.items()))
        if key not in self._programs:
            prog = build_program(self.ctx, "texels.glsl", defines)
            fmt = ("3f 3f 2f 3f", "in_position", "in_normal", "in_uv", "in_ids")
            vao = self.ctx.vertex_array(prog, [(self.gpu.vbo, *fmt)], skip_errors=True)
            grown = self.ctx.vertex_array(prog, [(self._grown, *fmt)], skip_errors=True)
            self._programs[key] = (prog, vao, grown)
        return self._programs[key]

    def _render(self, light_id: str, render_one: RenderOne) -> tuple[Any, Any]:
        if self._spare:
            tex, fbo = self._spare.pop()
        else:
            tex = self._texture()
            fbo = self.ctx.framebuffer([tex], self._depth)
        defines = render_one(light_id, None)
        prog, vao, grown = self._program(defines)
        render_one(light_id, prog)
        ctx = self.ctx
        fbo.use()
        fbo.viewport = (0, 0, *self.size)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.depth_func = "<"
        ctx.disable(ctx.CULL_FACE)
        # the triangles in front, their grown copies behind: padding fills only what no
        # triangle covers
        prog["u_depth"].value = 0.0
        self._wait()
        vao.render(first=self._first, vertices=self._count)
        prog["u_depth"].value = 0.5
        grown.render()
        self.renders += 1
        return tex, fbo

    def holds(self, light_id: str, key: Any) -> bool:
        """Whether the map of `light_id` is held for exactly `key`."""
        return self.key_of(light_id) == key

    def key_of(self, light_id: str) -> Any:
        """The key the map of `light_id` is held for, None when none is."""
        held = self._maps.get(light_id)
        return None if held is None else held[0]

    def update(
        self,
        cached: list[tuple[str, Any, NDArray[np.float32]]],
        render_one: RenderOne,
        baked: tuple[Any, NDArray[np.float32]] | None = None,
        reading: Collection[str] = (),
        baked_reading: bool = False,
        parked: Mapping[str, Any] | None = None,
    ) -> tuple[list[tuple[Any, NDArray[np.float32]]], NDArray[np.float32] | None]:
        """Make the sum texture hold the lights `cached` — (id, key, gain) triples: the
        light's map for `key` at unit gain (rendered when not held) times `gain` (3,) —
        plus, when given, `baked` = (key, gains (n_baked, 3)): the scene's baked lightmaps
        (as `SceneGpu.update_baked` last uploaded them for `key`) times their gains.

        The lights of `reading` (and with `baked_reading` the baked term) that the sum
        already holds keep the gains they are in it with. Returns, for those lights whose
        gain differs, (a bilinear sampler of the light's map, gain − its gain in the sum),
        and for the baked term the gains − its gains in the sum (None where they agree),
        which the shading pass adds per pixel: a dimmer drag costs a fetch, not a sum.
        `parked` (id → key): lights absent this frame (switched off, culled) whose maps are
        kept, out of the sum, while held for these keys, so that they rejoin without a
        render. `render_one(light_id, program)` sets a program's uniforms and textures for one
        light at unit gain (positions relative to the scene anchor) and returns the
        program's defines. The sum stays within the bound of FOLDS_MAX of itself summed
        afresh."""
        wanted = {i: key for i, key, _ in cached}
        live = {i: np.asarray(g, dtype=np.float32) for i, _, g in cached}
        parked_keys = parked or {}
        for light_id in list(self._maps):
            key = self._maps[light_id][0]
            if wanted.get(light_id) != key and parked_keys.get(light_id) != key:
                _, tex, fbo = self._maps.pop(light_id)
                self._spare.append((tex, fbo))
        # a light that left the sum, or whose map went, is summed afresh without it
        gone = [i for i in self._gains if i != _BAKED and (i not in wanted or i not in self._maps)]
        for light_id in gone:
            del self._gains[light_id]
        full = bool(gone)
        for light_id, key, _ in cached:
            if light_id not in self._maps:
                self._maps[light_id] = (key, *self._render(light_id, render_one))
        baked_key = None
        if baked is not None and self.gpu.baked is not None:
            baked_key = baked[0]
            live[_BAKED] = np.asarray(baked[1], dtype=np.float32)
        if self._baked_key is not None and baked_key != self._baked_key:
            full = True  # the sum holds the lightmaps of another time, or none are wanted
            self._gains.pop(_BAKED, None)
        keep = set(reading) | ({_BAKED} if baked_reading else set())
        target = {
            i: self._gains[i] if i in keep and i in self._gains else g for i, g in live.items()
        }
        adds: list[tuple[str, NDArray[np.float32]]] = []
        peaks = dict(self._peaks)
        for i, g in target.items():
            old = self._gains.get(i, np.zeros_like(g))
            if not np.array_equal(old, g):
                peak = np.maximum(peaks.get(i, g), g)
                peaks[i] = peak
                full = full or not bool(np.all(g >= FOLD_MIN_RATIO * peak))
                adds.append((i, g - old))
        full = full or self._folds + len(adds) > FOLDS_MAX
        if full:
            self._wait()
            self._add_to_sum(list(target.items()), clear=True)
            self._folds = 0
            peaks = dict(target)
        elif adds:
            self._wait()
            self._add_to_sum(adds, clear=False)
            self._folds += len(adds)
        if full or adds:
            self._wait()  # the frame's passes sample the sum
        self._gains = dict(target)
        # a term that neither changed nor was summed afresh keeps its peak; one that joins
        # at the gain it is held with (zero: a baked light at scale 0) starts at that gain
        self._peaks = {i: peaks.get(i, g) for i, g in target.items()}
        self._baked_key = baked_key
        lights = [
            (self._reader(self._maps[i][1]), live[i] - target[i])
            for i in reading
            if i in target and not np.array_equal(live[i], target[i])
        ]
        rest = None
        if baked_reading and _BAKED in target and not np.array_equal(live[_BAKED], target[_BAKED]):
            rest = live[_BAKED] - target[_BAKED]
        return lights, rest

    def _reader(self, tex: Any) -> Any:
        """A sampler reading the map `tex` bilinearly, as the shading pass reads the sum (the
        sum pass reads the maps texel for texel, NEAREST); `.use(unit)` binds both."""
        if tex.glo not in self._readers:
            self._readers[tex.glo] = self.ctx.sampler(
                texture=tex,
                filter=(self.ctx.LINEAR, self.ctx.LINEAR),
                repeat_x=False,
                repeat_y=False,
            )
        return self._readers[tex.glo]

    def _add_to_sum(self, terms: list[tuple[str, NDArray[np.float32]]], clear: bool) -> None:
        """Add each (light id or _BAKED, gains) term's texels times its gains to the sum,
        or with `clear` make the sum exactly their total: MAPS_PER_PASS maps (and the
        baked lightmaps) a pass, the first written, the others added by blending."""
        ctx = self.ctx
        fbo = self._sum_fbo
        fbo.use()
        fbo.viewport = (0, 0, *self.size)
        ctx.disable(ctx.DEPTH_TEST)
        maps = [(i, g) for i, g in terms if i != _BAKED]
        baked = [g for i, g in terms if i == _BAKED]
        chunks = [maps[k : k + MAPS_PER_PASS] for k in range(0, len(maps), MAPS_PER_PASS)]
        if baked and not chunks:
            chunks = [[]]
        if not chunks:
            if clear:
                fbo.clear(0.0, 0.0, 0.0, 0.0)
            return
        ctx.blend_func = ctx.ONE, ctx.ONE
        try:
            for k, chunk in enumerate(chunks):
                if k or not clear:
                    ctx.enable(ctx.BLEND)
                else:
                    ctx.disable(ctx.BLEND)  # the first pass writes every texel of the sum
                with_baked = bool(baked) and k == 0
                prog, vao = self._sum_program(len(chunk), with_baked)
                for unit, (light_id, _) in enumerate(chunk):
                    self._maps[light_id][1].use(unit)
                    prog[f"u_map{unit}"].value = unit
                if chunk:
                    gains = np.asarray([g for _, g in chunk], dtype=np.float32)
                    prog["u_gain"].write(gains.tobytes())
                if with_baked:
                    assert self.gpu.baked is not None  # update() takes the term only then
                    self.gpu.baked.use(MAPS_PER_PASS)
                    prog["u_baked"].value = MAPS_PER_PASS
                    prog["u_baked_gain"].write(
                        np.ascontiguousarray(baked[0], dtype=np.float32).tobytes()
                    )
                    prog["u_texel"].value = (1.0 / self.size[0], 1.0 / self.size[1])
                vao.render(vertices=3)
        finally:
            ctx.disable(ctx.BLEND)
            ctx.blend_func = ctx.SRC_ALPHA, ctx.ONE_MINUS_SRC_ALPHA

    def _sum_program(self, maps: int, baked: bool) -> tuple[Any, Any]:
        key = (maps, baked)
        if key not in self._sums:
            defines: dict[str, Any] = {"N_MAPS": maps}
            if baked:
                defines["N_BAKED"] = len(self.gpu.baked_ids)
            prog = build_program(self.ctx, "texels_sum.glsl", defines)
            self._sums[key] = (prog, self.ctx.vertex_array(prog, []))
        return self._sums[key]

    def release(self) -> None:
        for sampler in self._readers.values():
            sampler.release()
        self._readers.clear()
        for prog, vao, grown in self._programs.values():
            grown.release()
            vao.release()
            prog.release()
        self._programs.clear()
        for prog, vao in self._sums.values():
            vao.release()
            prog.release()
        self._sums.clear()
        maps = [(t, f) for _, t, f in self._maps.values()] + self._spare
        for tex, fbo in maps:
            fbo.release()
            tex.release()
        self._maps.clear()
        self._spare.clear()
        self._sum_fbo.release()
        self.sum.release()
        self._depth.release()
        self._grown.release()
