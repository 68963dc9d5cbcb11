"""Closed parts and their hidden back faces (andon/engine/gl/solids.py)."""

from __future__ import annotations

import numpy as np

from andon.engine.gl.solids import Solids
from tests.conftest import box, plane


def _corners(*meshes: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return np.concatenate([v[f] for v, f in meshes]).astype(np.float32)


def test_back_faces_of_a_closed_box_are_hidden_from_outside_only() -> None:
    cube = box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    floor = plane(4.0, z=-2.0)
    for flip in (False, True):  # either winding: the solid's side comes from its volume
        c = (cube[0], cube[1][:, ::-1] if flip else cube[1])
        solids = Solids(_corners(c, floor))
        n_box = len(c[1])
        assert (solids.part[:n_box] >= 0).all() and (solids.part[n_box:] < 0).all()
        hidden = solids.hidden(np.array([5.0, 0.3, 0.2]))
        # seen from +x, only the +x face (two triangles) faces the eye
        assert hidden[:n_box].sum() == n_box - 2
        tri = _corners(c)
        assert not hidden[:n_box][(tri[:, :, 0] == 0.5).all(axis=1)].any()
        assert not hidden[n_box:].any()  # an open part keeps its back faces
        assert not solids.hidden(np.zeros(3)).any()  # inside the box: nothing is hidden


def test_a_box_with_a_hole_is_not_closed() -> None:
    v, f = box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    solids = Solids(_corners((v, f[1:])))
    assert (solids.part < 0).all()
    assert not solids.hidden(np.array([3.0, 3.0, 3.0])).any()
