"""State reports: the latest of each vehicle, the history the ticks look up, and the
observations CAVs make of their neighbours.

A report whose generation time is not later than the stored one is stale and ignored
(late or duplicated messages never move a vehicle back in time); one too far ahead of the
vehicle's clock is implausible and refused (``ClockBounds``). The history keeps at most
one report per vehicle per ``history_spacing_s`` of its clock, so no vehicle can flood
it. Two SP processes may store the same vehicle's reports at once: the latest row takes
the newer report whoever writes first, a history row written twice is kept once, and rows
are written in vehicle order so two writers lock them in the same order (no deadlock).

The rows are written with fixed statements (no SQL compiled per batch, no dictionary per
row): on PostgreSQL one ``INSERT ... SELECT FROM unnest(arrays)`` per table, each column
one array parameter (the driver adapts an array in C, where ``executemany`` adapts every
row in Python: 1.6 times faster per batch of 300 measured side by side), on SQLite the
driver's own ``executemany``. The Python work per report is what limits a batch. On
PostgreSQL the reports' transaction commits with ``synchronous_commit = off`` (for that
transaction only): a database crash can lose the report transactions of the
last moments (at most three ``wal_writer_delay``, 0.6 s by default) though they were
acknowledged, never a ledger entry or a tick (they commit synchronously, and their commit
makes every earlier one durable too, the reports they read included). On SQLite the
writer of the service commits them with ``synchronous = NORMAL`` on a connection of its own
(``registry.reports.loop_writes.SqliteLoopWrites``); this path commits them as it commits
everything (``synchronous=FULL``).
"""

from __future__ import annotations

import functools
import math
import time
import zlib
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Engine, delete, or_, select

from db import transactions
from registry.reports import around
from registry.reports.around import Around, Near, between, observed, report_of
from registry.reports.models import ObservationRow, ReportHistoryRow, ReportRow
from registry.reports.records import (
    REPORT_HISTORY_S,
    ClockBounds,
    ObservationRecord,
    Outcome,
    StateReport,
)

_IN_CHUNK = 500
_FIELDS = ("generation_time_s", "x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")
_LATEST_COLUMNS = ("vehicle_id", *_FIELDS, "received_at_us", "history_at_s")
_HISTORY_COLUMNS = ("vehicle_id", *_FIELDS)
_OBSERVATION_COLUMNS = ("observer_id", "observed_id", "generation_time_s", *around.OBSERVED)
ASYNC_COMMIT = "SET LOCAL synchronous_commit = off"


@dataclass
class Stored:
    """What is stored of a vehicle before this batch (and what the batch changes)."""

    time_s: float
    received_s: float
    history_at_s: float | None


def _second(vehicle_id: str, time_s: float) -> int:
    """The second of the vehicle's clock that ``time_s`` falls in, each vehicle's seconds
    starting at a phase of its own: a fleet reporting on one grid crosses its whole
    seconds together, and pruning every history in one batch cost that batch 15-50 ms
    (measured at 200 vehicles); spread out, each batch prunes a few."""
    return math.floor(time_s + (zlib.crc32(vehicle_id.encode()) % 1000) / 1000)


STORED_COLUMNS = (
    "SELECT vehicle_id, generation_time_s, received_at_us, history_at_s FROM sp_reports"
)
PG_STORED = f"{STORED_COLUMNS} WHERE vehicle_id = ANY(%b::text[])"


@functools.cache
def _sqlite_stored(count: int) -> str:
    return f"{STORED_COLUMNS} WHERE vehicle_id IN ({', '.join('?' * count)})"


READ, ONE, MANY = "read", "one", "many"
Steps = Generator[tuple[str, Any, str], list[Any] | None, list[Outcome]]
"""A batch's statements as a driver runs them: each (sql, parameters, ``READ`` whose
rows are sent back, ``ONE`` or ``MANY`` for ``executemany``); the outcomes at the end."""


def run(
    steps: Steps, execute: Callable[[str, Any], Any], executemany: Callable[[str, Any], Any]
) -> list[Outcome]:
    """``steps`` on a driver's ``execute`` (its result iterates over rows) and
    ``executemany``: SQLAlchemy's ``exec_driver_sql`` or a DB-API connection's."""
    rows: list[Any] | None = None
    try:
        while True:
            sql, parameters, kind = steps.send(rows)
            found = (executemany if kind == MANY else execute)(sql, parameters)
            rows = list(found) if kind == READ else None
    except StopIteration as done:
        outcomes: list[Outcome] = done.value
        return outcomes


