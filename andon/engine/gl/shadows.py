"""Shadow maps in one depth atlas of square tiles, cached per light.

A spot takes one perspective tile covering its outer cone; a point light or an emitter takes
six tiles of a cube map (one per face, 90° each) or two dual-paraboloid tiles. Perspective
tiles (spots, cube faces) store the rasteriser's own window depth of the nearest occluder —
a depth-only pass with early depth testing, about 40 % cheaper on a software rasteriser than
writing a distance per fragment — with the near plane at `SHADOW_NEAR_RATIO` · far (or the
light's radius, if larger), which keeps 24-bit depth finer than a twentieth of a texel out
to the far plane. Dual-paraboloid tiles store the distance from the light over the far
distance (their mapping is not linear in clip space). The receiver computes the same
quantity for its kind and compares it with hardware 2×2 filtering (one `sampler2DShadow`
fetch). Tiles are rendered relative to the scene anchor and re-rendered only when their
light's position, aim or cone changed: a still light costs nothing per frame. A light that
changed is rendered at `shadow_moving_resolution` (cheaper, softer edges while it moves);
once it is unchanged its tiles are rendered again at full resolution, one light a frame.
Tiles at the moving resolution live in a texture of their own, cleared whole whenever one of
them is drawn — then every light on moving tiles draws its own again —, since a software
rasteriser clears a scissored tile by drawing it but a whole texture as memory. So that
texture holds only the lights on moving tiles, their tiles side by side, and is as large as
they need: an operator dragging one light pays for clearing its tiles, not the atlas's.
At the lower resolution a cube map renders only the faces that can hold a point the views
see (their frusta, `visible_faces`); a face a later view needs is rendered when it is needed.
Full-resolution tiles are always whole: only those serve the illuminance map. Perspective
tiles leave out the triangles that cannot shadow anything from their light: back faces of
closed parts it is outside of (solids.py) and faces in the scene's supporting planes it is
inside of (supporting.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.geometry import box_corners, photometric_frame
from andon.engine.gl.scene_gpu import GpuSettings, SceneGpu
from andon.engine.gl.settle import Stillness, advance
from andon.engine.gl.shaders import build_program
from andon.engine.lighting import Emitter, PointLight, SpotLight

AnyLight = PointLight | SpotLight | Emitter

# forward, right, up of the six cube faces (lights.glsl CUBE_F, CUBE_R, CUBE_U)
CUBE_FACES = (
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
)
_CUBE_AXES = np.array(CUBE_FACES, dtype=np.float64)  # (face, forward|right|up, 3)
SHADOW_SPOT, SHADOW_CUBE, SHADOW_PARABOLOID = 1, 2, 3
# near plane of perspective tiles over their far distance: window depth then resolves
# far · (far / near) / 2^24 ≈ 6e-5 · far at the far plane (a 512² cube face's texel there is
# 4e-3 · far); occluders nearer the light than this (or its radius) cast no shadow
SHADOW_NEAR_RATIO = 1e-3
# moving textures of different layouts kept allocated (which lights move changes)
MOVING_TARGETS_KEPT = 2
# the spot's map covers its outer cone plus this margin, so the cone edge is never clamped
SPOT_MARGIN_DEG = 2.0
# a cube face counts as seen when a frustum reaches within this slope of it (the receivers'
# normal offset and the 2×2 filter reach a little past a face's edge)
FACE_MARGIN = 0.02


def visible_faces(
    light_position: NDArray[np.float64], frusta: list[NDArray[np.float64]]
) -> set[int]:
    """The cube faces (CUBE_FACES order) of a light at `light_position` that can hold a point
    inside one of `frusta` ((8, 3) corners each, world metres): a face is left out only when
    every corner of every frustum lies outside one of its four side planes."""
    if not frusta:
        return set()
    v = np.stack(frusta) - light_position  # (n, 8, 3)
    reach = (1.0 + FACE_MARGIN) * (v @ _CUBE_AXES[:, 0].T)  # (n, 8, face)
    side = v @ _CUBE_AXES[:, 1:].reshape(12, 3).T  # (n, 8, face · (right, up))
    side = side.reshape(*side.shape[:2], 6, 2)
    # per frustum and face: some corner within each of the four side planes
    inside = np.stack(
        [(sign * side[..., j] <= reach).any(axis=1) for j in (0, 1) for sign in (1.0, -1.0)]
    ).all(axis=0)  # (n, face)
    return {int(k) for k in np.flatnonzero(inside.any(axis=0))}


@dataclass(frozen=True)
class ShadowSlot:
    """Where a light's shadow lives: its first tile, kind, far distance (m), for a spot
    tan of the map's half field of view, and the near plane (m) of perspective tiles."""

    first_tile: int
    kind: int
    far: float
    tan_half: float
    resolution: int  # texels a side of each of its tiles (≤ the atlas's tile size)
    near: float
    moving: bool = False  # in the moving lights' texture (cells of `resolution`), not the atlas

    def receiver_constants(self, tile_size: int) -> tuple[float, ...]:
        """What a receiver needs of this slot (lights.glsl `visibility`), worked out once
        here rather than per pixel: (depth_a, depth_b, texel_k, st_scale) and (texel
        offset and clamp range of a tile's filter footprint, in units of the atlas's
        `tile_size`: half_res, lo, hi).

        texel_k is one shadow texel's size per metre of distance from the light. A receiver
        at distance `dist` is compared half a texel (at that distance) nearer the light:
        at (1 − texel_k / 2) of its distance. Perspective tiles store window depth
        a − b / axial, axial the distance along the tile's forward axis, so with that
        factor folded in: depth_a − depth_b / axial. Paraboloid tiles store distance / far:
        depth_a = 1 / far."""
        res = float(self.resolution)
        if self.kind == SHADOW_PARABOLOID:
            texel_k = 4.0 / res
            depth_a, depth_b, st_scale = 1.0 / self.far, 0.0, 1.0
        else:
            texel_k = (2.0 * self.tan_half if self.kind == SHADOW_SPOT else 2.0) / res
            f, n = self.far, self.near
            depth_a = f / (f - n)
            depth_b = f * n / ((f - n) * (1.0 - 0.5 * texel_k))
            st_scale = 1.0 / self.tan_half
        t = float(tile_size)
        return (depth_a, depth_b, texel_k, st_scale, 0.5 * res / t, 0.5 / t, (res - 0.5) / t)


