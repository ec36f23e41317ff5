"""The report batches of PostgreSQL written on the event loop, with a connection of
psycopg's own (``psycopg.AsyncConnection``) instead of a worker thread.

Same statements, outcomes and rows as ``ReportStore.record`` (its ``sort_out`` and
``writes``; the tests run both on one sequence and compare). Why: the writer's thread
waited for the interpreter lock at each of a batch's round trips while the event loop
held it, up to the 5 ms switch interval each time, so a batch of 30 reports took 10-20 ms
under load where it takes 2-3 ms alone (measured at 300-450 vehicles). On the loop a
round trip is a wait the loop spends serving the streams.

Failures as the thread's path maps them: a write the database refuses is
``ConstraintViolation``; a lost connection, a deadlock or a serialization failure is
retried on a fresh connection (bounded, with the same backoff), then ``Unavailable``.
"""

from __future__ import annotations

import asyncio
import random
from collections.abc import Sequence
from typing import Any

import psycopg

from db import transactions
from db.engine import connect_async
from db.errors import ConstraintViolation, Unavailable
from registry.reports.records import Outcome, StateReport
from registry.reports.service import (
    ASYNC_COMMIT,
    PG_STORED,
    ReportStore,
    Stored,
    pg_statements,
    road_clock_parameters,
    writes,
)


class LoopWrites:
    """``record`` for the event loop; one connection, one batch at a time (the report
    writer's)."""

    def __init__(self, store: ReportStore) -> None:
        self.store = store
        self._connection: psycopg.AsyncConnection[Any] | None = None
        self._lock = asyncio.Lock()

    async def record(self, reports: Sequence[StateReport]) -> list[Outcome]:
        """Store each report unless it is stale or implausible; one outcome per report."""
        async with self._lock:
            for attempt in range(transactions.MAX_WRITE_ATTEMPTS):
                try:
                    return await self._attempt(reports)
                except psycopg.IntegrityError as exc:
                    raise ConstraintViolation(f"the database refused the write: {exc}") from exc
                except psycopg.OperationalError as exc:
                    lost = self._connection is None or self._connection.broken
                    if lost:
                        await self.close()
                    why = transactions.reason(exc.sqlstate, lost, type(exc).__name__)
                    if not lost and exc.sqlstate not in transactions.TRANSIENT_SQLSTATES:
                        raise Unavailable(f"database unavailable: {why}") from exc
                    if attempt + 1 == transactions.MAX_WRITE_ATTEMPTS:
                        raise Unavailable(
                            f"database busy after {attempt + 1} attempts ({why})"
                        ) from exc
                    await asyncio.sleep(random.uniform(*transactions.BACKOFF_S) * (2**attempt))
            raise AssertionError("unreachable")

    async def _attempt(self, reports: Sequence[StateReport]) -> list[Outcome]:
        if self._connection is None:
            self._connection = await connect_async(self.store.engine)
        store = self.store
        async with self._connection.transaction(), self._connection.cursor() as cursor:
            await cursor.execute(ASYNC_COMMIT)
            now_s = store.now_s()
            ids = sorted({r.vehicle_id for r in reports})
            await cursor.execute(PG_STORED, (ids,))
            stored = {v: Stored(t, us / 1e6, mark) for v, t, us, mark in await cursor.fetchall()}
            statements = pg_statements()
            road_s = None
            if store.bounds is not None and any(v not in stored for v in ids):
                parameters = road_clock_parameters(store.bounds, now_s)
                await cursor.execute(statements.road_clock, parameters)
                found = await cursor.fetchone()
                road_s = None if found is None or found[0] is None else float(found[0])
            before = {v: s.time_s for v, s in stored.items()}
            outcomes, latest, history = store.sort_out(lambda: road_s, reports, stored, now_s)
            for sql, params in writes(statements, latest, history, stored, before, now_s):
                if isinstance(params, list):
                    await cursor.executemany(sql, params)
                else:
                    await cursor.execute(sql, params)
        return outcomes

    async def close(self) -> None:
        connection, self._connection = self._connection, None
        if connection is not None:
            try:
                await connection.close()
            except psycopg.Error:
                pass  # closing a lost connection: nothing to keep
