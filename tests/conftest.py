"""Shared fixtures: paths to the shared reference data and small scene bundles built on disk."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from andon.engine.meshes import write_ply

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared reference data; missing data is a failure, never a skip."""
    assert SHARED_DATA.is_dir(), f"shared reference data not found at {SHARED_DATA}"
    return SHARED_DATA


def linear_material(mid: str, gain: float = 1.0, offset: float = 0.0) -> dict[str, Any]:
    """A material whose channels all read c = offset + gain·E (code values per lux)."""
    ch = {"kind": "linear", "gain": gain, "offset": offset}
    return {"id": mid, "response": {"r": ch, "g": ch, "b": ch}}


def plane(
    size: float, z: float = 0.0, centre: tuple[float, float] = (0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """A square at height z facing +Z."""
    cx, cy = centre
    h = size / 2
    v = np.array(
        [[cx - h, cy - h, z], [cx + h, cy - h, z], [cx + h, cy + h, z], [cx - h, cy + h, z]]
    )
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def box(
    lo: tuple[float, float, float], hi: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box with outward faces."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ]
    )
    f = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [2, 3, 7],
            [2, 7, 6],
            [1, 2, 6],
            [1, 6, 5],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )
    return v, f


BundleMaker = Callable[..., Path]


@pytest.fixture
def make_bundle(tmp_path: Path) -> BundleMaker:
    """Write a scene bundle: `make_bundle(surface={"floor.ply": (v, f)}, cg={...}, **scene)`
    where surface/cg map mesh file names to (vertices, faces); returns scene.json's path."""

    def make(
        surface: dict[str, tuple[np.ndarray, np.ndarray]],
        cg: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
        materials: list[dict[str, Any]] | None = None,
        folder: str = "bundle",
        **fields: Any,
    ) -> Path:
        root = tmp_path / folder
        root.mkdir(exist_ok=True)
        for name, (v, f) in {**surface, **(cg or {})}.items():
            write_ply(root / name, v, f)
        doc: dict[str, Any] = {
            "name": "test scene",
            "materials": materials or [linear_material("m"), linear_material("bg")],
            "surface": [{"mesh": n, "material": "m"} for n in surface],
            "default_material": "bg",
        }
        if cg:
            doc["cg_objects"] = [{"id": Path(n).stem, "mesh": n, "material": "m"} for n in cg]
        doc.update(fields)
        (root / "scene.json").write_text(json.dumps(doc))
        return root / "scene.json"

    return make
