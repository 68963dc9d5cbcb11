"""Where the service keeps what must survive a restart: the lighting state of each scene,
presets, the scenes themselves and which one is active.

`Store` is the interface; `SqliteStore` the embedded default (a SQLite database plus a
folder of scene bundles, no set-up); `RedisStore` (redis_store.py) the shared store of a
cluster of engine nodes. Every method is synchronous and may block on disk or network: call
it from a worker thread, never from the event loop. A method that changes something returns
only once the change is durable (SQLite: committed with ``synchronous=FULL`` in WAL mode;
Redis: as durable as its persistence settings make it, docs/cluster.md), so an
acknowledgement sent after it survives ``kill -9``.

Versions: one global lighting-state version counts every committed change of any scene.
The store does not compute documents, but it guards their order: a commit made with
``expected`` happens only if the global version is still ``expected`` (compare-and-set), so
two nodes editing at once can never both commit on the same version; the loser re-reads
and retries (live.py). A shared store also has a change feed (`subscribe`) that tells every
node what the others committed.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from andon.server.settings import Settings, redact_url


@dataclass(frozen=True)
class SceneRecord:
    """A stored scene: `id`, its display `name`, upload time (unix seconds), total size of
    its files (bytes), their count, and the folder holding the bundle."""

    id: str
    name: str
    created_at: float
    size_bytes: int
    files: int
    path: Path

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "name": self.name,
            "created_at": self.created_at,
            "size_bytes": self.size_bytes,
            "files": self.files,
        }


@dataclass(frozen=True)
class Snapshot:
    """What a store holds at one instant: the global `version`, the `active` scene id and
    that scene's state record (None when there is no active scene)."""

    version: int
    active: str | None
    state: dict[str, Any] | None


class StoreError(Exception):
    """A store operation that cannot be done (unknown scene, scene in use)."""


class StoreUnavailable(Exception):
    """The shared store cannot be reached or did not answer in time.

    store : which store (any password redacted); reason : what failed; unsure : a change
    was sent but its answer never came, so the store may or may not have applied it (it
    shows in the state once the store is back).
    """

    def __init__(self, store: str, reason: str, unsure: bool = False) -> None:
        self.store = store
        self.reason = reason
        self.unsure = unsure
        super().__init__(f"the shared store {store} is unreachable: {reason}")


class ChangeFeed(Protocol):
    """A subscription to a shared store's changes, as JSON-able events in commit order:
    ``{"type": "state" | "scene", "version", "scene_id", "doc", "note", "node"}`` and
    ``{"type": "presets", "scene_id", "node"}``. Every method raises StoreUnavailable when
    the subscription is lost or the store stops answering."""

    async def open(self) -> None:
        """Subscribe (before the caller reads the store, so nothing committed after that
        read can be missed)."""
        ...

    async def next(self, timeout_s: float) -> dict[str, Any] | None:
        """The next event, or None when none came within `timeout_s` (the connection was
        checked meanwhile)."""
        ...

    async def close(self) -> None: ...


