"""Three replicas' wall clocks on one database, in simulated time: one replica's own clock
+0.5 s, +2 s, -2 s off the database's or drifting 5 %, or one paused past its lease and
resumed. No tick starts before its t_k by the database's clock, none is lost, no stream is
pushed an older tick after a newer one (the late one is dropped and counted).

The database is a fake (its clock, its advisory locks, the wall maneuvers' next k); the
replicas are the service's ``WallClock``, ``AdvisoryLeases``, ``AgreedClock`` and
``Hub``; time moves by hand, nothing sleeps."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

from app.clock import WallClock, instants
from app.leases import AdvisoryLeases
from app.metrics import Metrics
from app.push import Frame, Hub, Watcher
from app.settings import Settings
from app.sp.wall import Lost, Scheduled
from planner.record import CostsRecord, Phase, TickRecord
from registry import ManeuverRecord
from tests.app.test_leases import FakeSession, Server
from wire.clock import road_time_s

DELTA, GRACE, STEP = 0.1, 0.05, 0.01
EPOCH = 1_800_000_000.0
LOST_AFTER_S = 3 * DELTA
TICKS = 60
"""A maneuver completes after this many ticks (the next one starts)."""


@dataclass
class Wall:
    start_s: float
    next_k: int = 0
    ended: str | None = None


@dataclass
class Database:
    now: float = EPOCH
    server: Server = field(default_factory=Server)
    walls: dict[str, Wall] = field(default_factory=dict)
    starts: list[tuple[str, str, int, float]] = field(default_factory=list)
    """Every tick stored: (replica, maneuver, k, the database's road time at its start)."""

    def road_s(self) -> float:
        return road_time_s(self.now)


class TimedSession(FakeSession):
    """A lease session that also reads the database's clock (and opens again once
    closed, as ``db.replicas.LockSession`` does)."""

    def __init__(self, database: Database) -> None:
        super().__init__(database.server)
        self.database, self.closed = database, True  # opened by its first use

    def clock_s(self) -> float:
        if self.closed:
            self.closed = False
            self.connect()
        self._check()
        return self.database.now

    def close(self) -> None:
        super().close()
        self.closed = True


def record(k: int, time_s: float, phase: Phase = Phase.LONGITUDINAL) -> TickRecord:
    return TickRecord(k, time_s, phase, None, {}, CostsRecord(0.0, {}), None, {}, False)


def maneuver(maneuver_id: str, next_k: int) -> ManeuverRecord:
    return ManeuverRecord(
        maneuver_id, "C", "U", None, ["C", "U", "h1"], "longitudinal", next_k, next_k, {}, {}
    )


class Maneuvers:
    """The wall maneuvers as one replica sees them in the database: a tick reads the
    vehicles' reports (each reports at every grid instant of the database's clock) and
    is stored over the next k, or replays a stored one."""

    def __init__(self, database: Database, name: str, notify: Callable[..., None]) -> None:
        self.database, self.name, self.notify = database, name, notify

    def scheduled(self) -> list[Scheduled]:
        walls = self.database.walls.items()
        return [Scheduled(m, w.next_k, w.start_s, DELTA) for m, w in walls if w.ended is None]

    def instant(self, time_s: float, maneuver_ids: list[str], started: float) -> Instant:
        return Instant(self, time_s, maneuver_ids, started)

    def tick_on_clock(self, maneuver_id: str, time_s: float, started: float) -> TickRecord | Lost:
        wall, now = self.database.walls[maneuver_id], self.database.road_s()
        k = round((time_s - wall.start_s) / DELTA)
        if k < wall.next_k or wall.ended is not None:
            return record(k, time_s)  # another stored it: replayed, pushed by nobody
        newest_report = math.floor(now / DELTA + 1e-9) * DELTA
        if newest_report < time_s - LOST_AFTER_S:  # ticked this far ahead of the reports
            wall.ended = "lost"
            return Lost(["h1"])
        self.database.starts.append((self.name, maneuver_id, k, now))
        wall.next_k += 1
        phase = Phase.COMPLETED if k + 1 >= TICKS else Phase.LONGITUDINAL
        if phase.ended:
            wall.ended = "completed"
        self.notify(self.name, maneuver_id, k, record(k, time_s, phase))
        return record(k, time_s, phase)


@dataclass
class Instant:
    """The ticks due at one instant, each ticked as ``Maneuvers.tick_on_clock`` has it."""

    maneuvers: Maneuvers
    time_s: float
    maneuver_ids: list[str]
    started: float

    def planning(self) -> list[object]:
        return []

    def close(self) -> dict[str, TickRecord | Lost]:
        tick = self.maneuvers.tick_on_clock
        return {m: tick(m, self.time_s, self.started) for m in self.maneuver_ids}


@dataclass
class SP:
    maneuvers: Maneuvers
    parameters: object


class Parameters:
    def setup(self, config: object) -> object:
        return type("Setup", (), {"sampling_period_s": DELTA})()


class Replica:
    def __init__(
        self, database: Database, name: str, local: Callable[[], float], notify: Callable[..., None]
    ) -> None:
        self.name, self.database, self.paused = name, database, False
        settings = Settings(
            environment="test",
            database_url="sqlite://",
            report_grace_s=GRACE,
            operator_token="operator-secret-for-the-tests-0123456789",
            auditor_token="auditor-secret-for-the-tests-01234567890",
        )
        leases = AdvisoryLeases(
            TimedSession(database), name, DELTA, 2.0, local, settings.clock_skew_max_s
        )
        self.agreed = leases.agreed
        self.metrics = Metrics()
        sp = SP(Maneuvers(database, name, notify), Parameters())
        self.wall = WallClock(
            sp, settings, self.metrics, local, leases, self.agreed, sleep=self._sleep
        )  # type: ignore[arg-type]
        self.hub: Hub | None = None
        """The serving replica's push (on the loop ``run`` plays on)."""
        self.wake_at = database.now
        self.paused_until = 0.0

    async def _sleep(self, seconds: float) -> None:
        self.database.now += seconds  # an early tick waits: time passes for everyone

    async def round(self) -> None:
        """One wake-up of its wall clock: what is due, ticked (overruns followed)."""
        for items in instants(self.wall.due()):
            await self.wall._instant_chain(items)  # noqa: SLF001 - one instant, in line
        self.wake_at = self.database.now + self.wall._until_next_s()  # noqa: SLF001


class Cluster:
    """Three replicas; replica 2 serves h1's stream, and every stored tick is notified
    to it (replica ``held`` holds back the notifications it has not sent when paused)."""

    def __init__(self, clocks: list[Callable[[Database], Callable[[], float]]]) -> None:
        self.database = Database()
        self.replicas = [
            Replica(self.database, f"r{i}", clock(self.database), self.notify)
            for i, clock in enumerate(clocks)
        ]
        self.pushed: list[Frame] = []
        self.held: dict[str, list[tuple[str, int, TickRecord]]] = {}
        self.subscription = None
        self.paused_once = False

    def notify(self, origin: str, maneuver_id: str, k: int, tick: TickRecord) -> None:
        """A stored tick's notification: sent at the next step (after its commit), or,
        when its replica is paused by then, once it resumes."""
        self.held.setdefault(origin, []).append((maneuver_id, k, tick))

    def _send_notifications(self) -> None:
        for replica in self.replicas:
            if replica.paused:
                continue
            for maneuver_id, k, tick in self.held.pop(replica.name, []):
                assert self.replicas[2].hub is not None
                self.replicas[2].hub.ticked(maneuver(maneuver_id, k + 1), tick, None)

    async def run(
        self,
        seconds: float,
        pause: tuple[int, float, float] | None = None,
        watcher: Watcher | None = None,
    ) -> None:
        """Play ``seconds`` of the cluster; ``watcher`` sees the serving replica's ticks."""
        serving = Hub(self.replicas[2].metrics, asyncio.get_running_loop(), watcher)
        self.replicas[2].hub = serving
        self.subscription = subscription = serving.subscribe("h1")
        for i in range(4):  # four maneuvers, started on the grid
            self.database.walls[f"m{i}"] = Wall(self._grid_s() + i * DELTA)
        end = self.database.now + seconds
        while self.database.now < end:
            self.database.now += STEP
            for replica in self.replicas:
                replica.paused = self.database.now < replica.paused_until
            self._send_notifications()
            for index, replica in enumerate(self.replicas):
                if not replica.paused and self.database.now >= replica.wake_at:
                    stored = len(self.database.starts)
                    await replica.round()
                    if len(self.database.starts) > stored:
                        self._pause(index, replica, pause)
            self._restart_done()
            await asyncio.sleep(0)  # the hub's deliveries run (no time passes)
            while not subscription.queue.empty():
                self.pushed.append(subscription.queue.get_nowait())

    def _pause(self, index: int, replica: Replica, pause: tuple[int, float, float] | None) -> None:
        """Stop the replica right after a round that stored a tick (``pause``: which
        replica, from when on, for how long), before it notifies it."""
        if pause is None or index != pause[0] or self.paused_once:
            return
        if self.database.now - EPOCH >= pause[1]:
            replica.paused_until = self.database.now + pause[2]
            self.paused_once = True

    def _restart_done(self) -> None:
        """A completed maneuver is followed by a new one on the grid (the road goes on)."""
        for maneuver_id, wall in list(self.database.walls.items()):
            if wall.ended == "completed":
                self.database.walls[f"{maneuver_id}+"] = Wall(self._grid_s() + DELTA)
                wall.ended = "completed and followed"

    def _grid_s(self) -> float:
        return math.floor(self.database.road_s() / DELTA + 1e-6) * DELTA

    def early_ticks(self) -> list[tuple[str, str, int, float]]:
        walls = self.database.walls
        return [s for s in self.database.starts if s[3] < walls[s[1]].start_s + s[2] * DELTA]

    def backward_pushes(self) -> int:
        newest: dict[str, int] = {}
        backward = 0
        for frame in self.pushed:
            if frame.k < newest.get(frame.maneuver_id, -1):
                backward += 1
            newest[frame.maneuver_id] = max(frame.k, newest.get(frame.maneuver_id, -1))
        return backward

    def lost(self) -> int:
        return sum(1 for w in self.database.walls.values() if w.ended == "lost")

    def ticks_missing(self) -> int:
        """Ticks due by now (t_k plus the grace plus a Delta) not stored."""
        now = self.database.road_s()
        missing = 0
        for wall in self.database.walls.values():
            if wall.ended is None:
                due = math.floor((now - GRACE - wall.start_s) / DELTA)
                missing += max(0, due - wall.next_k)
        return missing


def true(database: Database) -> Callable[[], float]:
    return lambda: database.now


def off(offset_s: float, rate: float = 1.0) -> Callable[[Database], Callable[[], float]]:
    return lambda database: lambda: EPOCH + offset_s + (database.now - EPOCH) * rate


@pytest.mark.parametrize(
    ("skewed", "ticks_from_it"),
    [(off(0.5), "none"), (off(2.0), "none"), (off(-2.0), "none"), (off(0.0, 1.05), "some")],
    ids=["+0.5 s", "+2 s", "-2 s", "x1.05"],
)
def test_a_skewed_replica_ticks_nothing_early_and_loses_nothing(
    skewed: Callable[[Database], Callable[[], float]], ticks_from_it: str
) -> None:
    cluster = Cluster([skewed, true, true])
    asyncio.run(cluster.run(30.0))
    assert cluster.early_ticks() == []
    assert cluster.lost() == 0 and cluster.ticks_missing() == 0
    by_skewed = [s for s in cluster.database.starts if s[0] == "r0"]
    if ticks_from_it == "none":  # off past the bound from the start: never a lease
        assert by_skewed == [] and cluster.replicas[0].metrics.clock_skewed._value.get() == 1
    else:  # drifting: corrected while within the bound, then it gives its leases back
        assert by_skewed and max(s[3] for s in by_skewed) - road_time_s(EPOCH) < 2.5
        assert cluster.replicas[0].agreed.measured_skewed
    assert len(cluster.database.starts) >= 4 * 250  # every maneuver ticked all along
    assert cluster.backward_pushes() == 0


def test_a_replica_paused_past_its_lease_pushes_nothing_backwards() -> None:
    """Replica 0 stops for 3 s (its lease session lives on, as a stopped process's
    does): the others depose it and tick on; when it resumes, the tick notifications it
    held are older than what h1's stream was pushed since: dropped, counted."""
    cluster = Cluster([true, true, true])
    asyncio.run(cluster.run(12.0, pause=(0, 3.0, 3.0)))
    assert cluster.early_ticks() == []
    assert cluster.lost() == 0 and cluster.ticks_missing() == 0
    assert cluster.backward_pushes() == 0
    serving = cluster.replicas[2].metrics
    assert serving.pushes_dropped.labels("older")._value.get() >= 1  # the held ones
    paused = cluster.replicas[0].paused_until
    since = [
        s for s in cluster.database.starts if s[0] == "r0" and s[3] > road_time_s(paused - 3.0)
    ]
    assert since and min(s[3] for s in since) >= road_time_s(paused)  # none while stopped
    others = cluster.replicas[1:]
    assert sum(r.wall.leases.depositions for r in others) >= 1  # its stuck leases taken


def test_a_tick_woken_before_its_t_k_waits_for_it() -> None:
    """A reading of the database's clock that takes 0.3 s, answered at its end, puts
    the agreed clock 0.15 s ahead with 0.15 s of doubt, more than the report grace: the
    tick its wake-up finds due waits until t_k has passed for sure."""
    database = Database()
    replica = Replica(database, "r0", true(database), lambda *a: None)
    t_k = database.road_s() + 0.35
    database.walls["m0"] = Wall(t_k - 11 * DELTA, next_k=11)
    real_read = replica.agreed.source
    assert real_read is not None

    def slow_read() -> float | None:
        database.now += 0.3
        return real_read()

    replica.agreed.source = slow_read
    asyncio.run(replica.round())
    assert replica.wall.held_back >= 1
    k, started = database.starts[0][2:]
    assert k == 11 and t_k <= started < t_k + 0.01  # at t_k, not before
    assert all(s[3] >= t_k + (s[2] - 11) * DELTA for s in database.starts)  # and the chain


async def _rounds(replica: Replica, count: int) -> None:
    for _ in range(count):
        await replica.round()
        replica.database.now = max(replica.database.now, replica.wake_at)


def test_a_stream_is_given_each_tick_once_in_order_whatever_arrives_late() -> None:
    """C gets a tick's record and its advice (two kinds, one k); the same tick again is
    dropped (repeated), an older one too (older, counted), and a stream's current advice
    read when it opened is dropped when a newer push is queued already."""

    async def play() -> tuple[list[tuple[int, str]], Metrics]:
        metrics = Metrics()
        hub = Hub(metrics, asyncio.get_running_loop())
        c = hub.subscribe("C")
        for k in (3, 3, 5, 4):
            hub.ticked(maneuver("m0", k + 1), record(k, 10.0 + k * DELTA), None)
        await asyncio.sleep(0)
        hub.catch_up(c, "m0", 4, "{}")  # read from the database before tick 5 was pushed
        hub.catch_up(c, "m1", 7, "{}")  # another maneuver's: queued
        frames = [c.queue.get_nowait() for _ in range(c.queue.qsize())]
        return [(f.k, f.kind) for f in frames], metrics

    frames, metrics = asyncio.run(play())
    assert frames == [(3, "tick"), (3, "advice"), (5, "tick"), (5, "advice"), (7, "advice")]
    assert metrics.pushes_dropped.labels("repeated")._value.get() == 2  # tick and advice of 3
    assert metrics.pushes_dropped.labels("older")._value.get() == 2  # 4 pushed, 4 caught up
