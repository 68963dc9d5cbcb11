"""Glare on the GPU: the separable normalised Gaussian of `andon.engine.glare` over the
emitter layer, at full resolution for small σ and on a layer downsampled by 2^k for large σ
(so no pass takes more than ⌈4·glare_max_sigma⌉ + 1 taps a side: bounded cost), then added
to the 8-bit relit frame with the state's strength, in place."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from andon.engine.gl.cameras import Rect
from andon.engine.gl.scene_gpu import GpuSettings
from andon.engine.gl.shaders import build_program
from andon.engine.glare import gaussian_weights


def glare_plan(
    sigma_px: float, eye_width: int, height: int, max_sigma: float
) -> tuple[int, float, int]:
    """(levels k, σ at that level in px, taps a side) for a blur of `sigma_px` pixels."""
    k = 0
    while (
        sigma_px / 2**k > max_sigma
        and eye_width % 2 ** (k + 1) == 0
        and eye_width >> (k + 1) >= 8
        and height >> (k + 1) >= 8
    ):
        k += 1
    level_sigma = sigma_px / 2**k
    taps = 1 if level_sigma <= 0 else max(1, math.ceil(4.0 * level_sigma) + 1)
    return k, level_sigma, taps


@functools.lru_cache(maxsize=64)
def _weights(sigma: float, taps: int) -> bytes:
    """The blur's weights at offsets 0..taps-1 as the shader takes them (float32): the same
    σ frame after frame."""
    return gaussian_weights(sigma, np.arange(taps, dtype=np.float64)).astype(np.float32).tobytes()


# (inner, outer, lit) rectangles of one view (x, y, w, h in the full-resolution frame):
# `GlarePass.run`
Region = tuple[Rect, Rect, Rect]


class GlarePass:
    """Owns the glare programs and the ping-pong textures of each level. `wait`
    (GlContext.wait) runs before each pass: every pass reads what the one before drew;
    `barrier` (GlContext.texture_barrier) before the composite, which reads the pixels it
    writes."""

    def __init__(
        self,
        ctx: Any,
        settings: GpuSettings,
        wait: Callable[[], None],
        barrier: Callable[[], None],
    ) -> None:
        self.ctx = ctx
        self.settings = settings
        self._wait = wait
        self._barrier = barrier
        self._programs: dict[tuple[str, int, int], Any] = {}
        self._vao: dict[tuple[str, int, int], Any] = {}
        self._targets: dict[tuple[int, int, int], tuple[Any, Any]] = {}
        # the blur and the composite read texels at their centres (glare.glsl): NEAREST,
        # also from textures that other passes read LINEAR
        self._nearest = ctx.sampler(
            filter=(ctx.NEAREST, ctx.NEAREST), repeat_x=False, repeat_y=False
        )

    def _program(self, kind: str, taps: int = 1, views: int = 1) -> tuple[Any, Any]:
        """The program of a pass: "down" (`taps` = levels, for `views` views side by
        side), "blur" or "composite"."""
        key = (kind, taps, views)
        if key not in self._programs:
            if kind == "down":
                prog = build_program(self.ctx, "downsample.glsl", {"LEVELS": taps, "VIEWS": views})
            else:
                defines = {"TAPS": taps, "COMPOSITE": kind == "composite"}
                prog = build_program(self.ctx, "glare.glsl", defines)
            self._programs[key] = prog
            self._vao[key] = self.ctx.vertex_array(prog, [])
        return self._programs[key], self._vao[key]

    def _target(self, w: int, h: int, slot: int) -> tuple[Any, Any]:
        key = (w, h, slot)
        if key not in self._targets:
            dtype = "f2" if self.settings.half_float else "f4"
            tex = self.ctx.texture((w, h), 4, dtype=dtype)
            tex.filter = (self.ctx.LINEAR, self.ctx.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            self._targets[key] = (tex, self.ctx.framebuffer([tex]))
        return self._targets[key]

    def support(
        self, sigma_px: tuple[float, float], eye_width: int, height: int
    ) -> tuple[int, int]:
        """(s, a): the glare of a pixel reaches no further than s pixels (downsampling,
        blur taps and upsampling together: beyond, the glare is exactly zero), and the
        passes work on blocks of a pixels (2^levels)."""
        k, _, _ = glare_plan(max(sigma_px), eye_width, height, self.settings.glare_max_sigma)
        taps = max(max(1, math.ceil(4.0 * s / 2**k) + 1) for s in sigma_px)
        return 2**k * (taps + 2), 2**k

    def run(
        self,
        frame: Any,
        layer: Any,
        eye_width: int,
        sigma_px: tuple[float, float],
        strength: float,
        frame_fbo: Any,
        regions: list[Region] | None = None,
    ) -> None:
        """Blur `layer` and add strength × blur to the 8-bit `frame` (a texture, the
        only colour target of `frame_fbo`), in place.

        With `regions` (each view's (inner, outer, lit) rectangles of the full-resolution
        frame), only those are worked on: the outer must hold the inner grown by
        `support()`, and it and the lit one be aligned to its block size; `layer` must be
        valid in each lit rectangle and, without downsampling (`support()`'s block 1), in
        each outer one (elsewhere it is read as zero); only the inner rectangles of
        `frame` are written. Without: the whole `layer` is valid and the whole frame
        written."""
        w, h = layer.size
        sigma = max(sigma_px)
        k, _, _ = glare_plan(sigma, eye_width, h, self.settings.glare_max_sigma)
        scale = 2**k  # full-resolution pixels per texel of the blurred level

        def draw(vao: Any, fbo: Any, per_texel: int, rect: Callable[[Region], Rect]) -> None:
            """One pass into `fbo`, whose texels are `per_texel` pixels a side, over each
            view's `rect` of its region."""
            self._wait()
            if regions is None:
                vao.render(vertices=3)
                return
            # each view's own rectangle: a box around both would cover the frame between them
            for x, y, rw, rh in (rect(r) for r in regions):
                d = per_texel
                fbo.scissor = (x // d, y // d, -(-rw // d), -(-rh // d))
                vao.render(vertices=3)
            fbo.scissor = None

        # What each pass must cover: the composite the inner rectangle; the vertical blur the
        # texels its bilinear upsampling reads there (the inner one grown by a texel of the
        # blurred level); the horizontal one those columns over the rows the vertical one
        # reads (the outer rectangle's); the downsampling the whole outer rectangle.
        def read(r: Region) -> Rect:
            x, y, rw, rh = r[0]
            x0, y0 = max(0, x - scale), max(0, y - scale)
            return (x0, y0, min(w, x + rw + scale) - x0, min(h, y + rh + scale) - y0)

        def columns(r: Region) -> Rect:
            x, _, rw, _ = read(r)
            return (x, r[1][1], rw, r[1][3])

        src = layer
        cw, ch, ew = w, h, eye_width
        if k:
            # one pass of filtered fetches: `layer` must be filtered LINEAR
            cw, ch, ew = w >> k, h >> k, eye_width >> k
            tex, fbo = self._target(cw, ch, 10)
            views = max(1, w // eye_width)
            prog, vao = self._program("down", k, views)
            src.use(0)
            prog["u_source"].value = 0
            prog["u_eye_width"].value = ew
            lit = np.tile(np.array([0.0, 0.0, 1e9, 1e9], dtype=np.float32), (views, 1))
            for _, _, (x, y, rw, rh) in regions or []:
                lit[min(x // eye_width, views - 1)] = (
                    x >> k,
                    y >> k,
                    (x + rw) >> k,
                    (y + rh) >> k,
                )
            prog["u_lit"].write(lit.tobytes())
            fbo.use()
            fbo.viewport = (0, 0, cw, ch)
            draw(vao, fbo, scale, lambda r: r[1])
            src = tex
        for axis, s in ((0, sigma_px[0] / scale), (1, sigma_px[1] / scale)):
            if s <= 0:
                continue
            taps = max(1, math.ceil(4.0 * s) + 1)
            prog, vao = self._program("blur", taps)
            tex, fbo = self._target(cw, ch, axis)
            src.use(0)
            self._nearest.use(0)
            prog["u_source"].value = 0
            prog["u_direction"].value = (1.0, 0.0) if axis == 0 else (0.0, 1.0)
            prog["u_weights"].write(_weights(s, taps))
            prog["u_eye_width"].value = ew
            fbo.use()
            fbo.viewport = (0, 0, cw, ch)
            draw(vao, fbo, scale, columns if axis == 0 else read)
            src = tex
        self._nearest.clear(0)
        prog, vao = self._program("composite")
        frame.use(0)
        src.use(1)
        if not k:  # read at its texels' centres; a downsampled layer is upsampled LINEAR
            self._nearest.use(1)
        prog["u_frame"].value = 0
        prog["u_blurred"].value = 1
        prog["u_strength"].value = strength
        prog["u_eye_width"].value = eye_width
        prog["u_low_eye_width"].value = ew
        prog["u_blur_scale"].value = (cw / w, ch / h) if k else (1.0, 1.0)
        frame_fbo.use()
        frame_fbo.viewport = (0, 0, w, h)
        # each pixel reads only itself, once, before writing itself: defined after a
        # texture barrier (OpenGL 4.5, 9.3.1)
        self._barrier()
        draw(vao, frame_fbo, 1, lambda r: r[0])
        self._nearest.clear(1)

    def release(self) -> None:
        self._nearest.release()
        for tex, fbo in self._targets.values():
            fbo.release()
            tex.release()
        for vao in self._vao.values():
            vao.release()
        for prog in self._programs.values():
            prog.release()
        self._targets.clear()
        self._vao.clear()
        self._programs.clear()
