"""Group the state reports that arrive together into one database transaction, and refuse
what the service cannot store in time.

At 10 Hz per vehicle, a transaction per report spends its time committing. The writer
queues the reports of all connections and writes them in batches (at most
``MAX_BATCH_REPORTS`` reports, gathered for ``max_wait_s``), in a worker thread or, on
PostgreSQL, on the event loop itself (``registry.reports.loop_writes``); every caller is
answered only after its batch is committed, so an acknowledged report is stored (on
PostgreSQL, see ``registry.reports.service`` for what a database crash can still lose).

Back-pressure: a report is refused at once (``Overloaded``: 503 with Retry-After over
REST, ``slow_down`` on the stream), never queued behind more than it can wait for, when

* the reports already waiting would take the writer longer than ``queue_delay_max_s`` to
  store at the rate it has been storing them, or
* the event loop has run more than ``loop_lag_max_s`` late at ``LATE_PROBES`` probes in a
  row (the process has no CPU to spare: what it accepted would wait in its sockets
  instead; one stall, a collection or a start, is not overload).

A refusal costs no database work, so the process keeps the latency of what it accepts
bounded instead of letting every answer grow late together.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Protocol

from fastapi.concurrency import run_in_threadpool

from app.errors import Overloaded
from app.threads import Inflight
from registry import MAX_BATCH_REPORTS, Outcome, StateReport
from wire.clock import road_time_s

Write = Callable[[Sequence[StateReport]], list[Outcome]]


class LoopWrite(Protocol):
    """A batch written on the event loop (``registry.reports.loop_writes.LoopWrites``)."""

    async def record(self, reports: Sequence[StateReport]) -> list[Outcome]: ...

    async def close(self) -> None: ...


MAX_QUEUED = 10_000
"""Reports waiting for a write, at most, whatever the measured rate."""
LAG_PROBE_S = 0.01
"""How often the event loop's lateness is measured."""
MAX_HEARD = 100_000
"""Vehicles whose latest report time the writer remembers, at most."""
LATE_PROBES = 3
"""Late probes in a row that mean the loop is overloaded."""


