"""Durability: an acknowledged edit survives kill -9 of `andon serve`; the SQLite store
commits with WAL + synchronous=FULL and keeps a failed scene replacement from losing the
previous scene."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from test_server_harness import free_port, tiny_scene

from andon.server.store import SqliteStore, StoreError


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


ROOT = Path(__file__).resolve().parents[1]


def _serve(scene: Path, data: Path, port: int, *extra: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ANDON_LOG_LEVEL": "warning"}
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "andon",
            "serve",
            "--scene",
            str(scene),
            "--port",
            str(port),
            "--data-dir",
            str(data),
            "--renderer",
            "reference",
            *extra,
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


def _wait_healthy(
    proc: subprocess.Popen[bytes], url: str, timeout_s: float = 60.0
) -> dict[str, object]:
    deadline = time.monotonic() + timeout_s
    with httpx.Client(timeout=2.0) as c:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                out = proc.stdout.read().decode() if proc.stdout else ""
                raise AssertionError(f"andon serve exited with {proc.returncode}:\n{out}")
            try:
                r = c.get(url + "/api/health")
                if r.status_code == 200 and r.json()["status"] == "ok":
                    return dict(r.json())
            except httpx.TransportError:
                pass
            time.sleep(0.1)
    raise AssertionError("andon serve did not become healthy in time")


def _kill(proc: subprocess.Popen[bytes]) -> str:
    """Kill -9 (if still running) and return what it printed."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    out = ""
    if proc.stdout:
        out = proc.stdout.read().decode(errors="replace")
        proc.stdout.close()
    return out


def test_an_acknowledged_edit_survives_kill_minus_9(tmp_path: Path, tiny: Path) -> None:
    data = tmp_path / "data"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve(tiny, data, port)
    try:
        _wait_healthy(proc, url)
        with httpx.Client(base_url=url, timeout=10.0) as c:
            r = c.patch(
                "/api/state",
                json={"ops": [{"op": "update_light", "id": "key", "set": {"intensity": 77.5}}]},
            )
            assert r.status_code == 200, r.text
            acked = r.json()["version"]
            assert c.put("/api/presets/cue-1").status_code == 200
        os.kill(proc.pid, signal.SIGKILL)  # right after the acknowledgement
    finally:
        _kill(proc)
    assert proc.returncode == -signal.SIGKILL

    proc = _serve(tiny, data, port)
    try:
        health = _wait_healthy(proc, url)
        with httpx.Client(base_url=url, timeout=10.0) as c:
            doc = c.get("/api/state").json()
            presets = c.get("/api/presets").json()["presets"]
    finally:
        _kill(proc)
    assert health["scene_id"] == "bundle"
    assert doc["version"] == acked
    assert doc["state"]["lights"][0]["intensity"] == 77.5
    assert [p["name"] for p in presets] == ["cue-1"]


def test_without_tokens_serve_binds_loopback_only_and_says_so(
    tmp_path: Path,
    tiny: Path,
) -> None:
    port = free_port()
    proc = _serve(tiny, tmp_path / "d", port, "--host", "0.0.0.0")
    try:
        health = _wait_healthy(proc, f"http://127.0.0.1:{port}")
    finally:
        out = _kill(proc)
    assert "binding to 127.0.0.1 only instead of 0.0.0.0" in out
    assert f"operator page at http://127.0.0.1:{port}/" in out
    assert health["auth"] == "none (loopback only)"


def test_sqlite_store_is_durable_by_configuration(tmp_path: Path) -> None:
    store = SqliteStore(tmp_path)
    try:
        store.commit_state("s", 3, {"version": 3, "state": {}})
    finally:
        store.close()
    db = sqlite3.connect(tmp_path / "andon.db")
    try:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        db.close()
    store = SqliteStore(tmp_path)
    try:
        assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert store.version() == 3
        assert store.load_state("s") == {"version": 3, "state": {}}
    finally:
        store.close()


def test_put_scene_keeps_the_old_scene_when_the_commit_fails(tmp_path: Path) -> None:
    store = SqliteStore(tmp_path)
    try:
        first = store.staging_dir()
        (first / "scene.json").write_text("old")
        store.put_scene("room", "Room", first, replace=False)
        second = store.staging_dir()
        (second / "scene.json").write_text("new")
        with pytest.raises(StoreError):
            store.put_scene("room", "Room", second, replace=False)
        store._db.execute(
            "CREATE TRIGGER no BEFORE UPDATE ON scenes BEGIN SELECT RAISE(ABORT, 'x'); END"
        )
        with pytest.raises(sqlite3.IntegrityError):
            store.put_scene("room", "Room", second, replace=True)
        assert (tmp_path / "scenes" / "room" / "scene.json").read_text() == "old"
        store.set_active_scene("room", 1, {"version": 1})
        with pytest.raises(StoreError):
            store.delete_scene("room")
    finally:
        store.close()


def test_recovery_removes_half_made_uploads(tmp_path: Path) -> None:
    store = SqliteStore(tmp_path)
    store.staging_dir()
    (tmp_path / "scenes" / "orphan").mkdir()
    store.close()
    store = SqliteStore(tmp_path)
    try:
        assert not list((tmp_path / "staging").iterdir())
        assert not (tmp_path / "scenes" / "orphan").exists()
    finally:
        store.close()
