"""Group the state reports that arrive together into one database transaction.

At 10 Hz per vehicle, a transaction per report spends its time committing. The writer
queues the reports of all connections and writes them in batches (at most
``MAX_BATCH_REPORTS`` reports, waiting at most ``max_wait_s`` for more); every caller is
answered only after its batch is committed, so an acknowledged report is stored. The queue
is bounded: past ``max_queued`` waiting requests the sender is told to come back later
(``Overloaded``, a 503 with Retry-After), never an unbounded growth of memory.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence

from fastapi.concurrency import run_in_threadpool

from app.errors import Overloaded
from registry import MAX_BATCH_REPORTS, Outcome, StateReport

Write = Callable[[Sequence[StateReport]], list[Outcome]]
MAX_QUEUED = 10_000
"""Requests (a report or a batch each) waiting for a write, at most."""


class ReportWriter:
    def __init__(
        self,
        write: Write,
        max_wait_s: float = 0.002,
        max_queued: int = MAX_QUEUED,
        retry_after_s: float = 1.0,
    ) -> None:
        self.write, self.max_wait_s, self.retry_after_s = write, max_wait_s, retry_after_s
        self._queue: asyncio.Queue[tuple[list[StateReport], asyncio.Future[list[Outcome]]]] = (
            asyncio.Queue(maxsize=max_queued)
        )
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    async def submit(self, reports: list[StateReport]) -> list[Outcome]:
        """Store the reports; what became of each (stored, stale, implausible)."""
        if self._task is None or self._task.done():
            return await run_in_threadpool(self.write, reports)
        future: asyncio.Future[list[Outcome]] = asyncio.get_running_loop().create_future()
        try:
            self._queue.put_nowait((reports, future))
        except asyncio.QueueFull:
            raise Overloaded(
                "too many reports waiting to be stored: try again shortly", self.retry_after_s
            ) from None
        return await future

    async def _collect(self) -> list[tuple[list[StateReport], asyncio.Future[list[Outcome]]]]:
        """The next batch: the first waiting request, then whatever arrives within
        ``max_wait_s``, up to ``MAX_BATCH_REPORTS`` reports."""
        loop = asyncio.get_running_loop()
        items = [await self._queue.get()]
        size = len(items[0][0])
        deadline = loop.time() + self.max_wait_s
        while size < MAX_BATCH_REPORTS:
            timeout = deadline - loop.time()
            if timeout <= 0:
                break
            try:
                item = await asyncio.wait_for(self._queue.get(), timeout)
            except TimeoutError:
                break
            items.append(item)
            size += len(item[0])
        return items

    async def _run(self) -> None:
        while True:
            items = await self._collect()
            batch = [report for reports, _ in items for report in reports]
            try:
                stored = await run_in_threadpool(self.write, batch)
            except Exception as exc:  # noqa: BLE001 - every waiting caller gets the error
                for _, future in items:
                    if not future.done():
                        future.set_exception(exc)
                continue
            offset = 0
            for reports, future in items:
                if not future.done():
                    future.set_result(stored[offset : offset + len(reports)])
                offset += len(reports)
