"""The report batches written on the event loop (``registry.reports.loop_writes``) give the
outcomes and rows of ``ReportStore.record``, and fail as it does, on both databases; on
SQLite a batch that meets another writer's lock goes to a thread and the loop runs on."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy import Engine, text

from db.errors import ConstraintViolation
from registry import ClockBounds, Outcome, Registry, StateReport
from registry.reports.loop_writes import LoopWrites, SqliteLoopWrites
from registry.reports.records import Observation
from registry.vehicles.service import Station

VEHICLES = ("A", "B", "C")


@pytest.fixture
def pg(engine: Engine) -> Engine:
    if engine.dialect.name != "postgresql":
        pytest.skip("PostgreSQL's connection")
    return engine


@pytest.fixture
def sqlite(engine: Engine) -> Engine:
    if engine.dialect.name != "sqlite":
        pytest.skip("SQLite's lock")
    return engine


def _with_vehicle_r(engine: Engine) -> Registry:
    registry = Registry(engine)
    registry.vehicles.register(Station("R", "HDV"), "R" * 64, 2**62)
    return registry


def _loop_writes(registry: Registry) -> LoopWrites | SqliteLoopWrites:
    postgres = registry.engine.dialect.name == "postgresql"
    return (LoopWrites if postgres else SqliteLoopWrites)(registry.reports)


def _batches() -> list[tuple[float, list[StateReport]]]:
    """(server time, batch): stale, implausible, first reports, observations, and 15 s at
    10 Hz (the history pruned to its window)."""
    seen = Observation("A", 10.0, 4.0, 25.0, 0.5, 0.2)
    found = [
        (
            1000.0,
            [
                StateReport("A", 1.0, 0.0, 4.0, 0.0, 25.0),
                StateReport("B", 1.0, 5.0, 0.0, 0.0, 25.0, 0.1, (seen,)),
            ],
        ),
        (
            1000.1,
            [
                StateReport("A", 1.0, 9.0, 4.0, 0.0, 25.0),  # stale
                StateReport("A", 1.1, 2.5, 4.0, 0.0, 25.0),
                StateReport("B", 1e9, 0.0, 0.0, 0.0, 25.0),
            ],
        ),  # implausible
        (1000.2, [StateReport("C", 500.0, 0.0, 0.0, 0.0, 25.0)]),  # ahead of the road
    ]
    for n in range(12, 160):
        t = round(0.1 * n, 1)
        found.append(
            (
                1000.0 + t,
                [
                    StateReport("A", t, 25.0 * t, 4.0, 0.0, 25.0),
                    StateReport("B", t, 25.0 * t + 5, 0.0, 0.0, 25.0, 0.2, (seen,)),
                    StateReport("C", t, 25.0 * t - 5, 0.0, 0.0, 25.0),
                ],
            )
        )
    return found


def _rows(engine: Engine) -> dict[str, list[tuple[Any, ...]]]:
    queries = {
        "latest": "SELECT vehicle_id, generation_time_s, x_m, accel_mps2, received_at_us,"
        " history_at_s FROM sp_reports ORDER BY vehicle_id",
        "history": "SELECT vehicle_id, generation_time_s, x_m FROM sp_report_history"
        " ORDER BY vehicle_id, generation_time_s",
        "observations": "SELECT observer_id, observed_id, generation_time_s, x_m"
        " FROM sp_observations ORDER BY observer_id, generation_time_s",
    }
    with engine.connect() as conn:
        return {name: [tuple(r) for r in conn.execute(text(sql))] for name, sql in queries.items()}


def _play(record: Callable[[list[StateReport]], list[Outcome]], now: list[float]) -> list[Any]:
    outcomes = []
    for server_s, batch in _batches():
        now[0] = server_s
        outcomes.append(record(batch))
    return outcomes


def test_the_loop_writes_what_the_thread_writes(engine: Engine) -> None:
    now = [0.0]
    bounds = ClockBounds(rate_max=2.0, jump_max_s=10.0, first_window_s=30.0)
    registry = Registry(engine, clock=lambda: now[0], history_spacing_s=0.5, clock_bounds=bounds)
    for vehicle_id in VEHICLES:
        registry.vehicles.register(Station(vehicle_id, "HDV"), vehicle_id * 64, 2**62)
    by_thread = _play(registry.reports.record, now)
    rows = _rows(engine)
    assert by_thread[1] == [Outcome.STALE, Outcome.STORED, Outcome.IMPLAUSIBLE]
    assert by_thread[2] == [Outcome.IMPLAUSIBLE]
    assert len(rows["history"]) < 3 * 16 * 2  # pruned to the window
    for vehicle_id in VEHICLES:
        registry.reports.reset(vehicle_id)

    async def on_the_loop() -> list[Any]:
        writes = _loop_writes(registry)
        try:
            found = []
            for server_s, batch in _batches():
                now[0] = server_s
                found.append(await writes.record(batch))
            return found
        finally:
            await writes.close()

    assert asyncio.run(on_the_loop()) == by_thread
    assert _rows(engine) == rows


def test_a_refused_batch_is_a_constraint_violation_and_leaves_nothing_open(
    engine: Engine,
) -> None:
    registry = _with_vehicle_r(engine)

    async def play() -> None:
        writes = _loop_writes(registry)
        try:
            with pytest.raises(ConstraintViolation):  # an unregistered vehicle
                await writes.record([StateReport("nobody", 1.0, 0.0, 0.0, 0.0, 1.0)])
            stored = await writes.record([StateReport("R", 1.0, 0.0, 0.0, 0.0, 1.0)])
            assert stored == [Outcome.STORED]  # nothing of the refused batch was left open
        finally:
            await writes.close()

    asyncio.run(play())
    assert registry.reports.latest(["R"])["R"].generation_time_s == 1.0


def test_the_loop_retries_on_a_fresh_connection_when_the_database_drops_it(pg: Engine) -> None:
    registry = _with_vehicle_r(pg)

    async def play() -> None:
        writes = LoopWrites(registry.reports)
        try:
            await writes.record([StateReport("R", 1.0, 0.0, 0.0, 0.0, 1.0)])
            assert writes._connection is not None
            pid = writes._connection.info.backend_pid
            with pg.connect() as conn:  # the database drops the writer's connection
                conn.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})
            stored = await writes.record([StateReport("R", 2.0, 0.0, 0.0, 0.0, 1.0)])
            assert stored == [Outcome.STORED]
        finally:
            await writes.close()

    asyncio.run(play())
    assert registry.reports.latest(["R"])["R"].generation_time_s == 2.0


def test_a_sqlite_batch_meeting_a_lock_goes_to_a_thread_and_the_loop_runs_on(
    sqlite: Engine,
) -> None:
    """Another connection holds the write lock for a while: the batch is stored once the
    lock is let go (by a worker thread, which waits for it), and meanwhile the event loop
    keeps running other tasks (it is never blocked on the lock)."""
    registry = _with_vehicle_r(sqlite)
    locked, release = threading.Event(), threading.Event()

    def hold_the_lock() -> None:
        other = sqlite3.connect(sqlite.url.database or "", isolation_level=None)
        other.execute("BEGIN IMMEDIATE")
        locked.set()
        release.wait(10)
        other.execute("COMMIT")
        other.close()

    async def play() -> tuple[list[Outcome], int, int]:
        holder = threading.Thread(target=hold_the_lock)
        holder.start()
        await asyncio.to_thread(locked.wait, 10)
        told: list[int] = []
        writes = SqliteLoopWrites(registry.reports, lambda: told.append(1))
        beats = 0

        async def beat() -> None:
            nonlocal beats
            while True:
                await asyncio.sleep(0)
                beats += 1
                if beats == 20:
                    release.set()  # the loop ran 20 times while the batch waited

        beating = asyncio.get_running_loop().create_task(beat())
        try:
            started = time.monotonic()
            outcomes = await writes.record([StateReport("R", 1.0, 0.0, 0.0, 0.0, 1.0)])
            assert time.monotonic() - started < 10
            assert told == [1]  # the service's metric is told
            return outcomes, beats, writes.handed_over
        finally:
            beating.cancel()
            await writes.close()
            holder.join()

    outcomes, beats, handed_over = asyncio.run(play())
    assert outcomes == [Outcome.STORED]
    assert beats >= 20 and handed_over == 1
    assert registry.reports.latest(["R"])["R"].generation_time_s == 1.0


def test_the_sqlite_loop_writer_checkpoints_the_log_itself(sqlite: Engine) -> None:
    """Its connection never checkpoints at a commit; a worker thread does, so the log is
    copied into the database while only reports are written."""
    registry = _with_vehicle_r(sqlite)

    async def play() -> None:
        writes = SqliteLoopWrites(registry.reports)
        try:
            await writes.record([StateReport("R", 1.0, 0.0, 0.0, 0.0, 1.0)])
            assert writes._connection is not None
            autocheckpoint = writes._connection.execute("PRAGMA wal_autocheckpoint").fetchone()
            assert autocheckpoint == (0,)
            await asyncio.wait(set(writes._handed))  # the first commit's checkpoint
            assert not writes._checkpointing and writes._checkpointer is not None
            writes._checkpointed_at = -float("inf")  # due again at the next commit
            await writes.record([StateReport("R", 2.0, 1.0, 0.0, 0.0, 1.0)])
            await asyncio.wait(set(writes._handed))
        finally:
            await writes.close()

    asyncio.run(play())
    database = sqlite.url.database or ""
    with sqlite3.connect(database) as check:  # nothing is left in the log to copy
        busy, frames, copied = check.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
    assert busy == 0 and frames == copied
    assert registry.reports.latest(["R"])["R"].generation_time_s == 2.0
