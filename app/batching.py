"""One call for what arrives together: a ``Batcher`` gathers its callers' items for
``max_wait_s`` from the first that finds it idle, makes one call of up to ``max_items``
(a request never split), answers each caller with its slice and every caller of a
failed call with the error; what arrives meanwhile is the next call. Its worker runs
only while something waits, a task of its owner's ``Loops`` (so no start, and the
supervisor sees it fail). Used by the report writer and the credential lookups.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Generic, TypeVar

from app.supervisor import Loops
from app.timing import SYSTEM, Timing

T = TypeVar("T")
R = TypeVar("R")


class Batcher(Generic[T, R]):
    def __init__(
        self,
        call: Callable[[list[T]], Awaitable[list[R]]],
        max_wait_s: float,
        max_items: int,
        loops: Loops,
        timing: Timing = SYSTEM,
    ) -> None:
        """``call`` answers a list of items with one result per item, in order."""
        self.call, self.max_wait_s, self.max_items = call, max_wait_s, max_items
        self.loops, self.timing = loops, timing
        self._waiting: deque[tuple[list[T], asyncio.Future[list[R]], float]] = deque()
        """Each waiting request: its items, its answer, when it arrived (``timing.now``)."""
        self.queued = 0
        """Items waiting for a call (not those of the call under way)."""
        self.calling_since: float | None = None
        """When the oldest request of the call under way arrived."""
        self._worker: asyncio.Task[None] | None = None

    def submit(self, items: list[T]) -> asyncio.Future[list[R]]:
        """One result per item, once the call that took them is done (or its error)."""
        future: asyncio.Future[list[R]] = asyncio.get_running_loop().create_future()
        self._waiting.append((items, future, self.timing.now()))
        self.queued += len(items)
        if self._worker is None or self._worker.done():
            self._worker = self.loops.spawn(self._work(), transient=True)
        return future

    def oldest(self) -> float | None:
        """When the oldest request not yet answered arrived (in the call under way or
        waiting), None when none is."""
        calling = self.calling_since
        try:
            waiting: float | None = self._waiting[0][2]
        except IndexError:  # empty, or read from another thread while the loop takes it
            waiting = None
        if calling is None or waiting is None:
            return waiting if calling is None else calling
        return min(calling, waiting)

    def _take(self) -> list[tuple[list[T], asyncio.Future[list[R]]]]:
        """The next call's requests in order, up to ``max_items`` items."""
        items, future, self.calling_since = self._waiting.popleft()
        taken = [(items, future)]
        size = len(items)
        while self._waiting and size + len(self._waiting[0][0]) <= self.max_items:
            items, future, _ = self._waiting.popleft()
            taken.append((items, future))
            size += len(items)
        self.queued -= size
        return taken

    async def _work(self) -> None:
        try:
            await self.timing.sleep(self.max_wait_s)  # let the requests arriving together join
            while self._waiting:
                await self._one(self._take())
        except asyncio.CancelledError:  # stopped: nobody is left waiting for an answer
            while self._waiting:
                self._waiting.popleft()[1].cancel()
            self.queued = 0
            raise

    async def _one(self, taken: list[tuple[list[T], asyncio.Future[list[R]]]]) -> None:
        try:
            results = await self.call([item for items, _ in taken for item in items])
        except BaseException as exc:  # every caller of the call gets its error
            for _, future in taken:
                if future.done():
                    continue
                if isinstance(exc, Exception):
                    future.set_exception(exc)
                else:
                    future.cancel()
            if not isinstance(exc, Exception):
                raise
            return
        finally:
            self.calling_since = None
        offset = 0
        for items, future in taken:
            if not future.done():
                future.set_result(results[offset : offset + len(items)])
            offset += len(items)
