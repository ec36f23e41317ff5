"""Group the state reports that arrive together into one database transaction.

At 10 Hz per vehicle, a transaction per report spends its time committing. The writer
queues the reports of all connections and writes them in batches (at most
``max_batch`` reports, waiting at most ``max_wait_s`` for more); every caller is answered
only after its batch is committed, so an acknowledged report is stored.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence

from fastapi.concurrency import run_in_threadpool

from registry import StateReport

Write = Callable[[Sequence[StateReport]], list[bool]]


class ReportWriter:
    def __init__(self, write: Write, max_batch: int = 2000, max_wait_s: float = 0.002) -> None:
        self.write, self.max_batch, self.max_wait_s = write, max_batch, max_wait_s
        self._queue: asyncio.Queue[tuple[list[StateReport], asyncio.Future[list[bool]]]] = (
            asyncio.Queue()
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

    async def submit(self, reports: list[StateReport]) -> list[bool]:
        """Store the reports; True for each one stored, False for each one ignored (stale)."""
        if self._task is None or self._task.done():
            return await run_in_threadpool(self.write, reports)
        future: asyncio.Future[list[bool]] = asyncio.get_running_loop().create_future()
        await self._queue.put((reports, future))
        return await future

    async def _run(self) -> None:
        while True:
            items = [await self._queue.get()]
            size = len(items[0][0])
            deadline = asyncio.get_running_loop().time() + self.max_wait_s
            while size < self.max_batch:
                timeout = deadline - asyncio.get_running_loop().time()
                if timeout <= 0:
                    break
                try:
                    item = await asyncio.wait_for(self._queue.get(), timeout)
                except TimeoutError:
                    break
                items.append(item)
                size += len(item[0])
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
