"""What the service does by itself, not because someone asked: warm the solvers at
start, expire the driving periods past their deadline (every toll back), write the
observers' verdicts gathered since the last round, end the maneuvers nobody ticks any
more (their periods are free again), and learn from the maneuvers whose drivers could not
be learned at their end (docs/learning.md)."""

from __future__ import annotations

import gc
import logging

from fastapi.concurrency import run_in_threadpool

from app.metrics import Metrics
from app.settings import Settings
from app.sp import SocialPlanner
from app.supervisor import Loops
from app.threads import Inflight
from app.timing import SYSTEM, Timing

log = logging.getLogger("app")


class Housekeeping:
    def __init__(
        self,
        sp: SocialPlanner,
        settings: Settings,
        metrics: Metrics,
        warm_up: bool = True,
        timing: Timing = SYSTEM,
    ) -> None:
        self.sp, self.settings, self.metrics, self.timing = sp, settings, metrics, timing
        self.warm_up = warm_up
        """Compile and run every solver once at start (``warm`` until then False)."""
        self.warm = False
        self.loops = Loops("housekeeping")
        self._threads = Inflight()

    def start(self) -> None:
        if self.warm_up:
            self.loops.spawn(self._warm_up())
        else:
            self.warm = True
        self.loops.spawn(self._chores())

    async def stop(self) -> None:
        await self.loops.cancel()
        await self._threads.drain()  # a round under way finishes with its connections

    async def _warm_up(self) -> None:
        try:
            await run_in_threadpool(self.sp.parameters.warm_up)
        except Exception:  # noqa: BLE001 - a cold solver is slow, not wrong
            log.exception("warming the solvers failed; the first ticks will compile them")
        # What start-up and the warm-up built lives as long as the process: kept out of
        # the collector's full passes, which would otherwise walk it (a pause of a tick's
        # length) every time they run.
        gc.collect()
        gc.freeze()
        self.warm = True

    async def _chores(self) -> None:
        while True:
            await self.timing.sleep(self.settings.period_expiry_scan_s)
            try:
                await self._threads.run(self.run_once)
            except Exception:  # noqa: BLE001 - the next round tries again
                log.exception("housekeeping failed")

    def run_once(self) -> tuple[list[str], list[str]]:
        """(periods expired, maneuvers ended as abandoned) by this round."""
        expired = self.sp.accounts.expire_due()
        self.sp.maneuvers.verdicts.flush()
        abandoned = self.sp.maneuvers.end_idle(self.settings.maneuver_idle_timeout_s)
        self.sp.learning.retry()  # maneuvers whose drivers could not be learned at their end
        for _ in expired:
            self.metrics.ledger_operations.labels("expire_period").inc()
        return expired, abandoned
