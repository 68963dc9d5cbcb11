"""The relighting service: stream and control endpoints, REST, lighting-state stores.

Never touches GL: frames are handed to the engine's owner thread (`worker.py`). Public
names are re-exported lazily, so that importing the settings does not start the web stack.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "create_app": "app",
    "websocket_options": "app",
    "Settings": "settings",
    "load_settings": "settings",
    "Store": "store",
    "SqliteStore": "store",
    "StoreError": "store",
    "RedisStore": "redis_store",
    "LiveState": "live",
    "EngineWorker": "worker",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'andon.server' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"andon.server.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
