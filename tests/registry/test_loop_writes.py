"""The report batches written on the event loop (``registry.reports.loop_writes``) give the
outcomes and rows of ``ReportStore.record``, and fail as it does (PostgreSQL only)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy import Engine, text

from db.errors import ConstraintViolation
from registry import ClockBounds, Outcome, Registry, StateReport
from registry.reports.loop_writes import LoopWrites
from registry.reports.records import Observation

VEHICLES = ("A", "B", "C")


@pytest.fixture
def pg(engine: Engine) -> Engine:
    if engine.dialect.name != "postgresql":
        pytest.skip("the event-loop writes are PostgreSQL's")
    return engine


def _batches() -> list[tuple[float, list[StateReport]]]:
    """(server time, batch): stale, implausible, first reports, observations, and 15 s at
    10 Hz (the history pruned to its window)."""
    seen = Observation("A", 10.0, 4.0, 25.0, 0.5, 0.2)
    found = [
        (1000.0, [StateReport("A", 1.0, 0.0, 4.0, 0.0, 25.0),
                  StateReport("B", 1.0, 5.0, 0.0, 0.0, 25.0, 0.1, (seen,))]),
        (1000.1, [StateReport("A", 1.0, 9.0, 4.0, 0.0, 25.0),  # stale
                  StateReport("A", 1.1, 2.5, 4.0, 0.0, 25.0),
                  StateReport("B", 1e9, 0.0, 0.0, 0.0, 25.0)]),  # implausible
        (1000.2, [StateReport("C", 500.0, 0.0, 0.0, 0.0, 25.0)]),  # ahead of the road
    ]  # fmt: skip
    for n in range(12, 160):
        t = round(0.1 * n, 1)
        found.append((1000.0 + t, [
            StateReport("A", t, 25.0 * t, 4.0, 0.0, 25.0),
            StateReport("B", t, 25.0 * t + 5, 0.0, 0.0, 25.0, 0.2, (seen,)),
            StateReport("C", t, 25.0 * t - 5, 0.0, 0.0, 25.0),
        ]))  # fmt: skip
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


def test_the_loop_writes_what_the_thread_writes(pg: Engine) -> None:
    now = [0.0]
    bounds = ClockBounds(rate_max=2.0, jump_max_s=10.0, first_window_s=30.0)
    registry = Registry(pg, clock=lambda: now[0], history_spacing_s=0.5, clock_bounds=bounds)
    for vehicle_id in VEHICLES:
        registry.vehicles.register(vehicle_id, "HDV", vehicle_id * 64, 2**62)
    by_thread = _play(registry.reports.record, now)
    rows = _rows(pg)
    assert by_thread[1] == [Outcome.STALE, Outcome.STORED, Outcome.IMPLAUSIBLE]
    assert by_thread[2] == [Outcome.IMPLAUSIBLE]
    assert len(rows["history"]) < 3 * 16 * 2  # pruned to the window
    for vehicle_id in VEHICLES:
        registry.reports.reset(vehicle_id)

    async def on_the_loop() -> list[Any]:
        writes = LoopWrites(registry.reports)
        try:
            found = []
            for server_s, batch in _batches():
                now[0] = server_s
                found.append(await writes.record(batch))
            return found
        finally:
            await writes.close()

    assert asyncio.run(on_the_loop()) == by_thread
    assert _rows(pg) == rows


def test_the_loop_refuses_and_retries_as_the_thread_does(pg: Engine) -> None:
    registry = Registry(pg)
    registry.vehicles.register("R", "HDV", "R" * 64, 2**62)

    async def play() -> None:
        writes = LoopWrites(registry.reports)
        try:
            with pytest.raises(ConstraintViolation):  # an unregistered vehicle
                await writes.record([StateReport("nobody", 1.0, 0.0, 0.0, 0.0, 1.0)])
            assert await writes.record([StateReport("R", 1.0, 0.0, 0.0, 0.0, 1.0)]) == [
                Outcome.STORED
            ]
            assert writes._connection is not None
            pid = writes._connection.info.backend_pid
            with pg.connect() as conn:  # the database drops the writer's connection
                conn.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})
            assert await writes.record([StateReport("R", 2.0, 0.0, 0.0, 0.0, 1.0)]) == [
                Outcome.STORED
            ]
        finally:
            await writes.close()

    asyncio.run(play())
    assert registry.reports.latest(["R"])["R"].generation_time_s == 2.0
