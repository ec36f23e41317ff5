"""The PostgreSQL functions of the ledger (``ledger/sql/v1/*.sql``, then ``v2/`` to
``v7/``, each in name order; a later version replaces some of an earlier one's functions).

Migrations 0008, 0010, 0012, 0013, 0016, 0018 and 0019 create them; ``Ledger.setup()``
creates them on a PostgreSQL database made without the migrations (``create_ledger(url)``,
the tests' ``create_all``).
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Connection, text

FUNCTIONS_VERSION = 7
SQL_ROOT = Path(__file__).with_name("sql")
VERSION_FUNCTION = "ledger_functions_version()"
"""Installed from v3 on: the version of the set in the database."""


def functions_sql() -> str:
    texts = []
    for version in range(1, FUNCTIONS_VERSION + 1):
        files = sorted((SQL_ROOT / f"v{version}").glob("*.sql"))
        assert files, SQL_ROOT / f"v{version}"
        texts += [path.read_text(encoding="utf-8") for path in files]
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
