"""A scene bundle loaded from disk: the validated scene plus its meshes, lightmaps and IES
files as arrays, with every reference checked before anything uses it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from andon.engine.errors import InputError
from andon.engine.geometry import quaternion_to_matrix
from andon.engine.lighting import Emitter, LightingState
from andon.engine.meshes import TriangleMesh, load_mesh
from andon.engine.scene import Placement, Scene, load_scene

if TYPE_CHECKING:
    from andon.engine.photometry import Photometry


@dataclass(frozen=True)
class Geometry:
    """The triangles of one layer (surface model, or CG objects) in the world frame.

    vertices : (n, 3) float64, metres, world frame.
    faces : (m, 3) int64.
    face_material : (m,) int64, index into `scene.materials`.
    face_object : (m,) int64, index of the surface part or CG object the face belongs to.
    vertex_normals : (n, 3) float64, unit.
    uv : (m, 3, 2) float64 lightmap uv per face corner, or None.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    face_material: NDArray[np.int64]
    face_object: NDArray[np.int64]
    vertex_normals: NDArray[np.float64]
    uv: NDArray[np.float64] | None = None

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def face_normals(self) -> NDArray[np.float64]:
        """(m, 3) unit face normals (degenerate faces were dropped at load)."""
        t = self.vertices[self.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)


def apply_placement(vertices: NDArray[np.float64], placement: Placement) -> NDArray[np.float64]:
    """Object frame → world frame: scale, rotate, translate."""
    r = quaternion_to_matrix(placement.quaternion)
    return (placement.scale * vertices) @ r.T + np.asarray(placement.position)


def _join(
    meshes: list[tuple[TriangleMesh, NDArray[np.float64], NDArray[np.int64], int]],
) -> Geometry:
    """Join (mesh, world vertices, per-face material, object index) into one Geometry."""
    verts, faces, mats, objs, normals = [], [], [], [], []
    offset = 0
    for mesh, world, face_mat, obj in meshes:
        placed = TriangleMesh(world, mesh.faces, mesh.face_part, mesh.part_names, mesh.kept)
        verts.append(world)
        faces.append(mesh.faces + offset)
        mats.append(face_mat)
        objs.append(np.full(len(mesh.faces), obj, dtype=np.int64))
        normals.append(placed.vertex_normals())
        offset += len(world)
    return Geometry(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces),
        face_material=np.concatenate(mats),
        face_object=np.concatenate(objs),
        vertex_normals=np.concatenate(normals),
    )


def surface_layer(
    scene: Scene, root: Path, report: list[str]
) -> tuple[Geometry, NDArray[np.bool_]]:
    """The scene's surface model joined in file order (no uv), and the (m_file,) mask of the
    faces kept over its files' faces (the uv file's layout); appends the meshes' load notes
    to `report`.

    Raises InputError for an unparsable mesh or a mesh part with no material.
    """
    mat_index = {m.id: i for i, m in enumerate(scene.materials)}
    parts = []
    kept = []
    for i, part in enumerate(scene.surface):
        mesh = load_mesh(root / part.mesh, part.mesh)
        report.extend(mesh.report)
        kept.append(mesh.kept)
        per_part = []
        for name in mesh.part_names:
            mid = part.materials.get(name, part.material)
            if mid is None:
                raise InputError(
                    f"mesh part {name!r} has no material: add it to `materials` or set `material`",
                    f"surface[{i}] ({part.mesh})",
                )
            per_part.append(mat_index[mid])
        face_mat = np.asarray(per_part, dtype=np.int64)[mesh.face_part]
        parts.append((mesh, mesh.vertices, face_mat, i))
    return _join(parts), np.concatenate(kept)


def cg_layer(scene: Scene, root: Path, report: list[str]) -> Geometry | None:
    """The scene's CG objects placed in the world and joined (face_object = index into
    `cg_objects`), or None without any; appends the meshes' load notes to `report`.

    Raises InputError for an unparsable mesh.
    """
    if not scene.cg_objects:
        return None
    mat_index = {m.id: i for i, m in enumerate(scene.materials)}
    parts = []
    for i, obj in enumerate(scene.cg_objects):
        mesh = load_mesh(root / obj.mesh, obj.mesh)
        report.extend(mesh.report)
        world = apply_placement(mesh.vertices, obj.placement)
        face_mat = np.full(len(mesh.faces), mat_index[obj.material], dtype=np.int64)
        parts.append((mesh, world, face_mat, i))
    return _join(parts)


def _load_array(path: Path, where: str) -> NDArray[np.float64]:
    if not path.is_file():
        raise InputError("file not found", where)
    try:
        arr = np.load(path, allow_pickle=False)
    # any type: a mangled header raises the tokenizer's errors, a huge shape MemoryError
    except Exception as exc:
        raise InputError(f"not a readable .npy array: {type(exc).__name__}: {exc}", where) from None
    if arr.dtype.kind != "f":
        raise InputError(f"expected a float16/float32/float64 array, got {arr.dtype}", where)
    out = np.asarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(out)):
        raise InputError("array holds NaN or Inf", where)
    return out


