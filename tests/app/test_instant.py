"""The wall ticks due at one instant are one batch (``app.sp.wall.Instant``): read in one
read, saved in one write with one ledger call (on PostgreSQL one statement each), and
they decide, store and assess what each maneuver's tick alone does; a maneuver that
another process moved on is decided again alone, and the others' ticks stand."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, event

from app.clock import WallClock, instants
from app.metrics import Metrics
from app.sp import SocialPlanner
from app.sp.wall import Instant, Lost
from db import direct
from db.engine import make_engine
from db.schema import upgrade_to_head
from ledger.service import Ledger
from planner.record import TickRecord
from registry import Registry, StateReport, Station
from sim.scenario import load_scenario
from tests.app.conftest import make_settings
from tests.databases import BACKENDS, FakeClock, fresh_database
from wire.clock import ITS_EPOCH_UNIX_S

DELTA = 0.1
ROAD_START_S = 700_000_000.0
"""t_0 on the road's clock (seconds since the ITS epoch), on the Delta grid."""
ROADS = ("1", "2", "3")
"""Three copies of one road, 5 km apart: C, U and B (a human driver with a toll)."""
TOLL = 20


@dataclass
class World:
    """The SP on one database, its clock at the road's t_0, three wall maneuvers started."""

    engine: Engine
    clock: FakeClock
    sp: SocialPlanner

    def report(self, t: float, roads: tuple[str, ...] = ROADS) -> None:
        reports = []
        for n, road in enumerate(ROADS):
            if road not in roads:
                continue
            x, dt = 5000.0 * n, t - ROAD_START_S
            reports += [
                StateReport(f"B{road}", t, x - 50.0 + 28.0 * dt, 4.0, 0.0, 28.0),
                StateReport(f"C{road}", t, x + 25.0 * dt, 0.0, 0.0, 25.0),
                StateReport(f"U{road}", t, x + 40.0 + 25.0 * dt, 0.0, 0.0, 25.0),
            ]
        self.sp.registry.reports.record(reports)

    def at(self, k: int, roads: tuple[str, ...] = ROADS) -> float:
        """t_k, with the clock moved there and the roads' vehicles reporting at it."""
        t = ROAD_START_S + k * DELTA
        self.clock.now = ITS_EPOCH_UNIX_S + t
        self.report(t, roads)
        return t

    def ticks(self, maneuver_id: str) -> list[dict[str, Any]]:
        """The maneuver's stored tick records, without their solve times."""
        found = []
        for tick in self.sp.registry.maneuvers.ticks(maneuver_id, limit=100):
            record = dict(tick.record)
            record.pop("solve_ms")
            found.append(record)
        return found

    def assessed(self, road: str) -> list[tuple[str, int, str, int]]:
        rows = self.sp.ledger.period_assessments(f"p{road}", limit=1000).items
        return [(a.maneuver_id, a.k, a.vehicle_id, a.charge_tokens) for a in rows]


def _world(url: str, tmp_path: Path) -> World:
    upgrade_to_head(url)
    engine = make_engine(url)
    clock = FakeClock(ITS_EPOCH_UNIX_S + ROAD_START_S)
    settings = make_settings(tmp_path / "unused.sqlite3", database_url=url)
    ledger = Ledger(engine, clock=clock)
    ledger.setup()
    registry = Registry(engine, clock)
    scenario = load_scenario(settings.scenario_path)
    world = World(engine, clock, SocialPlanner(ledger, registry, scenario, settings, clock))
    sp = world.sp
    for road in ROADS:
        sp.credentials.register(Station(f"C{road}", "CAV", desired_speed_mps=30.0), 3600.0)
        sp.credentials.register(Station(f"U{road}", "obstacle"), 3600.0)
        sp.credentials.register(Station(f"B{road}", "HDV", desired_speed_mps=28.0), 3600.0)
        sp.accounts.top_up(f"B{road}", 10_000, transfer_id=f"t-B{road}")
        sp.accounts.open_period(f"p{road}", {f"B{road}": TOLL}, cav_id=f"C{road}")
    world.report(ROAD_START_S)
    for road in ROADS:  # each request ticks its t_0 (an instant of one)
        sp.maneuvers.request(f"C{road}", f"m{road}", f"U{road}", f"p{road}", clock="wall")
    return world


@pytest.fixture(params=BACKENDS)
def worlds(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[World, World]]:
    """Two worlds alike, each on a database of its own of the backend."""
    with (
        fresh_database(request.param, tmp_path) as one,
        fresh_database(request.param, tmp_path) as other,
    ):
        pair = (_world(one, tmp_path), _world(other, tmp_path))
        try:
            yield pair
        finally:
            for world in pair:
                world.engine.dispose()


class Statements:
    """Every statement sent (through SQLAlchemy, and on the driver's connection:
    ``db.direct``) and every transaction begun through SQLAlchemy."""

    def __init__(self, engine: Engine, monkeypatch: pytest.MonkeyPatch) -> None:
        self.sent: list[str] = []
        self.transactions = 0
        event.listen(engine, "before_cursor_execute", lambda *a: self.sent.append(a[2]))
        event.listen(engine, "begin", lambda *_: self._begun())
        real = direct.execute

        def execute(engine: Engine, sql: str, params: Any) -> Any:
            self.sent.append(sql)
            return real(engine, sql, params)

        monkeypatch.setattr(direct, "execute", execute)

    def _begun(self) -> None:
        self.transactions += 1

    def of(self, run: Any) -> list[str]:
        self.sent.clear()
        self.transactions = 0
        run()
        return [" ".join(sql.split())[:60] for sql in self.sent]


