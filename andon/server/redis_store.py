"""`RedisStore`: the lighting state, presets and scene records of a cluster of engine nodes in
one Redis, with the scene files in a folder every node can read (a shared ``--data-dir``).

Keys (``P`` is ``{<store_prefix>}``, braces so that every key hashes to one slot)::

    P:version            the global lighting-state version (integer as a string)
    P:active             the active scene id
    P:state:<scene>      a scene's last state record (JSON, with its version)
    P:commits            the ids of the last 64 commits (a list; makes a retried commit safe)
    P:scenes             hash: scene id → JSON {name, created_at, size_bytes, files}
    P:presets:<scene>    hash: preset name → JSON {saved_at, doc}
    P:lock:scene:<id>    lock held while a scene's folder is replaced or deleted
    P:events             the pub/sub channel of the change feed

A state change is one Lua script (`COMMIT`): it checks that the global version is still the
one the edit was computed on (compare-and-set), writes the record and the version, and
publishes the change, atomically; so two nodes can never both commit on the same version.
A node whose commit lost re-reads the state and recomputes the edit (live.py), which is
where the stale-edit rule of state.py is applied against the newest document.

Calls are synchronous (the `Store` contract: worker threads). The change feed (`RedisFeed`)
is asynchronous (``redis.asyncio``) and runs on the event loop. Every failure to reach
Redis becomes `StoreUnavailable`.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import redis
import redis.asyncio as aioredis
from redis.asyncio.retry import Retry as AsyncRetry
from redis.backoff import NoBackoff
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import LockError, RedisError, ResponseError
from redis.exceptions import TimeoutError as RedisTimeoutError
from redis.retry import Retry

from andon.server.settings import Settings, redact_url
from andon.server.store import (
    SceneRecord,
    Snapshot,
    StoreError,
    StoreUnavailable,
    folder_size,
    install_folder,
    remove_folder,
)

log = logging.getLogger("andon.server")

RECENT_COMMITS = 64  # commit ids kept in P:commits (the LTRIM in COMMIT)
# staging and trash entries older than this are left-overs of a crashed node (other nodes'
# uploads in progress are younger): removed at start-up
STALE_S = 3600.0
LOCK_LEASE_S = 120.0
MIN_REDIS = (6, 0, 6)  # LPOS in the commit script
# Redis answers that mean "not now" rather than "wrong request"
_UNAVAILABLE_REPLIES = ("READONLY", "MISCONF", "LOADING", "MASTERDOWN", "NOREPLICAS", "BUSY")

# KEYS: 1 version, 2 state:<scene>, 3 active, 4 scenes, 5 commits
# ARGV: 1 expected version ('' = unconditional), 2 new version, 3 scene id, 4 record JSON,
#       5 mode ('state' | 'activate'), 6 channel, 7 event JSON, 8 commit id
# Returns {1, version} committed, {2, version} this commit id was committed before (a retry),
# {0, version} the version moved on (or another scene is active), {-1, version} unknown scene.
COMMIT = """
local cur = tonumber(redis.call('GET', KEYS[1]) or '0')
if redis.call('LPOS', KEYS[5], ARGV[8]) then
  return {2, cur}
end
if ARGV[1] ~= '' then
  if cur ~= tonumber(ARGV[1]) or tonumber(ARGV[2]) <= cur then
    return {0, cur}
  end
end
if ARGV[5] == 'activate' then
  if redis.call('HEXISTS', KEYS[4], ARGV[3]) == 0 then
    return {-1, cur}
  end
  redis.call('SET', KEYS[3], ARGV[3])
elseif ARGV[1] ~= '' and redis.call('GET', KEYS[3]) ~= ARGV[3] then
  return {0, cur}
end
redis.call('SET', KEYS[2], ARGV[4])
redis.call('SET', KEYS[1], ARGV[2])
redis.call('LPUSH', KEYS[5], ARGV[8])
redis.call('LTRIM', KEYS[5], 0, 63)
redis.call('PUBLISH', ARGV[6], ARGV[7])
return {1, tonumber(ARGV[2])}
"""

# KEYS: 1 version, 2 active; ARGV: 1 the state key prefix (P:state:). Returns
# {version, active or '', active state JSON or ''} read at one instant.
SNAPSHOT = """
local active = redis.call('GET', KEYS[2])
local state = false
if active then
  state = redis.call('GET', ARGV[1] .. active)