def road_clock_parameters(bounds: ClockBounds, now_s: float) -> tuple[float, float, int]:
    """``Statements.road_clock``'s parameters: the highest clock rate, now and the start of
    the first-report window (µs)."""
    return bounds.rate_max, now_s * 1e6, int((now_s - bounds.first_window_s) * 1e6)


class ReportStore:
    def __init__(
        self,
        engine: Engine,
        clock: Callable[[], float] = time.time,
        history_spacing_s: float = 0.0,
        bounds: ClockBounds | None = None,
    ) -> None:
        self.engine = engine
        self._clock = clock
        self.history_spacing_s = history_spacing_s
        self.bounds = bounds

    def now_s(self) -> float:
        return self._clock()

    def record(self, reports: Sequence[StateReport]) -> list[Outcome]:
        """Store each report unless it is stale or implausible; one outcome per report
        (``registry.reports.loop_writes`` runs the same ``steps`` on the event loop)."""

        def write(conn: Connection) -> list[Outcome]:
            postgres = conn.dialect.name == "postgresql"
            if postgres:
                conn.exec_driver_sql(ASYNC_COMMIT)
            return run(self.steps(reports, postgres), conn.exec_driver_sql, conn.exec_driver_sql)

        return transactions.write(self.engine, write)

    def steps(self, reports: Sequence[StateReport], postgres: bool) -> Steps:
        """``record``'s work in the caller's transaction: each vehicle's stored report
        time, when it arrived and its history mark; the road's clock when a vehicle
        reports first (the newest report received within the first-report window,
        carried to now at the highest clock rate); the rows written."""
        now_s = self._clock()
        ids = sorted({r.vehicle_id for r in reports})
        statements = pg_statements() if postgres else sqlite_statements()
        rows: list[Any] = []
        if postgres:  # one array parameter, not a list of them
            rows = (yield PG_STORED, (ids,), READ) or []
        else:
            for i in range(0, len(ids), _IN_CHUNK):
                chunk = tuple(ids[i : i + _IN_CHUNK])
                rows += (yield _sqlite_stored(len(chunk)), chunk, READ) or []
        stored = {v: Stored(t, us / 1e6, mark) for v, t, us, mark in rows}
        road_s = None
        if self.bounds is not None and any(v not in stored for v in ids):
            parameters = road_clock_parameters(self.bounds, now_s)
            found = (yield statements.road_clock, parameters, READ) or [(None,)]
            road_s = None if found[0][0] is None else float(found[0][0])
        before = {v: s.time_s for v, s in stored.items()}
        outcomes, latest, history = self.sort_out(lambda: road_s, reports, stored, now_s)
        for sql, params in writes(statements, latest, history, stored, before, now_s):
            yield sql, params, MANY if isinstance(params, list) else ONE
        return outcomes

    def sort_out(
        self,
        road_clock_s: Callable[[], float | None],
        reports: Sequence[StateReport],
        stored: dict[str, Stored],
        now_s: float,
    ) -> tuple[list[Outcome], dict[str, StateReport], list[StateReport]]:
        """Each report's outcome, the newest plausible report per vehicle, and the reports
        the history keeps (one per ``history_spacing_s``); ``stored`` is updated to what
        the batch stores. ``road_clock_s`` is asked at most once, for a first report."""
        road_s: list[float | None] = []
        latest: dict[str, StateReport] = {}
        outcomes: list[Outcome] = []
        history: list[StateReport] = []
        for report in reports:
            previous = stored.get(report.vehicle_id)
            t = report.generation_time_s
            if previous is not None and t <= previous.time_s:
                outcomes.append(Outcome.STALE)
                continue
            if self.bounds is not None:
                if previous is None and not road_s:
                    road_s.append(road_clock_s())
                plausible = (
                    self.bounds.allows_first(road_s[0], t)
                    if previous is None
                    else self.bounds.allows_next(previous.time_s, previous.received_s, now_s, t)
                )
                if not plausible:
                    outcomes.append(Outcome.IMPLAUSIBLE)
                    continue
            outcomes.append(Outcome.STORED)
            latest[report.vehicle_id] = report
            mark = None if previous is None else previous.history_at_s
            if mark is None or t >= mark + self.history_spacing_s:
                history.append(report)
                mark = t
            stored[report.vehicle_id] = Stored(t, now_s, mark)
        return outcomes, latest, history

    def latest(self, vehicle_ids: Sequence[str] | None = None) -> dict[str, StateReport]:
        """The latest report of each listed vehicle (of every vehicle without a list)."""
        return transactions.read(self.engine, lambda conn: _latest(conn, vehicle_ids))

    def around(
        self,
        cav_id: str,
        obstacle_id: str,
        rear_m: float,
        front_m: float,
        also: Sequence[str],
        start_s: float,
        end_s: float,
    ) -> Around:
        """What a tick reads, in one read transaction: the latest reports of the vehicles
        within [x_C - rear_m, x_U + front_m] of C's and U's latest reports and of ``also``
        wherever they are (on a long road the rest stay in the database), and the history
        and the observations in [start_s, end_s] of every vehicle among them (on
        PostgreSQL one statement: ``around_many`` of one)."""
        return around.read(
            self.engine, [Near(cav_id, obstacle_id, rear_m, front_m, also, start_s, end_s)]
        )[0]

    def around_many(self, queries: Sequence[Near]) -> list[Around]:
        """``around`` for many ticks (an instant's), in one read: on PostgreSQL one
        statement (``registry.reports.around.PG_AROUND``)."""
        return around.read(self.engine, queries)

    def between(
        self, vehicle_ids: Sequence[str], start_s: float, end_s: float
    ) -> dict[str, list[StateReport]]:
        """The listed vehicles' stored reports generated in [start_s, end_s], oldest first
        (reports older than ``REPORT_HISTORY_S`` before a vehicle's latest are gone)."""
        return transactions.read(
            self.engine, lambda conn: between(conn, vehicle_ids, start_s, end_s)
        )

    def observations_between(
        self, observed_ids: Sequence[str], start_s: float, end_s: float
    ) -> dict[str, list[ObservationRecord]]:
        """What was observed of the listed vehicles in [start_s, end_s], by observed id."""
        if not observed_ids:
            return {}
        return transactions.read(
            self.engine, lambda conn: observed(conn, observed_ids, start_s, end_s)
        )

    def reset(self, vehicle_id: str) -> int:
        """Forget everything the vehicle reported and what others observed of it (an
        operator's repair of a poisoned state); the number of rows removed."""

        def write(conn: Connection) -> int:
            removed = 0
            for statement in (
                delete(ObservationRow).where(
                    or_(
                        ObservationRow.observer_id == vehicle_id,
                        ObservationRow.observed_id == vehicle_id,
                    )
                ),
                delete(ReportHistoryRow).where(ReportHistoryRow.vehicle_id == vehicle_id),
                delete(ReportRow).where(ReportRow.vehicle_id == vehicle_id),
            ):
                removed += conn.execute(statement).rowcount
            return removed

        return transactions.write(self.engine, write)