def _instant(world: World, time_s: float, ids: list[str]) -> dict[str, Any]:
    instant = world.sp.maneuvers.instant(time_s, ids, time.perf_counter())
    for entry in instant.planning():
        instant.plan(entry)
    return instant.close()


def test_an_instants_ticks_are_one_read_and_one_save_and_each_tick_s_own(
    worlds: tuple[World, World], monkeypatch: pytest.MonkeyPatch
) -> None:
    alone, together = worlds
    ids = [f"m{road}" for road in ROADS]
    statements = Statements(together.engine, monkeypatch)
    postgres = together.engine.dialect.name == "postgresql"
    for k in range(1, 6):
        for m in ids:  # each maneuver's tick on its own, in turn
            tick = alone.sp.maneuvers.tick_on_clock(m, alone.at(k), time.perf_counter())
            assert isinstance(tick, TickRecord) and tick.k == k
        t = together.at(k)
        sent = statements.of(lambda t=t: _instant(together, t, ids))
        if postgres:  # every maneuver as this process stored it: one read, one save
            assert len(sent) == 2, sent
            assert sent[0].startswith("WITH q AS")
            assert sent[1].startswith("WITH input AS")
        else:  # one read transaction, one write transaction
            assert statements.transactions == 2, sent
    for road in ROADS:
        assert together.ticks(f"m{road}") == alone.ticks(f"m{road}")
        assert together.assessed(road) == alone.assessed(road)
        assert [a[1] for a in together.assessed(road)] == list(range(6))
    for world in worlds:
        assert world.sp.ledger.verify().clean


def test_a_maneuver_moved_on_elsewhere_is_decided_again_and_the_others_stand(
    worlds: tuple[World, World],
) -> None:
    world = worlds[0]
    ids = [f"m{road}" for road in ROADS]
    t = world.at(1)
    held = world.sp.maneuvers.held["m2"]
    moved = world.sp.maneuvers.tick_on_clock("m2", t, time.perf_counter())  # "another process"
    world.sp.maneuvers.held["m2"] = held  # this one still holds m2 as it was at t_0
    outcomes = _instant(world, t, ids)
    assert outcomes["m2"] == moved  # decided again: the tick stored, replayed
    for road in ROADS:
        record = outcomes[f"m{road}"]
        assert isinstance(record, TickRecord) and record.k == 1
        assert [a[1] for a in world.assessed(road)] == [0, 1]
        assert world.sp.registry.maneuvers.get(f"m{road}").next_k == 2


def test_an_instant_ends_its_lost_maneuver_and_ticks_the_others(
    worlds: tuple[World, World],
) -> None:
    world = worlds[0]
    ids = [f"m{road}" for road in ROADS]
    world.sp.maneuvers.abort("m1")
    for k in range(1, 5):  # road 3 is silent from t_0 on: lost past 3 Delta (at k = 4)
        world.at(k, roads=("2",))
        outcomes = _instant(world, ROAD_START_S + k * DELTA, ids)
        assert isinstance(outcomes["m1"], Exception)  # ended: nothing to tick
        assert isinstance(outcomes["m2"], TickRecord) and outcomes["m2"].k == k
        if k < 4:
            assert isinstance(outcomes["m3"], TickRecord)
    assert outcomes["m3"] == Lost(["C3", "U3", "B3"])
    assert world.sp.registry.maneuvers.get("m3").phase == "failed"
    assert [a[1] for a in world.assessed("2")] == [0, 1, 2, 3, 4]


def test_the_wall_clock_ticks_the_maneuvers_due_at_one_instant_together(
    worlds: tuple[World, World], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The SP's clock (on the world's clock, its loop stepped by hand): at a wake-up the
    maneuvers due at t_k are one instant (one read, one save), and every one is ticked."""
    world = worlds[0]
    settings = world.sp.settings
    clock = WallClock(world.sp, settings, Metrics(), clock=world.clock)
    opened, seen = world.sp.maneuvers.instant, []

    def instant(time_s: float, ids: Sequence[str], started: float) -> Instant:
        seen.append(sorted(ids))
        return opened(time_s, ids, started)

    monkeypatch.setattr(world.sp.maneuvers, "instant", instant)
    for k in (1, 2):
        world.at(k)
        world.clock.now += settings.report_grace_s  # the wake-up: t_k plus the grace

        async def wake_up() -> None:
            for items in instants(clock.due()):
                await clock._instant_chain(items)  # noqa: SLF001 - one instant, in line

        asyncio.run(wake_up())
        assert seen[-1] == ["m1", "m2", "m3"]
        for road in ROADS:
            assert world.sp.registry.maneuvers.get(f"m{road}").next_k == k + 1
    assert len(seen) == 2 and clock.failures == clock.overruns == 0
