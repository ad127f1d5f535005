"""A bounded worker pool: calls run in threads, a few wait, and the rest are turned away at once."""

from __future__ import annotations

import asyncio
import functools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")


class Busy(Exception):
    """Every worker is busy and the queue is full (answered 503 with Retry-After)."""

    def __init__(self, pool: str):
        super().__init__(f"the {pool} queue is full; retry later")
        self.pool = pool


class WorkerPool:
    """At most ``workers`` calls run at once and ``queue`` more wait; beyond that :meth:`run` raises
    :class:`Busy` instead of piling work up. Counted from submission until the thread finishes, so a
    request whose client went away still holds its place while its work runs."""

    def __init__(self, name: str, workers: int, queue: int):
        if workers < 1 or queue < 0:
            raise ValueError(f"{name} pool: workers must be >= 1 and queue >= 0 (got {workers}, {queue})")
        self.name = name
        self.capacity = workers + queue
        self.pending = 0
        self._executor = ThreadPoolExecutor(workers, thread_name_prefix=name)

    async def run(self, call: Callable[..., T], *args) -> T:
        """``call(*args)`` in a worker thread; raises :class:`Busy` when the pool is full."""
        if self.pending >= self.capacity:
            raise Busy(self.name)
        loop = asyncio.get_running_loop()
        future = self._executor.submit(functools.partial(call, *args))
        self.pending += 1
        future.add_done_callback(lambda _: loop.call_soon_threadsafe(self._release))
        return await asyncio.wrap_future(future)

    def _release(self) -> None:
        self.pending -= 1

    def shutdown(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
