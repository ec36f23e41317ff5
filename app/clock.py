"""The SP's own clock: every wall maneuver is ticked at t_0 + k Delta on the road's clock
(``wire.clock``), from the latest reports, with no client call.

Every wall maneuver starts on the road's Delta grid, so one wake-up per Delta serves
them all: the clock wakes at each grid instant plus the report grace, reads which wall
maneuvers are due (one query), and ticks those due at one instant t_k as one batch
(``app.sp.wall.Instant``): read in one read, planned in worker threads (at most
``tick_concurrency`` at once), saved in one write. A tick starts on time whatever the
vehicles do; one that starts late has its lateness measured, one that finishes after its
sampling period has ended is an overrun, counted and logged, and the next tick of that
maneuver follows at once (the overrun ones of an instant together): no tick is ever
skipped. A tick that fails (the database gone for a moment) is
tried again at the next wake-up.

With several replicas on one PostgreSQL, each ticks only the maneuvers it holds a lease
of (``app.leases``): at each wake-up it takes its share of those due that nobody holds,
gives back the leases of those that ended, and ticks the rest of its own. Every instant
here is the database's clock (``app.agreed_clock``), read once per wake-up: all replicas
see the same t_k due at the same moment, and a replica whose own clock is off the
database's past the bound holds no lease. A tick never starts before its t_k by that
clock (less the reading's uncertainty): one woken early waits for it, counted.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from app.agreed_clock import AgreedClock
from app.leases import Claimable, Leases, SoleLeases
from app.metrics import Metrics
from app.settings import Settings
from app.sp import SocialPlanner
from app.sp.wall import Entry, Instant, Lost, Outcome
from app.supervisor import Loops
from app.threads import Inflight
from wire.clock import road_time_s

log = logging.getLogger("app")

EARLY_WAKE_S = 0.005
"""A wake-up this much before a tick's start (t_k plus the grace) still finds it due: the
loop's timers run on the monotonic clock and the road's on the wall clock, and one that
wakes a hair early would otherwise leave the tick to the next wake-up, a whole Delta late
(``_on_time`` still holds every tick back until t_k itself has passed)."""
LOOK_AGAIN_AT = (0.35, 0.65)
"""When, after a wake-up, the maneuvers due that another replica held are looked at again
(in sampling periods after it): a holder killed just before the wake-up has lost its locks
by one of them (its kernel ends its sessions 10-100 ms after its death), and a tick taken
over then is stored within the period."""
LOOK_AGAIN_MARGIN = 0.1
"""No look this near the next wake-up (in sampling periods): that one claims."""
MAX_EARLY_WAITS = 3
"""How often a tick woken before its t_k waits again before it gives the turn up (the
next wake-up finds it due)."""


@dataclass(frozen=True)
class Due:
    maneuver_id: str
    k: int
    time_s: float
    """t_k on the road's clock."""
    delta_s: float


