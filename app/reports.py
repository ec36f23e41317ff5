"""Group the state reports that arrive together into one database transaction, and refuse
what the service cannot store in time.

At 10 Hz per vehicle, a transaction per report spends its time committing. The writer
queues the reports of all connections and writes them in batches (at most
``MAX_BATCH_REPORTS`` reports, gathered for ``max_wait_s``: ``app.batching``) through
the one write interface both databases implement, ``Records`` (on the event loop with a
connection of its own: ``registry.reports.loop_writes``); every caller is answered only
after its batch is committed, so an acknowledged report is stored (see
``registry.reports.service`` for what a database crash can still lose).

Back-pressure: a report is refused at once (``Overloaded``: 503 with Retry-After over
REST, ``slow_down`` on the stream), never queued behind more than it can wait for, when

* the oldest report not yet stored has waited longer than ``queue_delay_max_s`` for a
  whole ``shed_interval_s`` (a standing queue, as CoDel reads a router's queue: a burst
  that one slow batch leaves behind drains by itself and refuses nothing; a queue that
  stays is more than the writer can store in time), at the pace of CoDel's control law
  (``_shed``), or more than ``max_queued`` reports wait, or
* the event loop has run more than ``loop_lag_max_s`` late at ``LATE_PROBES`` probes in a
  row (the process has no CPU to spare: what it accepted would wait in its sockets
  instead; one stall, a collection or a start, is not overload).

A refusal costs no database work, so the process keeps the latency of what it accepts
bounded instead of letting every answer grow late together.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from app.batching import Batcher
from app.errors import Overloaded
from app.supervisor import Loops
from app.timing import SYSTEM, Timing
from registry import MAX_BATCH_REPORTS, Outcome, StateReport
from wire.clock import road_time_s


class Records(Protocol):
    """The one write of a batch, as both databases do it
    (``registry.reports.loop_writes``: ``LoopWrites``, ``SqliteLoopWrites``)."""

    async def record(self, reports: Sequence[StateReport]) -> list[Outcome]: ...

    async def close(self) -> None: ...


MAX_WAIT_S = 0.002
"""How long the first report of a batch waits for others to join it."""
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
        records: Records,
        max_wait_s: float = MAX_WAIT_S,
        max_queued: int = MAX_QUEUED,
        retry_after_s: float = 1.0,
        queue_delay_max_s: float = 0.02,
        loop_lag_max_s: float = 0.02,
        shed_interval_s: float = 0.03,
        on_refused: Callable[[str, int], None] | None = None,
        on_batch: Callable[[int, float], None] | None = None,
        timing: Timing = SYSTEM,
    ) -> None:
        self.records, self.timing, self.retry_after_s = records, timing, retry_after_s
        self.max_queued, self.queue_delay_max_s = max_queued, queue_delay_max_s
        self.loop_lag_max_s, self.shed_interval_s = loop_lag_max_s, shed_interval_s
        self.on_refused = on_refused
        """Told each refusal's reason (``busy``: the loop ran late; ``queue``: too many
        waiting) and its count of reports (the service's metrics)."""
        self.on_batch = on_batch
        """Told each batch written: its reports and its seconds (the service's metrics)."""
        self.loops = Loops("report writer")
        self.batches: Batcher[StateReport, Outcome] = Batcher(
            self._write, max_wait_s, MAX_BATCH_REPORTS, self.loops, timing
        )
        self._above_since: float | None = None
        """Since when the oldest report not yet stored has waited too long, if it has."""
        self.shedding = False
        """A standing queue: some arriving reports are refused until it drains."""
        self._shed_count = 0
        self._next_shed = -math.inf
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
        self.loops.spawn(self._probe())

    async def stop(self) -> None:
        await self.loops.cancel()
        await self.records.close()  # a batch under way is written with its connection

    async def _write(self, batch: list[StateReport]) -> list[Outcome]:
        started = time.perf_counter()
        outcomes = await self.records.record(batch)
        if self.on_batch is not None:
            self.on_batch(len(batch), time.perf_counter() - started)
        return outcomes

    def _shed(self, now: float) -> bool:
        """Whether to refuse this arrival: CoDel's control law (Nichols and Jacobson,
        RFC 8289) on the age of the oldest report not yet stored. Once that age has stayed
        above ``queue_delay_max_s`` for a whole ``shed_interval_s`` the writer refuses one
        arrival, then another after interval / sqrt(n) for the n-th, more and more often
        while the queue stands, none once it is back under the target. Each refused
        vehicle waits its Retry-After, so a few refusals drain a queue that a burst left,
        and a lasting overload meets refusals often enough to shed it."""
        oldest = self.batches.oldest()
        if oldest is None or now - oldest <= self.queue_delay_max_s:
            self._above_since, self.shedding = None, False
            return False
        if self._above_since is None:
            self._above_since = now
        if not self.shedding:
            if now - self._above_since < self.shed_interval_s:
                return False
            self.shedding = True  # a standing queue: refuse, and keep refusing more often
            recent = now - self._next_shed < 16 * self.shed_interval_s
            self._shed_count = max(1, self._shed_count - 2) if recent else 1
            self._next_shed = now + self.shed_interval_s / math.sqrt(self._shed_count)
            return True
        if now < self._next_shed:
            return False
        self._shed_count += 1
        self._next_shed += self.shed_interval_s / math.sqrt(self._shed_count)
        return True

    def admit(self, count: int) -> None:
        """Raise ``Overloaded`` when ``count`` more reports cannot be stored in time."""
        if self._late_probes >= LATE_PROBES:
            kind, reason = "busy", "the service is busy"
        elif self.batches.queued + count > self.max_queued or self._shed(self.timing.now()):
            kind, reason = "queue", "too many reports waiting to be stored"
        else:
            return
        self.refused += count
        if self.on_refused is not None:
            self.on_refused(kind, count)
        raise Overloaded(f"{reason}: slow down and try again shortly", self.retry_after_s)

    async def submit(self, reports: list[StateReport]) -> list[Outcome]:
        """Store the reports; what became of each (stored, stale, implausible). A vehicle
        is heard by a report stored or ignored, and by one refused for overload (the
        service's lag is not its silence); not by one refused as implausible."""
        try:
            self.admit(len(reports))
        except Overloaded:
            self._hear(reports)
            raise
        outcomes = await self.batches.submit(reports)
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

    def listened_s(self) -> float:
        """The road time up to which this process has heard its vehicles: what arrived
        before it was read and stored, or refused. The event loop's reading stops at the
        previous probe's time until a probe runs on time again, and a report waiting in the
        queue or in the batch being written holds it at its arrival: a stall of the loop or
        of the writer is the SP's silence, not the vehicles'. No bound before the probes."""
        at = self._listened_at
        if at is None:
            return math.inf
        oldest = self.batches.oldest()
        return road_time_s(at if oldest is None else min(at, oldest))

    async def _probe(self) -> None:
        timing = self.timing
        previous = timing.now()
        while True:
            due = timing.monotonic() + LAG_PROBE_S
            await timing.sleep(LAG_PROBE_S)
            self.lag_s = timing.monotonic() - due
            if self.lag_s <= self.loop_lag_max_s:
                self._listened_at = previous
            previous = timing.now()
            self._late_probes = self._late_probes + 1 if self.lag_s > self.loop_lag_max_s else 0
