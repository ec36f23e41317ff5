"""The PostgreSQL functions of the ledger (``ledger/sql/v1/*.sql``, in name order).

Migration 0008 creates them; ``Ledger.setup()`` creates them on a PostgreSQL database
made without the migrations (``create_ledger(url)``, the tests' ``create_all``).
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Connection, text

FUNCTIONS_VERSION = 1
SQL_FOLDER = Path(__file__).with_name("sql") / f"v{FUNCTIONS_VERSION}"
CHECK_FUNCTION = "ledger_apply_transfers"
"""A function whose presence says the set is installed."""


def functions_sql() -> str:
    files = sorted(SQL_FOLDER.glob("*.sql"))
    assert files, SQL_FOLDER
    return "\n".join(path.read_text(encoding="utf-8") for path in files)


def installed(conn: Connection) -> bool:
    found = conn.execute(text("SELECT to_regproc(:name)"), {"name": CHECK_FUNCTION}).scalar()
    return found is not None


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
