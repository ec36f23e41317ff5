"""Each flow that changes the registry and the ledger is one unit of work: a crash at any
point of it (before every statement it sends, before its commit, after its last
statement; on PostgreSQL also after every write inside a statement) leaves it whole or
absent, the SP process started again finds it so, and the flow done again is whole.

The flows: a tick (its save and its assessment), the ticks of one instant on the wall
clock (each tick's save and assessment, all in one write), opening a period (the CAV it is bound
to, and its tolls committed) and closing one (its settlement). After every crash: no tick
without its assessment and no assessment without its tick, no period half-open or
half-closed, the ledger's ``verify`` clean and its debits equal to its credits (no token
created or lost), each period's charges the sum of its assessments.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, event, text
from sqlalchemy.exc import DBAPIError

from app.sp import SocialPlanner
from db import direct
from db.engine import make_engine
from db.schema import upgrade_to_head
from ledger.errors import IdempotencyConflict, InsufficientFunds, NotFound
from ledger.schemas import AssessmentRow
from ledger.service import Ledger
from registry import Registry, StateReport, Station
from sim.scenario import load_scenario
from tests.app.conftest import make_settings
from tests.databases import BACKENDS, FakeClock, fresh_database
from wire.clock import ITS_EPOCH_UNIX_S

TOLL = 20
DELTA = 0.1
WRITTEN_TABLES = (
    "sp_maneuvers",
    "sp_maneuver_ticks",
    "sp_maneuver_participants",
    "sp_period_cavs",
    "sp_period_fleets",
    "ledger_accounts",
    "ledger_transfers",
    "ledger_assessments",
    "ledger_periods",
    "ledger_period_tolls",
    "ledger_pending_timeouts",
    "ledger_chain_head",
)
"""The tables the three flows write (PostgreSQL's crash points inside a statement)."""
IN_STATEMENT_CRASH = """
CREATE TABLE test_crash (at int NOT NULL, seen int NOT NULL);
INSERT INTO test_crash VALUES (0, 0);
CREATE FUNCTION test_crash_point() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    UPDATE test_crash SET seen = seen + 1;
    IF (SELECT at = seen FROM test_crash) THEN
        RAISE EXCEPTION 'the process died here';
    END IF;
    RETURN NULL;
END $$;
"""


class Died(Exception):
    """The process died at this point."""


class Crashes:
    """Crash points: before every statement sent (through SQLAlchemy or ``db.direct``),
    before every commit, after every statement ``db.direct`` sent; on PostgreSQL the
    writes inside a statement (a trigger after each, ``IN_STATEMENT_CRASH``)."""

    def __init__(self, engine: Engine, monkeypatch: pytest.MonkeyPatch) -> None:
        self.engine, self.at, self.seen = engine, 0, 0
        event.listen(engine, "before_cursor_execute", lambda *_: self._point())
        event.listen(engine, "commit", lambda *_: self._point())
        real = direct.execute

        def execute(engine: Engine, sql: str, params: Any) -> Any:
            self._point()
            found = real(engine, sql, params)
            self._point()
            return found

        monkeypatch.setattr(direct, "execute", execute)
        self.in_statements = engine.dialect.name == "postgresql"
        if self.in_statements:
            with engine.begin() as conn:
                conn.exec_driver_sql(IN_STATEMENT_CRASH)
                for table in WRITTEN_TABLES:
                    conn.exec_driver_sql(
                        f"CREATE TRIGGER test_crash AFTER INSERT OR UPDATE OR DELETE ON {table}"
                        " FOR EACH STATEMENT EXECUTE FUNCTION test_crash_point()"
                    )

    def _point(self) -> None:
        self.seen += 1
        if self.seen == self.at:
            raise Died(f"the process died at point {self.at}")

    def run(self, flow: Callable[[], object], at: int, inside: bool = False) -> bool | None:
        """``flow()`` with a crash at point ``at`` (``inside``: at the ``at``-th write
        inside a statement); whether it crashed, None when the flow ended before it."""
        self.at, self.seen = (0, 0) if inside else (at, 0)
        if inside:
            self._arm(at)
        try:
            flow()
        except Died:
            return True
        except DBAPIError as exc:
            if "the process died here" not in str(exc.orig):
                raise
            return True
        finally:
            reached = self._arm(0) if inside else self.seen
            self.at = 0
        return None if reached < at else False

    def _arm(self, at: int) -> int:
        """Arm the in-statement crash at ``at`` (0: disarm); the writes seen since."""
        with self.engine.begin() as conn:
            seen = int(conn.execute(text("SELECT seen FROM test_crash")).scalar_one())
            conn.execute(text("UPDATE test_crash SET at = :at, seen = 0"), {"at": at})
        return seen

    def every_point(
        self, attempt: Callable[[], Callable[[], object]], check: Callable[[], None]
    ) -> int:
        """A fresh ``attempt()`` of the flow cut short at each point in turn; each time
        the state checked in a process started again, then the same flow done again
        there and checked (whole); the points it was cut short at."""
        points = 0
        for inside in (False, True) if self.in_statements else (False,):
            at = 1
            while True:
                flow = attempt()
                crashed = self.run(flow, at, inside)
                check()
                if crashed is None:  # the flow ended before this point: every one was seen
                    break
                points += crashed
                flow()
                check()
                at += 1
        return points


@dataclass
class World:
    """The SP on a database; ``restart`` is a process started again (nothing held)."""

    engine: Engine
    settings: Any
    clock: FakeClock = field(default_factory=FakeClock)
    sp: SocialPlanner = field(init=False)
    periods: list[str] = field(default_factory=list)
    cavs: dict[str, tuple[str, str]] = field(default_factory=dict)
    """The CAV each period is opened for and its driver (default: C and B)."""

    def __post_init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        ledger = Ledger(self.engine, clock=self.clock)
        ledger.setup()
        registry = Registry(self.engine, self.clock)
        scenario = load_scenario(self.settings.scenario_path)
        self.sp = SocialPlanner(ledger, registry, scenario, self.settings, self.clock)

    def road(self, t: float) -> None:
        """C behind U, B in the fast lane behind C, all at constant speed."""
        reports = [
            StateReport("B", t, -50.0 + 28.0 * t, 4.0, 0.0, 28.0),
            StateReport("C", t, 25.0 * t, 0.0, 0.0, 25.0),
            StateReport("U", t, 40.0 + 25.0 * t, 0.0, 0.0, 25.0),
        ]
        self.sp.registry.reports.record(reports)

    def open(self, period_id: str, cav: str = "C", driver: str = "B") -> None:
        self.sp.accounts.open_period(period_id, {driver: TOLL}, cav_id=cav)
        self.cavs[period_id] = (cav, driver)
        if period_id not in self.periods:
            self.periods.append(period_id)

    def opened(self) -> list[str]:
        """The periods the ledger holds, each bound to its CAV (or neither: never one alone)."""
        found = []
        for period_id in self.periods:
            bound = self.sp.registry.periods.cav(period_id)
            try:
                self.sp.ledger.get_period(period_id)
            except NotFound:
                assert bound is None, f"{period_id} bound to a CAV but not opened"
                continue
            cav, _ = self.cavs.get(period_id, ("C", "B"))
            assert bound == cav, f"{period_id} opened but bound to {bound!r}"
            found.append(period_id)
        return found

    def check(self) -> None:
        """In a process started again: debits equal credits; B's committed tokens are the
        tolls of its open periods; each period charged what its assessments say, and
        settled whole when closed; the journal verifies."""
        self.restart()
        ledger = self.sp.ledger
        totals = ledger.totals()
        assert totals["debits_posted_tokens"] == totals["credits_posted_tokens"], totals
        assert totals["debits_pending_tokens"] == totals["credits_pending_tokens"], totals
        committed = {driver: 0 for _, driver in [("C", "B"), *self.cavs.values()]}
        for period_id in self.opened():
            _, driver = self.cavs.get(period_id, ("C", "B"))
            period = ledger.get_period(period_id)
            rows = ledger.period_assessments(period_id, limit=1000).items
            charged = {t.vehicle_id: t.charged_tokens for t in period.tolls}
            assert charged[driver] == sum(a.charge_tokens for a in rows), period_id
            if period.is_open:
                committed[driver] += TOLL
            else:  # settled whole: the charge posted, the rest given back
                settled = ledger.settlement(period_id)
                assert settled.charged_tokens[driver] + settled.refunded_tokens[driver] == TOLL
        for driver, tokens in committed.items():
            assert ledger.get_wallet(driver).debits_pending_tokens == tokens
        assert ledger.verify().clean


@pytest.fixture(params=BACKENDS)
def world(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[World]:
    with fresh_database(request.param, tmp_path) as url:
        upgrade_to_head(url)
        engine = make_engine(url)
        settings = make_settings(tmp_path / "unused.sqlite3", database_url=url)
        world = World(engine, settings)
        credentials = world.sp.credentials
        credentials.register(Station("C", "CAV", desired_speed_mps=30.0), 3600.0)
        credentials.register(Station("U", "obstacle"), 3600.0)
        credentials.register(Station("B", "HDV", desired_speed_mps=28.0), 3600.0)
        world.sp.accounts.top_up("B", 10_000, transfer_id="t-B")
        try:
            yield world
        finally:
            engine.dispose()


def test_a_period_opens_whole_or_not_at_all(world: World, monkeypatch: pytest.MonkeyPatch) -> None:
    crashes = Crashes(world.engine, monkeypatch)

    def attempt() -> Callable[[], object]:
        """The operator opens a new period for C (again, after a crash: the same)."""
        period_id = f"p{len(world.periods)}"
        world.periods.append(period_id)
        return lambda: world.open(period_id)

    points = crashes.every_point(attempt, world.check)
    assert points >= 4
    assert len(world.opened()) == len(world.periods)


def test_a_tick_is_stored_and_assessed_together_or_not_at_all(
    world: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    world.open("p1")
    world.road(0.0)
    world.sp.maneuvers.request("C", "m1", "U", "p1")
    crashes = Crashes(world.engine, monkeypatch)
    asked = {"k": 0}

    def tick() -> None:
        """The CAV asks for tick k (again, after a crash: the same t_k)."""
        t = round(DELTA * asked["k"], 10)
        world.road(t)
        world.sp.maneuvers.tick("C", "m1", t)
        asked["k"] += 1

    def check() -> None:
        world.check()
        ticks = world.sp.registry.maneuvers.ticks("m1", limit=1000)
        assert [t.k for t in ticks] == list(range(world.sp.registry.maneuvers.get("m1").next_k))
        assessed = [(t.k, t.record["assessment"]) for t in ticks]
        measured = [k for k, assessment in assessed if assessment and "B" in assessment["agents"]]
        rows = world.sp.ledger.period_assessments("p1", limit=1000).items
        assert [(a.maneuver_id, a.k) for a in rows] == [("m1", k) for k in measured]

    points = crashes.every_point(lambda: tick, check)
    assert points >= 10
    assert world.sp.registry.maneuvers.get("m1").next_k == asked["k"] > points


def test_an_instants_ticks_are_each_stored_and_assessed_together_or_not_at_all(
    world: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The wall ticks of one instant (``app.sp.wall.Instant``: one read, one save with
    one ledger call) cut at every point: each tick with its assessment or neither, and
    the instant done again in a process started again ticks them all."""
    credentials = world.sp.credentials
    credentials.register(Station("C2", "CAV", desired_speed_mps=30.0), 3600.0)
    credentials.register(Station("U2", "obstacle"), 3600.0)
    credentials.register(Station("B2", "HDV", desired_speed_mps=28.0), 3600.0)
    world.sp.accounts.top_up("B2", 10_000, transfer_id="t-B2")
    start_s = 700_000_000.0  # t_0 on the road's clock

    def roads(k: int) -> float:
        """The clock at t_k, both roads (5 km apart) reporting at it."""
        t = start_s + DELTA * k
        world.clock.now = ITS_EPOCH_UNIX_S + t
        reports = []
        for x, (b, c, u) in ((0.0, ("B", "C", "U")), (5000.0, ("B2", "C2", "U2"))):
            reports += [
                StateReport(b, t, x - 50.0 + 28.0 * DELTA * k, 4.0, 0.0, 28.0),
                StateReport(c, t, x + 25.0 * DELTA * k, 0.0, 0.0, 25.0),
                StateReport(u, t, x + 40.0 + 25.0 * DELTA * k, 0.0, 0.0, 25.0),
            ]
        world.sp.registry.reports.record(reports)
        return t

    world.open("p1")
    world.open("p2", cav="C2", driver="B2")
    asked = {"k": 0, "pairs": 0}
    made: list[tuple[str, str, str]] = []  # (maneuver, period, driver)

    def start_pair() -> None:
        """Two new wall maneuvers at t_k (each request ticks its t_0)."""
        asked["pairs"] += 1
        roads(asked["k"])
        for cav, obstacle, period, driver in (("C", "U", "p1", "B"), ("C2", "U2", "p2", "B2")):
            maneuver_id = f"{cav}-{asked['pairs']}"
            world.sp.maneuvers.request(cav, maneuver_id, obstacle, period, clock="wall")
            made.append((maneuver_id, period, driver))
        asked["k"] += 1

    def attempt() -> Callable[[], object]:
        """The wall clock's next instant for the pair under way (a new pair when the last
        has ended: C merged), the vehicles' reports for it sent first (not cut)."""
        pair = [m for m, _, _ in made[-2:]]
        ended = ("completed", "failed")
        if not made or all(world.sp.registry.maneuvers.get(m).phase in ended for m in pair):
            start_pair()
            pair = [m for m, _, _ in made[-2:]]
        t = roads(asked["k"])

        def instant() -> None:
            """The instant t_k for the pair (again, after a crash: the same t_k)."""
            ticks = world.sp.maneuvers.instant(t, pair, time.perf_counter())
            for entry in ticks.planning():
                ticks.plan(entry)
            for outcome in ticks.close().values():
                if isinstance(outcome, BaseException):
                    raise outcome
            if asked["k"] == round((t - start_s) / DELTA):
                asked["k"] += 1

        return instant

    def check() -> None:
        world.check()
        for maneuver_id, period_id, driver in made:
            ticks = world.sp.registry.maneuvers.ticks(maneuver_id, limit=1000)
            next_k = world.sp.registry.maneuvers.get(maneuver_id).next_k
            assert [t.k for t in ticks] == list(range(next_k))
            assessed = [(t.k, t.record["assessment"]) for t in ticks]
            measured = [k for k, a in assessed if a and driver in a["agents"]]
            rows = world.sp.ledger.period_assessments(period_id, limit=1000).items
            found = [a.k for a in rows if a.maneuver_id == maneuver_id]
            assert found == measured, maneuver_id

    crashes = Crashes(world.engine, monkeypatch)
    points = crashes.every_point(attempt, check)
    assert points >= 12  # about 14 on PostgreSQL, 20 on SQLite


def test_a_period_closes_whole_or_not_at_all(world: World, monkeypatch: pytest.MonkeyPatch) -> None:
    crashes = Crashes(world.engine, monkeypatch)

    def attempt() -> Callable[[], object]:
        """A new open period with a tick assessed in it (a charge to post, the rest to
        give back), which the operator closes (again, after a crash)."""
        period_id = f"q{len(world.periods)}"
        world.open(period_id)
        row = AssessmentRow("B", 0.3, 0.2, 0.4, 0.5, 1.0)
        world.sp.ledger.record_assessments(period_id, 0, 0.5, [row], maneuver_id="m0")
        return lambda: world.sp.accounts.close_period(period_id)

    points = crashes.every_point(attempt, world.check)
    assert points >= 2
    assert all(world.sp.ledger.get_period(p).status == "closed" for p in world.periods)


def test_a_period_the_ledger_refuses_leaves_no_binding(world: World) -> None:
    with pytest.raises(InsufficientFunds):
        world.sp.accounts.open_period("too-dear", {"B": 1_000_000}, cav_id="C")
    assert world.sp.registry.periods.cav("too-dear") is None
    world.open("fine")
    with pytest.raises(IdempotencyConflict):  # the same period with other tolls
        world.sp.accounts.open_period("fine", {"B": TOLL + 1}, cav_id="C")
    assert world.opened() == ["fine"]
    world.check()
