"""Scene upload, list, get, activate, delete — and every refusal: each sends the bad input,
checks the 4xx and its message, and checks that nothing stored was lost."""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import random
import stat
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from test_server_harness import Running, settings_for, start_server, tiny_scene

from andon.server.bundles import make_zip


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


@pytest.fixture
def limited(tmp_path: Path, tiny: Path) -> Iterator[Running]:
    """The service with small upload limits: 300 kB, 12 files, ratio 50."""
    settings = settings_for(
        tmp_path,
        tiny,
        max_upload_bytes=300_000,
        max_upload_files=12,
        max_compression_ratio=50.0,
        max_unpacked_bytes=5_000_000,
    )
    running = start_server(settings)
    try:
        yield running
    finally:
        running.stop()


def files_of(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def stored(running: Running) -> dict[str, Any]:
    """Everything stored: the scene list, active scene, state, presets and every file."""
    data = running.settings.data_dir / "scenes"
    digests = {
        p.relative_to(data).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(data.rglob("*"))
        if p.is_file()
    }
    with running.client() as c:
        scenes = c.get("/api/scenes").json()
        state = c.get("/api/state").json()
    return {"scenes": scenes, "state": state, "files": digests}


def post_zip(running: Running, body: bytes, query: str = "", ctype: str = "application/zip") -> Any:
    with running.client() as c:
        return c.post("/api/scenes" + query, content=body, headers={"content-type": ctype})


def _zip_with(
    files: dict[str, bytes], extra: list[zipfile.ZipInfo] | None = None, data: bytes = b"x"
) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, content in files.items():
            z.writestr(name, content)
        for info in extra or []:
            z.writestr(info, data)
    return buf.getvalue()


def _symlink(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name)
    info.create_system = 3
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    return info


def test_upload_zip_list_get_activate_delete(limited: Running, tiny: Path) -> None:
    r = post_zip(limited, make_zip(files_of(tiny)), "?id=room-b")
    assert r.status_code == 201, r.text
    assert r.json()["id"] == "room-b" and r.json()["active"] is False
    with limited.client() as c:
        listed = c.get("/api/scenes").json()
        assert {s["id"] for s in listed["scenes"]} == {"bundle", "room-b"}
        assert listed["active"] == "bundle"
        got = c.get("/api/scenes/room-b").json()
        assert got["scene"]["name"] == "test scene" and got["files"] == len(files_of(tiny))
        r = c.post("/api/scenes/room-b/activate")
        assert r.status_code == 200
        assert c.get("/api/health").json()["scene_id"] == "room-b"
        plan = c.get("/api/scenes/room-b").json()["plan"]
        assert plan["bounds"] == [-2.0, -2.0, 2.0, 2.0] and plan["segments"]
        assert c.delete("/api/scenes/bundle").status_code == 200
        assert [s["id"] for s in c.get("/api/scenes").json()["scenes"]] == ["room-b"]
        assert c.get("/api/scenes/bundle").status_code == 404
    assert not (limited.settings.data_dir / "scenes" / "bundle").exists()


def test_upload_multipart_files_and_multipart_zip(limited: Running, tiny: Path) -> None:
    files = files_of(tiny)
    with limited.client() as c:
        parts = [("files", (name, data)) for name, data in files.items()]
        r = c.post("/api/scenes", files=parts, data={"id": "parts", "activate": "true"})
        assert r.status_code == 201, r.text
        assert r.json()["active"] is True
        r = c.post(
            "/api/scenes", files=[("bundle", ("room.zip", make_zip(files)))], data={"id": "zipped"}
        )
        assert r.status_code == 201, r.text
        ids = {s["id"] for s in c.get("/api/scenes").json()["scenes"]}
    assert ids == {"bundle", "parts", "zipped"}


def test_a_zip_of_a_folder_is_accepted(limited: Running, tiny: Path) -> None:
    nested = {f"my-room/{k}": v for k, v in files_of(tiny).items()}
    r = post_zip(limited, make_zip({**nested, "__MACOSX/._x.json": b"junk"}), "?id=nested")
    assert r.status_code == 201, r.text


# 1.2 MB that deflates about 40× (below the ratio limit): five of them pass 5 MB unpacked
_PATTERN = random.Random(0).randbytes(30_000) * 40


def _bad_scene_json(files: dict[str, bytes]) -> dict[str, bytes]:
    doc = json.loads(files["scene.json"])
    doc["materials"][0]["response"]["r"]["gain"] = -1
    return {**files, "scene.json": json.dumps(doc).encode()}


REFUSALS: list[tuple[str, Any, int, str | None, str]] = [
    (
        "dot-dot path",
        lambda f: make_zip({**f, "../evil.json": b"{}"}),
        400,
        "../evil.json",
        "escapes the bundle",
    ),
    (
        "absolute path",
        lambda f: make_zip({**f, "/etc/evil.json": b"{}"}),
        400,
        "/etc/evil.json",
        "absolute",
    ),
    (
        "backslash path",
        lambda f: make_zip({**f, "..\\evil.json": b"{}"}),
        400,
        "..\\evil.json",
        "backslash",
    ),
    (
        "symlink",
        lambda f: _zip_with(f, [_symlink("link.ply")], b"/etc/passwd"),
        400,
        "link.ply",
        "symlink",
    ),
    (
        "too many files",
        lambda f: make_zip({**f, **{f"n{i}.txt": b"." for i in range(12)}}),
        413,
        None,
        "at most 12 files",
    ),
    (
        "ratio bomb",
        lambda f: make_zip({**f, "bomb.npy": bytes(4_000_000)}),
        413,
        "bomb.npy",
        "compression ratio",
    ),
    (
        "unpacked size",
        lambda f: make_zip({**f, **{f"big{i}.txt": _PATTERN for i in range(5)}}),
        413,
        None,
        "unpacked",
    ),
    (
        "unknown file type",
        lambda f: make_zip({**f, "run.exe": b"MZ"}),
        415,
        "run.exe",
        "unknown file type '.exe'",
    ),
    ("gzip instead of zip", lambda f: gzip.compress(b"scene"), 415, None, "got gzip"),
    ("not an archive", lambda f: b"just some text", 415, None, "no known format"),
    ("broken zip", lambda f: make_zip(f)[:-40], 400, None, "zip archive"),
    (
        "no scene.json",
        lambda f: make_zip({"floor.ply": f["floor.ply"]}),
        422,
        "scene.json",
        "expected scene.json",
    ),
    (
        "invalid scene JSON",
        lambda f: make_zip(_bad_scene_json(f)),
        422,
        "scene.json",
        "materials[0].response.r.linear.gain",
    ),
    (
        "scene JSON syntax",
        lambda f: make_zip({**f, "scene.json": b"{not json"}),
        422,
        "scene.json",
        "Invalid JSON",
    ),
    (
        "mesh that does not parse",
        lambda f: make_zip({**f, "floor.ply": b"ply\ngarbage\n"}),
        422,
        "floor.ply",
        "",
    ),
    (
        "missing mesh",
        lambda f: make_zip({k: v for k, v in f.items() if k != "box.ply"}),
        422,
        "box.ply",
        "",
    ),
]


@pytest.mark.parametrize(
    ("make", "status", "field", "words"),
    [r[1:] for r in REFUSALS],
    ids=[r[0] for r in REFUSALS],
)
def test_refused_uploads_leave_everything_stored(
    limited: Running,
    tiny: Path,
    make: Any,
    status: int,
    field: str | None,
    words: str,
) -> None:
    before = stored(limited)
    r = post_zip(limited, make(files_of(tiny)), "?id=bad")
    assert r.status_code == status, r.text
    body = r.json()
    assert words in body["detail"], body
    if field is not None:
        assert body["field"] is not None and field in body["field"], body
    assert stored(limited) == before
    assert not list((limited.settings.data_dir / "staging").iterdir())


def test_oversized_upload_is_refused_with_and_without_a_length(limited: Running) -> None:
    before = stored(limited)
    big = b"PK\x03\x04" + bytes(400_000)
    r = post_zip(limited, big)
    assert r.status_code == 413 and "at most 300000 bytes" in r.json()["detail"]

    def chunks() -> Iterator[bytes]:
        yield b"PK\x03\x04"
        for _ in range(40):
            yield bytes(10_000)

    with limited.client() as c:
        r = c.post("/api/scenes", content=chunks(), headers={"content-type": "application/zip"})
    assert r.status_code == 413 and "at most 300000 bytes" in r.json()["detail"]
    assert stored(limited) == before


def test_wrong_content_type_and_multipart_escapes_are_refused(limited: Running, tiny: Path) -> None:
    before = stored(limited)
    r = post_zip(limited, make_zip(files_of(tiny)), ctype="text/plain")
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
    with limited.client() as c:
        parts = [("files", (n, d)) for n, d in files_of(tiny).items()] + [
            ("files", ("../../outside.json", b"{}"))
        ]
        r = c.post("/api/scenes", files=parts)
    assert r.status_code == 400 and "escapes" in r.json()["detail"]
    assert stored(limited) == before


def test_a_failed_replacement_leaves_the_previous_scene(limited: Running, tiny: Path) -> None:
    files = files_of(tiny)
    with limited.client() as c:
        assert (
            c.put(
                "/api/scenes/bundle",
                content=make_zip(files),
                headers={"content-type": "application/zip"},
            ).status_code
            == 200
        )
        c.patch("/api/state", json={"ops": [{"op": "set_tone", "tone": [0.1, 0.2, 0.3]}]})
    before = stored(limited)
    with limited.client() as c:
        r = c.put(
            "/api/scenes/bundle",
            content=make_zip({**files, "box.ply": b"solid nothing\n"}),
            headers={"content-type": "application/zip"},
        )
        assert r.status_code == 422 and r.json()["field"] == "box.ply"
        health = c.get("/api/health").json()
    assert stored(limited) == before
    assert health["scene_id"] == "bundle"


def test_scene_id_rules_and_conflicts(limited: Running, tiny: Path) -> None:
    body = make_zip(files_of(tiny))
    r = post_zip(limited, body, "?id=Bad%20Id")
    assert r.status_code == 422 and r.json()["field"] == "id"
    r = post_zip(limited, body, "?id=bundle")
    assert r.status_code == 409 and "exists" in r.json()["detail"]
    r = post_zip(limited, body)
    assert r.status_code == 201 and r.json()["id"].startswith("test-scene-")
    with limited.client() as c:
        r = c.delete("/api/scenes/bundle")
        assert r.status_code == 409 and "active" in r.json()["detail"]
        assert c.delete("/api/scenes/nothing").status_code == 404
        assert c.post("/api/scenes/nothing/activate").status_code == 404
