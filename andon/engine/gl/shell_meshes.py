"""Emitter shells given as meshes of the bundle (`Emitter.shell_mesh`): their vertex buffers
for shell.glsl's MESH variant, and what a frame needs to know of any shell's shape — the
box that holds its pixels, the sphere about the light that holds it (the near plane) and
how near it comes to its light (the culling bound)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import SceneBundle
from andon.engine.gl.cameras import TriangleBounds
from andon.engine.lighting import Emitter


@dataclass(frozen=True)
class ShellShape:
    """A shell in its light's frame at unit scale (metres once times `shell_radius`): `lo`,
    `hi` its bounding box, `outer` the farthest any of it lies from the light, `inner` a
    lower bound of the nearest (0 where it passes through the light)."""

    lo: NDArray[np.float64]
    hi: NDArray[np.float64]
    outer: float
    inner: float


SPHERE = ShellShape(-np.ones(3), np.ones(3), 1.0, 1.0)


class ShellMeshes:
    """The shell meshes of one bundle, loaded and uploaded on first use (GL thread), with
    the vertex arrays that feed them to programs; `release()` frees both."""

    def __init__(self, ctx: Any, bundle: SceneBundle) -> None:
        self.ctx = ctx
        self.bundle = bundle
        self._shapes: dict[str, ShellShape] = {}
        self._buffers: dict[str, tuple[Any, int]] = {}
        self._arrays: dict[tuple[Any, str], Any] = {}  # (program, mesh path) → vertex array

    def shape(self, light: Emitter) -> ShellShape:
        """The shape of `light`'s shell: its mesh's (InputError when the bundle cannot load
        it), or the sphere."""
        relpath = light.shell_mesh
        if relpath is None:
            return SPHERE
        if relpath not in self._shapes:
            mesh = self.bundle.shell_mesh(relpath)
            corners = mesh.vertices[mesh.faces]
            inner = TriangleBounds.of(corners).min_distance(np.zeros(3))
            self._shapes[relpath] = ShellShape(
                mesh.vertices.min(axis=0),
                mesh.vertices.max(axis=0),
                float(np.linalg.norm(mesh.vertices, axis=1).max()),
                max(0.0, inner),
            )
        return self._shapes[relpath]

    def buffer(self, relpath: str) -> tuple[Any, int]:
        """(vertex buffer of (position, unit vertex normal) float32 rows, three a triangle;
        its vertex count) of the shell mesh `relpath`."""
        if relpath not in self._buffers:
            mesh = self.bundle.shell_mesh(relpath)
            rows = np.concatenate(
                [mesh.vertices[mesh.faces], mesh.vertex_normals()[mesh.faces]], axis=2
            ).reshape(-1, 6)
            buf = self.ctx.buffer(np.ascontiguousarray(rows, dtype=np.float32).tobytes())
            self._buffers[relpath] = (buf, len(rows))
        return self._buffers[relpath]

    def vertex_array(self, prog: Any, relpath: str) -> Any:
        """The vertex array feeding `prog` (shell.glsl's MESH variant) the mesh `relpath`."""
        key = (prog, relpath)
        if key not in self._arrays:
            buf, _ = self.buffer(relpath)
            self._arrays[key] = self.ctx.vertex_array(
                prog, [(buf, "3f 3f", "in_position", "in_normal")]
            )
        return self._arrays[key]

    def release(self) -> None:
        """Free the vertex arrays and buffers (before the programs they feed are freed)."""
        for vao in self._arrays.values():
            vao.release()
        self._arrays.clear()
        for buf, _ in self._buffers.values():
            buf.release()
        self._buffers.clear()
