"""The service test suite on the Redis store: the state, preset, scene, stream-edit,
health and metrics tests of the test_server_* modules, collected again here with fixtures
that give the service ``--store redis://...`` (the session's redis-server, a key prefix of
each test's own). The same functions run against the embedded SQLite store in their own
modules, so both stores pass one suite. A few Redis-only checks of the store follow.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from test_redis_harness import RedisServer
from test_server_control import (
    test_an_edit_during_a_fade_stops_the_fade,
    test_bad_edits_are_refused_naming_the_field,
    test_control_edit_errors_carry_the_request_id,
    test_preset_recall_over_websocket_and_solo,
    test_presets_save_list_recall_with_fade_and_delete,
    test_rest_edits_are_broadcast_and_each_bumps_the_version_by_one,
    test_stale_edit_of_the_same_field_is_refused_others_merge,
    test_subscribers_get_the_state_first_then_every_edit,
)
from test_server_harness import (
    Running,
    serving,
    settings_for,
    start_server,
    test_service_starts_on_loopback_and_answers_health,
    tiny_scene,
)
from test_server_metrics import (
    test_health_reports_what_runs,
    test_metrics_names_exist_and_counters_move,
)
from test_server_scenes import (
    test_a_failed_replacement_leaves_the_previous_scene,
    test_a_zip_of_a_folder_is_accepted,
    test_refused_uploads_leave_everything_stored,
    test_scene_id_rules_and_conflicts,
    test_upload_multipart_files_and_multipart_zip,
    test_upload_zip_list_get_activate_delete,
    test_wrong_content_type_and_multipart_escapes_are_refused,
)
from test_server_stream import (
    test_activating_another_scene_asks_sessions_to_reconnect,
    test_an_edit_reaches_the_next_frame,
)

from andon.server.redis_store import RedisStore
from andon.server.settings import Settings
from andon.server.store import StoreError

pytest_plugins = ["test_redis_harness"]

SUITE = [
    test_an_edit_during_a_fade_stops_the_fade,
    test_bad_edits_are_refused_naming_the_field,
    test_control_edit_errors_carry_the_request_id,
    test_preset_recall_over_websocket_and_solo,
    test_presets_save_list_recall_with_fade_and_delete,
    test_rest_edits_are_broadcast_and_each_bumps_the_version_by_one,
    test_stale_edit_of_the_same_field_is_refused_others_merge,
    test_subscribers_get_the_state_first_then_every_edit,
    test_service_starts_on_loopback_and_answers_health,
    test_health_reports_what_runs,
    test_metrics_names_exist_and_counters_move,
    test_a_failed_replacement_leaves_the_previous_scene,
    test_a_zip_of_a_folder_is_accepted,
    test_refused_uploads_leave_everything_stored,
    test_scene_id_rules_and_conflicts,
    test_upload_multipart_files_and_multipart_zip,
    test_upload_zip_list_get_activate_delete,
    test_wrong_content_type_and_multipart_escapes_are_refused,
    test_activating_another_scene_asks_sessions_to_reconnect,
    test_an_edit_reaches_the_next_frame,
]


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


@pytest.fixture
def on_redis(redis_server: RedisServer, prefix: str) -> dict[str, Any]:
    """Settings that put the service on the session's Redis under this test's prefix."""
    return {"store": redis_server.url, "store_prefix": prefix}


@pytest.fixture
def service(tmp_path: Path, tiny: Path, on_redis: dict[str, Any]) -> Iterator[Running]:
    yield from serving(tmp_path, tiny, **on_redis)


@pytest.fixture
def limited(tmp_path: Path, tiny: Path, on_redis: dict[str, Any]) -> Iterator[Running]:
    """As test_server_scenes' `limited`, on Redis."""
    settings = settings_for(
        tmp_path,
        tiny,
        max_upload_bytes=300_000,
        max_upload_files=12,
        max_compression_ratio=50.0,
        max_unpacked_bytes=5_000_000,
        **on_redis,
    )
    running = start_server(settings)
    try:
        yield running
    finally:
        running.stop()


def test_the_suite_runs_on_redis(service: Running) -> None:
    assert service.services.store.kind == "redis"
    with service.client() as c:
        health = c.get("/api/health").json()
    assert (health["store_kind"], health["store"], health["status"]) == ("redis", "ok", "ok")
    assert len(SUITE) == 20


# -- the store itself ----------------------------------------------------------------------


@pytest.fixture
def store(tmp_path: Path, redis_server: RedisServer, prefix: str) -> Iterator[RedisStore]:
    s = RedisStore.connect(
        Settings(data_dir=tmp_path / "shared", store=redis_server.url, store_prefix=prefix)
    )
    try:
        yield s
    finally:
        s.close()


def _scene(store: RedisStore, scene_id: str) -> None:
    staged = store.staging_dir()
    (staged / "scene.json").write_text("{}")
    store.put_scene(scene_id, scene_id.title(), staged, replace=False)


def test_commits_are_compare_and_set_on_the_global_version(store: RedisStore) -> None:
    _scene(store, "room")
    assert store.set_active_scene("room", 1, {"version": 1}, expected=0)
    assert store.commit_state("room", 2, {"version": 2}, expected=1)
    # a second commit computed on version 1 loses: nothing written
    assert not store.commit_state("room", 2, {"version": 2, "lost": True}, expected=1)
    # a version that does not move forward is refused too
    assert not store.commit_state("room", 2, {"version": 2}, expected=2)
    # another scene's state cannot be committed while it is not active
    _scene(store, "hall")
    assert not store.commit_state("hall", 3, {"version": 3}, expected=2)
    snap = store.snapshot()
    assert (snap.version, snap.active, snap.state) == (2, "room", {"version": 2})
    with pytest.raises(StoreError, match="unknown scene 'nowhere'"):
        store.set_active_scene("nowhere", 3, {"version": 3}, expected=2)


