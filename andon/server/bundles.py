"""Safe unpacking of uploaded scene bundles into a staging folder, and their validation.

An upload is a zip archive (the request body, or the one file of a multipart form) or the
bundle's files as multipart parts whose file names are their paths in the bundle. Nothing
is written outside the staging folder and nothing replaces a stored scene until the staged
bundle has loaded with `load_bundle`. Refused, each with its own message:

- member paths that are absolute, contain ``..``, backslashes, drive letters or NUL, or
  collide with another member; symlinks and other special files; encrypted members;
- more than `max_files` files, an upload over `max_upload_bytes`, members decompressing
  past `max_unpacked_bytes` in total or past `max_compression_ratio` (bomb);
- file types a bundle never holds, and uploads that are neither zip nor multipart;
- a bundle without ``scene.json``, invalid scene JSON (the message names the field),
  meshes, lightmaps or IES files that do not load (the message names the file).

Everything here blocks (disk, zlib, mesh parsing): run it in a worker thread.
"""

from __future__ import annotations

import io
import shutil
import stat
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO

from andon.engine.bundle import SceneBundle, load_bundle
from andon.engine.errors import InputError

ALLOWED_SUFFIXES = frozenset(
    {
        ".json",
        ".obj",
        ".mtl",
        ".ply",
        ".gltf",
        ".glb",
        ".bin",
        ".stl",
        ".off",
        ".npy",
        ".ies",
        ".png",
        ".jpg",
        ".jpeg",
        ".txt",
        ".md",
    }
)
IGNORED_PREFIXES = ("__MACOSX/",)
IGNORED_NAMES = frozenset({".DS_Store", "Thumbs.db"})
_CHUNK = 1 << 16


