"""The live lighting state and the active scene: edits serialised, made durable, then
published.

`LiveState` owns the current `StateDoc`. An edit is applied under one asyncio lock and
committed to the store in a worker thread as a compare-and-set on the version it was
computed from (acknowledged only after the commit returns); then the new document becomes
current (the engine thread picks up its render snapshot atomically for the next frame) and
a ``state`` event goes to every listener (the control hub broadcasts it). The store, not
this node, decides which edit gets which version: when another node committed first the
commit is refused, the node re-reads the state and recomputes the edit on it (the
stale-edit rule of state.py is then judged against the newest document), up to
`COMMIT_ATTEMPTS` times.

With a shared store, what other nodes commit arrives through the change feed
(cluster.py's `Follower`) at `apply_remote`, which applies events in version order and
re-reads the whole state (`resync`) when one is missing. While the store is unreachable
(`StoreHealth` degraded) the node keeps its last state for streaming and refuses edits at
once with ``store_unavailable`` (HTTP 503).

Presets are recalled with a cross-fade: the fade commits one version per step (every
`fade_step_s`); an operator's edit during a fade (on any node) stops it where it is and
applies on top.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from andon.engine.errors import InputError
from andon.engine.lighting import LightingState, load_lighting_state, parse_lighting_state
from andon.engine.scene import Scene
from andon.server.cluster import StoreHealth
from andon.server.metrics import Metrics
from andon.server.state import EditError, StateDoc, apply_ops, blend
from andon.server.store import (
    SceneRecord,
    Snapshot,
    Store,
    StoreError,
    StoreUnavailable,
    folder_size,
)
from andon.server.worker import EngineScene, EngineWorker

log = logging.getLogger("andon.server")

Listener = Callable[[dict[str, Any]], None]
PRESET_NAME_MAX = 64
# tries of an edit whose commit other nodes keep winning before it is refused as ``busy``
COMMIT_ATTEMPTS = 8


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


def reversioned(doc: StateDoc, version: int) -> StateDoc:
    """`doc` as the state at `version` (an activation gives a scene's state a new version)."""
    return StateDoc(
        version,
        doc.state.model_copy(update={"version": version}),
        doc.scene_id,
        doc.mute,
        doc.solo,
        doc.changes,
        doc.floor,
    )


class LiveState:
    """The current lighting document and active scene of the service."""

    def __init__(
        self,
        store: Store,
        worker: EngineWorker,
        metrics: Metrics,
        fade_step_s: float = 0.1,
        health: StoreHealth | None = None,
    ) -> None:
        self.store = store
        self.worker = worker
        self.metrics = metrics
        self.fade_step_s = fade_step_s
        self.health = health if health is not None else StoreHealth(metrics, store.describe())
        self.doc: StateDoc | None = None
        self.render_state: LightingState = LightingState()
        self.scene: Scene | None = None
        self.engine_scene: EngineScene | None = None
        self.plan: dict[str, Any] | None = None
        self._scene_path: Path | None = None
        self._lock = asyncio.Lock()
        self._listeners: list[Listener] = []
        self._fade_generation = 0
        self._fade_task: asyncio.Task[None] | None = None
        self.fading: dict[str, Any] | None = None
        self._presets_cache: list[dict[str, Any]] | None = None
        self._presets_lock = asyncio.Lock()
        self._presets_published: tuple[str | None, list[dict[str, Any]]] | None = None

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

    # -- the store's health ------------------------------------------------------------------

    def _unavailable(self, exc: StoreUnavailable | None = None) -> EditError:
        reason = exc.reason if exc is not None else self.health.error or "not answering"
        message = (
            f"the shared store {self.store.describe()} is unreachable ({reason}): edits are "
            f"refused until it answers again; this node keeps serving state version "
            f"{self.version}"
        )
        if exc is not None and exc.unsure:
            message += (
                "; the store may have applied this change before the connection failed: "
                "if so, it shows in the state once the store is back"
            )
        return EditError("store_unavailable", message, "store", self.version)

    def _check_store(self) -> None:
        """Refuse at once while the store is known to be unreachable."""
        if not self.health.ok:
            raise self._unavailable()

    def require_store(self) -> None:
        """EditError ``store_unavailable`` (503) while the store is known to be unreachable:
        for changes made outside this class (scene uploads and deletions)."""
        self._check_store()

    @contextmanager
    def _refusing(self) -> Iterator[None]:
        """StoreUnavailable inside becomes a degraded node and a ``store_unavailable``
        EditError (503) for the caller."""
        try:
            yield
        except StoreUnavailable as exc:
            self.health.fail(exc.reason)
            raise self._unavailable(exc) from None

    # -- edits -------------------------------------------------------------------------------

    async def edit(self, ops: Any, *, author: str, base_version: int | None = None) -> StateDoc:
        """Apply an edit; returns the committed document (EditError if refused)."""
        async with self._lock:
            if not author.startswith("fade:"):
                self._stop_fade()
            try:
                with self._refusing():
                    new = await self._edit_locked(ops, author, base_version)
            except EditError as exc:
                self.metrics.edits.labels(exc.code).inc()
                raise
            self.metrics.edits.labels("accepted").inc()
            return new

    async def _edit_locked(self, ops: Any, author: str, base_version: int | None) -> StateDoc:
        for attempt in range(COMMIT_ATTEMPTS):
            self._check_store()
            doc = self._need_doc()
            ahead = base_version is not None and base_version > doc.version
            if ahead and attempt == 0 and self.store.shared:
                # based on a version another node has shown its operator, not yet here
                await self._refresh_locked("behind")
                doc = self._need_doc()
            try:
                new = apply_ops(
                    doc, ops, author=author, base_version=base_version, scene=self.scene
                )
                await asyncio.to_thread(self._check_files, new.state, "state")
            except EditError as exc:
                exc.current_version = doc.version
                raise
            if await self._commit(new, author, doc.version):
                return new
            await self._lost_race()
        raise self._busy()

    def _check_files(self, state: LightingState, source: str) -> None:
        """EditError when a light of `state` names an IES file or shell mesh the active
        scene's bundle cannot load: refused at the edit, not failing every frame after it
        (off the event loop: a first check parses the file)."""
        es = self.engine_scene
        if es is None:
            return
        try:
            es.bundle.check_files(state, source)
        except InputError as exc:
            raise EditError("invalid", exc.message, exc.where) from None

    def _busy(self) -> EditError:
        return EditError(
            "busy",
            f"expected to commit within {COMMIT_ATTEMPTS} tries, but other nodes committed "
            "first every time; try again",
            None,
            self.version,
        )

    async def _commit(self, new: StateDoc, author: str | None, expected: int) -> bool:
        """Store `new` if the store is still at `expected`, then make it current and publish
        (call with the lock held). False: another node committed first, nothing changed."""
        note = {"author": author, "fading": self.fading}
        ok = await asyncio.to_thread(
            self.store.commit_state,
            new.scene_id,
            new.version,
            new.to_record(),
            expected=expected,
            note=note,
        )
        if ok:
            self._install(new, author)
        return ok

    async def _lost_race(self) -> None:
        """Another node committed first: catch up before trying again."""
        self.metrics.store_conflicts.inc()
        await self._refresh_locked("conflict")

    def _install(self, doc: StateDoc, author: str | None) -> None:
        """Make `doc` current and publish it (call with the lock held)."""
        self.doc = doc
        self.render_state = doc.render_state()
        self.metrics.state_version.set(doc.version)
        self.publish(self.state_event(author))

    # -- presets -----------------------------------------------------------------------------

    async def _read_presets(self, checked: bool = True) -> list[dict[str, Any]]:
        doc = self._need_doc()
        if checked:
            self._check_store()
        with self._refusing():
            listed = await asyncio.to_thread(self.store.list_presets, doc.scene_id)
        self._presets_cache = listed
        return listed

    async def presets(self) -> list[dict[str, Any]]:
        """The active scene's presets, read from the store."""
        return await self._read_presets()

    async def send_presets(self, send: Callable[[dict[str, Any]], None]) -> None:
        """Give one new subscriber the preset list, in order with the broadcasts; while
        the store is unreachable, the last list this node saw (if any)."""
        if self.doc is None:
            return
        async with self._presets_lock:
            listed: list[dict[str, Any]] | None
            try:
                listed = await self._read_presets()
            except EditError:
                listed = self._presets_cache
            if listed is not None:
                send({"type": "presets", "presets": listed})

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
            await asyncio.to_thread(self._check_files, parsed, "state")
            record = {
                "state": parsed.model_dump(mode="json"),
                "mute": [],
                "solo": [],
                "version": None,
            }
        self._check_store()
        with self._refusing():
            await asyncio.to_thread(self.store.save_preset, doc.scene_id, name, record)
        await self._publish_presets()
        return {"name": name, "version": record["version"]}

    async def delete_preset(self, name: str) -> None:
        doc = self._need_doc()
        self._check_store()
        with self._refusing():
            deleted = await asyncio.to_thread(self.store.delete_preset, doc.scene_id, name)
        if not deleted:
            raise EditError("unknown", f"unknown preset {name!r}", "name")
        await self._publish_presets()

    async def get_preset(self, name: str) -> dict[str, Any]:
        doc = self._need_doc()
        self._check_store()
        with self._refusing():
            rec = await asyncio.to_thread(self.store.get_preset, doc.scene_id, name)
        if rec is None:
            raise EditError("unknown", f"unknown preset {name!r}", "name")
        return rec

    async def _publish_presets(self, checked: bool = True) -> None:
        """Broadcast the preset list if it changed since the last broadcast (read under a
        lock, so the last list sent is never older than the last change made); skipped
        while the store cannot be read."""
        if self.doc is None:
            return
        async with self._presets_lock:
            try:
                listed = await self._read_presets(checked)
            except EditError as exc:
                log.warning("preset list not broadcast: %s", exc.message)
                return
            key = (self.scene_id, listed)
            if key == self._presets_published:
                return
            self._presets_published = key
            self.publish({"type": "presets", "presets": listed})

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
        try:
            goal = parse_lighting_state(target, f"preset {name}")
        except InputError as exc:
            raise EditError("invalid", exc.message, exc.where) from None
        await asyncio.to_thread(self._check_files, goal, f"preset {name}")
        loop = asyncio.get_running_loop()
        async with self._lock:
            self._stop_fade()
            with self._refusing():
                for _ in range(COMMIT_ATTEMPTS):
                    self._check_store()
                    doc = self._need_doc()
                    start = doc.state
                    self._fade_generation += 1
                    gen = self._fade_generation
                    t0 = loop.time()
                    self.fading = {"preset": name, "fade_s": fade_s}
                    step = {
                        "op": "replace",
                        "state": blend(start, goal, 0.0).model_dump(mode="json"),
                    }
                    new = apply_ops(doc, [step], author=f"fade:{name}", scene=self.scene)
                    if await self._commit(new, author, doc.version):
                        break
                    self.fading = None
                    await self._lost_race()
                else:
                    raise self._busy()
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
                    doc = self.doc
                    new = apply_ops(doc, [op], author=f"fade:{name}", scene=self.scene)
                    if not self.health.ok:
                        log.warning("fade to preset %s stopped: the store is unreachable", name)
                        self._stop_fade()
                        return
                    try:
                        ok = await self._commit(new, f"fade:{name}", doc.version)
                    except StoreUnavailable as exc:
                        self.health.fail(exc.reason)
                        log.warning("fade to preset %s stopped: %s", name, exc)
                        self._stop_fade()
                        return
                    if not ok:  # another node changed the state: that edit stops the fade
                        self._stop_fade()
                        return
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
        next version, durably. With `restore` (start-up), a scene the store already has
        active at its last committed version is joined as it is, with nothing written."""
        self._check_store()
        with self._refusing():
            rec = await asyncio.to_thread(self.store.get_scene, scene_id)
            if rec is None:
                raise StoreError(f"unknown scene {scene_id!r}")
            async with self._lock:
                es = await asyncio.wrap_future(self.worker.activate(scene_id, rec.path))
                try:
                    doc, author = await self._activation_locked(scene_id, es, restore)
                except BaseException:
                    await self._restore_engine()
                    raise
                await self._set_scene(es, rec.path, doc, author)
        await self._publish_presets()
        return es

    def _usable(
        self, stored: dict[str, Any] | None, scene_id: str, scene: Scene
    ) -> StateDoc | None:
        """A stored state record as a document for `scene`, or None if missing or unusable."""
        if stored is None:
            return None
        try:
            doc = StateDoc.from_record(stored, scene_id)
            scene.check_state(doc.state)
            return doc
        except (InputError, KeyError, ValueError, TypeError) as exc:
            log.warning("stored state of scene %s unusable (%s); starting afresh", scene_id, exc)
            return None

    async def _activation_locked(
        self, scene_id: str, es: EngineScene, restore: bool
    ) -> tuple[StateDoc, str]:
        """Commit the activation (compare-and-set, retried); returns the scene's document."""
        scene = es.bundle.scene
        for _ in range(COMMIT_ATTEMPTS):
            snap = await asyncio.to_thread(self.store.snapshot)
            last = snap.version
            if snap.active == scene_id:
                stored = snap.state
            else:
                stored = await asyncio.to_thread(self.store.load_state, scene_id)
            doc = self._usable(stored, scene_id, scene)
            if restore and doc is not None and snap.active == scene_id and doc.version == last:
                return doc, "restore"  # the store has this scene active already: join it
            version = max(self.version, last) + 1
            if doc is None:
                state = await asyncio.to_thread(initial_state, es.bundle.root, scene)
                doc = StateDoc.initial(state, scene_id, version)
            else:
                doc = reversioned(doc, version)
            if await asyncio.to_thread(
                self.store.set_active_scene,
                scene_id,
                version,
                doc.to_record(),
                expected=last,
                note={"author": "activate"},
            ):
                return doc, "activate"
            self.metrics.store_conflicts.inc()
        raise self._busy()

    async def _set_scene(self, es: EngineScene, path: Path, doc: StateDoc, author: str) -> None:
        """Make the engine's newly loaded scene and its document current and publish both
        (call with the lock held)."""
        plan = await asyncio.to_thread(plan_of, es)
        self._stop_fade()
        self.scene = es.bundle.scene
        self.engine_scene = es
        self._scene_path = path
        self.plan = plan
        self.doc = doc
        self.render_state = doc.render_state()
        self.metrics.state_version.set(doc.version)
        self.publish(
            {"type": "scene", "scene_id": doc.scene_id, "name": self.scene.name, "plan": plan}
        )
        self.publish(self.state_event(author))

    async def _restore_engine(self) -> None:
        """After a failed activation: the engine goes back to the scene still current."""
        if self.scene_id is None or self._scene_path is None:
            return
        try:
            self.engine_scene = await asyncio.wrap_future(
                self.worker.activate(self.scene_id, self._scene_path)
            )
        except Exception:
            log.exception("could not reload scene %s after a failed activation", self.scene_id)

    # -- following a shared store ------------------------------------------------------------

    async def resync(self, reason: str) -> None:
        """Re-read the whole state from the store and catch up with it (the follower, on
        subscribing and reconnecting). StoreUnavailable if the store cannot be read."""
        async with self._lock:
            await self._refresh_locked(reason)
        await self._publish_presets(checked=False)  # they may have changed meanwhile too

    async def apply_remote(self, event: dict[str, Any]) -> None:
        """One event of the store's change feed: the next version is applied, an older one
        (this node's own commits among them) ignored, a gap read from the store whole."""
        kind = event.get("type")
        if kind == "presets":
            if event.get("node") != self.store.node_id and event.get("scene_id") == self.scene_id:
                await self._publish_presets()
            return
        if kind not in ("state", "scene"):
            log.warning("ignoring a change-feed event of unknown type %r", kind)
            return
        joined = False
        async with self._lock:
            version = int(event["version"])
            scene_id = str(event["scene_id"])
            if version <= self.version:
                return
            if version != self.version + 1 or (kind == "state" and scene_id != self.scene_id):
                await self._refresh_locked("gap")
                return
            note = dict(event.get("note") or {})
            author = note.get("author")
            self._stop_fade()  # another node's change stops this node's fade
            if kind == "scene":
                await self._join_locked(scene_id, dict(event["doc"]), author or "activate")
                joined = True
            else:
                doc = StateDoc.from_record(dict(event["doc"]), scene_id)
                self.fading = note.get("fading")
                self._install(doc, author)
        if joined:
            await self._publish_presets()

    async def _join_locked(self, scene_id: str, record: dict[str, Any], author: str) -> None:
        """Load the scene the store has active, with its state, as committed elsewhere."""
        rec = await asyncio.to_thread(self.store.get_scene, scene_id)
        if rec is None:
            raise StoreError(f"the store's active scene {scene_id!r} has no scene record")
        es = await asyncio.wrap_future(self.worker.activate(scene_id, rec.path))
        try:
            doc = StateDoc.from_record(record, scene_id)
            es.bundle.scene.check_state(doc.state)
        except (InputError, KeyError, ValueError, TypeError) as exc:
            await self._restore_engine()
            raise StoreError(
                f"expected the store's state of scene {scene_id!r} to fit the scene, got {exc}"
            ) from None
        await self._set_scene(es, rec.path, doc, author)

    async def _refresh_locked(self, reason: str) -> None:
        """Catch up with the store's snapshot (call with the lock held)."""
        self.metrics.store_resyncs.labels(reason).inc()
        snap = await asyncio.to_thread(self.store.snapshot)
        if self.doc is not None and snap.version < self.version:
            await self._heal_locked(snap)
            return
        if snap.active is None or snap.state is None:
            return
        if snap.active != self.scene_id:
            await self._join_locked(snap.active, snap.state, "resync")
        elif snap.version > self.version:
            self._stop_fade()
            self._install(StateDoc.from_record(snap.state, snap.active), "resync")

    async def _heal_locked(self, snap: Snapshot) -> None:
        """The store is behind this node (Redis restarted without its data, or from an old
        copy): write this node's state back so that versions never go backwards (the node
        with the newest state wins; the others follow it). Of a lost store, the active
        scene's record is restored from its folder; presets are gone."""
        doc = self._need_doc()
        log.warning(
            "the store is at version %d, behind this node's %d: it lost data (persistence "
            "off?); writing this node's state back",
            snap.version,
            doc.version,
        )
        self.metrics.store_resyncs.labels("heal").inc()
        if self._scene_path is not None and self.scene is not None:
            if await asyncio.to_thread(self.store.get_scene, doc.scene_id) is None:
                size, count = await asyncio.to_thread(folder_size, self._scene_path)
                record = SceneRecord(
                    doc.scene_id, self.scene.name, time.time(), size, count, self._scene_path
                )
                await asyncio.to_thread(self.store.adopt_scene, record)
        for _ in range(COMMIT_ATTEMPTS):
            if snap.version >= doc.version:  # another node healed it (as far or further)
                if snap.version > doc.version and snap.active is not None and snap.state:
                    if snap.active != self.scene_id:
                        await self._join_locked(snap.active, snap.state, "resync")
                    else:
                        self._install(StateDoc.from_record(snap.state, snap.active), "resync")
                return
            if await asyncio.to_thread(
                self.store.set_active_scene,
                doc.scene_id,
                doc.version,
                doc.to_record(),
                expected=snap.version,
                note={"author": "heal"},
            ):
                return
            snap = await asyncio.to_thread(self.store.snapshot)
        raise self._busy()