def _perspective(tan_half: float, near: float, far: float) -> NDArray[np.float64]:
    return np.array(
        [
            [1.0 / tan_half, 0.0, 0.0, 0.0],
            [0.0, 1.0 / tan_half, 0.0, 0.0],
            [0.0, 0.0, (far + near) / (far - near), -2.0 * far * near / (far - near)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def _view(rows: NDArray[np.float64], eye: NDArray[np.float64]) -> NDArray[np.float64]:
    m = np.eye(4)
    m[:3, :3] = rows
    m[:3, 3] = -rows @ eye
    return m


class ShadowAtlas:
    """The depth atlas and the per-light cache. Owned by the engine on its GL thread.
    `copy_texture` (GlContext.copy_texture) clears an atlas tile by copying a cleared one
    over it, as memory: llvmpipe clears a scissored part of a texture by drawing over it,
    ≈ 6× slower (a 1024² tile: 2.4 ms against 0.4 ms), and moves the tiles it holds into
    a larger atlas when lights are added past its size; None, or a GL without the copy:
    the scissored clear, and a larger atlas renders every tile again."""

    def __init__(
        self,
        ctx: Any,
        gpu: SceneGpu,
        settings: GpuSettings,
        copy_texture: Callable[..., bool] | None = None,
    ) -> None:
        self.ctx = ctx
        self._copy_texture = copy_texture
        self._blank: tuple[Any, Any] | None = None  # a cleared tile and its framebuffer
        self.gpu = gpu
        self.settings = settings
        self.res = settings.shadow_resolution
        self._box_corners = box_corners(*gpu.bbox)  # the scene's: every tile's far plane
        self.texture: Any = None
        self.fbo: Any = None
        # tiles at the moving resolution live in a texture of their own, cleared whole
        # (llvmpipe clears a scissored tile by drawing it; a whole texture it clears as
        # memory), with only the moving lights' tiles: its layout fits them
        self.moving_texture: Any = None
        self._moving_fbo: Any = None
        self.moving_cols = 0
        self.moving_rows = 0
        # the last few moving textures by layout, so that lights starting and stopping do
        # not allocate one each time (a clear of fresh memory also faults its pages in)
        self._moving_targets: dict[tuple[int, int], tuple[Any, Any]] = {}
        self.cols = 0
        self.rows = 0
        # what each tile holds now: (light key, face, resolution) — a light is cached when
        # its tiles still hold its key, whatever other lights were drawn since
        self._content: list[tuple[Any, int, int] | None] = []
        # what the moving texture holds: light id → (key, first cell, faces drawn)
        self._moving: dict[str, tuple[Any, int, frozenset[int]]] = {}
        # each light's key and how long it has stood (settle.py: a light moved step by step
        # gets full-resolution tiles only once it has stood for longer than its steps)
        self._still: dict[str, Stillness] = {}
        # each light's run of atlas tiles (first, count), present or absent (_placement)
        self._places: dict[str, tuple[int, int]] = {}
        self._programs: dict[bool, tuple[Any, Any]] = {}
        # a light's perspective tiles leave out the back faces of closed parts it is outside
        # of (solids.py) and the supporting faces it is inside of (supporting.py), over an
        # index buffer per light slot: written when the light is drawn, which happens at
        # most once a frame, so no pending draw still reads it
        self._slot_draws: dict[int, tuple[Any, Any]] = {}
        self.renders = 0  # tiles rendered since creation (tests and the bench read it)

    def _program(self, paraboloid: bool) -> tuple[Any, Any]:
        if paraboloid not in self._programs:
            prog = build_program(self.ctx, "shadow.glsl", {"PARABOLOID": paraboloid})
            vbo = self.gpu.paraboloid_vbo() if paraboloid else self.gpu.shadow_vbo
            vao = self.ctx.vertex_array(prog, [(vbo, "3f", "in_position")])
            self._programs[paraboloid] = (prog, vao)
        return self._programs[paraboloid]

    def _tiles(self, light: AnyLight) -> int:
        if isinstance(light, SpotLight):
            return 1
        return 6 if self.settings.shadow_kind == "cube" else 2

    def _ensure(self, tiles: int) -> bool:
        """Make the atlas hold `tiles`; True when what it held was lost. A larger atlas
        gets the tiles of the one before copied to the same tile numbers (as memory: the
        same texels), so lights added past its size render only their own tiles."""
        if self.texture is not None and self.cols * self.rows >= tiles:
            return False
        cols = max(1, math.ceil(math.sqrt(tiles)))
        rows = max(1, math.ceil(tiles / cols))
        texture, fbo = self._depth_target(cols * self.res, rows * self.res)
        content: list[tuple[Any, int, int] | None] = [None] * (cols * rows)
        kept = False
        if self.texture is not None and self._copy_texture is not None:
            kept = True
            for i, held in enumerate(self._content):
                if held is None:
                    continue
                old = ((i % self.cols) * self.res, (i // self.cols) * self.res)
                new = ((i % cols) * self.res, (i // cols) * self.res)
                rect = (*old, self.res, self.res)
                if not self._copy_texture(self.texture, texture, *new, rect):
                    kept = False
                    break
                content[i] = held
        if kept:
            self.fbo.release()
            self.texture.release()
        else:
            self._release_textures()
            content = [None] * (cols * rows)
        self.texture, self.fbo = texture, fbo
        self.cols, self.rows = cols, rows
        self._content = content
        return not kept

    def _placement(self, lights: list[AnyLight]) -> dict[str, int]:
        """The first atlas tile of each light's run of tiles. A light keeps its run while
        it casts shadows, and a light that stops (switched off, culled) keeps it while no
        other needs the room, so that switching one light off or on re-renders no other
        light's tiles (nor its own, when they still hold it); absent lights give way
        oldest first, and only when the present ones cannot fit otherwise are they laid
        out afresh."""
        count = {light.id: self._tiles(light) for light in lights}
        if self._ensure(sum(count.values())):
            self._places = {}
        places = {i: r for i, r in self._places.items() if count.get(i, r[1]) == r[1]}
        cap = self.cols * self.rows
        for light_id, n in count.items():
            while light_id not in places:
                taken = [False] * cap
                for first, m in places.values():
                    taken[first : first + m] = [True] * m
                free = next((f for f in range(cap - n + 1) if not any(taken[f : f + n])), None)
                if free is not None:
                    places[light_id] = (free, n)
                    continue
                absent = [i for i in places if i not in count]
                if absent:
                    del places[absent[0]]
                    continue
                # the present lights' runs leave no room: lay them all out afresh
                places, first = {}, 0
                for i, m in count.items():
                    places[i] = (first, m)
                    first += m
        # the present lights last: absent ones are given up in the order they left
        for light_id in count:
            places[light_id] = places.pop(light_id)
        self._places = places
        return {i: places[i][0] for i in count}

    @property
    def _moving_res(self) -> int:
        return min(self.settings.shadow_moving_resolution or self.res, self.res)

    def _depth_target(self, width: int, height: int) -> tuple[Any, Any]:
        tex = self.ctx.depth_texture((width, height))
        tex.compare_func = "<="
        f = self.ctx.NEAREST if self.settings.shadow_filter == "nearest" else self.ctx.LINEAR
        tex.filter = (f, f)
        tex.repeat_x = tex.repeat_y = False
        return tex, self.ctx.framebuffer(depth_attachment=tex)

    def _moving_target(self, cells: int) -> None:
        """Make the moving texture one of `cells` cells of the moving resolution (a row of
        them, as many rows as the GL's texture size needs), cleared."""
        res = self._moving_res
        cols = max(1, min(cells, self.ctx.info["GL_MAX_TEXTURE_SIZE"] // res))
        layout = (cols, math.ceil(cells / cols))
        target = self._moving_targets.pop(layout, None)
        if target is None:
            if len(self._moving_targets) >= MOVING_TARGETS_KEPT:
                oldest = next(iter(self._moving_targets))
                tex, fbo = self._moving_targets.pop(oldest)
                fbo.release()
                tex.release()
            target = self._depth_target(layout[0] * res, layout[1] * res)
        self._moving_targets[layout] = target  # the most recent last
        self.moving_texture, self._moving_fbo = target
        self.moving_cols, self.moving_rows = layout
        self._moving_fbo.use()
        self._moving_fbo.clear(depth=1.0)

    def _clear_tile(self, viewport: tuple[int, int, int, int]) -> None:
        """Clear the atlas's tile at `viewport` to the far depth."""
        if self._copy_texture is not None:
            if self._blank is None:
                self._blank = self._depth_target(self.res, self.res)
                self._blank[1].clear(depth=1.0)
            if self._copy_texture(self._blank[0], self.texture, viewport[0], viewport[1]):
                return
        self.fbo.clear(depth=1.0, viewport=viewport)

    def _release_textures(self) -> None:
        if self._blank is not None:
            self._blank[1].release()
            self._blank[0].release()
            self._blank = None
        if self.texture is not None:
            self.fbo.release()
            self.texture.release()
        for tex, fbo in self._moving_targets.values():
            fbo.release()
            tex.release()
        self._moving_targets.clear()
        self._moving = {}
        self.texture = self.fbo = self.moving_texture = self._moving_fbo = None

    def cell_size(self, slot: ShadowSlot) -> int:
        """Texels a side of the cells of the texture `slot` lives in."""
        return slot.resolution if slot.moving else self.res

    @property
    def atlas_uniform(self) -> tuple[float, float, float, float]:
        """lights.glsl `u_atlas`: (columns, 1 / columns, 1 / rows, 0)."""
        return (float(self.cols), 1.0 / self.cols, 1.0 / self.rows, 0.0)

    @property
    def moving_atlas_uniform(self) -> tuple[float, float, float, float]:
        """lights.glsl `u_atlas_moving`: the same of the moving texture."""
        cols, rows = max(self.moving_cols, 1), max(self.moving_rows, 1)
        return (float(cols), 1.0 / cols, 1.0 / rows, 0.0)

    def update(
        self,
        lights: list[AnyLight],
        frusta: list[NDArray[np.float64]] | None = None,
        shells: list[tuple[NDArray[np.float64], float]] | None = None,
    ) -> dict[str, ShadowSlot]:
        """Slots for every shadow-casting light, re-rendering only lights that changed.
        `frusta` ((8, 3) world corners of each view's frustum): cube maps at the moving
        resolution render only the faces these can see (None: every face). `shells`
        (world centre, radius of each enabled emitter's shell): receivers off the scene's
        geometry, which decide the faces that shadow nothing (supporting.py)."""
        rel_shells = [
            (np.asarray(c, dtype=np.float64) - self.gpu.anchor, r) for c, r in shells or []
        ]
        if not lights:
            return {}
        place = self._placement(lights)
        slots: dict[str, ShadowSlot] = {}
        full = self.res
        moving = self._moving_res
        stills: dict[str, Stillness] = {}
        # first the lights whose full-resolution tiles hold them, or that have stood long
        # enough to count as stopped (settle.py) and get them now (one light a frame, so
        # that lights stopping together do not make one slow frame); the others take
        # moving tiles
        pending: list[tuple[AnyLight, int, Any, set[int], NDArray[np.bool_]]] = []
        upgraded = False
        for light in lights:
            idle = self._idle(light, rel_shells)
            key = (*self._key(light), idle.tobytes())
            still = stills[light.id] = advance(self._still.get(light.id), key)
            n = self._tiles(light)
            first = place[light.id]
            if self._content[first : first + n] == [(key, k, full) for k in range(n)]:
                slots[light.id] = self._slot(light, first, full)
                continue
            if moving == full or (not upgraded and still.settled):
                slots[light.id] = self._render(light, first, full, set(range(n)), idle, first)
                self._content[first : first + n] = [(key, k, full) for k in range(n)]
                upgraded = upgraded or moving < full
                continue
            faces = set(range(n))
            if frusta is not None and n == 6:
                faces = visible_faces(np.asarray(light.position, dtype=np.float64), frusta)
            pending.append((light, first, key, faces, idle))
        self._still = stills
        if not pending:
            return slots
        # moving tiles. Held where the moving texture has each such light's faces for its
        # key. Lights all standing since they were drawn there (waiting for their turn at
        # full resolution), some of whose faces are missing, are drawn again in the cells
        # they had: a tile's texels depend on where in the texture it is rasterised, so
        # those of a standing light stay as they were. Otherwise the texture is made for
        # these lights' tiles side by side. Either way it is cleared whole, and each light
        # draws the faces it needs.
        held = {
            light.id: r
            for light, _, key, _, _ in pending
            if (r := self._moving.get(light.id)) is not None and r[0] == key
        }
        standing = len(held) == len(pending)
        if standing and all(faces <= held[light.id][2] for light, _, _, faces, _ in pending):
            for light, *_ in pending:
                slots[light.id] = self._slot(light, held[light.id][1], moving, True)
            return slots
        if standing:
            cells = {light_id: r[1] for light_id, r in held.items()}
            self._moving_fbo.use()
            self._moving_fbo.clear(depth=1.0)
        else:
            cells, used = {}, 0
            for light, *_ in pending:
                cells[light.id] = used
                used += self._tiles(light)
            self._moving_target(used)
        self._moving = {}
        for light, first, key, faces, idle in pending:
            cell = cells[light.id]
            slots[light.id] = self._render(light, cell, moving, faces, idle, first)
            self._moving[light.id] = (key, cell, frozenset(faces))
        return slots

    def _key(self, light: AnyLight) -> tuple[Any, ...]:
        cone = light.outer_angle if isinstance(light, SpotLight) else None
        return (
            self.settings.shadow_kind,
            light.kind,
            light.position,
            light.direction,
            light.roll,
            light.radius,
            cone,
        )

    def _idle(
        self, light: AnyLight, shells: list[tuple[NDArray[np.float64], float]]
    ) -> NDArray[np.bool_]:
        """Which supporting faces (supporting.py) the light's perspective tiles leave out."""
        faces = self.gpu.shadow_supporting
        if not faces.any or self._tiles(light) == 2:  # dual-paraboloid tiles draw them all
            return np.zeros(len(faces.index), dtype=bool)
        return faces.idle(np.asarray(light.position, dtype=np.float64) - self.gpu.anchor, shells)

    def _slot(
        self, light: AnyLight, first_tile: int, resolution: int, moving: bool = False
    ) -> ShadowSlot:
        far = self._far(np.asarray(light.position, dtype=np.float64))
        near = max(light.radius, far * SHADOW_NEAR_RATIO)
        if isinstance(light, SpotLight):
            tan_half = math.tan(math.radians(min(light.outer_angle + SPOT_MARGIN_DEG, 89.0)))
            return ShadowSlot(first_tile, SHADOW_SPOT, far, tan_half, resolution, near, moving)
        kind = SHADOW_CUBE if self.settings.shadow_kind == "cube" else SHADOW_PARABOLOID
        return ShadowSlot(first_tile, kind, far, 1.0, resolution, near, moving)

    def _far(self, lp: NDArray[np.float64]) -> float:
        corners = self._box_corners
        return float(np.linalg.norm(corners - lp, axis=1).max()) * 1.01 + 1e-6

    def _render(
        self,
        light: AnyLight,
        first_tile: int,
        resolution: int,
        faces: set[int],
        idle: NDArray[np.bool_],
        atlas_tile: int,
    ) -> ShadowSlot:
        """Render the tiles `faces` (indices among the light's tiles) of `light` from
        `first_tile` on, without the supporting faces `idle` (`_idle`): into the atlas at
        full resolution, each tile cleared first, otherwise into the moving texture
        (cleared whole by `update`). `atlas_tile`: the light's first tile in the atlas,
        whichever texture it is drawn into (it names the light's index buffer)."""
        anchor = self.gpu.anchor
        lp = np.asarray(light.position, dtype=np.float64)
        basis = photometric_frame(light.direction, light.roll)
        rel = lp - anchor
        moving = resolution < self.res
        fbo = self._moving_fbo if moving else self.fbo
        fbo.use()
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.disable(self.ctx.CULL_FACE)
        slot = self._slot(light, first_tile, resolution, moving)
        far, near = slot.far, slot.near
        views: list[tuple[NDArray[np.float64], NDArray[np.float64] | None]]
        if slot.kind == SHADOW_SPOT:
            views = [(basis.T, _perspective(slot.tan_half, near, far))]
        elif slot.kind == SHADOW_CUBE:
            views = [
                (np.array([r, u, f], dtype=np.float64), _perspective(1.0, near, far))
                for f, r, u in CUBE_FACES
            ]
        else:
            bx, by, ax = basis[:, 0], basis[:, 1], basis[:, 2]
            views = [(np.array([bx, by, ax]), None), (np.array([bx, -by, -ax]), None)]
        paraboloid = slot.kind == SHADOW_PARABOLOID
        prog, vao = self._program(paraboloid)
        count = -1
        if not paraboloid and (self.gpu.shadow_solids.any or idle.any()):
            vao, count = self._occluders(atlas_tile, rel, prog, idle)
        prog["u_anchor_to_origin"].value = (0.0, 0.0, 0.0)
        if paraboloid:  # perspective tiles store window depth: no light position, no far
            prog["u_light"].value = tuple(rel.astype(np.float32))
            prog["u_far"].value = far
        for k, (rows, proj) in enumerate(views):
            if k not in faces:
                continue
            t = first_tile + k
            cell = self.cell_size(slot)
            cols = self.moving_cols if moving else self.cols
            vp = ((t % cols) * cell, (t // cols) * cell, resolution, resolution)
            fbo.viewport = vp
            if not moving:
                self._clear_tile(vp)
                fbo.use()
            if proj is None:
                prog["u_basis_x"].value = tuple(rows[0])
                prog["u_basis_y"].value = tuple(rows[1])
                prog["u_axis"].value = tuple(rows[2])
            else:
                clip = proj @ _view(rows, rel)
                prog["u_clip_from_origin"].write(clip.T.astype(np.float32).tobytes())
            vao.render(vertices=count)
            self.renders += 1
        return slot

    def _occluders(
        self, first_tile: int, light_rel: NDArray[np.float64], prog: Any, idle: NDArray[np.bool_]
    ) -> tuple[Any, int]:
        """A vertex array over the shadow geometry without the back faces the light at
        `light_rel` (anchor-relative) cannot see and the supporting faces `idle`, and its
        vertex count."""
        if first_tile not in self._slot_draws:
            n = self.gpu.shadow_vbo.size // 12
            ibo = self.ctx.buffer(reserve=4 * n)
            fmt = [(self.gpu.shadow_vbo, "3f", "in_position")]
            self._slot_draws[first_tile] = (ibo, self.ctx.vertex_array(prog, fmt, ibo, 4))
        ibo, vao = self._slot_draws[first_tile]
        keep = ~self.gpu.shadow_solids.hidden(light_rel)
        keep[self.gpu.shadow_supporting.index[idle]] = False
        tri = np.flatnonzero(keep)
        ibo.write((3 * tri[:, None] + np.arange(3)).astype(np.int32).tobytes())
        return vao, 3 * len(tri)

    def release(self) -> None:
        for ibo, vao in self._slot_draws.values():
            vao.release()
            ibo.release()
        self._slot_draws.clear()
        for prog, vao in self._programs.values():
            vao.release()
            prog.release()
        self._programs.clear()
        self._release_textures()
