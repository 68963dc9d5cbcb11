"""Where the service keeps what must survive a restart: the lighting state of each scene,
presets, the scenes themselves and which one is active.

`Store` is the interface; `SqliteStore` the embedded default (a SQLite database plus a
folder of scene bundles, no set-up). A shared store for several engine nodes (Redis, say)
implements the same methods. Every method is synchronous and may block on disk: call it
from a worker thread, never from the event loop. A method that changes something returns
only once the change is durable (committed with ``synchronous=FULL`` in WAL mode), so an
acknowledgement sent after it survives ``kill -9``.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol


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


class StoreError(Exception):
    """A store operation that cannot be done (unknown scene, scene in use)."""


class Store(Protocol):
    """Durable service state. Documents are JSON-able dicts; the store does not interpret
    them beyond the version."""

    def version(self) -> int:
        """The last committed lighting-state version (0 for a new store)."""
        ...

    def load_state(self, scene_id: str) -> dict[str, Any] | None:
        """The last committed state document of a scene, or None."""
        ...

    def commit_state(self, scene_id: str, version: int, doc: dict[str, Any]) -> None:
        """Durably record `doc` as the scene's state at `version` (also the global version)."""
        ...

    def active_scene(self) -> str | None: ...

    def set_active_scene(self, scene_id: str, version: int, doc: dict[str, Any]) -> None:
        """Durably make `scene_id` active with its state `doc` at `version`, in one step."""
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

    def list_presets(self, scene_id: str) -> list[dict[str, Any]]:
        """[{name, saved_at, version}] of a scene's presets, by name."""
        ...

    def get_preset(self, scene_id: str, name: str) -> dict[str, Any] | None: ...

    def save_preset(self, scene_id: str, name: str, doc: dict[str, Any]) -> None: ...

    def delete_preset(self, scene_id: str, name: str) -> bool: ...

    def close(self) -> None: ...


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


def _folder_size(path: Path) -> tuple[int, int]:
    files = [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files), len(files)


class SqliteStore:
    """`Store` on a SQLite file (`<data_dir>/andon.db`, WAL, synchronous=FULL) and a folder
    of bundles (`<data_dir>/scenes/<id>/`). Safe to call from several threads."""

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

    def _tx(self, statements: list[tuple[str, tuple[Any, ...]]]) -> None:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for sql, params in statements:
                    self._db.execute(sql, params)
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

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

    def commit_state(self, scene_id: str, version: int, doc: dict[str, Any]) -> None:
        self._tx(self._state_statements(scene_id, version, doc))

    def active_scene(self) -> str | None:
        row = self._one("SELECT value FROM meta WHERE key = 'active_scene'")
        return None if row is None else str(row[0])

    def set_active_scene(self, scene_id: str, version: int, doc: dict[str, Any]) -> None:
        if self.get_scene(scene_id) is None:
            raise StoreError(f"unknown scene {scene_id!r}")
        self._tx(
            [
                *self._state_statements(scene_id, version, doc),
                (
                    "INSERT INTO meta (key, value) VALUES ('active_scene', ?) "
                    "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                    (scene_id,),
                ),
            ]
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
        size, count = _folder_size(staged)
        target = self.scenes_dir / scene_id
        old: Path | None = None
        if target.exists():
            old = self._trash / f"{scene_id}-{uuid.uuid4().hex}"
            target.rename(old)
        try:
            staged.rename(target)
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
        except BaseException:
            if target.exists() and old is not None:
                shutil.rmtree(target, ignore_errors=True)
            if old is not None:
                old.rename(target)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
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
        target = self.scenes_dir / scene_id
        if target.exists():
            trash = self._trash / f"{scene_id}-{uuid.uuid4().hex}"
            target.rename(trash)
            shutil.rmtree(trash, ignore_errors=True)
        return True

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

    def close(self) -> None:
        with self._lock:
            self._db.close()
