"""A bounded pool for CPU-bound work (parsing, embedding, re-ranking), off the event loop.

``workers`` threads run jobs; at most ``workers + queue`` jobs are admitted at once. A job beyond
that is refused at once with :class:`Saturated` (HTTP 503 + ``Retry-After``) instead of queueing
without bound. A slot is released when its job finishes, even if the client went away.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")


class Saturated(Exception):
    """Every worker is busy and the wait queue is full."""

    def __init__(self, retry_after_s: int) -> None:
        super().__init__("server busy: all workers and queue slots are taken; retry later")
        self.retry_after_s = retry_after_s


class WorkPool:
    """ThreadPoolExecutor(workers) admitting at most ``workers + queue`` jobs (non-blocking)."""

    def __init__(self, workers: int, queue: int, *, retry_after_s: int = 1) -> None:
        self.workers = int(workers)
        self.capacity = int(workers) + int(queue)
        self.retry_after_s = int(retry_after_s)
        self._executor = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="agloc-work")
        self._slots = threading.BoundedSemaphore(self.capacity)
        self._lock = threading.Lock()
        self._admitted = 0

    @property
    def admitted(self) -> int:
        """Jobs running or waiting now."""
        return self._admitted

    def _release(self, _: Future) -> None:
        with self._lock:
            self._admitted -= 1
        self._slots.release()

    async def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn(*args, **kwargs)`` on a worker; raise :class:`Saturated` when no slot is free."""
        if not self._slots.acquire(blocking=False):
            raise Saturated(self.retry_after_s)
        with self._lock:
            self._admitted += 1
        try:
            future = self._executor.submit(fn, *args, **kwargs)
        except BaseException:
            self._release(Future())
            raise
        future.add_done_callback(self._release)
        return await asyncio.wrap_future(future)

    def shutdown(self) -> None:
        """Stop accepting jobs; running ones finish in their threads."""
        self._executor.shutdown(wait=False, cancel_futures=True)
