"""Work the service's own tasks hand to worker threads, finished before it stops.

Cancelling a task that awaits ``run_in_threadpool`` does not stop the thread: it goes on
with a database connection after the engine is disposed. The service's own tasks (the
clock's ticks, the housekeeping) run their thread work through one ``Inflight``, and stop
waits for it.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, TypeVar

from fastapi.concurrency import run_in_threadpool

T = TypeVar("T")

STOP_WAIT_S = 30.0
"""How long a stop waits for thread work under way (a tick, a housekeeping round)."""


class Inflight:
    def __init__(self) -> None:
        self._running: set[asyncio.Future[Any]] = set()

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in a worker thread; a cancelled caller leaves it to finish."""
        future: asyncio.Future[T] = asyncio.ensure_future(run_in_threadpool(fn, *args))
        self._running.add(future)
        future.add_done_callback(self._running.discard)
        return await asyncio.shield(future)

    def busy(self) -> bool:
        """Whether thread work is under way."""
        return bool(self._running)

    async def drain(self, timeout_s: float = STOP_WAIT_S) -> None:
        """Wait for the thread work under way (its errors were its callers')."""
        if self._running:
            await asyncio.wait(set(self._running), timeout=timeout_s)