def test_keys_live_under_the_prefix_in_one_hash_slot(
    store: RedisStore, redis_server: RedisServer, prefix: str
) -> None:
    _scene(store, "room")
    store.set_active_scene("room", 1, {"version": 1}, expected=0)
    store.save_preset("room", "cue", {"state": {}, "version": 1})
    with redis_server.client() as r:
        keys = sorted(r.keys(f"{{{prefix}}}:*"))
        assert keys == sorted(
            f"{{{prefix}}}:{k}"
            for k in ("version", "active", "state:room", "commits", "scenes", "presets:room")
        )
        assert r.get(f"{{{prefix}}}:version") == "1"
        assert json.loads(r.hget(f"{{{prefix}}}:scenes", "room"))["name"] == "Room"


def test_a_scene_in_use_is_not_deleted_and_a_replacement_failure_keeps_the_old(
    store: RedisStore, tmp_path: Path
) -> None:
    _scene(store, "room")
    store.set_active_scene("room", 1, {"version": 1}, expected=0)
    with pytest.raises(StoreError, match="is active"):
        store.delete_scene("room")
    staged = store.staging_dir()
    (staged / "scene.json").write_text("new")
    with pytest.raises(StoreError, match="exists"):
        store.put_scene("room", "Room", staged, replace=False)
    assert (tmp_path / "shared" / "scenes" / "room" / "scene.json").read_text() == "{}"
    _scene(store, "hall")
    assert store.delete_scene("hall") is True
    assert store.delete_scene("hall") is False
    assert not (tmp_path / "shared" / "scenes" / "hall").exists()


# -- configuration ---------------------------------------------------------------------------


def test_the_store_is_chosen_by_flag_or_variable_and_checked() -> None:
    import argparse

    from andon.commands import serve
    from andon.engine.errors import InputError
    from andon.server.settings import load_settings

    assert load_settings(environ={}).store == "sqlite"
    env = {"ANDON_STORE": "redis://h:6379/2", "ANDON_STORE_PREFIX": "stage-b"}
    s = load_settings(environ=env)
    assert (s.store, s.store_prefix, s.shared_store) == ("redis://h:6379/2", "stage-b", True)
    parser = argparse.ArgumentParser()
    serve.configure(parser)
    args = parser.parse_args(["--store", "redis://other:6380/0"])
    assert load_settings(args, environ=env).store == "redis://other:6380/0"
    with pytest.raises(InputError) as info:
        load_settings(environ={"ANDON_STORE": "mysql://root:hunter2@db/andon"})
    assert info.value.where == "store" and "expected sqlite or a Redis URL" in info.value.message
    assert "hunter2" not in info.value.message and "root:***@db" in info.value.message
    with pytest.raises(InputError) as info:
        load_settings(environ={"ANDON_STORE_PREFIX": "a b"})
    assert info.value.where == "store_prefix"


def test_an_unreachable_redis_at_start_up_is_named_after_the_wait(tmp_path: Path) -> None:
    from test_server_harness import free_port

    from andon.server.store import StoreUnavailable

    url = f"redis://:secret@127.0.0.1:{free_port()}/0"
    settings = Settings(data_dir=tmp_path, store=url, store_connect_s=0.3)
    with pytest.raises(StoreUnavailable) as info:
        RedisStore.connect(settings)
    assert "no answer within 0.3 s at start-up" in str(info.value)
    assert "secret" not in str(info.value) and "redis://:***@127.0.0.1:" in str(info.value)


def test_health_and_metrics_name_the_store(service: Running) -> None:
    with service.client() as c:
        text = c.get("/metrics").text
    for name in (
        "andon_store_up 1.0",
        "andon_store_failures_total",
        "andon_store_conflicts_total",
    ):
        assert name in text


def test_a_missed_version_makes_the_node_reread_the_whole_state(
    service: Running, redis_server: RedisServer, prefix: str, tmp_path: Path
) -> None:
    from test_redis_harness import wait_for

    live = service.services.live
    v = live.version
    other = RedisStore.connect(
        Settings(data_dir=tmp_path / "data", store=redis_server.url, store_prefix=prefix)
    )
    try:
        rec = other.load_state("bundle")
        assert rec is not None and rec["version"] == v

        def at(version: int, tone: float) -> dict[str, Any]:
            state = {**rec["state"], "version": version, "tone": [tone, tone, tone]}
            return {**rec, "version": version, "state": state}

        # version v + 1 committed without a message reaching the node (a lost message) ...
        with redis_server.client() as r:
            r.set(f"{{{prefix}}}:state:bundle", json.dumps(at(v + 1, 0.1)))
            r.set(f"{{{prefix}}}:version", str(v + 1))
        # ... then v + 2 published as usual
        assert other.commit_state(
            "bundle", v + 2, at(v + 2, 0.2), expected=v + 1, note={"author": "elsewhere"}
        )
    finally:
        other.close()
    wait_for(lambda: live.version == v + 2, 10, "the node at the newest version")
    assert live.doc is not None and live.doc.state.tone == (0.2, 0.2, 0.2)
    with service.client() as c:
        text = c.get("/metrics").text
    assert 'andon_store_resyncs_total{reason="gap"} 1.0' in text
