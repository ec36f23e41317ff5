"""The PostgreSQL functions of the ledger: their live definitions, each once, in
``ledger/sql/`` (journal, transfers, periods).

``Ledger.setup()`` installs them on a PostgreSQL database made without the migrations
(``create_ledger(url)``, the tests' ``create_all``). The migrations keep the history: each
released version is a folder of ``migrations/ledger_sql/`` that its revision runs (0008,
0010, 0012, 0013, 0016, 0018, 0019 for v1 to v7). A change to a function is a new folder there,
a revision, and its definition here edited to match; ``tests/ledger/test_ledger_sql.py``
checks that a database migrated through the history and one given the live set hold the
same functions, definition for definition.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Connection, text

FUNCTIONS_VERSION = 7
SQL_ROOT = Path(__file__).with_name("sql")
LIVE_FILES = ("journal.sql", "transfers.sql", "periods.sql")
VERSION_FUNCTION = "ledger_functions_version()"
"""The version of the set in the database."""


def functions_sql() -> str:
    """The live set, as one script. Function bodies are not checked as they are created
    (as pg_dump restores them): a definition may name one that the set creates later."""
    texts = ["SET LOCAL check_function_bodies = false;"]
    texts += [(SQL_ROOT / name).read_text(encoding="utf-8") for name in LIVE_FILES]
    return "\n".join(texts)


def installed(conn: Connection) -> bool:
    """Whether the database holds this version of the set (or a later one)."""
    found = conn.execute(text("SELECT to_regprocedure(:name)"), {"name": VERSION_FUNCTION})
    if found.scalar() is None:
        return False
    version = conn.execute(text("SELECT ledger_functions_version()")).scalar()
    return version is not None and int(version) >= FUNCTIONS_VERSION


def install(conn: Connection) -> None:
    """Create (or replace) the functions, one installer at a time."""
    conn.execute(text("SELECT pg_advisory_xact_lock('ledger_transfers'::regclass::oid::bigint)"))
    execute_script(conn, functions_sql())


def execute_script(conn: Connection, sql: str) -> None:
    """Run ``sql`` as it is: through the driver's cursor without parameters, so that
    the ``%s`` of PL/pgSQL's ``format()`` are not taken for placeholders."""
    cursor = conn.connection.dbapi_connection.cursor()  # type: ignore[union-attr]
    try:
        cursor.execute(sql)
    finally:
        cursor.close()