class Store(Protocol):
    """Durable service state. Documents are JSON-able dicts; the store does not interpret
    them beyond the version.

    kind : ``sqlite`` | ``redis``; shared : whether other nodes use the same store;
    node_id : this process's name in the change feed.
    """

    kind: str
    shared: bool
    node_id: str

    def describe(self) -> str:
        """Which store this is, for logs and health (no password)."""
        ...

    def version(self) -> int:
        """The last committed lighting-state version (0 for a new store)."""
        ...

    def load_state(self, scene_id: str) -> dict[str, Any] | None:
        """The last committed state document of a scene, or None."""
        ...

    def snapshot(self) -> Snapshot:
        """The global version, the active scene and its state, read at one instant."""
        ...

    def commit_state(
        self,
        scene_id: str,
        version: int,
        doc: dict[str, Any],
        *,
        expected: int | None = None,
        note: Mapping[str, Any] | None = None,
    ) -> bool:
        """Durably record `doc` as the scene's state at `version` (also the global version).
        With `expected`: only if the global version is still `expected`, `version` is above
        it and `scene_id` is the active scene; False (nothing written) otherwise. `note`
        (author, fade) travels with the change feed's event and is not stored."""
        ...

    def active_scene(self) -> str | None: ...

    def set_active_scene(
        self,
        scene_id: str,
        version: int,
        doc: dict[str, Any],
        *,
        expected: int | None = None,
        note: Mapping[str, Any] | None = None,
    ) -> bool:
        """Durably make `scene_id` active with its state `doc` at `version`, in one step
        (StoreError for an unknown scene); `expected` and `note` as in `commit_state`."""
        ...

    def list_scenes(self) -> list[SceneRecord]: ...

    def get_scene(self, scene_id: str) -> SceneRecord | None: ...

    def staging_dir(self) -> Path:
        """A new empty folder on the store's file system to unpack an upload into."""
        ...

    def put_scene(self, scene_id: str, name: str, staged: Path, replace: bool) -> SceneRecord:
        """Move a validated bundle from `staged` into the store as `scene_id`; an existing
        scene of that id is replaced only with `replace` (else StoreError). On any failure
        the previous scene is left as it was."""
        ...

    def delete_scene(self, scene_id: str) -> bool:
        """Remove a scene, its state and presets; False if there was none. StoreError for
        the active scene."""
        ...

    def adopt_scene(self, record: SceneRecord) -> None:
        """Record a scene whose files are already in the store's folder, if it has no
        record (a shared store that lost its data, healed from a node: live.py)."""
        ...

    def list_presets(self, scene_id: str) -> list[dict[str, Any]]:
        """[{name, saved_at, version}] of a scene's presets, by name."""
        ...

    def get_preset(self, scene_id: str, name: str) -> dict[str, Any] | None: ...

    def save_preset(self, scene_id: str, name: str, doc: dict[str, Any]) -> None: ...

    def delete_preset(self, scene_id: str, name: str) -> bool: ...

    def subscribe(self) -> ChangeFeed | None:
        """A new change feed (not yet open), or None for a store no other node shares."""
        ...

    def close(self) -> None: ...


def open_store(settings: Settings) -> Store:
    """The store the settings name: SQLite in `data_dir`, or Redis (waiting up to
    `store_connect_s` for it to answer). Blocking: call from a worker thread."""
    if not settings.shared_store:
        return SqliteStore(settings.data_dir)
    try:
        from andon.server.redis_store import RedisStore
    except ImportError as exc:  # the redis client is an optional dependency
        raise StoreError(
            f"expected the redis Python package for --store {redact_url(settings.store)}, "
            f"got an import error ({exc}): pip install redis"
        ) from None
    return RedisStore.connect(settings)


def folder_size(path: Path) -> tuple[int, int]:
    """(total bytes, file count) of the files under `path`."""
    files = [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files), len(files)