class UploadError(Exception):
    """A refused upload: HTTP `status`, a message saying what was expected and what came,
    and the offending file or field (`field`), if any."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        self.status = status
        self.message = message
        self.field = field
        super().__init__(f"{field}: {message}" if field else message)

    def to_json(self) -> dict[str, str | None]:
        return {"code": "upload_refused", "message": self.message, "field": self.field}


@dataclass(frozen=True)
class UploadLimits:
    """max_upload_bytes: the request body; max_unpacked_bytes: all files once unpacked;
    max_files: files in the bundle; max_compression_ratio: unpacked / packed bytes, per
    member and overall."""

    max_upload_bytes: int = 256 * 1024 * 1024
    max_unpacked_bytes: int = 1024 * 1024 * 1024
    max_files: int = 2000
    max_compression_ratio: float = 200.0


def sniff_format(head: bytes) -> str:
    """'zip', or the name of a format that is refused ('gzip', 'tar', ...), or 'unknown'."""
    if head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "zip"
    if head.startswith(b"\x1f\x8b"):
        return "gzip"
    if head.startswith(b"BZh"):
        return "bzip2"
    if head.startswith(b"\xfd7zXZ"):
        return "xz"
    if head.startswith(b"7z\xbc\xaf"):
        return "7z"
    if head.startswith(b"Rar!"):
        return "rar"
    if len(head) > 262 and head[257:262] == b"ustar":
        return "tar"
    return "unknown"


def member_path(name: str) -> PurePosixPath | None:
    """The safe relative path of an archive member or uploaded file name; None for entries
    that are skipped (folders, OS junk). UploadError for any path that could escape."""
    if "\x00" in name:
        raise UploadError(400, "expected a file name without NUL bytes", repr(name))
    if "\\" in name:
        raise UploadError(400, "expected '/'-separated paths, got a backslash", name)
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise UploadError(400, "expected a path relative to the bundle, got an absolute one", name)
    p = PurePosixPath(name)
    if ".." in p.parts:
        raise UploadError(400, "path escapes the bundle ('..')", name)
    parts = [x for x in p.parts if x not in ("", ".")]
    if not parts or name.endswith("/"):
        return None
    if name.startswith(IGNORED_PREFIXES) or parts[-1] in IGNORED_NAMES:
        return None
    rel = PurePosixPath(*parts)
    if rel.suffix.lower() not in ALLOWED_SUFFIXES:
        raise UploadError(
            415,
            f"unknown file type {rel.suffix or '(none)'!r}: expected one of "
            f"{', '.join(sorted(ALLOWED_SUFFIXES))}",
            name,
        )
    return rel


def _target(dest: Path, rel: PurePosixPath, seen: set[str]) -> Path:
    key = str(rel).lower()
    if key in seen:
        raise UploadError(400, "expected each file once, got a duplicate", str(rel))
    seen.add(key)
    target = dest.joinpath(*rel.parts)
    # belt and braces: the resolved target must stay inside the staging folder
    if not target.resolve().is_relative_to(dest.resolve()):
        raise UploadError(400, "path escapes the bundle", str(rel))
    target.parent.mkdir(parents=True, exist_ok=True)
    return target


def unpack_zip(source: IO[bytes], dest: Path, limits: UploadLimits) -> list[str]:
    """Extract a zip archive into `dest` (an empty folder) under `limits`; the files'
    relative paths. UploadError for anything refused (dest is then left to the caller)."""
    try:
        archive = zipfile.ZipFile(source)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise UploadError(
            400, f"expected a readable zip archive, got a broken one ({exc})"
        ) from None
    with archive:
        infos = archive.infolist()
        entries: list[tuple[zipfile.ZipInfo, PurePosixPath]] = []
        for info in infos:
            kind = stat.S_IFMT(info.external_attr >> 16) if info.create_system == 3 else 0
            if kind == stat.S_IFLNK:
                raise UploadError(400, "expected regular files, got a symlink", info.filename)
            if kind and kind not in (stat.S_IFREG, stat.S_IFDIR):
                raise UploadError(400, "expected regular files, got a special file", info.filename)
            rel = member_path(info.filename)
            if rel is None:
                continue
            if info.flag_bits & 0x1:
                raise UploadError(
                    400, "expected unencrypted members, got an encrypted one", rel.as_posix()
                )
            entries.append((info, rel))
        if len(entries) > limits.max_files:
            raise UploadError(413, f"expected at most {limits.max_files} files, got {len(entries)}")
        for info, rel in entries:
            if (
                info.compress_size
                and info.file_size / info.compress_size > limits.max_compression_ratio
            ):
                raise UploadError(
                    413,
                    f"expected a compression ratio ≤ {limits.max_compression_ratio:g}, got "
                    f"{info.file_size / info.compress_size:.0f} (a decompression bomb?)",
                    rel.as_posix(),
                )
        declared = sum(i.file_size for i, _ in entries)
        packed = sum(i.compress_size for i, _ in entries)
        _check_unpacked(declared, packed, limits)
        seen: set[str] = set()
        written = 0
        out: list[str] = []
        for info, rel in entries:
            target = _target(dest, rel, seen)
            size = 0
            try:
                with archive.open(info) as src, open(target, "wb") as dst:
                    while chunk := src.read(_CHUNK):
                        size += len(chunk)
                        written += len(chunk)
                        # headers can lie: hold the real bytes to the limits as they come
                        if size > info.file_size:
                            raise UploadError(
                                400,
                                f"expected {info.file_size} bytes as the archive declares, "
                                "got more",
                                rel.as_posix(),
                            )
                        _check_unpacked(written, max(packed, 1), limits, final=False)
                        dst.write(chunk)
            except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
                if isinstance(exc, UploadError):
                    raise
                raise UploadError(
                    400, f"expected a readable member, got a broken one ({exc})", rel.as_posix()
                ) from None
            out.append(rel.as_posix())
        return out


def _check_unpacked(unpacked: int, packed: int, limits: UploadLimits, final: bool = True) -> None:
    if unpacked > limits.max_unpacked_bytes:
        raise UploadError(
            413,
            f"expected at most {limits.max_unpacked_bytes} bytes unpacked, got "
            + (f"{unpacked}" if final else f"more than {limits.max_unpacked_bytes}"),
        )
    if packed and unpacked / packed > limits.max_compression_ratio and unpacked > 1 << 20:
        raise UploadError(
            413,
            f"expected a compression ratio ≤ {limits.max_compression_ratio:g}, got "
            f"{unpacked / packed:.0f} (a decompression bomb?)",
        )


def write_files(
    files: Iterable[tuple[str, IO[bytes]]], dest: Path, limits: UploadLimits
) -> list[str]:
    """Write uploaded files (name = path in the bundle, readable binary file) into `dest`."""
    seen: set[str] = set()
    out: list[str] = []
    total = 0
    for name, src in files:
        rel = member_path(name)
        if rel is None:
            continue
        if len(out) >= limits.max_files:
            raise UploadError(413, f"expected at most {limits.max_files} files, got more")
        target = _target(dest, rel, seen)
        with open(target, "wb") as dst:
            while chunk := src.read(_CHUNK):
                total += len(chunk)
                if total > limits.max_unpacked_bytes:
                    raise UploadError(
                        413, f"expected at most {limits.max_unpacked_bytes} bytes, got more"
                    )
                dst.write(chunk)
        out.append(rel.as_posix())
    return out


def bundle_root(dest: Path) -> Path:
    """The folder of the staged bundle holding scene.json: `dest` itself or its one
    top-level folder (archives made by zipping a folder)."""
    if (dest / "scene.json").is_file():
        return dest
    children = [c for c in dest.iterdir()]
    if len(children) == 1 and children[0].is_dir() and (children[0] / "scene.json").is_file():
        return children[0]
    raise UploadError(422, "expected scene.json at the top of the bundle, got none", "scene.json")


def validate_staged(dest: Path) -> tuple[Path, SceneBundle]:
    """Load the staged bundle with every file it names; UploadError 422 carrying the
    InputError's message (it names the file and field) when it does not load."""
    root = bundle_root(dest)
    try:
        bundle = load_bundle(root)
    except InputError as exc:
        raise UploadError(422, exc.message, _relative_where(exc.where, root)) from None
    return root, bundle


def _relative_where(where: str | None, root: Path) -> str | None:
    if where is None:
        return None
    prefix = str(root) + "/"
    return where.replace(prefix, "")


def stage_upload(
    kind: str,
    payload: IO[bytes] | list[tuple[str, IO[bytes]]],
    dest: Path,
    limits: UploadLimits,
) -> tuple[Path, SceneBundle]:
    """Unpack (`kind` 'zip' with a file, or 'files' with named files) into `dest` and
    validate; returns the bundle folder and the loaded bundle. On UploadError `dest` is
    emptied."""
    try:
        if kind == "zip":
            assert not isinstance(payload, list)
            unpack_zip(payload, dest, limits)
        else:
            assert isinstance(payload, list)
            names = write_files(payload, dest, limits)
            if not names:
                raise UploadError(400, "expected the bundle's files, got none")
        return validate_staged(dest)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise


def make_zip(files: dict[str, bytes]) -> bytes:
    """A zip archive of `files` (path → content), deflated: what `andon` clients upload."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


def zip_folder(folder: Path) -> bytes:
    """The files of a bundle folder as a zip archive (paths relative to the folder)."""
    files = {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }
    return make_zip(files)
