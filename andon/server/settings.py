"""The service's configuration: one frozen object, built once, flowing one way.

This is the only module that reads ``os.environ``. Every ``andon serve`` flag has an
environment variable ``ANDON_<FLAG>`` (``--data-dir`` ↔ ``ANDON_DATA_DIR``); a flag given on
the command line wins over the variable, which wins over the default. Building settings has
no side effects; `effective_host` applies the loopback-only rule without touching anything.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from andon.engine.errors import InputError

ENV_PREFIX = "ANDON_"
LOOPBACK = "127.0.0.1"


@dataclass(frozen=True)
class Settings:
    """Everything the service is configured with (units in the field names)."""

    host: str = LOOPBACK
    port: int = 8000
    data_dir: Path = Path("andon-data")
    scene: Path | None = None
    renderer: str = "auto"  # auto | gl | reference
    operator_token: str | None = None
    viewer_token: str | None = None
    cors_origins: tuple[str, ...] = ()
    # stream limits
    max_frame_bytes: int = 8 * 1024 * 1024
    max_views: int = 4
    max_in_flight: int = 2
    frame_queue_size: int = 8
    outbox_size: int = 4
    max_bad_messages: int = 20
    bad_window_s: float = 10.0
    hello_timeout_s: float = 10.0
    # control and REST limits
    max_control_bytes: int = 64 * 1024
    control_outbox_size: int = 16
    # uploads
    max_upload_bytes: int = 256 * 1024 * 1024
    max_unpacked_bytes: int = 1024 * 1024 * 1024
    max_upload_files: int = 2000
    max_compression_ratio: float = 200.0
    # engine
    jpeg_threads: int = 4
    fade_step_s: float = 0.1
    preview_width: int = 160
    log_level: str = "info"
    # store: "sqlite" (the embedded default in data_dir) or a Redis URL shared by several
    # nodes (redis://host:6379/0, rediss://..., unix:///path?db=0); see docs/cluster.md
    store: str = "sqlite"
    store_prefix: str = "andon"  # Redis key prefix: one cluster (stage) per prefix
    store_timeout_s: float = 2.0  # per Redis call: a node answers 503 rather than hang
    store_ping_s: float = 1.0  # idle subscription check; a silent Redis is found within ~2×
    store_backoff_max_s: float = 5.0  # reconnect back-off doubles from 0.1 s up to this
    store_connect_s: float = 30.0  # how long start-up waits for the store to answer

    @property
    def shared_store(self) -> bool:
        """True when the store is shared by several nodes (Redis)."""
        return self.store != "sqlite"

    @property
    def auth_enabled(self) -> bool:
        return bool(self.operator_token or self.viewer_token)

    def effective_host(self) -> str:
        """The host to bind: as configured when tokens are set, else loopback only."""
        if self.auth_enabled or is_loopback(self.host):
            return self.host
        return LOOPBACK

    def binding_note(self) -> str | None:
        """What to tell the user about the loopback-only rule, or None."""
        if self.auth_enabled:
            return None
        if not is_loopback(self.host):
            return (
                f"no operator or viewer token configured: binding to {LOOPBACK} only instead of "
                f"{self.host} (set ANDON_OPERATOR_TOKEN and ANDON_VIEWER_TOKEN to serve others)"
            )
        return (
            f"no operator or viewer token configured: serving on loopback ({self.host}) only, "
            "without authentication"
        )


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


_INT_FIELDS = {f.name for f in fields(Settings) if f.type in ("int", int)}
_FLOAT_FIELDS = {f.name for f in fields(Settings) if f.type in ("float", float)}

# flags of `andon serve` (the most used settings); every Settings field also has its variable
CLI_FIELDS = (
    "scene",
    "host",
    "port",
    "data_dir",
    "renderer",
    "operator_token",
    "viewer_token",
    "store",
)
STORE_SCHEMES = ("redis://", "rediss://", "unix://")


def _convert(name: str, raw: str) -> Any:
    try:
        if name in _INT_FIELDS:
            return int(raw)
        if name in _FLOAT_FIELDS:
            return float(raw)
    except ValueError:
        kind = "an integer" if name in _INT_FIELDS else "a number"
        raise InputError(f"expected {kind}, got {raw!r}", ENV_PREFIX + name.upper()) from None
    if name in ("data_dir", "scene"):
        return Path(raw) if raw else None
    if name == "cors_origins":
        return tuple(o.strip() for o in raw.split(",") if o.strip())
    if name in ("operator_token", "viewer_token"):
        return raw or None
    if name == "store":
        return raw or "sqlite"
    return raw


def load_settings(
    args: argparse.Namespace | None = None,
    environ: Mapping[str, str] | None = None,
    **overrides: Any,
) -> Settings:
    """Settings from defaults ← environment ← command-line arguments ← `overrides`."""
    env = os.environ if environ is None else environ
    values: dict[str, Any] = {}
    for f in fields(Settings):
        key = ENV_PREFIX + f.name.upper()
        if key in env:
            values[f.name] = _convert(f.name, env[key])
    if args is not None:
        for f in fields(Settings):
            v = getattr(args, f.name, None)
            if v is not None:
                values[f.name] = Path(v) if f.name in ("data_dir", "scene") else v
    values.update(overrides)
    settings = replace(Settings(), **values)
    validate(settings)
    return settings


def validate(s: Settings) -> None:
    """InputError naming the setting whose value cannot work."""
    if s.renderer not in ("auto", "gl", "reference", "null"):
        raise InputError(f"expected auto, gl, reference or null, got {s.renderer!r}", "renderer")
    if not 0 <= s.port <= 65535:
        raise InputError(f"expected a port in [0, 65535], got {s.port}", "port")
    positive = (
        "max_frame_bytes",
        "max_views",
        "max_in_flight",
        "frame_queue_size",
        "outbox_size",
        "max_bad_messages",
        "max_control_bytes",
        "control_outbox_size",
        "max_upload_bytes",
        "max_unpacked_bytes",
        "max_upload_files",
        "jpeg_threads",
        "preview_width",
    )
    for name in positive:
        if getattr(s, name) < 1:
            raise InputError(f"expected a value ≥ 1, got {getattr(s, name)}", name)
    if s.store != "sqlite" and not s.store.startswith(STORE_SCHEMES):
        raise InputError(
            f"expected sqlite or a Redis URL (redis://host:6379/0, rediss://..., unix://...), "
            f"got {redact_url(s.store)!r}",
            "store",
        )
    if not s.store_prefix or any(c in s.store_prefix for c in "{} \t\n"):
        raise InputError(
            f"expected a key prefix without spaces or braces, got {s.store_prefix!r}",
            "store_prefix",
        )
    for name in (
        "bad_window_s",
        "hello_timeout_s",
        "fade_step_s",
        "max_compression_ratio",
        "store_timeout_s",
        "store_ping_s",
        "store_backoff_max_s",
        "store_connect_s",
    ):
        if not getattr(s, name) > 0:
            raise InputError(f"expected a value > 0, got {getattr(s, name)}", name)
    if s.max_in_flight > 8:
        raise InputError(f"expected at most 8, got {s.max_in_flight}", "max_in_flight")
    for o in s.cors_origins:
        if o != "*" and not o.startswith(("http://", "https://")):
            raise InputError(f"expected an origin like https://host:port, got {o!r}", "cors")


def redact_url(url: str) -> str:
    """`url` with any password replaced by ``***`` (for logs, health and error messages)."""
    return re.sub(r"^([a-z]+://[^:/@]*:)[^@]*@", r"\1***@", url)
