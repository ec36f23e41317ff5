"""Engines for the two supported databases.

SQLite (the embedded default) runs in WAL mode with ``synchronous=FULL`` (or ``NORMAL``,
where the database is a scratch record of a simulated run: a commit then survives a crash
of any process, not a power cut; ``sqlite_synchronous``); writers open
their transactions with ``BEGIN IMMEDIATE`` so that they serialize on the database lock
instead of failing on a lock upgrade, readers with a plain ``BEGIN`` (a WAL snapshot that
never blocks writers). PostgreSQL uses READ COMMITTED.
"""

from __future__ import annotations

import weakref
from typing import Any

import psycopg
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url

from db.errors import InvalidInput

READ_ONLY_OPTION = "store_read_only"
"""Execution option that marks a connection's transactions as read-only."""

SQLITE_BUSY_TIMEOUT_MS = 30_000
SQLITE_SYNCHRONOUS = ("FULL", "NORMAL")
"""SQLite's durability in WAL mode: FULL syncs the log at every commit; NORMAL at each
checkpoint only (a commit survives a crash of any process, the last ones may not survive
a power cut; the database stays whole either way)."""
_SESSION_SETTINGS: weakref.WeakKeyDictionary[Engine, list[str]] = weakref.WeakKeyDictionary()


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def make_engine(
    url: str,
    *,
    pool_size: int = 10,
    pool_timeout_s: float = 30.0,
    lock_timeout_ms: int | None = None,
    statement_timeout_ms: int | None = None,
    sqlite_synchronous: str = "FULL",
) -> Engine:
    """An engine for a ``sqlite:///FILE`` or ``postgresql+psycopg://...`` URL.

    ``pool_size`` connections at most (no overflow: a service sizes its worker threads to
    it); waiting longer than ``pool_timeout_s`` for one fails (``db.errors.Unavailable``).
    On PostgreSQL every connection gets ``lock_timeout`` and ``statement_timeout`` (a
    stalled writer elsewhere makes statements fail in bounded time instead of piling up),
    and ``jit = off``: the project's statements are short, and a plan whose cost the
    planner overestimates (a prune of many vehicles' history, measured) was compiled for
    150 ms before it ran for 10.
    """
    parsed = make_url(url)
    backend = parsed.get_backend_name()
    if sqlite_synchronous not in SQLITE_SYNCHRONOUS:
        raise InvalidInput(f"sqlite_synchronous must be one of {', '.join(SQLITE_SYNCHRONOUS)}")
    pool = {"pool_size": pool_size, "max_overflow": 0, "pool_timeout": pool_timeout_s}
    if backend == "sqlite":
        if parsed.database in (None, "", ":memory:"):
            raise InvalidInput("the SQLite database needs a file, not an in-memory database")
        engine = create_engine(
            parsed, **pool, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}
        )
        _configure_sqlite(engine, sqlite_synchronous)
        return engine
    if backend == "postgresql":
        # No pre-ping: a dropped connection fails the write, which is retried (idempotent).
        engine = create_engine(parsed, **pool)
        _configure_postgresql(engine, lock_timeout_ms, statement_timeout_ms)
        return engine
    raise InvalidInput(f"unsupported database backend {backend!r} (use sqlite or postgresql)")


def _configure_postgresql(
    engine: Engine, lock_timeout_ms: int | None, statement_timeout_ms: int | None
) -> None:
    settings = ["SET jit = off"] + [
        f"SET {name} = {int(value)}"
        for name, value in (
            ("lock_timeout", lock_timeout_ms),
            ("statement_timeout", statement_timeout_ms),
        )
        if value is not None
    ]
    _SESSION_SETTINGS[engine] = settings

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        with dbapi_connection.cursor() as cursor:
            for statement in settings:
                cursor.execute(statement)
        dbapi_connection.commit()


def _configure_sqlite(engine: Engine, synchronous: str) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # The driver must not open transactions on its own: we emit BEGIN below.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
            cursor.execute("PRAGMA journal_mode = WAL")
            cursor.execute(f"PRAGMA synchronous = {synchronous}")
            cursor.execute("PRAGMA foreign_keys = ON")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        if connection.get_execution_options().get(READ_ONLY_OPTION):
            connection.exec_driver_sql("BEGIN")
        else:
            connection.exec_driver_sql("BEGIN IMMEDIATE")


async def connect_async(engine: Engine) -> psycopg.AsyncConnection[Any]:
    """A connection of psycopg's own to the PostgreSQL database of ``engine``, for code
    that runs on the event loop, with the same arguments and session settings as the
    engine's connections."""
    if engine.dialect.name != "postgresql":
        raise InvalidInput("an event-loop connection is for PostgreSQL only")
    _, arguments = engine.dialect.create_connect_args(engine.url)
    connection = await psycopg.AsyncConnection.connect(**arguments)
    async with connection.cursor() as cursor:
        for statement in _SESSION_SETTINGS.get(engine, []):
            await cursor.execute(statement)
    await connection.commit()
    return connection
