"""The forward path of the GL engine: a depth pre-pass, then each visible pixel shaded once
where it is rasterised (no G-buffer), and glare worked only around the emitters.

With `GpuSettings.live_scale` > 1 the per-pixel lights' ΔE is worked out first in a pass at
a reduced resolution (its own depth pre-pass, live.glsl) and the shading pass interpolates it
among the texels of each pixel's own plane (shade.glsl).

The scene's supporting faces (a room's walls, floor and ceiling: supporting.py) come last
in the order, in runs of their own; from an eye inside all their planes nothing lies behind
them, so the pre-pass leaves them out and the shading pass draws them after the rest,
tested against it: their hidden pixels are rejected before they are shaded (the demo's still
frame shaded ≈ 709k fragments for 614k pixels before, ≈ 632k with it).

Programs are specialised per triangle group (layer, table materials or not), so table
lookups exist only in the programs of table materials (llvmpipe runs both sides of a branch
wherever a block's pixels differ, as they do at the edges between materials). The
shading pass tests depth for equality with the pre-pass, whose program computes the same
invariant clip position; where triangles tie at the stored depth the pre-pass keeps the
first drawn (as the G-buffer does) and the shading pass draws in reverse, so that the same
triangle wins.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.gl.cameras import (
    AnyLight,
    Camera,
    Rect,
    draw_shells,
    geometry_uniforms,
    grow_rect,
)
from andon.engine.gl.glare_pass import GlarePass, Region
from andon.engine.gl.reach import group_order
from andon.engine.gl.scene_gpu import SceneGpu
from andon.engine.gl.shaders import build_program, members
from andon.engine.gl.shell_meshes import ShellMeshes

Draw = tuple[Any, Any, int]  # program, vertex array, index of its run of triangles

# colour masks of a glare frame's framebuffer (8-bit codes, glare layer)
_ON, _OFF = (True, True, True, True), (False, False, False, False)
_ONLY_FINAL = (_ON, _OFF)
_ONLY_LAYER = (_OFF, _ON)
_ALL = (_ON, _ON)


@dataclass(frozen=True)
class ForwardPrograms:
    """The programs of one frame's variant: each triangle group's draw, groups and their
    triangles in reverse vertex-buffer order (over the reversed index buffer, for the
    equality pass's ties), the shells', the background's."""

    reversed_groups: list[Draw]
    shell: tuple[Any, Any]
    background: tuple[Any, Any]
    # LIVE_REDUCED frames: the reduced-resolution ΔE program of each layer (1, 2) drawn
    live: dict[int, tuple[Any, Any]]
    # frames with an emitter whose shell is a mesh: its program (shell.glsl's MESH variant)
    # and the vertex array of each mesh, by its path in the bundle
    shell_mesh: Any = None
    shell_mesh_vao: Callable[[str], Any] | None = None

    def all(self) -> list[Any]:
        """Every program of the frame's passes."""
        return [
            *(d[0] for d in self.reversed_groups),
            self.shell[0],
            self.background[0],
            *(p for p, _ in self.live.values()),
            *([self.shell_mesh] if self.shell_mesh is not None else []),
        ]

    def mesh_draw(self, relpath: str) -> tuple[Any, Any]:
        """(program, vertex array) of the shell mesh `relpath` (cameras.draw_shells)."""
        if self.shell_mesh is None or self.shell_mesh_vao is None:
            raise RuntimeError("the frame's programs were made without shell meshes")
        return self.shell_mesh, self.shell_mesh_vao(relpath)


class ForwardPath:
    """Owns the forward programs and their vertex arrays (cached per variant) on the
    engine's GL thread; `release()` frees them."""

    def __init__(
        self,
        ctx: Any,
        gpu: SceneGpu,
        material_index: Callable[[str], int],
        default_material: int,
        glare: GlarePass,
        shells: ShellMeshes,
    ) -> None:
        self.ctx = ctx
        self.gpu = gpu
        self.shells = shells
        self.material_index = material_index
        self.default_material = default_material
        self.glare_pass = glare
        self._cache: dict[tuple[Any, ...], tuple[Any, Any]] = {}
        # the frame's triangle order (grouped by light mask, reach.py), and each view's part
        # of it without the back faces it cannot see (solids.py): in order for the
        # pre-pass, reversed for the shading pass's ties, the views one after another
        self._views_held = 0
        self._order_ibo: Any = None
        self._reversed_ibo: Any = None
        self._arranged: bytes | None = b"unset"
        self._culled: tuple[bytes | None, bytes, int] | None = None  # what _cull last wrote for
        self._order = np.zeros(0, dtype=np.int64)
        self._runs: list[tuple[int, int, int, int]] = []
        self._first_last_run = 0  # the runs from here on hold the supporting faces
        self._hull_last = False  # this frame draws them last (every eye inside their planes)
        # per view: (first triangle of its part, its length, each run's (start, count))
        self._view_runs: list[tuple[int, int, NDArray[np.int64]]] = []

    def _program(self, name: str, defines: dict[str, Any]) -> tuple[Any, Any]:
        key = (name, *sorted(defines.items()))
        if key not in self._cache:
            prog = build_program(self.ctx, name, defines)
            layout: list[tuple[Any, ...]]
            if name in ("forward.glsl", "live.glsl"):
                attrs = ("in_position", "in_normal", "in_uv", "in_ids")
                layout = [(self.gpu.vbo, "3f 3f 2f 3f", *attrs)]
            elif name == "shell.glsl":
                layout = [(self.gpu.cube, "3f", "in_corner")]
            elif name == "depth.glsl":
                layout = [(self.gpu.vbo, "3f 32x", "in_position")]
            else:
                layout = []
            # a variant may not read every attribute (CG objects have no lightmap uv); the
            # shading groups draw over the reversed order, the pre-passes over the order
            ibo = {
                "forward.glsl": self._reversed_ibo,
                "live.glsl": self._reversed_ibo,
                "depth.glsl": self._order_ibo,
            }.get(name)
            if name in ("forward.glsl", "live.glsl", "depth.glsl") and ibo is None:
                raise RuntimeError("ForwardPath.hold(views) must come first")
            vao = self.ctx.vertex_array(prog, layout, ibo, 4, skip_errors=True)
            self._cache[key] = (prog, vao)
        return self._cache[key]

    def programs(
        self,
        defines: dict[str, Any],
        masks: NDArray[np.int64] | None = None,
        shell_meshes: bool = False,
    ) -> ForwardPrograms:
        """The programs for a frame with the relight `defines` (engine.py); `masks`: the
        light mask of each surface triangle (reach.py), None for every light everywhere.
        LIVE_REDUCED in `defines`: the surfaces read the per-pixel lights' ΔE from the
        reduced-resolution pass (`live_pass`), whose programs come with them. With
        `shell_meshes` (an emitter's shell is a mesh) the MESH shell program comes too."""
        base = {k: v for k, v in defines.items() if k not in ("N_VIEWS", "GLARE")}
        # in a glare frame the shells write the glare layer too
        glare = bool(defines.get("GLARE"))
        self._arrange(masks)
        per_pixel = dict(base, LIVE_REDUCED=False)  # shells are lit from inside, per pixel
        live: dict[int, tuple[Any, Any]] = {}
        if base.get("LIVE_REDUCED"):
            for layer in sorted({self._layer(run) for run in range(len(self._runs))}):
                live[layer] = self._program(
                    "live.glsl", dict(per_pixel, LAYER=layer, LIVE_PASS=True)
                )
        shell = dict(per_pixel, FORWARD=True, GLARE_LAYER=glare)
        mesh = self._program("shell.glsl", dict(shell, MESH=True))[0] if shell_meshes else None
        return ForwardPrograms(
            self._groups(base),
            self._program("shell.glsl", shell),
            self._background(base),
            live,
            mesh,
            (lambda relpath: self.shells.vertex_array(mesh, relpath)) if mesh is not None else None,
        )

    def _layer(self, run: int) -> int:
        """The layer (1 surface, 2 CG) of the triangles of run `run`."""
        return int(list(self.gpu.draws)[self._runs[run][0]][0])

    def hold(self, views: int) -> None:
        """Make the order buffers hold `views` views (programs are rebuilt when they grow)."""
        if views <= self._views_held:
            return
        if self._order_ibo is not None:
            self.release()
        n = self.gpu.n_vertices * max(views, 2)
        self._order_ibo = self.ctx.buffer(reserve=4 * n)
        self._reversed_ibo = self.ctx.buffer(reserve=4 * n)
        self._views_held = max(views, 2)

    def _arrange(self, masks: NDArray[np.int64] | None) -> None:
        """Order the triangles by (group, light mask) for this frame's draws."""
        key = None if masks is None else masks.tobytes()
        if key == self._arranged:
            return
        n_tri = self.gpu.n_vertices // 3
        mask = np.full(n_tri, -1, dtype=np.int64)  # -1: every light
        if masks is not None:
            first, count = self.gpu.surface_triangles
            mask[first : first + count] = masks
        last = self.gpu.triangle_hull
        self._order, self._runs = group_order(self.gpu.triangle_group, mask, last)
        self._first_last_run = sum(1 for r in self._runs if not last[self._order[r[2]]])
        self._arranged = key

    def _cull(self, cameras: Sequence[Camera]) -> None:
        """Each view's part of the order: without the back faces of closed parts it is
        outside of (solids.py). The parts are rewritten only when the order or a view's set
        of hidden faces changed (a moving eye seldom crosses a face's plane)."""
        solids = self.gpu.solids
        hidden = [
            solids.hidden(np.asarray(cam.view.pose.position, dtype=np.float64) - self.gpu.anchor)
            for cam in cameras
        ]
        written = (self._arranged, b"".join(np.packbits(x).tobytes() for x in hidden), len(cameras))
        if self._culled == written:
            return
        starts = np.array([r[2] for r in self._runs], dtype=np.int64)
        ends = starts + np.array([r[3] for r in self._runs], dtype=np.int64)
        order_parts, reversed_parts = [], []
        self._view_runs = []
        base = 0
        for view_hidden in hidden:
            kept = ~view_hidden[self._order]
            before = np.concatenate([[0], np.cumsum(kept)])
            runs = np.stack([before[starts], before[ends] - before[starts]], 1)
            part = self._order[kept]
            self._view_runs.append((base, len(part), runs))
            corners = (3 * part[:, None] + np.arange(3)).astype(np.int32)
            order_parts.append(corners)
            reversed_parts.append(corners[::-1])
            base += len(part)
        self._order_ibo.write(np.ascontiguousarray(np.concatenate(order_parts)).tobytes())
        self._reversed_ibo.write(np.ascontiguousarray(np.concatenate(reversed_parts)).tobytes())
        self._culled = written

    def _groups(self, base: dict[str, Any]) -> list[Draw]:
        """The shading draws, in the reverse of the pre-pass's order."""
        keys = list(self.gpu.draws)
        draws: list[Draw] = []
        for run in reversed(range(len(self._runs))):
            group, mask, _, _ = self._runs[run]
            layer, table, closed = keys[group]
            d = dict(base, LAYER=layer, HAS_TABLE=table)
            d["ONLY_TABLES"] = self.gpu.only_tables[keys[group]]
            if closed >= 0:  # one material whose tables are compiled in
                d.update(self.gpu.closed_table(closed))
            if mask >= 0:
                d["SLOT_MASK"] = mask
            prog, vao = self._program("forward.glsl", d)
            draws.append((prog, vao, run))
        return draws

    def _background(self, base: dict[str, Any]) -> tuple[Any, Any]:
        return self._program(
            "background.glsl",
            {
                "N_MAT": base["N_MAT"],
                "HAS_TABLE": self.gpu.is_table_material(self.default_material),
                "N_TABLE_ROWS": base["N_TABLE_ROWS"],
                "LUT_SIZE": base["LUT_SIZE"],
            },
        )

    def depth_prepass(
        self,
        cameras: Sequence[Camera],
        fbo: Any,
        w: int,
        h: int,
        alpha: float = 0.0,
        surfaces: bool = True,
        all_faces: bool = False,
    ) -> None:
        """Depth of the nearest surface or CG object per pixel of `fbo`, views of `w`×`h`
        side by side (shells write their own depth in the first shading pass: they are
        small); colour targets of `fbo` are cleared to (0, 0, 0, `alpha`). `surfaces`
        False: the depth is only cleared, for a shading pass that finds it itself
        (`shade(prepassed=False)`). From an eye inside the supporting faces' planes (every
        view's) they are left out, for `shade` to draw last, unless `all_faces`."""
        ctx = self.ctx
        fbo.depth_mask = True
        fbo.use()
        fbo.viewport = (0, 0, len(cameras) * w, h)
        fbo.clear(0.0, 0.0, 0.0, alpha, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.depth_func = "<"
        ctx.disable(ctx.CULL_FACE)
        self._cull(cameras)
        anchor = self.gpu.anchor
        self._hull_last = self._first_last_run < len(self._runs) and all(
            self.gpu.hull.inside(np.asarray(cam.view.pose.position, dtype=np.float64) - anchor)
            for cam in cameras
        )
        if not surfaces:
            return
        prog, vao = self._program("depth.glsl", {})
        for i, cam in enumerate(cameras):
            fbo.viewport = (i * w, 0, w, h)
            geometry_uniforms(prog, cam)
            first, length, runs = self._view_runs[i]
            if self._hull_last and not all_faces:
                length = int(runs[self._first_last_run][0])  # the faces before them
            vao.render(first=3 * first, vertices=3 * length)

    def live_pass(
        self, programs: ForwardPrograms, cameras: Sequence[Camera], fbo: Any, w: int, h: int
    ) -> None:
        """ΔE of the per-pixel lights into `fbo` (a float target and its own depth), views
        of `w`×`h` side by side (the reduced size): its own depth pre-pass, then each
        visible pixel once (live.glsl)."""
        # a plane key nothing matches; every face, as this pass tests them all for equality
        self.depth_prepass(cameras, fbo, w, h, alpha=1e30, all_faces=True)
        self.ctx.depth_func = "=="
        fbo.depth_mask = False
        draws = [
            (*programs.live[self._layer(run)], run) for run in reversed(range(len(self._runs)))
        ]
        self._draw_groups(draws, cameras, fbo, w, h)

    def shade(
        self,
        programs: ForwardPrograms,
        cameras: Sequence[Camera],
        slot_lights: Sequence[AnyLight],
        fbo: Any,
        w: int,
        h: int,
        glare: bool = False,
        prepassed: bool = True,
    ) -> None:
        """Shade every visible pixel after the depth pre-pass; the shells add their own
        depth. `fbo`: the 8-bit frame, or in a `glare` frame its glare framebuffer (8-bit
        codes, glare layer), whose colour masks choose the targets: the surfaces write the
        first, the shells both (a software rasteriser finishes its scene whenever the
        framebuffer changes).
        `prepassed` False (no pre-pass drew the surfaces' depth): the surfaces test
        less-or-equal and write their depth, so the nearest fragment is the one kept and,
        drawn in the reverse order, ties go to the same triangle as with the pre-pass's
        equality test — a hidden fragment drawn before what hides it is shaded too.
        Where the pre-pass left the supporting faces out, they follow the rest, tested
        strictly nearer and written: a surface touching one keeps the pixels they tie on
        (where an object meets a wall the reference sees the object: the demo's frames
        differed from it by 20–69 codes on ≈ 18 such pixels drawn the other way)."""
        ctx = self.ctx
        for prog in programs.all():
            if "u_output_scale" in members(prog):  # not the reduced-resolution pass's
                prog["u_output_scale"].value = 1.0 / 255.0
        # with a pre-pass: only the stored nearest depth passes, and it stays as it is
        test, write = ("==", False) if prepassed else ("<=", True)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.depth_func = test
        fbo.depth_mask = write
        fbo.use()
        background: Draw = (*programs.background, -1)
        if glare:
            fbo.color_mask = _ONLY_FINAL
        if self._hull_last:
            split, groups = self._first_last_run, programs.reversed_groups
            self._draw_groups([d for d in groups if d[2] < split], cameras, fbo, w, h)
            ctx.depth_func = "<"
            fbo.depth_mask = True
            self._draw_groups([d for d in groups if d[2] >= split], cameras, fbo, w, h)
            ctx.depth_func = test
            fbo.depth_mask = write
            self._draw_groups([background], cameras, fbo, w, h)
        else:
            self._draw_groups([*programs.reversed_groups, background], cameras, fbo, w, h)
        if glare:
            fbo.color_mask = _ALL
        # shells are not in the pre-pass: they write their depth over what they hide
        ctx.depth_func = "<"
        fbo.depth_mask = True
        for i, cam in enumerate(cameras):
            fbo.viewport = (i * w, 0, w, h)
            draw_shells(*programs.shell, cam, slot_lights, self.material_index, programs.mesh_draw)

    def _draw_groups(
        self,
        draws: Sequence[Draw],
        cameras: Sequence[Camera],
        fbo: Any,
        w: int,
        h: int,
    ) -> None:
        """Each draw (its run of triangles; -1: a full-screen triangle) in every view of
        `fbo` (`w`×`h` each, side by side)."""
        # each program draws every view before the next is bound: half the program changes
        for prog, vao, run in draws:
            for i, cam in enumerate(cameras):
                if run >= 0:
                    # run `run` of view i's part, in that part's reversed order
                    first, length, runs = self._view_runs[i]
                    start, count = (int(x) for x in runs[run])
                    if count == 0:
                        continue
                    span = (3 * (first + length - start - count), 3 * count)
                else:
                    span = (0, 3)
                fbo.viewport = (i * w, 0, w, h)
                if "u_clip_from_anchor" in members(prog):  # not the background's
                    geometry_uniforms(prog, cam)
                if "u_inv_exposure" in members(prog):  # CG objects do not read the capture
                    prog["u_inv_exposure"].value = 1.0 / cam.view.exposure
                vao.render(first=span[0], vertices=span[1])

    def glare_rects(
        self, footprints: Sequence[Rect | None], sigma_px: tuple[float, float], w: int, h: int
    ) -> list[Region | None]:
        """Each view's (inner, outer, lit) rectangles (x, y, w, h in the side-by-side
        frame; None where no shell is in view): the blur has a finite support, so outside
        each shell's screen rectangle grown by it (inner) the glare is exactly zero, and the
        glare of the inner one reads the layer only inside the outer one; the shells write
        the layer only inside their own rectangle, which aligned to the downsampling's
        blocks is the lit one (the outer one where the layer is blurred as it is).
        `footprints`: each view's `shell_rect` (cameras.py)."""
        support, align = self.glare_pass.support(sigma_px, w, h)
        regions: list[Region | None] = []
        for i, fp in enumerate(footprints):
            if fp is None:
                regions.append(None)
                continue
            outer = grow_rect(fp, 2 * support, i * w, w, h, align)
            lit = grow_rect(fp, 0, i * w, w, h, align) if align > 1 else outer
            regions.append((grow_rect(fp, support, i * w, w, h, 1), outer, lit))
        return regions

    def clear_layer(self, glare_fbo: Any, regions: Sequence[Region | None]) -> None:
        """Zero the glare layer (the second target of `glare_fbo`) in the lit rectangles,
        before the shading pass, whose shells write their codes into it (the glare passes
        read the layer outside them as zero: llvmpipe clears by drawing, so by the area)."""
        glare_fbo.depth_mask = False  # clear() would clear the shared depth buffer too
        glare_fbo.color_mask = _ONLY_LAYER
        glare_fbo.use()
        for r in regions:
            if r is not None:
                glare_fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=r[2])
        glare_fbo.color_mask = _ALL

    def glare(
        self,
        regions: Sequence[Region | None],
        targets: dict[str, Any],
        sigma_px: tuple[float, float],
        strength: float,
        w: int,
    ) -> None:
        """Glare around the emitters only (`glare_rects`): outside the inner rectangles the
        8-bit frame the shading pass wrote stays; inside, the glare layer (the shells'
        codes, written by the shading pass into the cleared lit rectangles) is blurred and
        added to it."""
        self.ctx.disable(self.ctx.DEPTH_TEST)
        self.glare_pass.run(
            targets["final"],
            targets["layer"],
            w,
            sigma_px,
            strength,
            targets["final_fbo"],
            regions=[r for r in regions if r is not None],
        )

    def release(self) -> None:
        for prog, vao in self._cache.values():
            vao.release()
            prog.release()
        self._cache.clear()
        if self._order_ibo is not None:
            self._order_ibo.release()
            self._reversed_ibo.release()
            self._order_ibo = self._reversed_ibo = None
        self._views_held = 0
        self._arranged = b"unset"
        self._culled = None
