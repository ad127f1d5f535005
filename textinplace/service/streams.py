"""Per-stream state: one object per stream id, at most ``limit`` kept (the least recently used is dropped),
each with its own lock so a stream's frames are fused one at a time."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

S = TypeVar("S")


class Streams(Generic[S]):
    def __init__(self, factory: Callable[[], S], limit: int):
        if limit < 1:
            raise ValueError(f"max_streams must be >= 1 (got {limit})")
        self.factory = factory
        self.limit = limit
        self._entries: OrderedDict[str, tuple[threading.Lock, S]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, stream_id: str) -> tuple[threading.Lock, S]:
        """(lock, state) of ``stream_id``, made on first use; hold the lock while using the state."""
        with self._lock:
            entry = self._entries.pop(stream_id, None) or (threading.Lock(), self.factory())
            self._entries[stream_id] = entry
            while len(self._entries) > self.limit:
                self._entries.popitem(last=False)
            return entry

    def drop(self, stream_id: str) -> bool:
        """Forget ``stream_id``; False when it was not kept."""
        with self._lock:
            return self._entries.pop(stream_id, None) is not None