end
return {redis.call('GET', KEYS[1]) or '0', active or '', state or ''}
"""

# KEYS: 1 active, 2 scenes, 3 state:<id>, 4 presets:<id>; ARGV: 1 scene id.
# Returns 1 deleted, 0 no such scene, -1 the scene is active.
DELETE_SCENE = """
if redis.call('HEXISTS', KEYS[2], ARGV[1]) == 0 then
  return 0
end
if redis.call('GET', KEYS[1]) == ARGV[1] then
  return -1
end
redis.call('HDEL', KEYS[2], ARGV[1])
redis.call('DEL', KEYS[3], KEYS[4])
return 1
"""


def node_name() -> str:
    """A name for this process in the change feed: host, pid and a random part."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


class RedisStore:
    """`Store` on Redis plus a shared folder of bundles (``<data_dir>/scenes/<id>/``).

    Use `RedisStore.connect(settings)`. Safe to call from several threads (a connection
    pool); a command that fails on a broken pooled connection is retried once on a fresh
    one (commits carry an id, so a retried commit is never applied twice), a timeout is not.
    """

    kind = "redis"
    shared = True

    def __init__(self, settings: Settings, client: redis.Redis) -> None:
        self.url = settings.store
        self.timeout_s = settings.store_timeout_s
        self.node_id = node_name()
        self._r = client
        p = "{" + settings.store_prefix + "}"
        self._k_version = f"{p}:version"
        self._k_active = f"{p}:active"
        self._k_state = f"{p}:state:"
        self._k_commits = f"{p}:commits"
        self._k_scenes = f"{p}:scenes"
        self._k_presets = f"{p}:presets:"
        self._k_lock = f"{p}:lock:scene:"
        self.channel = f"{p}:events"
        self._commit = client.register_script(COMMIT)
        self._snapshot = client.register_script(SNAPSHOT)
        self._delete_scene = client.register_script(DELETE_SCENE)
        self.root = Path(settings.data_dir)
        self.scenes_dir = self.root / "scenes"
        self._staging = self.root / "staging"
        self._trash = self.root / "trash"
        for d in (self.root, self.scenes_dir, self._staging, self._trash):
            d.mkdir(parents=True, exist_ok=True)
        self._recover()

    @classmethod
    def connect(cls, settings: Settings) -> RedisStore:
        """Connect to `settings.store`, waiting up to `store_connect_s` (with back-off) for
        Redis to answer; StoreUnavailable if it never does."""
        try:
            client = redis.Redis.from_url(
                settings.store,
                decode_responses=True,
                socket_timeout=settings.store_timeout_s,
                socket_connect_timeout=settings.store_timeout_s,
                retry=Retry(NoBackoff(), 1, supported_errors=(RedisConnectionError,)),
                client_name="andon",
            )
        except ValueError as exc:
            raise StoreError(
                f"expected a Redis URL like redis://host:6379/0, got "
                f"{redact_url(settings.store)!r} ({exc})"
            ) from None
        deadline = time.monotonic() + settings.store_connect_s
        delay = 0.1
        while True:
            try:
                client.ping()
                break
            except (RedisError, OSError) as exc:
                if time.monotonic() + delay > deadline:
                    client.close()
                    raise StoreUnavailable(
                        redact_url(settings.store),
                        f"no answer within {settings.store_connect_s:g} s at start-up ({exc})",
                    ) from None
                log.warning("waiting for the store %s: %s", redact_url(settings.store), exc)
                time.sleep(delay)
                delay = min(delay * 2, settings.store_backoff_max_s)
        try:
            try:
                found = str(client.info("server").get("redis_version", "0"))
            except (RedisError, OSError) as exc:
                raise StoreUnavailable(redact_url(settings.store), f"INFO: {exc}") from None
            if tuple(int(x) for x in found.split(".")[:3] if x.isdigit()) < MIN_REDIS:
                raise StoreError(
                    f"expected Redis {'.'.join(map(str, MIN_REDIS))} or newer at "
                    f"{redact_url(settings.store)}, got {found}"
                )
            return cls(settings, client)
        except BaseException:
            client.close()
            raise

    def describe(self) -> str:
        return redact_url(self.url)

    @contextmanager
    def _calling(self, what: str, writes: bool = False) -> Iterator[None]:
        """Turn a failure to reach Redis during `what` into StoreUnavailable."""
        try:
            yield
        except RedisTimeoutError:
            raise StoreUnavailable(
                self.describe(), f"no answer within {self.timeout_s:g} s to {what}", writes
            ) from None
        except (RedisConnectionError, OSError) as exc:
            unsure = writes and "connecting to" not in str(exc)
            raise StoreUnavailable(self.describe(), f"{what}: {exc}", unsure) from None
        except ResponseError as exc:
            if str(exc).startswith(_UNAVAILABLE_REPLIES):
                raise StoreUnavailable(self.describe(), f"{what}: {exc}", writes) from None
            raise

    def _recover(self) -> None:
        """Remove staging and trash entries a crashed node left (older than STALE_S; other
        nodes may be unpacking into younger ones). Scene folders are never removed here:
        Redis may have lost their records while the files are still good."""
        now = time.time()
        for d in (self._staging, self._trash):
            for child in d.iterdir():
                try:
                    if now - child.stat().st_mtime > STALE_S:
                        shutil.rmtree(child, ignore_errors=True)
                except OSError:
                    pass

    # -- state -------------------------------------------------------------------------------

    def version(self) -> int:
        with self._calling("reading the version"):
            return int(self._r.get(self._k_version) or 0)

    def load_state(self, scene_id: str) -> dict[str, Any] | None:
        with self._calling(f"reading the state of {scene_id}"):
            raw = self._r.get(self._k_state + scene_id)
        return None if raw is None else dict(json.loads(raw))

    def snapshot(self) -> Snapshot:
        with self._calling("reading the state"):
            version, active, state = self._snapshot(
                keys=[self._k_version, self._k_active], args=[self._k_state]
            )
        return Snapshot(int(version), active or None, dict(json.loads(state)) if state else None)

    def _run_commit(
        self,
        mode: str,
        scene_id: str,
        version: int,
        doc: dict[str, Any],
        expected: int | None,
        note: Mapping[str, Any] | None,
    ) -> int:
        event = {
            "type": "state" if mode == "state" else "scene",
            "version": version,
            "scene_id": scene_id,
            "doc": doc,
            "note": dict(note or {}),
            "node": self.node_id,
        }
        with self._calling(f"committing version {version}", writes=True):
            result, _current = self._commit(
                keys=[
                    self._k_version,
                    self._k_state + scene_id,
                    self._k_active,
                    self._k_scenes,
                    self._k_commits,
                ],
                args=[
                    "" if expected is None else str(expected),
                    str(version),
                    scene_id,
                    json.dumps(doc),
                    mode,
                    self.channel,
                    json.dumps(event),
                    uuid.uuid4().hex,
                ],
            )
        return int(result)

    def commit_state(
        self,
        scene_id: str,
        version: int,
        doc: dict[str, Any],
        *,
        expected: int | None = None,
        note: Mapping[str, Any] | None = None,
    ) -> bool:
        return self._run_commit("state", scene_id, version, doc, expected, note) > 0

    def active_scene(self) -> str | None:
        with self._calling("reading the active scene"):
            active = self._r.get(self._k_active)
        return None if active is None else str(active)

    def set_active_scene(
        self,
        scene_id: str,
        version: int,
        doc: dict[str, Any],
        *,
        expected: int | None = None,
        note: Mapping[str, Any] | None = None,
    ) -> bool:
        result = self._run_commit("activate", scene_id, version, doc, expected, note)
        if result < 0:
            raise StoreError(f"unknown scene {scene_id!r}")
        return result > 0

    # -- scenes ------------------------------------------------------------------------------

    def _record(self, scene_id: str, raw: str) -> SceneRecord:
        meta = json.loads(raw)
        return SceneRecord(
            scene_id,
            str(meta["name"]),
            float(meta["created_at"]),
            int(meta["size_bytes"]),
            int(meta["files"]),
            self.scenes_dir / scene_id,
        )

    def list_scenes(self) -> list[SceneRecord]:
        with self._calling("listing the scenes"):
            rows = {str(k): str(v) for k, v in self._r.hgetall(self._k_scenes).items()}
        return [self._record(sid, rows[sid]) for sid in sorted(rows)]

    def get_scene(self, scene_id: str) -> SceneRecord | None:
        with self._calling(f"reading scene {scene_id}"):
            raw = self._r.hget(self._k_scenes, scene_id)
        return None if raw is None else self._record(scene_id, str(raw))

    def staging_dir(self) -> Path:
        d = self._staging / uuid.uuid4().hex
        d.mkdir()
        return d

    @contextmanager
    def _scene_lock(self, scene_id: str) -> Iterator[None]:
        """Hold the scene's lock (other nodes replacing or deleting it wait)."""
        with self._calling(f"locking scene {scene_id}", writes=True):
            lock = self._r.lock(
                self._k_lock + scene_id, timeout=LOCK_LEASE_S, blocking_timeout=LOCK_LEASE_S
            )
            if not lock.acquire():
                raise StoreError(f"scene {scene_id!r} is being changed by another node; try again")
        try:
            yield
        finally:
            try:
                with self._calling(f"unlocking scene {scene_id}", writes=True):
                    lock.release()
            except (LockError, StoreUnavailable) as exc:  # the lease ends it anyway
                log.warning("could not release the lock of scene %s: %s", scene_id, exc)

    def put_scene(self, scene_id: str, name: str, staged: Path, replace: bool) -> SceneRecord:
        with self._scene_lock(scene_id):
            if self.get_scene(scene_id) is not None and not replace:
                raise StoreError(
                    f"scene {scene_id!r} exists; PUT /api/scenes/{scene_id} replaces it"
                )
            size, count = folder_size(staged)
            meta = {"name": name, "created_at": time.time(), "size_bytes": size, "files": count}

            def commit() -> None:
                with self._calling(f"recording scene {scene_id}", writes=True):
                    self._r.hset(self._k_scenes, scene_id, json.dumps(meta))

            install_folder(staged, self.scenes_dir / scene_id, self._trash, commit)
        rec = self.get_scene(scene_id)
        if rec is None:
            raise StoreError(f"scene {scene_id!r} was deleted by another node meanwhile")
        return rec

    def delete_scene(self, scene_id: str) -> bool:
        with self._scene_lock(scene_id):
            with self._calling(f"deleting scene {scene_id}", writes=True):
                result = int(
                    self._delete_scene(
                        keys=[
                            self._k_active,
                            self._k_scenes,
                            self._k_state + scene_id,
                            self._k_presets + scene_id,
                        ],
                        args=[scene_id],
                    )
                )
            if result < 0:
                raise StoreError(f"scene {scene_id!r} is active: activate another scene first")
            if result == 0:
                return False
            remove_folder(self.scenes_dir / scene_id, self._trash)
        return True

    def adopt_scene(self, record: SceneRecord) -> None:
        meta = {
            "name": record.name,
            "created_at": record.created_at,
            "size_bytes": record.size_bytes,
            "files": record.files,
        }
        with self._calling(f"recording scene {record.id}", writes=True):
            self._r.hsetnx(self._k_scenes, record.id, json.dumps(meta))

    # -- presets -----------------------------------------------------------------------------

    def _presets_event(self, scene_id: str) -> str:
        return json.dumps({"type": "presets", "scene_id": scene_id, "node": self.node_id})

    def list_presets(self, scene_id: str) -> list[dict[str, Any]]:
        with self._calling(f"listing the presets of {scene_id}"):
            rows = {str(k): str(v) for k, v in self._r.hgetall(self._k_presets + scene_id).items()}
        out = []
        for name in sorted(rows):
            rec = json.loads(rows[name])
            out.append(
                {"name": name, "saved_at": rec["saved_at"], "version": rec["doc"].get("version")}
            )
        return out

    def get_preset(self, scene_id: str, name: str) -> dict[str, Any] | None:
        with self._calling(f"reading preset {name}"):
            raw = self._r.hget(self._k_presets + scene_id, name)
        return None if raw is None else dict(json.loads(raw)["doc"])

    def save_preset(self, scene_id: str, name: str, doc: dict[str, Any]) -> None:
        rec = json.dumps({"saved_at": time.time(), "doc": doc})
        with self._calling(f"saving preset {name}", writes=True):
            pipe = self._r.pipeline(transaction=True)
            pipe.hset(self._k_presets + scene_id, name, rec)
            pipe.publish(self.channel, self._presets_event(scene_id))
            pipe.execute()

    def delete_preset(self, scene_id: str, name: str) -> bool:
        with self._calling(f"deleting preset {name}", writes=True):
            pipe = self._r.pipeline(transaction=True)
            pipe.hdel(self._k_presets + scene_id, name)
            pipe.publish(self.channel, self._presets_event(scene_id))
            removed, _ = pipe.execute()
        return bool(removed)

    # -- feed --------------------------------------------------------------------------------

    def subscribe(self) -> RedisFeed:
        return RedisFeed(self.url, self.channel, self.timeout_s, self.describe())

    def close(self) -> None:
        self._r.close()