def _row(report: StateReport) -> tuple[Any, ...]:
    return (
        report.vehicle_id,
        report.generation_time_s,
        report.x_m,
        report.y_m,
        report.heading_rad,
        report.speed_mps,
        report.accel_mps2,
    )


def _latest(conn: Connection, vehicle_ids: Sequence[str] | None) -> dict[str, StateReport]:
    query = select(ReportRow)
    if vehicle_ids is not None:
        query = query.where(ReportRow.vehicle_id.in_(vehicle_ids))
    return {r.vehicle_id: report_of(r) for r in conn.execute(query)}


def writes(
    statements: Statements,
    latest: dict[str, StateReport],
    history: list[StateReport],
    stored: dict[str, Stored],
    before: dict[str, float],
    now_s: float,
) -> list[tuple[str, Any]]:
    """A batch's statements, each with its parameters: a tuple of column arrays for one
    statement (PostgreSQL's ``unnest``), a list of rows for ``executemany``."""
    now_us = int(now_s * 1_000_000)
    order = sorted(latest)  # vehicle order: two writers lock rows in the same order
    found: list[tuple[str, Any]] = []

    def add(statement: str, rows: list[tuple[Any, ...]]) -> None:
        if rows:
            found.append((statement, statements.parameters(rows)))

    add(statements.latest, [(*_row(latest[v]), now_us, stored[v].history_at_s) for v in order])
    pruned = [
        (v, latest[v].generation_time_s - REPORT_HISTORY_S)
        for v in order
        if v in before and _second(v, latest[v].generation_time_s) > _second(v, before[v])
    ]
    if pruned:  # one range of the key per vehicle (a join over arrays scans the table)
        found += [(statements.prune_history, pruned), (statements.prune_observations, pruned)]
    add(statements.history, sorted(_row(r) for r in history))  # by vehicle, then time
    observations = [
        (
            r.vehicle_id,
            o.observed_id,
            r.generation_time_s,
            o.x_m,
            o.y_m,
            o.speed_mps,
            o.sigma_position_m,
            o.sigma_speed_mps,
        )
        for r in history
        for o in r.observations
    ]
    add(statements.observations, sorted(observations))
    return found


