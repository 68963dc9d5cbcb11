"""The paper's illuminance map (照度マップ): ΔE of still lights stored per lightmap texel
of the surface model, so a frame whose lights did not move pays one texture fetch per real
pixel instead of a lighting evaluation.

Each cached light has its own texel map, rendered once when it becomes still (with its
shadows) and kept while it stays still; the relight pass reads the sum of the cached maps.
Baked lightmaps whose gains (scale · colour) and keyframe time are still are added into the
same sum, resampled bilinearly at its texel centres, so the pass fetches one texture instead
of two. CG objects and shells have no lightmap and always get every light per pixel.

The rule (GpuSettings.illum_map): a light is served from the map once its position, aim,
cone, intensity and colour have been the same for `ILLUM_MAP_STILL_FRAMES` frames in a
row, when the scene has a lightmap atlas; a light that changes goes back to per-pixel
evaluation that same frame. Its price is the map's resolution: bilinear texels blur shadow
and cone edges (`andon bench` reports the error against the per-pixel path).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from andon.engine.gl.scene_gpu import SceneGpu
from andon.engine.gl.shaders import build_program
from andon.engine.lightmap import dilate

ILLUM_MAP_STILL_FRAMES = 2


class IlluminanceMap:
    """Per-light texel maps and their sum. Owned by the engine on its GL thread."""

    def __init__(self, ctx: Any, gpu: SceneGpu, resolution: int) -> None:
        self.ctx = ctx
        self.gpu = gpu
        self.res = resolution
        self._maps: dict[str, tuple[Any, Any, np.ndarray]] = {}  # id -> (key, texture, data)
        self._programs: dict[tuple[Any, ...], tuple[Any, Any]] = {}
        self.sum = ctx.texture((resolution, resolution), 4, dtype="f4")
        self.sum.filter = (ctx.LINEAR, ctx.LINEAR)
        self.sum.repeat_x = self.sum.repeat_y = False
        self._sum_ids: tuple[Any, ...] = ((), None)
        self._target = ctx.texture((resolution, resolution), 4, dtype="f4")
        self._fbo = ctx.framebuffer([self._target])
        self.renders = 0

    def _program(self, defines: dict[str, Any]) -> tuple[Any, Any]:
        key = tuple(sorted(defines.items()))
        if key not in self._programs:
            prog = build_program(self.ctx, "texels.glsl", defines)
            vao = self.ctx.vertex_array(
                prog,
                [(self.gpu.vbo, "3f 3f 2f 3f", "in_position", "in_normal", "in_uv", "in_ids")],
            )
            self._programs[key] = (prog, vao)
        return self._programs[key]

    def update(
        self,
        cached: list[tuple[str, Any]],
        render_one: Any,
        baked: tuple[Any, Any] | None = None,
    ) -> Any:
        """Make the sum texture hold exactly the lights `cached` ((id, key) pairs), plus
        the baked term `baked` = (key, maps) when given: maps() returns (h, w, 3) lux (the
        baked lightmaps times their gains), called only when the key changed.
        `render_one(light_id, program)` sets a program's uniforms for one light (positions
        relative to the scene anchor). Returns the sum texture."""
        wanted = dict(cached)
        for light_id in list(self._maps):
            if wanted.get(light_id) != self._maps[light_id][0]:
                self._maps.pop(light_id)
        for light_id, key in cached:
            if light_id in self._maps:
                continue
            defines = render_one(light_id, None)
            prog, vao = self._program(defines)
            render_one(light_id, prog)
            self._fbo.use()
            self._fbo.viewport = (0, 0, self.res, self.res)
            self._fbo.clear(0.0, 0.0, 0.0, 0.0)
            self.ctx.disable(self.ctx.DEPTH_TEST)
            vao.render()
            raw = np.frombuffer(self._target.read(), dtype=np.float32).reshape(
                self.res, self.res, 4
            )
            covered = raw[..., 3] > 0.5
            # fill the padding around each chart so bilinear lookups at seams stay lit
            data = dilate(raw[..., :3].astype(np.float64), covered, passes=3).astype(np.float32)
            self._maps[light_id] = (key, None, data)
            self.renders += 1
        ids = (
            tuple((i, self._maps[i][0]) for i in sorted(self._maps)),
            None if baked is None else baked[0],
        )
        if ids != self._sum_ids:
            total = np.zeros((self.res, self.res, 4), dtype=np.float32)
            for _, _, data in self._maps.values():
                total[..., :3] += data
            if baked is not None:
                total[..., :3] += _resample(baked[1](), self.res)
            self.sum.write(total.tobytes())
            self._sum_ids = ids
        return self.sum

    def release(self) -> None:
        for prog, vao in self._programs.values():
            vao.release()
            prog.release()
        self._programs.clear()
        self._fbo.release()
        self._target.release()
        self.sum.release()


def _resample(maps: np.ndarray, res: int) -> np.ndarray:
    """(res, res, 3) float32: bilinear samples of `maps` ((h, w, 3), clamped at the edges as
    the GL sampler is) at the texel centres of a res² map over the same uv square."""
    out = cv2.resize(maps.astype(np.float32), (res, res), interpolation=cv2.INTER_LINEAR)
    return np.asarray(out, dtype=np.float32)