class RedisFeed:
    """The change feed on Redis pub/sub (`ChangeFeed`). One per connection attempt: open,
    read with `next` until it raises, close, and make a new one to reconnect."""

    def __init__(self, url: str, channel: str, timeout_s: float, describe: str) -> None:
        self.url = url
        self.channel = channel
        self.timeout_s = timeout_s
        self.describe = describe
        self._client: aioredis.Redis | None = None
        self._pubsub: Any = None
        self._heard = 0.0

    def _unavailable(self, what: str, exc: BaseException) -> StoreUnavailable:
        return StoreUnavailable(self.describe, f"{what}: {exc or type(exc).__name__}")

    async def open(self) -> None:
        try:
            self._client = aioredis.Redis.from_url(
                self.url,
                decode_responses=True,
                socket_timeout=self.timeout_s,
                socket_connect_timeout=self.timeout_s,
                retry=AsyncRetry(NoBackoff(), 0),
                client_name="andon-feed",
            )
            self._pubsub = self._client.pubsub()
            await self._pubsub.subscribe(self.channel)
            # wait for the confirmation: only then is every later commit sure to reach us
            deadline = asyncio.get_running_loop().time() + self.timeout_s
            while True:
                left = deadline - asyncio.get_running_loop().time()
                if left <= 0:
                    raise TimeoutError(f"no subscription confirmation in {self.timeout_s:g} s")
                msg = await self._pubsub.get_message(timeout=left)
                if msg is not None and msg.get("type") == "subscribe":
                    break
            self._heard = asyncio.get_running_loop().time()
        except (RedisError, OSError) as exc:
            raise self._unavailable("subscribing to the change feed", exc) from None

    async def next(self, timeout_s: float) -> dict[str, Any] | None:
        assert self._pubsub is not None, "open the feed first"
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        # silent for this long although pinged: the connection is dead or Redis is stalled
        stall_s = 2 * timeout_s + self.timeout_s
        try:
            while True:
                left = deadline - loop.time()
                if left <= 0:
                    if loop.time() - self._heard > stall_s:
                        raise TimeoutError(
                            f"no answer on the change feed for {loop.time() - self._heard:.1f} s"
                        )
                    await self._pubsub.ping()
                    return None
                msg = await self._pubsub.get_message(timeout=left)
                if msg is None:
                    continue
                self._heard = loop.time()
                if msg.get("type") == "message":
                    try:
                        event = json.loads(msg["data"])
                    except ValueError:
                        event = None
                    if isinstance(event, dict):
                        return event
                    log.warning("ignoring a change-feed message that is not a JSON object")
        except (RedisError, OSError) as exc:
            raise self._unavailable("reading the change feed", exc) from None

    async def close(self) -> None:
        pubsub, client = self._pubsub, self._client
        self._pubsub = self._client = None
        for closing in (pubsub, client):
            if closing is None:
                continue
            try:
                await closing.aclose()
            except (RedisError, OSError) as exc:
                log.debug("closing the change feed: %s", exc)
