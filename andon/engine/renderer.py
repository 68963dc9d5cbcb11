"""The one interface every relighting back end offers, and the factory that picks one.

A renderer is created, used and closed on one thread (the GL back end requires it: its
context belongs to the thread that made it). Callers such as the server's engine worker
hold it for the life of a scene and call `relight` per frame with one immutable
lighting-state snapshot for all views of that frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import SceneBundle
from andon.engine.errors import InputError
from andon.engine.lighting import LightingState
from andon.engine.reference import ReferenceRelighter, View

RendererKind = Literal["auto", "gl", "reference", "null"]


class Renderer(Protocol):
    """Relights views of one scene."""

    name: str

    def relight(self, views: Sequence[View], state: LightingState) -> list[NDArray[np.uint8]]:
        """Relit (h, w, 3) uint8 RGB images, one per view, in order."""
        ...

    def close(self) -> None:
        """Release every resource; safe to call twice."""
        ...


class ReferenceRenderer:
    """The float64 reference behind the Renderer interface: exact and slow (seconds per
    640×480 view), for tests, ground truth and machines where no GL context can be made."""

    name = "reference"

    def __init__(self, bundle: SceneBundle) -> None:
        self._ref: ReferenceRelighter | None = ReferenceRelighter(bundle)

    def relight(self, views: Sequence[View], state: LightingState) -> list[NDArray[np.uint8]]:
        if self._ref is None:
            raise RuntimeError("renderer is closed")
        return [r.image for r in self._ref.relight(views, state)]

    def close(self) -> None:
        self._ref = None

    def __enter__(self) -> ReferenceRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NullRenderer:
    """Returns every view's captured image unchanged: the codec-only floor that `andon
    bench` measures the service's round trip against (decode, queue, encode, no relight)."""

    name = "null"

    def __init__(self, bundle: SceneBundle) -> None:
        self.bundle = bundle

    def relight(self, views: Sequence[View], state: LightingState) -> list[NDArray[np.uint8]]:
        return [v.image for v in views]

    def close(self) -> None:
        pass


def open_renderer(bundle: SceneBundle, kind: RendererKind = "reference") -> Renderer:
    """A renderer for `bundle`: `reference`, `gl` (the moderngl engine), `auto` (GL when a
    context can be created, else the reference), or `null` (no relighting, for benchmarks).
    Call on the thread that will use it."""
    if kind == "reference":
        return ReferenceRenderer(bundle)
    if kind == "null":
        return NullRenderer(bundle)
    if kind in ("gl", "auto"):
        try:
            from andon.engine.gl import GlRenderer
        except ImportError as exc:
            if kind == "gl":
                raise InputError(f"the GL engine is not available: {exc}", "renderer") from None
            return ReferenceRenderer(bundle)
        try:
            renderer: Renderer = GlRenderer(bundle)
        except Exception:
            if kind == "gl":
                raise
            return ReferenceRenderer(bundle)
        return renderer
    raise InputError(f"expected one of auto, gl, reference, null; got {kind!r}", "renderer")
