"""The report writer's one write interface (``app.reports.Records``), on the event loop: on
PostgreSQL with a connection of psycopg's own (``psycopg.AsyncConnection``,
``LoopWrites``), on SQLite with a connection of the driver's own, in place
(``SqliteLoopWrites``). The statements are ``ReportStore.steps``, as the thread's
``record`` runs them (the tests run both on one sequence and compare). Why not in a
worker thread: it waited for the interpreter lock at each of a batch's round trips (on
SQLite at each row) while the loop held it, and a batch took many times what it takes
alone (docs/journal/2026-12-17-service-load.md).

Failures as the thread's path maps them: a write the database refuses is
``ConstraintViolation``; a lost connection, a deadlock or a serialization failure is
retried on a fresh connection (bounded, with the same backoff), then ``Unavailable``.
"""

from __future__ import annotations

import asyncio
import random
import sqlite3
import time
from collections.abc import Callable, Sequence
from typing import Any

import psycopg

from db import transactions
from db.engine import connect_async
from db.errors import ConstraintViolation, Unavailable
from registry.reports.records import Outcome, StateReport
from registry.reports.service import ASYNC_COMMIT, MANY, READ, ReportStore, run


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
        async with self._connection.transaction(), self._connection.cursor() as cursor:
            await cursor.execute(ASYNC_COMMIT)
            steps, rows = self.store.steps(reports, postgres=True), None
            try:
                while True:
                    sql, parameters, kind = steps.send(rows)
                    if kind == MANY:
                        await cursor.executemany(sql, parameters)
                    else:
                        await cursor.execute(sql, parameters)
                    rows = await cursor.fetchall() if kind == READ else None
            except StopIteration as done:
                outcomes: list[Outcome] = done.value
        return outcomes

    async def close(self) -> None:
        connection, self._connection = self._connection, None
        if connection is not None:
            try:
                await connection.close()
            except psycopg.Error:
                pass  # closing a lost connection: nothing to keep


CHECKPOINT_EVERY_S = 0.5
"""How often the SQLite report writer has the write-ahead log copied into the database."""


class SqliteLoopWrites:
    """``record`` for the event loop on SQLite, done in place with a connection of its own:
    the batch's statements run on the loop's thread (a batch of 300 reports takes a few
    milliseconds of it), so no worker waits for the interpreter lock at each row.

    The connection never waits for the database's write lock: when another writer holds it
    (a tick's, a registration's), the batch goes to a worker thread instead
    (``ReportStore.record``, which waits and retries), and so does a batch that meets any
    other operational error; the loop is never blocked on another transaction. It commits
    with ``synchronous = NORMAL``: the write-ahead log is not flushed to disk at each
    report commit, but at the next commit of any other connection (they commit with
    ``FULL``, and the log is one file: flushing it flushes every earlier commit) and at
    each checkpoint. So a crash of the machine can lose the report commits since the last
    of those, though they were acknowledged, never a ledger entry or a tick; a crash of the
    service alone loses nothing committed.

    Nor does the loop's connection copy the log into the database at its commits (SQLite's
    automatic checkpoint, a copy and two flushes that took 20 ms of the loop, measured):
    every ``CHECKPOINT_EVERY_S`` after a commit a worker thread runs a passive checkpoint
    on a connection of its own, which waits for nobody and flushes what it copies. So the
    reports a machine crash can lose are at most those of the last half second or so."""

    def __init__(
        self, store: ReportStore, on_handed_over: Callable[[], None] | None = None
    ) -> None:
        self.store = store
        self._connection: sqlite3.Connection | None = None
        self._handed: set[asyncio.Future[Any]] = set()
        self.handed_over = 0
        """Batches written by a worker thread because the database was busy."""
        self.on_handed_over = on_handed_over
        """Told each batch handed to a worker thread (the service's metrics)."""
        self._checkpointer: sqlite3.Connection | None = None
        self._checkpointing = False
        self._checkpointed_at = -float("inf")

    def _connect(self) -> sqlite3.Connection:
        if self._connection is None:
            database = self.store.engine.url.database
            connection = sqlite3.connect(database or "", isolation_level=None, timeout=0)
            for pragma in (
                "busy_timeout = 0",
                "journal_mode = WAL",
                "synchronous = NORMAL",
                "foreign_keys = ON",
                "wal_autocheckpoint = 0",
            ):
                connection.execute(f"PRAGMA {pragma}")
            self._connection = connection
        return self._connection

    async def record(self, reports: Sequence[StateReport]) -> list[Outcome]:
        """Store each report unless it is stale or implausible; one outcome per report."""
        try:
            outcomes = self._attempt(reports)
        except sqlite3.IntegrityError as exc:
            raise ConstraintViolation(f"the database refused the write: {exc}") from exc
        except sqlite3.OperationalError:  # busy, or worse: the thread's path waits and maps
            self.handed_over += 1
            if self.on_handed_over is not None:
                self.on_handed_over()
            return await asyncio.shield(self._in_thread(self.store.record, reports))
        if (
            not self._checkpointing
            and time.monotonic() >= self._checkpointed_at + CHECKPOINT_EVERY_S
        ):
            self._checkpointing = True
            self._in_thread(self._checkpoint)
        return outcomes

    def _in_thread(self, fn: Any, *args: Any) -> asyncio.Future[Any]:
        """``fn(*args)`` in a worker thread, waited for by ``close``."""
        future = asyncio.ensure_future(asyncio.to_thread(fn, *args))
        self._handed.add(future)
        future.add_done_callback(self._handed.discard)
        return future

    def _checkpoint(self) -> None:
        """Copy the log into the database as far as no reader needs it (a worker thread)."""
        try:
            if self._checkpointer is None:
                database = self.store.engine.url.database or ""
                self._checkpointer = sqlite3.connect(database, check_same_thread=False)
            self._checkpointer.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
        except sqlite3.Error:  # busy or unusable: the next round tries again, afresh
            if self._checkpointer is not None:
                self._checkpointer.close()
            self._checkpointer = None
        finally:
            self._checkpointed_at = time.monotonic()
            self._checkpointing = False

    def _attempt(self, reports: Sequence[StateReport]) -> list[Outcome]:
        connection = self._connect()
        connection.execute("BEGIN IMMEDIATE")  # busy at once when another writer holds it
        try:
            steps = self.store.steps(reports, postgres=False)
            outcomes = run(steps, connection.execute, connection.executemany)
            connection.execute("COMMIT")
        except BaseException:
            self._roll_back()
            raise
        return outcomes

    def _roll_back(self) -> None:
        connection = self._connection
        if connection is None or not connection.in_transaction:
            return
        try:
            connection.execute("ROLLBACK")
        except sqlite3.Error:  # the connection is unusable: the next batch opens another
            self._connection = None
            connection.close()

    async def close(self) -> None:
        if self._handed:  # a batch handed to a thread is written with its connection
            await asyncio.wait(set(self._handed))
        for connection in (self._connection, self._checkpointer):
            if connection is not None:
                connection.close()
        self._connection = self._checkpointer = None
