"""The service's parts, made in the app's lifespan and shared by the routers through
``app.state.services`` (no globals, nothing built at import time)."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from starlette.requests import HTTPConnection

from andon.server.bundles import UploadLimits
from andon.server.live import LiveState
from andon.server.metrics import Metrics
from andon.server.readouts import ObserverCamera
from andon.server.security import Guard
from andon.server.sessions import SessionManager
from andon.server.settings import Settings
from andon.server.store import Store
from andon.server.worker import EngineWorker

if TYPE_CHECKING:
    from andon.server.control import ControlHub


@dataclass
class Services:
    """Everything a request handler may need."""

    settings: Settings
    store: Store
    worker: EngineWorker
    live: LiveState
    hub: ControlHub
    sessions: SessionManager
    metrics: Metrics
    pool: ThreadPoolExecutor
    guard: Guard
    limits: UploadLimits
    loop: asyncio.AbstractEventLoop | None = None  # the loop serving this app
    observer: ObserverCamera | None = None
    preview_cache: dict[tuple[Any, ...], Any] = field(default_factory=dict)


def services_of(conn: HTTPConnection) -> Services:
    """The services of the app serving this request or WebSocket."""
    svc: Services = conn.app.state.services
    return svc
