"""A bounded outgoing queue per client, drained by that client's own sender task, so one
slow client never delays another (nothing is ever awaited on another client's socket).

When a queue is full: an item with the same `key` as a queued one replaces it (the full
state document: the newest wins); otherwise the oldest relit frame is turned into its
small "dropped: slow_client" notice; and if nothing can be shrunk the oldest item is
discarded and `overflowed` is set (the owner then closes that client).
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class OutItem:
    """One message to send. data: bytes (binary frame) or str (text frame); kind: 'relit'
    items may be shrunk to a dropped notice; key: coalescing key or None; seq: the frame."""

    data: bytes | str
    kind: str = "message"
    key: str | None = None
    seq: int | None = None


class Outbox:
    """Bounded FIFO of OutItem for one client (use on the event loop only)."""

    def __init__(self, capacity: int, shrink: Callable[[OutItem], OutItem] | None = None) -> None:
        self.capacity = capacity
        self._shrink = shrink
        self._items: deque[OutItem] = deque()
        self._ready = asyncio.Event()
        self.overflowed = False
        self.closed = False

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: OutItem) -> list[OutItem]:
        """Queue `item`; returns the relit items that were shrunk or discarded to make room."""
        if self.closed:
            return []
        lost: list[OutItem] = []
        if item.key is not None:
            for i, old in enumerate(self._items):
                if old.key == item.key:
                    del self._items[i]
                    break
        self._items.append(item)
        while len(self._items) > self.capacity:
            for i, old in enumerate(self._items):
                if old.kind == "relit" and self._shrink is not None:
                    self._items[i] = self._shrink(old)
                    lost.append(old)
                    break
            else:
                old = self._items.popleft()
                if old.kind == "relit":
                    lost.append(old)
                self.overflowed = True
        self._ready.set()
        return lost

    async def get(self) -> OutItem:
        """The next item (waits while empty)."""
        while not self._items:
            self._ready.clear()
            await self._ready.wait()
        return self._items.popleft()

    def close(self) -> None:
        self.closed = True
        self._items.clear()