class WallClock:
    def __init__(
        self,
        sp: SocialPlanner,
        settings: Settings,
        metrics: Metrics,
        clock: Callable[[], float] = time.time,
        leases: Leases | None = None,
        agreed: AgreedClock | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        self.sp, self.settings, self.metrics, self.clock = sp, settings, metrics, clock
        self.leases: Leases = leases if leases is not None else SoleLeases()
        self.agreed = agreed if agreed is not None else AgreedClock(clock)
        self.sleep = sleep
        self.held_back = 0
        """Ticks woken before their t_k (by the agreed clock) that waited for it."""
        self.delta_s = sp.parameters.setup({}).sampling_period_s
        self.running: set[str] = set()
        self.overruns = 0
        self.lost_vehicles = 0
        self.failures = 0
        self._slots = asyncio.Semaphore(settings.tick_concurrency)
        self.loops = Loops("wall clock")
        self._ticks: set[asyncio.Task[None]] = set()
        self._threads = Inflight()

    def now_s(self) -> float:
        """The road's time now, on the agreed clock."""
        return road_time_s(self.agreed.now())

    def start(self) -> None:
        self.loops.spawn(self._run())

    async def stop(self) -> None:
        await self.loops.cancel()
        for task in list(self._ticks):
            task.cancel()
        await asyncio.gather(*self._ticks, return_exceptions=True)
        await self._threads.drain()  # ticks under way finish with their connections
        await self._threads.run(self.leases.close)

    @property
    def threads(self) -> Inflight:
        """The thread work of its reads and instants under way (what a test that moves a
        virtual clock, ``app.timing``, waits for before it moves it further)."""
        return self._threads

    async def _run(self) -> None:
        while True:
            await self.sleep(self._until_next_s())
            woke_s = self.now_s()
            await self._start_due()
            await self._look_again(woke_s)

    async def _start_due(self) -> None:
        try:
            due = await self._threads.run(self.due)
        except Exception:  # noqa: BLE001 - the next wake-up reads again
            log.exception("reading the wall maneuvers failed")
            return
        # one whose previous tick is still running is left to it: it follows at once
        fresh = [item for item in due if item.maneuver_id not in self.running]
        for items in instants(fresh):
            self.running.update(item.maneuver_id for item in items)
            task = asyncio.get_running_loop().create_task(self._instant_chain(items))
            self._ticks.add(task)
            task.add_done_callback(self._ticks.discard)

    async def _look_again(self, woke_s: float) -> None:
        """Maneuvers due that another replica held at the wake-up (``woke_s``, on the
        road's clock) are looked at again at ``LOOK_AGAIN_AT`` of the period, between
        wake-ups: a replica killed just before the wake-up loses its locks only once its
        kernel has torn its memory down (tens of milliseconds for a replica's few hundred
        megabytes), and a lock freed then is taken at the next look, not a whole Delta
        later. A live holder keeps its lock: a look costs one round trip."""
        next_wake_s = self._next_wake_s(woke_s + EARLY_WAKE_S)
        for at in LOOK_AGAIN_AT:
            look_s = woke_s + at * self.delta_s
            if (
                not self.leases.watching()
                or look_s > next_wake_s - LOOK_AGAIN_MARGIN * self.delta_s
            ):
                return  # nothing to look at, or the next wake-up is near: it claims
            await self.sleep(max(0.0, look_s - self.now_s()))
            try:
                taken = await self._threads.run(self.leases.look_again)
            except Exception:  # noqa: BLE001 - the next wake-up claims
                log.exception("looking again at the wall maneuvers failed")
                return
            if taken:
                log.info("took %d maneuvers over between wake-ups", len(taken))
                await self._start_due()

    def _until_next_s(self) -> float:
        """Seconds to the next grid instant plus the report grace."""
        now = self.now_s()
        return max(0.0, self._next_wake_s(now) - now)

    def _next_wake_s(self, after_s: float) -> float:
        """The first grid instant plus the report grace after ``after_s`` (road time)."""
        grace = self.settings.report_grace_s
        return (math.floor((after_s - grace) / self.delta_s) + 1) * self.delta_s + grace

    def due(self) -> list[Due]:
        """The wall maneuvers this replica ticks now: those whose next tick's start (t_k
        plus the grace) has come by the agreed clock, read first; none while that clock
        is unchecked (every lease given back)."""
        self.agreed.sync()
        self.metrics.show_clock(self.agreed.offset_s, self.agreed.measured_skewed)
        if not self.agreed.checked:
            self.leases.refuse()
            self.metrics.show_leases(self.leases.held(), self.leases.replicas)
            return []
        now = self.now_s()
        found = []
        scheduled = self.sp.maneuvers.scheduled()
        skew_s, lost_periods = self.settings.wall_clock_skew_max_s, self.settings.lost_after_periods
        for m in scheduled:
            cut_short_s = skew_s + lost_periods * m.delta_s
            if m.next_k == 0 and now < m.start_s + cut_short_s:
                # the request ticks t_0 itself (t_0 is C's latest report, up to the allowed
                # skew old); past this bound its replica died before t_0 (a failed request
                # ends its maneuver): the clock starts it
                continue
            time_s = m.start_s + m.next_k * m.delta_s
            if time_s + self.settings.report_grace_s <= now + EARLY_WAKE_S:
                found.append(Due(m.maneuver_id, m.next_k, time_s, m.delta_s))
        grace = self.settings.report_grace_s
        claimable = [Claimable(d.maneuver_id, now - d.time_s - grace, d.k) for d in found]
        mine = self.leases.claim(claimable, [m.maneuver_id for m in scheduled])
        self.metrics.show_leases(self.leases.held(), self.leases.replicas)
        return [d for d in found if d.maneuver_id in mine]

    async def _instant_chain(self, items: list[Due]) -> None:
        """Tick the instant's maneuvers, then those of them overran, at once, as the next
        instant, until none is due any more."""
        try:
            while items:
                following = await self._instant(items)
                going_on = {item.maneuver_id for item in following}
                self.running.difference_update(
                    item.maneuver_id for item in items if item.maneuver_id not in going_on
                )
                items = following
        finally:
            self.running.difference_update(item.maneuver_id for item in items)

    async def _on_time(self, item: Due) -> bool:
        """Whether the tick may start: the agreed clock is checked and t_k has passed by
        it for sure (one woken early waits, at most ``MAX_EARLY_WAITS`` times)."""
        for _ in range(MAX_EARLY_WAITS):
            if not self.agreed.checked:
                return False
            early_s = item.time_s - road_time_s(self.agreed.earliest())
            if early_s <= 0:
                return True
            self.held_back += 1
            self.metrics.ticks_held_back.inc()
            await self.sleep(early_s)
        return False

    async def _instant(self, items: list[Due]) -> list[Due]:
        """One instant's ticks (``app.sp.wall.Instant``): read in one read, each planned
        in a worker thread (at most ``tick_concurrency`` at once), saved in one write;
        the ticks that follow at once (their tick overran)."""
        if not await self._on_time(items[0]):
            return []  # the next wake-up finds them due (or another replica does)
        lateness = self.now_s() - items[0].time_s - self.settings.report_grace_s
        for _ in items:
            self.metrics.tick_lateness.observe(max(0.0, lateness))
        started = time.perf_counter()
        try:
            ids = [item.maneuver_id for item in items]
            instant = await self._threads.run(
                self.sp.maneuvers.instant, items[0].time_s, ids, started
            )
            await asyncio.gather(*(self._plan(instant, entry) for entry in instant.planning()))
            outcomes = await self._threads.run(instant.close)
        except Exception as exc:  # noqa: BLE001 - tried again at the next wake-up
            self.failures += len(items)
            log.warning("wall ticks at %.3f failed: %s", items[0].time_s, exc)
            return []
        following = []
        for item in items:
            after = await self._after(item, outcomes[item.maneuver_id], started)
            if after is not None:
                following.append(after)
        return following

    async def _plan(self, instant: Instant, entry: Entry) -> None:
        async with self._slots:
            await self._threads.run(instant.plan, entry)

    async def _after(self, item: Due, outcome: Outcome, started: float) -> Due | None:
        """What one tick of an instant leaves: metrics, an overrun logged, the lease given
        back at its end; its next tick when that is due already (it follows at once)."""
        if isinstance(outcome, Exception):
            self.failures += 1
            log.warning("wall tick %s k=%d failed: %s", item.maneuver_id, item.k, outcome)
            return None
        self.metrics.tick_duration.labels("wall").observe(time.perf_counter() - started)
        finished = self.now_s()
        if isinstance(outcome, Lost):
            self.metrics.lost_vehicles.inc(len(outcome.vehicles))
            self.lost_vehicles += len(outcome.vehicles)
            await self._threads.run(self.leases.release, item.maneuver_id)
            return None
        self.metrics.ticks.labels(outcome.phase.value).inc()
        for kind, times_ms in outcome.solve_ms.items():
            for ms in times_ms:
                self.metrics.solves.labels(kind).observe(ms / 1000)
        if finished > item.time_s + item.delta_s + self.settings.report_grace_s:
            self.overruns += 1
            self.metrics.tick_overruns.inc()
            log.warning(
                "wall tick %s k=%d overran: finished %.1f ms after its period ended",
                item.maneuver_id,
                item.k,
                1000 * (finished - item.time_s - item.delta_s - self.settings.report_grace_s),
            )
        if outcome.phase.ended:
            await self._threads.run(self.leases.release, item.maneuver_id)
            return None
        if not await self._threads.run(self.leases.after_tick, item.maneuver_id):
            return None  # handed over to a replica with room: it ticks the next t_k
        following = item.time_s + item.delta_s
        if following + self.settings.report_grace_s <= finished:
            return Due(item.maneuver_id, item.k + 1, following, item.delta_s)
        return None


def instants(due: list[Due]) -> list[list[Due]]:
    """The maneuvers due, by the instant t_k they are due at (earliest first): one batch
    each."""
    by_time: dict[float, list[Due]] = {}
    for item in due:
        by_time.setdefault(round(item.time_s, 6), []).append(item)
    return [by_time[t] for t in sorted(by_time)]
