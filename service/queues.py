"""The bounded queue every sink owns: the latest frame wins.

When a sink cannot keep up, the *oldest* queued items are dropped and
counted, so what it eventually sends is the most recent state of the face.
``put`` is synchronous, O(1) and never blocks the source or the pipeline.
"""

from __future__ import annotations

import asyncio
import collections
from typing import Generic, TypeVar

__all__ = ["DropOldestQueue"]

T = TypeVar("T")


class DropOldestQueue(Generic[T]):
    """A bounded FIFO that drops its oldest item when full, and counts the drops.

    Parameters
    ----------
    maxlen : int
        Capacity, items.
    """

    __slots__ = ("_items", "maxlen", "dropped", "_wake")

    def __init__(self, maxlen: int) -> None:
        self._items: collections.deque[T] = collections.deque(maxlen=maxlen)
        self.maxlen = maxlen
        self.dropped = 0
        self._wake = asyncio.Event()

    def put(self, item: T) -> None:
        """Append an item; drop (and count) the oldest when full. Never blocks."""
        items = self._items
        if len(items) == self.maxlen:
            self.dropped += 1  # deque(maxlen) evicts the left (oldest) item
        items.append(item)
        self._wake.set()

    def popleft(self) -> T:
        return self._items.popleft()

    def __len__(self) -> int:
        return len(self._items)

    def wake(self) -> None:
        """Wake the waiter even though nothing was put (the transport resumed)."""
        self._wake.set()

    async def wait(self) -> None:
        """Wait until the queue is non-empty."""
        while not self._items:
            self._wake.clear()
            await self._wake.wait()

    def clear(self) -> None:
        self._items.clear()