def install_folder(staged: Path, target: Path, trash: Path, commit: Callable[[], None]) -> None:
    """Move `staged` to `target` and run `commit` (record it); if anything fails the old
    `target` is put back. The old folder goes through `trash` and is removed at the end.
    `staged`, `target` and `trash` must be on one file system (renames)."""
    old: Path | None = None
    if target.exists():
        old = trash / f"{target.name}-{uuid.uuid4().hex}"
        target.rename(old)
    try:
        staged.rename(target)
        commit()
    except BaseException:
        if target.exists() and old is not None:
            shutil.rmtree(target, ignore_errors=True)
        if old is not None:
            old.rename(target)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def remove_folder(target: Path, trash: Path) -> None:
    """Remove `target` by renaming it into `trash` first (never half-deleted in place)."""
    if target.exists():
        gone = trash / f"{target.name}-{uuid.uuid4().hex}"
        target.rename(gone)
        shutil.rmtree(gone, ignore_errors=True)


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS scenes (
    id TEXT PRIMARY KEY, name TEXT NOT NULL, created_at REAL NOT NULL,
    size_bytes INTEGER NOT NULL, files INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS states (
    scene_id TEXT PRIMARY KEY, version INTEGER NOT NULL, doc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS presets (
    scene_id TEXT NOT NULL, name TEXT NOT NULL, saved_at REAL NOT NULL, doc TEXT NOT NULL,
    PRIMARY KEY (scene_id, name));
"""


class SqliteStore:
    """`Store` on a SQLite file (`<data_dir>/andon.db`, WAL, synchronous=FULL) and a folder
    of bundles (`<data_dir>/scenes/<id>/`). Safe to call from several threads; one node
    only (no change feed)."""

    kind = "sqlite"
    shared = False
    node_id = "local"

    def __init__(self, data_dir: str | Path) -> None:
        self.root = Path(data_dir)
        self.scenes_dir = self.root / "scenes"
        self._staging = self.root / "staging"
        self._trash = self.root / "trash"
        for d in (self.root, self.scenes_dir, self._staging, self._trash):
            d.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(
            self.root / "andon.db", check_same_thread=False, isolation_level=None
        )
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        self._recover()

    def _recover(self) -> None:
        """After a crash: drop half-made uploads and folders no committed row names."""
        for d in (self._staging, self._trash):
            for child in d.iterdir():
                shutil.rmtree(child, ignore_errors=True)
        known = {r[0] for r in self._db.execute("SELECT id FROM scenes")}
        for child in self.scenes_dir.iterdir():
            if child.name not in known:
                shutil.rmtree(child, ignore_errors=True)

    def describe(self) -> str:
        return f"sqlite:{self.root / 'andon.db'}"

    def _tx(
        self,
        statements: list[tuple[str, tuple[Any, ...]]],
        check: Callable[[], bool] | None = None,
    ) -> bool:
        """Run `statements` in one transaction; with `check`, only if it returns True
        inside the transaction (else nothing is written and the result is False)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                if check is not None and not check():
                    self._db.execute("ROLLBACK")
                    return False
                for sql, params in statements:
                    self._db.execute(sql, params)
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")
            return True

    def _meta(self, key: str) -> str | None:
        """A meta value, read on the connection as it is (call with the lock held)."""
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def _cas(self, expected: int | None, version: int, scene_id: str | None) -> Callable[[], bool]:
        """The check of a compare-and-set commit (see `Store.commit_state`)."""

        def check() -> bool:
            if expected is None:
                return True
            current = int(self._meta("version") or 0)
            if current != expected or version <= current:
                return False
            return scene_id is None or self._meta("active_scene") == scene_id

        return check

    def _one(self, sql: str, params: tuple[Any, ...] = ()) -> tuple[Any, ...] | None:
        with self._lock:
            row: tuple[Any, ...] | None = self._db.execute(sql, params).fetchone()
            return row

    def _all(self, sql: str, params: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            return list(self._db.execute(sql, params).fetchall())

    # -- state -------------------------------------------------------------------------------

    def version(self) -> int:
        row = self._one("SELECT value FROM meta WHERE key = 'version'")
        return int(row[0]) if row else 0

    def load_state(self, scene_id: str) -> dict[str, Any] | None:
        row = self._one("SELECT doc FROM states WHERE scene_id = ?", (scene_id,))
        return None if row is None else dict(json.loads(row[0]))

    def _state_statements(
        self, scene_id: str, version: int, doc: dict[str, Any]
    ) -> list[tuple[str, tuple[Any, ...]]]:
        return [
            (
                "INSERT INTO states (scene_id, version, doc) VALUES (?, ?, ?) "
                "ON CONFLICT(scene_id) DO UPDATE SET version = excluded.version, "
                "doc = excluded.doc",
                (scene_id, version, json.dumps(doc)),
            ),
            (
                "INSERT INTO meta (key, value) VALUES ('version', ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (str(version),),
            ),
        ]

    def snapshot(self) -> Snapshot:
        with self._lock:
            version = int(self._meta("version") or 0)
            active = self._meta("active_scene")
            row = None
            if active is not None:
                row = self._db.execute(
                    "SELECT doc FROM states WHERE scene_id = ?", (active,)
                ).fetchone()
        return Snapshot(version, active, None if row is None else dict(json.loads(row[0])))

    def commit_state(
        self,
        scene_id: str,
        version: int,
        doc: dict[str, Any],
        *,
        expected: int | None = None,
        note: Mapping[str, Any] | None = None,
    ) -> bool:
        return self._tx(
            self._state_statements(scene_id, version, doc), self._cas(expected, version, scene_id)
        )

    def active_scene(self) -> str | None:
        row = self._one("SELECT value FROM meta WHERE key = 'active_scene'")
        return None if row is None else str(row[0])

    def set_active_scene(
        self,
        scene_id: str,
        version: int,
        doc: dict[str, Any],
        *,
        expected: int | None = None,
        note: Mapping[str, Any] | None = None,
    ) -> bool:
        if self.get_scene(scene_id) is None:
            raise StoreError(f"unknown scene {scene_id!r}")
        return self._tx(
            [
                *self._state_statements(scene_id, version, doc),
                (
                    "INSERT INTO meta (key, value) VALUES ('active_scene', ?) "
                    "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                    (scene_id,),
                ),
            ],
            self._cas(expected, version, None),
        )

    # -- scenes ------------------------------------------------------------------------------

    def _record(self, row: tuple[Any, ...]) -> SceneRecord:
        sid, name, created, size, files = row
        return SceneRecord(sid, name, created, size, files, self.scenes_dir / sid)

    def list_scenes(self) -> list[SceneRecord]:
        rows = self._all("SELECT id, name, created_at, size_bytes, files FROM scenes ORDER BY id")
        return [self._record(r) for r in rows]

    def get_scene(self, scene_id: str) -> SceneRecord | None:
        row = self._one(
            "SELECT id, name, created_at, size_bytes, files FROM scenes WHERE id = ?", (scene_id,)
        )
        return None if row is None else self._record(row)

    def staging_dir(self) -> Path:
        d = self._staging / uuid.uuid4().hex
        d.mkdir()
        return d

    def put_scene(self, scene_id: str, name: str, staged: Path, replace: bool) -> SceneRecord:
        existing = self.get_scene(scene_id)
        if existing is not None and not replace:
            raise StoreError(f"scene {scene_id!r} exists; PUT /api/scenes/{scene_id} replaces it")
        size, count = folder_size(staged)

        def commit() -> None:
            self._tx(
                [
                    (
                        "INSERT INTO scenes (id, name, created_at, size_bytes, files) "
                        "VALUES (?, ?, ?, ?, ?) ON CONFLICT(id) DO UPDATE SET "
                        "name = excluded.name, created_at = excluded.created_at, "
                        "size_bytes = excluded.size_bytes, files = excluded.files",
                        (scene_id, name, time.time(), size, count),
                    )
                ]
            )

        install_folder(staged, self.scenes_dir / scene_id, self._trash, commit)
        rec = self.get_scene(scene_id)
        assert rec is not None
        return rec

    def delete_scene(self, scene_id: str) -> bool:
        if self.get_scene(scene_id) is None:
            return False
        if self.active_scene() == scene_id:
            raise StoreError(f"scene {scene_id!r} is active: activate another scene first")
        self._tx(
            [
                ("DELETE FROM scenes WHERE id = ?", (scene_id,)),
                ("DELETE FROM states WHERE scene_id = ?", (scene_id,)),
                ("DELETE FROM presets WHERE scene_id = ?", (scene_id,)),
            ]
        )
        remove_folder(self.scenes_dir / scene_id, self._trash)
        return True

    def adopt_scene(self, record: SceneRecord) -> None:
        self._tx(
            [
                (
                    "INSERT OR IGNORE INTO scenes (id, name, created_at, size_bytes, files) "
                    "VALUES (?, ?, ?, ?, ?)",
                    (record.id, record.name, record.created_at, record.size_bytes, record.files),
                )
            ]
        )

    # -- presets -----------------------------------------------------------------------------

    def list_presets(self, scene_id: str) -> list[dict[str, Any]]:
        rows = self._all(
            "SELECT name, saved_at, doc FROM presets WHERE scene_id = ? ORDER BY name", (scene_id,)
        )
        return [
            {"name": n, "saved_at": t, "version": json.loads(d).get("version")} for n, t, d in rows
        ]

    def get_preset(self, scene_id: str, name: str) -> dict[str, Any] | None:
        row = self._one("SELECT doc FROM presets WHERE scene_id = ? AND name = ?", (scene_id, name))
        return None if row is None else dict(json.loads(row[0]))

    def save_preset(self, scene_id: str, name: str, doc: dict[str, Any]) -> None:
        self._tx(
            [
                (
                    "INSERT INTO presets (scene_id, name, saved_at, doc) VALUES (?, ?, ?, ?) "
                    "ON CONFLICT(scene_id, name) DO UPDATE SET saved_at = excluded.saved_at, "
                    "doc = excluded.doc",
                    (scene_id, name, time.time(), json.dumps(doc)),
                )
            ]
        )

    def delete_preset(self, scene_id: str, name: str) -> bool:
        if self.get_preset(scene_id, name) is None:
            return False
        self._tx([("DELETE FROM presets WHERE scene_id = ? AND name = ?", (scene_id, name))])
        return True

    def subscribe(self) -> ChangeFeed | None:
        return None

    def close(self) -> None:
        with self._lock:
            self._db.close()