@dataclass(frozen=True)
class Statements:
    latest: str
    history: str
    observations: str
    prune_history: str
    prune_observations: str
    road_clock: str
    """The road's clock: max(t + rate (now - received) / 1e6) over the window's reports."""
    columns: bool
    """Whether an INSERT takes its rows as column arrays (else one row at a time)."""

    def parameters(self, rows: list[tuple[Any, ...]]) -> Any:
        if self.columns:
            return tuple(list(column) for column in zip(*rows, strict=True))
        return rows


def _assemble(
    insert: Callable[[str, tuple[str, ...]], str], mark: str, columns: bool
) -> Statements:
    """The three INSERTs, given how one starts (``INSERT INTO t (...) ... ON CONFLICT``),
    the two prunes (a vehicle and a bound a row) and the road's clock, with the driver's
    parameter ``mark``."""
    updated = ", ".join(f"{name} = excluded.{name}" for name in _LATEST_COLUMNS[1:])
    prune = "DELETE FROM {} WHERE {} = {mark} AND generation_time_s < {mark}"
    road_clock = (
        f"SELECT max(generation_time_s + {mark} * (({mark} - received_at_us) / 1e6))"
        f" FROM {ReportRow.__tablename__} WHERE received_at_us >= {mark}"
    )
    return Statements(
        latest=f"{insert(ReportRow.__tablename__, _LATEST_COLUMNS)} (vehicle_id) DO UPDATE "
        f"SET {updated} WHERE {ReportRow.__tablename__}.generation_time_s "
        "< excluded.generation_time_s",
        history=f"{insert(ReportHistoryRow.__tablename__, _HISTORY_COLUMNS)} DO NOTHING",
        observations=f"{insert(ObservationRow.__tablename__, _OBSERVATION_COLUMNS)} DO NOTHING",
        prune_history=prune.format(ReportHistoryRow.__tablename__, "vehicle_id", mark=mark),
        prune_observations=prune.format(ObservationRow.__tablename__, "observer_id", mark=mark),
        road_clock=road_clock,
        columns=columns,
    )


@functools.cache
def sqlite_statements() -> Statements:
    """The statements of SQLite (sqlite3's ``?``), a row at a time (``executemany``)."""

    def insert(table: str, columns: tuple[str, ...]) -> str:
        marks = ", ".join("?" for _ in columns)
        return f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({marks}) ON CONFLICT"

    return _assemble(insert, "?", columns=False)


_ARRAY_TYPES = {
    "vehicle_id": "text",
    "observer_id": "text",
    "observed_id": "text",
    "received_at_us": "bigint",
}


@functools.cache
def pg_statements() -> Statements:
    """The statements of PostgreSQL: every row of a batch in one INSERT, a column
    an array (``unnest`` keeps the arrays' order, so rows lock in vehicle order)."""

    def insert(table: str, columns: tuple[str, ...]) -> str:
        arrays = ", ".join(f"%b::{_ARRAY_TYPES.get(c, 'float8')}[]" for c in columns)
        return (
            f"INSERT INTO {table} ({', '.join(columns)}) SELECT * FROM unnest({arrays}) ON CONFLICT"
        )

    return _assemble(insert, "%s", columns=True)
