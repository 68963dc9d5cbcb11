"""Keeping one node in step with a shared store (docs/cluster.md).

`StoreHealth` is whether this node can reach the store, as it last found out; `/api/health`
and the ``andon_store_up`` gauge report it, and `LiveState` refuses edits at once while it
is degraded (they would be lost or block). `Follower` is the node's one task that consumes
the store's change feed: it subscribes, re-reads the whole state (`LiveState.resync`), then
hands every event to `LiveState.apply_remote`, which applies them in version order. When
the subscription fails or Redis stops answering, the node turns degraded and the follower
reconnects with exponential back-off (0.1 s doubling up to ``store_backoff_max_s``, with
jitter), resynchronising on every reconnection.
"""

from __future__ import annotations

import asyncio
import logging
import random
import time
from typing import TYPE_CHECKING, Any

from andon.server.metrics import Metrics
from andon.server.store import Store, StoreUnavailable

if TYPE_CHECKING:
    from andon.server.live import LiveState

log = logging.getLogger("andon.server")

BACKOFF_MIN_S = 0.1


def jittered(delay_s: float) -> float:
    """`delay_s` with ±25 % jitter, so nodes reconnecting after one outage spread out."""
    return delay_s * (0.75 + 0.5 * random.random())


class StoreHealth:
    """Whether the store answers, as this node last found out.

    ok : reachable; error : why not (None when ok); since : unix time it turned degraded.
    """

    def __init__(self, metrics: Metrics, store: str) -> None:
        self.metrics = metrics
        self.store = store
        self.ok = True
        self.error: str | None = None
        self.since: float | None = None
        metrics.store_up.set(1)

    def fail(self, reason: str) -> None:
        """Mark the store unreachable (counted in ``andon_store_failures_total``)."""
        self.metrics.store_failures.inc()
        if self.ok:
            log.warning("store %s degraded: %s", self.store, reason)
            self.since = time.time()
        self.ok = False
        self.error = reason
        self.metrics.store_up.set(0)

    def recover(self) -> None:
        if not self.ok:
            log.warning("store %s reachable again, state resynchronised", self.store)
        self.ok = True
        self.error = None
        self.since = None
        self.metrics.store_up.set(1)

    def to_json(self) -> dict[str, Any]:
        """The health endpoint's store fields."""
        return {
            "store": "ok" if self.ok else "degraded",
            "store_error": self.error,
            "store_degraded_since": self.since,
        }


class Follower:
    """The task that keeps a node's `LiveState` in step with a shared store's change feed.
    Use `start()` on the event loop and `await stop()`."""

    def __init__(
        self,
        store: Store,
        live: LiveState,
        health: StoreHealth,
        ping_s: float,
        backoff_max_s: float,
    ) -> None:
        self.store = store
        self.live = live
        self.health = health
        self.ping_s = ping_s
        self.backoff_max_s = backoff_max_s
        self.connections = 0  # successful (re)subscriptions, for tests and logs
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self.run(), name="andon-store-follower")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None

    async def run(self) -> None:
        """Subscribe, resync, apply events; on failure degrade, back off and start over."""
        backoff = BACKOFF_MIN_S
        while True:
            feed = self.store.subscribe()
            if feed is None:  # a store no other node shares: nothing to follow
                return
            try:
                await feed.open()
                await self.live.resync("start" if self.connections == 0 else "reconnect")
                self.connections += 1
                self.health.recover()
                backoff = BACKOFF_MIN_S
                while True:
                    event = await feed.next(self.ping_s)
                    if event is None:
                        if not self.health.ok:  # a call failed while the feed looked fine
                            await self.live.resync("recheck")
                            self.health.recover()
                        continue
                    await self.live.apply_remote(event)
            except asyncio.CancelledError:
                raise
            except StoreUnavailable as exc:
                self.health.fail(exc.reason)
            except Exception as exc:  # e.g. a scene another node activated does not load here
                log.exception("following the store failed")
                self.health.fail(f"{type(exc).__name__}: {exc}")
            finally:
                await feed.close()
            await asyncio.sleep(jittered(backoff))
            backoff = min(backoff * 2, self.backoff_max_s)
