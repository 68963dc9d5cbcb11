"""Triangle meshes from OBJ, PLY and glTF files (through trimesh), validated.

A mesh that does not parse, has non-finite vertices, indexes missing vertices or has no
triangles is an InputError naming the file. Degenerate triangles (zero area, so no normal)
are dropped and reported, so that nothing later divides by a zero-length normal.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from andon.engine.errors import InputError
from andon.engine.geometry import COORD_MAX

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".ply", ".gltf", ".glb", ".stl", ".off")

# A triangle whose area is below this fraction of the squared size of its mesh's bounding
# box has no trustworthy normal (cross products of float64 edges lose ~all digits there).
DEGENERATE_AREA_FRACTION = 1e-14


@dataclass(frozen=True)
class TriangleMesh:
    """A validated triangle mesh.

    vertices : (n, 3) float64, metres, in the file's (model) frame.
    faces : (m, 3) int64, indices into `vertices`, m ≥ 1, counter-clockwise seen from the
        front.
    face_part : (m,) int64, index into `part_names` of the file part each face came from.
    kept : (m_file,) bool over the file's faces in order: False for dropped degenerate faces.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    face_part: NDArray[np.int64]
    part_names: tuple[str, ...]
    kept: NDArray[np.bool_]
    report: tuple[str, ...] = field(default=())

    @property
    def dropped(self) -> int:
        return int((~self.kept).sum())

    def face_normals(self) -> NDArray[np.float64]:
        """(m, 3) unit face normals (all faces are non-degenerate)."""
        t = self.vertices[self.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def vertex_normals(self) -> NDArray[np.float64]:
        """(n, 3) unit area-weighted vertex normals; a vertex of no face gets +Z."""
        t = self.vertices[self.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        acc = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(acc, self.faces[:, k], n)
        length = np.linalg.norm(acc, axis=1, keepdims=True)
        out = np.where(length > 0, acc / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
        return out


def _parts_from_trimesh(loaded: object, source: str) -> list[tuple[str, np.ndarray, np.ndarray]]:
    import trimesh

    parts: list[tuple[str, np.ndarray, np.ndarray]] = []
    if isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry[geom_name]
            if not isinstance(geom, trimesh.Trimesh):
                continue
            v = np.asarray(geom.vertices, dtype=np.float64)
            v = v @ np.asarray(transform)[:3, :3].T + np.asarray(transform)[:3, 3]
            parts.append((str(geom_name), v, np.asarray(geom.faces, dtype=np.int64)))
    elif isinstance(loaded, trimesh.Trimesh):
        name = str(loaded.metadata.get("name") or Path(source).stem)
        parts.append((name, np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces)))
    else:
        raise InputError(f"expected a triangle mesh, got {type(loaded).__name__}", source)
    return parts


def load_mesh(path: str | Path, source: str | None = None) -> TriangleMesh:
    """Load a mesh file, keep its face order, drop (and report) degenerate triangles.

    `source` names the file in messages (default: the path). Parts are the file's named
    geometries (OBJ material groups, glTF meshes), each placed by its node transform.
    """
    p = Path(path)
    where = source or str(p)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(
            f"unknown mesh format {p.suffix!r} (expected one of {MESH_SUFFIXES})", where
        )
    if not p.is_file():
        raise InputError("mesh file not found", where)
    import trimesh

    try:
        loaded = trimesh.load(str(p), process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise InputError(f"mesh does not parse: {type(exc).__name__}: {exc}", where) from None
    return mesh_from_parts(_parts_from_trimesh(loaded, where), where)


def mesh_from_parts(parts: list[tuple[str, np.ndarray, np.ndarray]], where: str) -> TriangleMesh:
    """Validate and join named (vertices (n, 3), faces (m, 3)) parts into one mesh."""
    vertices: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    face_part: list[np.ndarray] = []
    names: list[str] = []
    offset = 0
    for k, (name, v, f) in enumerate(parts):
        v = np.asarray(v, dtype=np.float64)
        f = np.asarray(f)
        if v.ndim != 2 or v.shape[1] != 3:
            raise InputError(f"part {name!r}: expected (n, 3) vertices, got {v.shape}", where)
        if f.size == 0:
            continue
        if f.ndim != 2 or f.shape[1] != 3:
            raise InputError(
                f"part {name!r}: expected triangles, got faces of shape {f.shape}", where
            )
        if not np.all(np.isfinite(v)):
            bad = int(np.argwhere(~np.isfinite(v))[0, 0])
            raise InputError(f"part {name!r}: vertex {bad} is not finite: {v[bad].tolist()}", where)
        if len(v) and np.abs(v).max() > COORD_MAX:
            far = int(np.argmax(np.abs(v).max(axis=1)))
            raise InputError(
                f"part {name!r}: vertex {far} lies beyond ±{COORD_MAX:g} m: {v[far].tolist()}",
                where,
            )
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(
                f"part {name!r}: face indices must lie in [0, {len(v) - 1}], "
                f"got [{int(f.min())}, {int(f.max())}]",
                where,
            )
        vertices.append(v)
        faces.append(f.astype(np.int64) + offset)
        face_part.append(np.full(len(f), k, dtype=np.int64))
        names.append(name)
        offset += len(v)
    if not faces:
        raise InputError("mesh has no triangles", where)
    all_v = np.concatenate(vertices)
    all_f = np.concatenate(faces)
    all_part = np.concatenate(face_part)
    # keep the part numbering aligned with `names` (parts without faces were skipped)
    remap = {k: i for i, k in enumerate(sorted(set(all_part.tolist())))}
    all_part = np.array([remap[k] for k in all_part.tolist()], dtype=np.int64)
    tri = all_v[all_f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    extent = float(np.ptp(all_v, axis=0).max()) if len(all_v) else 0.0
    kept = area2 > DEGENERATE_AREA_FRACTION * max(extent, 1e-300) ** 2
    report: list[str] = []
    if not kept.all():
        dropped = np.flatnonzero(~kept)
        shown = ", ".join(str(i) for i in dropped[:10]) + (" ..." if len(dropped) > 10 else "")
        report.append(f"{where}: dropped {len(dropped)} degenerate triangle(s): {shown}")
        log.warning(report[-1])
    if not kept.any():
        raise InputError(f"mesh has no triangles (all {len(kept)} are degenerate)", where)
    return TriangleMesh(
        vertices=all_v,
        faces=all_f[kept],
        face_part=all_part[kept],
        part_names=tuple(names),
        kept=kept,
        report=tuple(report),
    )


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary little-endian PLY (float64 vertices, so that a scene far from the
    origin keeps its millimetres; int32 triangle indices)."""
    v = np.asarray(vertices, dtype="<f8")
    f = np.asarray(faces, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    rows = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    rows["n"] = 3
    rows["idx"] = f
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(rows.tobytes())
