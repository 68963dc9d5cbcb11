"""Scene uploads and imports: receive the request body under the size limit, unpack and
validate it in a staging folder (bundles.py), then hand it to the store. The previous
scene of the same id is replaced only after the new one has loaded."""

from __future__ import annotations

import asyncio
import re
import shutil
import tempfile
import uuid
from collections.abc import AsyncGenerator, Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import Request

from andon.server.bundles import (
    UploadError,
    UploadLimits,
    member_path,
    sniff_format,
    stage_upload,
    validate_staged,
)
from andon.server.store import SceneRecord, Store

SCENE_ID = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")
ZIP_TYPES = ("application/zip", "application/x-zip-compressed", "application/octet-stream")


def check_scene_id(scene_id: str) -> str:
    if not SCENE_ID.match(scene_id):
        raise UploadError(
            422,
            f"expected a scene id of lower-case letters, digits, '_', '.', '-' (≤ 64), "
            f"got {scene_id!r}",
            "id",
        )
    return scene_id


def slug(name: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")[:40]
    return s or "scene"


@dataclass
class Upload:
    """A received upload: 'zip' with one file, or 'files' with named files; form fields."""

    kind: str
    payload: IO[bytes] | list[tuple[str, IO[bytes]]]
    fields: dict[str, str] = field(default_factory=dict)
    _close: list[Callable[[], Awaitable[None] | None]] = field(default_factory=list)

    async def close(self) -> None:
        for fn in self._close:
            res = fn()
            if res is not None:
                await res


async def _limited(request: Request, limit: int) -> AsyncGenerator[bytes, None]:
    n = 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise UploadError(413, f"expected an upload of at most {limit} bytes, got more")
        yield chunk


def _refuse_format(head: bytes, where: str | None = None) -> None:
    fmt = sniff_format(head)
    if fmt != "zip":
        raise UploadError(
            415,
            "unknown format: expected a zip archive or the bundle's files as multipart/form-data, "
            f"got {'data of no known format' if fmt == 'unknown' else fmt}",
            where,
        )


async def receive_upload(request: Request, limits: UploadLimits) -> Upload:
    """Read the request body (zip, or multipart form) under `limits.max_upload_bytes`."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limits.max_upload_bytes:
        raise UploadError(
            413, f"expected an upload of at most {limits.max_upload_bytes} bytes, got {length}"
        )
    if ctype == "multipart/form-data":
        parser = MultiPartParser(
            request.headers,
            _limited(request, limits.max_upload_bytes),
            max_files=limits.max_files + 1,
            max_fields=32,
            max_part_size=64 * 1024,
        )
        try:
            form = await parser.parse()
        except MultiPartException as exc:
            if "Too many files" in exc.message:
                raise UploadError(
                    413, f"expected at most {limits.max_files} files, got more"
                ) from None
            raise UploadError(400, f"expected well-formed multipart data: {exc.message}") from None
        upload = Upload("files", [], _close=[form.close])
        try:
            files: list[tuple[str, IO[bytes]]] = []
            for key, value in form.multi_items():
                if isinstance(value, UploadFile):
                    files.append((value.filename or key, value.file))
                else:
                    upload.fields[key] = value
            upload.payload = files
            if len(files) == 1:
                name, f = files[0]
                head = await asyncio.to_thread(_head, f)
                fmt = sniff_format(head)
                if fmt == "zip" or name.lower().endswith(".zip"):
                    upload.kind, upload.payload = "zip", f
                elif fmt != "unknown":
                    _refuse_format(head, name)
        except BaseException:
            await upload.close()
            raise
        return upload
    if ctype in ZIP_TYPES or ctype == "":
        spool: IO[bytes] = tempfile.SpooledTemporaryFile(max_size=8 << 20)
        upload = Upload("zip", spool, _close=[spool.close])
        try:
            async for chunk in _limited(request, limits.max_upload_bytes):
                await asyncio.to_thread(spool.write, chunk)
            head = await asyncio.to_thread(_head, spool)
            _refuse_format(head)
        except BaseException:
            await upload.close()
            raise
        return upload
    raise UploadError(
        415,
        "unknown format: expected a zip archive (application/zip) or multipart/form-data, got "
        f"{ctype!r}",
        "content-type",
    )


def _head(f: IO[bytes]) -> bytes:
    f.seek(0)
    head = f.read(512)
    f.seek(0)
    return head


def store_upload_sync(
    store: Store, upload: Upload, scene_id: str | None, replace: bool, limits: UploadLimits
) -> SceneRecord:
    """Stage, validate and store (worker thread). UploadError leaves the store as it was."""
    staging = store.staging_dir()
    try:
        root, bundle = stage_upload(upload.kind, upload.payload, staging, limits)
        sid = scene_id or f"{slug(bundle.scene.name)}-{uuid.uuid4().hex[:6]}"
        return store.put_scene(sid, bundle.scene.name, root, replace)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def same_files(a: Path, b: Path) -> bool:
    """Whether folders `a` and `b` hold the same files with the same bytes."""
    files_a = sorted(p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file())
    if files_a != files_b:
        return False
    for rel in files_a:
        pa, pb = a / rel, b / rel
        if pa.stat().st_size != pb.stat().st_size or pa.read_bytes() != pb.read_bytes():
            return False
    return True


def import_folder_sync(
    store: Store, path: Path, scene_id: str, limits: UploadLimits
) -> SceneRecord:
    """Copy a bundle folder (or a scene.json's folder) into the store as `scene_id`
    (replacing it), validating it first; files a bundle never holds are left behind. A
    stored scene with the same files is kept as it is (nodes of a cluster started with one
    ``--scene`` do not replace the folder under each other)."""
    folder = path.parent if path.is_file() else path
    staging = store.staging_dir()
    try:
        for src in sorted(folder.rglob("*")):
            if not src.is_file() or src.is_symlink():
                continue
            rel = src.relative_to(folder).as_posix()
            try:
                if member_path(rel) is None:
                    continue
            except UploadError:
                continue
            dst = staging / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
        root, bundle = validate_staged(staging)
        existing = store.get_scene(scene_id)
        if existing is not None and same_files(root, existing.path):
            return existing
        return store.put_scene(scene_id, bundle.scene.name, root, replace=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def scene_json(record: SceneRecord) -> dict[str, Any]:
    import json

    path = record.path / "scene.json"
    return dict(json.loads(path.read_text())) if path.is_file() else {}
