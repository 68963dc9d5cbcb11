"""The live lighting state and the active scene: edits serialised, made durable, then
published.

`LiveState` owns the current `StateDoc`. An edit is applied under one asyncio lock,
committed to the store in a worker thread (acknowledged only after the commit returns),
then the new document becomes current (the engine thread picks up its render snapshot
atomically for the next frame) and a ``state`` event goes to every listener (the control
hub broadcasts it). Presets are recalled with a cross-fade: the fade commits one version
per step (every `fade_step_s`); an operator's edit during a fade stops it where it is and
applies on top.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from andon.engine.errors import InputError
from andon.engine.lighting import LightingState, load_lighting_state, parse_lighting_state
from andon.engine.scene import Scene
from andon.server.metrics import Metrics
from andon.server.state import EditError, StateDoc, apply_ops, blend
from andon.server.store import Store, StoreError
from andon.server.worker import EngineScene, EngineWorker

log = logging.getLogger("andon.server")

Listener = Callable[[dict[str, Any]], None]
PRESET_NAME_MAX = 64


def check_preset_name(name: str) -> str:
    if not 1 <= len(name) <= PRESET_NAME_MAX or any(ord(c) < 32 for c in name) or "/" in name:
        raise EditError(
            "invalid",
            f"expected a preset name of 1 to {PRESET_NAME_MAX} printable characters without "
            f"'/', got {name!r}",
            "name",
        )
    return name


def plan_of(es: EngineScene, max_segments: int = 6000) -> dict[str, Any]:
    """A top-down plan of the surface model for the operator page: the XY bounds and the
    distinct triangle edges projected on the floor plane, metres."""
    import numpy as np

    g = es.bundle.surface
    v = g.vertices
    lo, hi = v.min(axis=0), v.max(axis=0)
    edges = np.concatenate([g.faces[:, [0, 1]], g.faces[:, [1, 2]], g.faces[:, [2, 0]]])
    a, b = v[edges[:, 0], :2], v[edges[:, 1], :2]
    seg = np.round(np.concatenate([a, b], axis=1), 3)
    # one direction per segment, then unique; drop zero-length ones (vertical edges)
    swap = (seg[:, 0] > seg[:, 2]) | ((seg[:, 0] == seg[:, 2]) & (seg[:, 1] > seg[:, 3]))
    seg[swap] = seg[swap][:, [2, 3, 0, 1]]
    seg = np.unique(seg, axis=0)
    seg = seg[np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) > 1e-3]
    if len(seg) > max_segments:
        seg = seg[np.linspace(0, len(seg) - 1, max_segments).astype(int)]
    return {
        "bounds": [float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])],
        "z_range": [float(lo[2]), float(hi[2])],
        "segments": seg.tolist(),
        "rigs": [r.name for r in es.bundle.scene.rigs],
        "baked": [b.id for b in es.bundle.scene.baked_lights],
        "materials": [m.id for m in es.bundle.scene.materials],
    }


def initial_state(root: Path, scene: Scene) -> LightingState:
    """A scene's first lighting state: its bundle's state.json when valid, else empty."""
    path = root / "state.json"
    if path.is_file():
        try:
            state = load_lighting_state(path)
            scene.check_state(state, "state.json")
            return state
        except InputError as exc:
            log.warning("ignoring the bundle's state.json: %s", exc)
    return LightingState()


class LiveState:
    """The current lighting document and active scene of the service."""

    def __init__(
        self, store: Store, worker: EngineWorker, metrics: Metrics, fade_step_s: float = 0.1
    ) -> None:
        self.store = store
        self.worker = worker
        self.metrics = metrics
        self.fade_step_s = fade_step_s
        self.doc: StateDoc | None = None
        self.render_state: LightingState = LightingState()
        self.scene: Scene | None = None
        self.engine_scene: EngineScene | None = None
        self.plan: dict[str, Any] | None = None
        self._lock = asyncio.Lock()
        self._listeners: list[Listener] = []
        self._fade_generation = 0
        self._fade_task: asyncio.Task[None] | None = None
        self.fading: dict[str, Any] | None = None

    # -- listeners ---------------------------------------------------------------------------

    def listen(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def publish(self, event: dict[str, Any]) -> None:
        for fn in list(self._listeners):
            try:
                fn(event)
            except Exception:  # a broken listener must not stop the others
                log.exception("state listener failed")

    @property
    def scene_id(self) -> str | None:
        return None if self.doc is None else self.doc.scene_id

    @property
    def version(self) -> int:
        return 0 if self.doc is None else self.doc.version

    def state_event(self, author: str | None = None) -> dict[str, Any]:
        assert self.doc is not None
        return {"type": "state", **self.doc.to_json(), "author": author, "fading": self.fading}

    def _need_doc(self) -> StateDoc:
        if self.doc is None:
            raise EditError("unknown", "no scene is active yet")
        return self.doc

    # -- edits -------------------------------------------------------------------------------

    async def edit(self, ops: Any, *, author: str, base_version: int | None = None) -> StateDoc:
        """Apply an edit; returns the committed document (EditError if refused)."""
        async with self._lock:
            doc = self._need_doc()
            if not author.startswith("fade:"):
                self._stop_fade()
            try:
                new = apply_ops(
                    doc, ops, author=author, base_version=base_version, scene=self.scene
                )
            except EditError as exc:
                exc.current_version = doc.version
                self.metrics.edits.labels(exc.code).inc()
                raise
            await self._commit(new, author)
            self.metrics.edits.labels("accepted").inc()
            return new

    async def _commit(self, new: StateDoc, author: str | None) -> None:
        """Durably store, then make current and publish (call with the lock held)."""
        await asyncio.to_thread(self.store.commit_state, new.scene_id, new.version, new.to_record())
        self.doc = new
        self.render_state = new.render_state()
        self.metrics.state_version.set(new.version)
        self.publish(self.state_event(author))

    # -- presets -----------------------------------------------------------------------------

    async def presets(self) -> list[dict[str, Any]]:
        doc = self._need_doc()
        return await asyncio.to_thread(self.store.list_presets, doc.scene_id)

    async def save_preset(self, name: str, state: dict[str, Any] | None = None) -> dict[str, Any]:
        """Save the current state (or `state`, validated against the scene) as preset `name`."""
        check_preset_name(name)
        doc = self._need_doc()
        if state is None:
            record = {
                "state": doc.state.model_dump(mode="json"),
                "mute": sorted(doc.mute),
                "solo": sorted(doc.solo),
                "version": doc.version,
            }
        else:
            try:
                parsed = parse_lighting_state(state, "state")
                if self.scene is not None:
                    self.scene.check_state(parsed, "state")
            except InputError as exc:
                raise EditError("invalid", exc.message, exc.where) from None
            record = {
                "state": parsed.model_dump(mode="json"),
                "mute": [],
                "solo": [],
                "version": None,
            }
        await asyncio.to_thread(self.store.save_preset, doc.scene_id, name, record)
        await self._publish_presets()
        return {"name": name, "version": record["version"]}

    async def delete_preset(self, name: str) -> None:
        doc = self._need_doc()
        if not await asyncio.to_thread(self.store.delete_preset, doc.scene_id, name):
            raise EditError("unknown", f"unknown preset {name!r}", "name")
        await self._publish_presets()

    async def get_preset(self, name: str) -> dict[str, Any]:
        doc = self._need_doc()
        rec = await asyncio.to_thread(self.store.get_preset, doc.scene_id, name)
        if rec is None:
            raise EditError("unknown", f"unknown preset {name!r}", "name")
        return rec

    async def _publish_presets(self) -> None:
        self.publish({"type": "presets", "presets": await self.presets()})

    async def recall(self, name: str, fade_s: float = 0.0, *, author: str) -> StateDoc:
        """Recall preset `name`, cross-fading over `fade_s` seconds (0: at once). Returns
        the document after the first step (the recall's acknowledgement)."""
        if not (isinstance(fade_s, int | float) and math.isfinite(fade_s) and 0 <= fade_s <= 3600):
            raise EditError("invalid", f"expected a fade in [0, 3600] s, got {fade_s!r}", "fade")
        rec = await self.get_preset(name)
        target = rec["state"]
        final_op = {
            "op": "replace",
            "state": target,
            "mute": rec.get("mute", []),
            "solo": rec.get("solo", []),
        }
        if fade_s <= 0:
            return await self.edit([final_op], author=author)
        async with self._lock:
            doc = self._need_doc()
            self._stop_fade()
            try:
                start = doc.state
                goal = parse_lighting_state(target, f"preset {name}")
            except InputError as exc:
                raise EditError("invalid", exc.message, exc.where) from None
            self._fade_generation += 1
            gen = self._fade_generation
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            self.fading = {"preset": name, "fade_s": fade_s}
            step_op = {"op": "replace", "state": blend(start, goal, 0.0).model_dump(mode="json")}
            new = apply_ops(doc, [step_op], author=f"fade:{name}", scene=self.scene)
            await self._commit(new, author)
        self._fade_task = asyncio.create_task(
            self._fade(gen, start, goal, final_op, t0, fade_s, name)
        )
        return new

    def _stop_fade(self) -> None:
        """Stop a running fade where it is (call with the lock held)."""
        self._fade_generation += 1
        self.fading = None

    async def _fade(
        self,
        gen: int,
        start: LightingState,
        goal: LightingState,
        final_op: dict[str, Any],
        t0: float,
        duration: float,
        name: str,
    ) -> None:
        loop = asyncio.get_running_loop()
        try:
            while True:
                await asyncio.sleep(self.fade_step_s)
                w = min(1.0, (loop.time() - t0) / duration)
                async with self._lock:
                    if gen != self._fade_generation or self.doc is None:
                        return
                    if w >= 1.0:
                        self.fading = None
                        op = final_op
                    else:
                        op = {
                            "op": "replace",
                            "state": blend(start, goal, w).model_dump(mode="json"),
                        }
                    new = apply_ops(self.doc, [op], author=f"fade:{name}", scene=self.scene)
                    await self._commit(new, f"fade:{name}")
                    if w >= 1.0:
                        return
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("fade to preset %s failed", name)

    # -- scenes ------------------------------------------------------------------------------

    async def activate(self, scene_id: str, restore: bool = False) -> EngineScene:
        """Make a stored scene active: the engine loads it (InputError leaves the previous
        scene active), its last state (or its bundle's state.json) becomes current at the
        next version, durably. With `restore` (start-up), a stored state that is the last
        committed one keeps its version."""
        rec = await asyncio.to_thread(self.store.get_scene, scene_id)
        if rec is None:
            raise StoreError(f"unknown scene {scene_id!r}")
        async with self._lock:
            es = await asyncio.wrap_future(self.worker.activate(scene_id, rec.path))
            scene = es.bundle.scene
            stored = await asyncio.to_thread(self.store.load_state, scene_id)
            last = await asyncio.to_thread(self.store.version)
            version = max(self.version, last) + 1
            if restore and stored is not None and int(stored.get("version", -1)) == last:
                version = last
            doc: StateDoc | None = None
            if stored is not None:
                try:
                    doc = StateDoc.from_record(stored, scene_id)
                    scene.check_state(doc.state)
                    doc = StateDoc(
                        version,
                        doc.state.model_copy(update={"version": version}),
                        scene_id,
                        doc.mute,
                        doc.solo,
                        doc.changes,
                        doc.floor,
                    )
                except (InputError, KeyError, ValueError, TypeError) as exc:
                    log.warning(
                        "stored state of scene %s unusable (%s); starting afresh", scene_id, exc
                    )
                    doc = None
            if doc is None:
                state = await asyncio.to_thread(initial_state, es.bundle.root, scene)
                doc = StateDoc.initial(state, scene_id, version)
            self._stop_fade()
            await asyncio.to_thread(self.store.set_active_scene, scene_id, version, doc.to_record())
            self.scene = scene
            self.engine_scene = es
            self.plan = await asyncio.to_thread(plan_of, es)
            self.doc = doc
            self.render_state = doc.render_state()
            self.metrics.state_version.set(version)
        self.publish({"type": "scene", "scene_id": scene_id, "name": scene.name, "plan": self.plan})
        self.publish(self.state_event("activate"))
        await self._publish_presets()
        return es