class ReportWriter:
    def __init__(
        self,
        write: Write,
        max_wait_s: float = 0.002,
        max_queued: int = MAX_QUEUED,
        retry_after_s: float = 1.0,
        queue_delay_max_s: float = 0.02,
        loop_lag_max_s: float = 0.02,
        on_loop: LoopWrite | None = None,
    ) -> None:
        self.write, self.max_wait_s, self.retry_after_s = write, max_wait_s, retry_after_s
        self.on_loop = on_loop
        """When given, the batches are written on the event loop, not in a worker thread."""
        self.max_queued, self.queue_delay_max_s = max_queued, queue_delay_max_s
        self.loop_lag_max_s = loop_lag_max_s
        self._waiting: deque[tuple[list[StateReport], asyncio.Future[list[Outcome]], float]]
        self._waiting = deque()
        """Each waiting request: its reports, its answer, when it arrived (wall time)."""
        self._writing_since: float | None = None
        """When the oldest request of the batch being written arrived."""
        self._queued = 0
        self._wake: asyncio.Event | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._threads = Inflight()
        self.rate_per_s: float | None = None
        """Reports stored per second of writing, as last measured (None before a write)."""
        self.lag_s = 0.0
        """How late the event loop ran at the last probe."""
        self._listened_at: float | None = None
        self._late_probes = 0
        self.refused = 0
        self.heard: dict[str, float] = {}
        """The latest generation time each vehicle reported here, stored or not: a report
        refused for overload still says the vehicle is there (the SP predicts its state
        instead of declaring it lost for the service's own lag)."""

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._tasks = [loop.create_task(self._run()), loop.create_task(self._probe())]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
        self._tasks = []
        await self._threads.drain()  # a batch under way is written with its connection
        if self.on_loop is not None:
            await self.on_loop.close()

    def capacity(self) -> int:
        """How many reports may wait: what the writer stores within ``queue_delay_max_s``
        at its measured rate (one batch before it has measured one), within
        ``max_queued``."""
        if self.rate_per_s is None:
            return min(self.max_queued, MAX_BATCH_REPORTS)
        return max(1, min(self.max_queued, int(self.rate_per_s * self.queue_delay_max_s)))

    def admit(self, count: int) -> None:
        """Raise ``Overloaded`` when ``count`` more reports cannot be stored in time."""
        if self._late_probes >= LATE_PROBES:
            reason = "the service is busy"
        elif self._queued and self._queued + count > self.capacity():
            reason = "too many reports waiting to be stored"
        else:
            return
        self.refused += count
        raise Overloaded(f"{reason}: slow down and try again shortly", self.retry_after_s)

    async def submit(self, reports: list[StateReport]) -> list[Outcome]:
        """Store the reports; what became of each (stored, stale, implausible). A vehicle
        is heard by a report stored or ignored, and by one refused for overload (the
        service's lag is not its silence); not by one refused as implausible."""
        if not self._tasks or self._tasks[0].done() or self._wake is None:
            outcomes = await run_in_threadpool(self.write, reports)
        else:
            try:
                self.admit(len(reports))
            except Overloaded:
                self._hear(reports)
                raise
            future: asyncio.Future[list[Outcome]] = asyncio.get_running_loop().create_future()
            self._waiting.append((reports, future, time.time()))
            self._queued += len(reports)
            self._wake.set()
            outcomes = await future
        self._hear(
            [r for r, o in zip(reports, outcomes, strict=True) if o is not Outcome.IMPLAUSIBLE]
        )
        return outcomes

    def _hear(self, reports: list[StateReport]) -> None:
        if len(self.heard) >= MAX_HEARD:
            self.heard.clear()  # only a hint: the stored reports remain
        for report in reports:
            if report.generation_time_s > self.heard.get(report.vehicle_id, -math.inf):
                self.heard[report.vehicle_id] = report.generation_time_s

    def _take(self) -> list[tuple[list[StateReport], asyncio.Future[list[Outcome]]]]:
        """The next batch: the waiting requests in order, up to ``MAX_BATCH_REPORTS``
        reports (a request is never split)."""
        reports, future, self._writing_since = self._waiting.popleft()
        items = [(reports, future)]
        size = len(reports)
        while self._waiting and size + len(self._waiting[0][0]) <= MAX_BATCH_REPORTS:
            reports, future, _ = self._waiting.popleft()
            items.append((reports, future))
            size += len(reports)
        self._queued -= size
        return items

    async def _run(self) -> None:
        assert self._wake is not None
        while True:
            if not self._waiting:
                self._wake.clear()
                await self._wake.wait()
                await asyncio.sleep(self.max_wait_s)  # let the reports arriving together join
            items = self._take()
            batch = [report for reports, _ in items for report in reports]
            started = time.perf_counter()
            try:
                if self.on_loop is not None:
                    stored = await self.on_loop.record(batch)
                else:
                    stored = await self._threads.run(self.write, batch)
            except Exception as exc:  # noqa: BLE001 - every waiting caller gets the error
                for _, future in items:
                    if not future.done():
                        future.set_exception(exc)
                continue
            finally:
                self._writing_since = None
            self._measured(len(batch), time.perf_counter() - started)
            offset = 0
            for reports, future in items:
                if not future.done():
                    future.set_result(stored[offset : offset + len(reports)])
                offset += len(reports)

    def _measured(self, count: int, elapsed_s: float) -> None:
        rate = count / max(elapsed_s, 1e-6)
        self.rate_per_s = rate if self.rate_per_s is None else 0.8 * self.rate_per_s + 0.2 * rate

    def listened_s(self) -> float:
        """The road time up to which this process has heard its vehicles: what arrived
        before it was read and stored, or refused. The event loop's reading stops at the
        previous probe's time until a probe runs on time again, and a report waiting in the
        queue or in the batch being written holds it at its arrival: a stall of the loop or
        of the writer is the SP's silence, not the vehicles'. No bound before the probes."""
        at = self._listened_at
        if at is None:
            return math.inf
        pending = self._writing_since
        try:
            queued: float | None = self._waiting[0][2]
        except IndexError:  # read from a tick's thread while the loop takes the queue
            queued = None
        for arrived in (pending, queued):
            if arrived is not None:
                at = min(at, arrived)
        return road_time_s(at)

    async def _probe(self) -> None:
        loop = asyncio.get_running_loop()
        previous = time.time()
        while True:
            due = loop.time() + LAG_PROBE_S
            await asyncio.sleep(LAG_PROBE_S)
            self.lag_s = loop.time() - due
            if self.lag_s <= self.loop_lag_max_s:
                self._listened_at = previous
            previous = time.time()
            self._late_probes = self._late_probes + 1 if self.lag_s > self.loop_lag_max_s else 0