@dataclass
class SceneBundle:
    """A scene with its files loaded. Build with `load_bundle`."""

    scene: Scene
    root: Path
    surface: Geometry
    cg: Geometry | None
    lightmaps: dict[str, list[tuple[float, NDArray[np.float64]]]]
    report: list[str] = field(default_factory=list)
    _photometry: dict[str, Photometry] = field(default_factory=dict, repr=False)
    _shells: dict[str, TriangleMesh] = field(default_factory=dict, repr=False)

    def file(self, relpath: str) -> Path:
        """Path of a bundle file (the scene format already refuses escaping paths)."""
        return self.root / relpath

    def photometry(self, relpath: str) -> Photometry:
        """The parsed IES file `relpath` of this bundle (cached)."""
        if relpath not in self._photometry:
            from andon.engine.photometry import load_ies

            # its TILT=<file> too must be the bundle's own
            self._photometry[relpath] = load_ies(self.file(relpath), confine=self.root)
        return self._photometry[relpath]

    def check_files(self, state: LightingState, source: str = "lighting state") -> None:
        """Raise InputError, naming the light's field, when a light of `state` names an IES
        file or a shell mesh this bundle cannot load (missing, malformed)."""
        for i, light in enumerate(state.lights):
            named: list[tuple[str, str | None, Callable[[str], object]]] = [
                ("ies", light.ies, self.photometry)
            ]
            if isinstance(light, Emitter):
                named.append(("shell_mesh", light.shell_mesh, self.shell_mesh))
            for key, relpath, load in named:
                if relpath is None:
                    continue
                try:
                    load(relpath)
                except InputError as exc:
                    # the file as the state names it: `where` has its path on this disk
                    line = getattr(exc, "line", None)
                    at = f"{relpath!r}" + (f" line {line}" if line else "")
                    raise InputError(
                        f"{at}: {exc.message}", f"{source}: lights[{i}].{key}"
                    ) from None

    def shell_mesh(self, relpath: str) -> TriangleMesh:
        """An emitter shell mesh of this bundle (cached), in its own frame."""
        if relpath not in self._shells:
            self._shells[relpath] = load_mesh(self.file(relpath), relpath)
        return self._shells[relpath]

    def lightmap(self, baked_id: str, time: float) -> NDArray[np.float64]:
        """(h, w, 3) float64 lux of a baked light at `time` seconds: its single map, or the
        linear blend of the two keyframes around `time` (clamped at the ends)."""
        keys = self.lightmaps[baked_id]
        if len(keys) == 1 or time <= keys[0][0]:
            return keys[0][1]
        if time >= keys[-1][0]:
            return keys[-1][1]
        times = [k[0] for k in keys]
        i = int(np.searchsorted(times, time, side="right")) - 1
        (t0, a), (t1, b) = keys[i], keys[i + 1]
        w = (time - t0) / (t1 - t0)  # t1 > t0: keyframe times strictly increase (validated)
        return (1.0 - w) * a + w * b


def load_bundle(path: str | Path) -> SceneBundle:
    """Load `scene.json` (or a folder holding one) and every file it names.

    Raises InputError naming the file and problem: unparsable meshes, materials the scene
    does not define for a mesh part, lightmaps of the wrong shape, a uv atlas whose triangle
    count differs from the surface model's.
    """
    p = Path(path)
    scene_path = p / "scene.json" if p.is_dir() else p
    scene = load_scene(scene_path)
    root = scene_path.parent
    report: list[str] = []
    surface, kept = surface_layer(scene, root, report)

    if scene.lightmap_uv is not None:
        uv = _load_array(root / scene.lightmap_uv, scene.lightmap_uv)
        if uv.shape != (len(kept), 3, 2):
            raise InputError(
                f"expected ({len(kept)}, 3, 2) uv per surface triangle corner, got {uv.shape}",
                scene.lightmap_uv,
            )
        surface = Geometry(
            surface.vertices,
            surface.faces,
            surface.face_material,
            surface.face_object,
            surface.vertex_normals,
            uv[kept],
        )

    cg = cg_layer(scene, root, report)

    lightmaps: dict[str, list[tuple[float, NDArray[np.float64]]]] = {}
    for baked in scene.baked_lights:
        refs = (
            [(0.0, baked.lightmap)]
            if baked.lightmap
            else [(k.time, k.lightmap) for k in baked.keyframes]
        )
        keys = []
        for t, rel in refs:
            arr = _load_array(root / rel, rel)
            if arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 1:
                raise InputError(f"expected a (height, width, 3) lightmap, got {arr.shape}", rel)
            if arr.min() < 0:
                raise InputError(f"lightmap illuminance must be ≥ 0, got {arr.min():.4g}", rel)
            keys.append((t, arr))
        lightmaps[baked.id] = keys
    return SceneBundle(scene, root, surface, cg, lightmaps, report)
