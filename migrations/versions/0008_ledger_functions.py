"""The ledger's write operations as PostgreSQL functions (one round trip each).

Creates ``ledger_journal_seq`` (the journal's sequence numbers, owned by
``ledger_transfers.seq`` and started after the last one in use) and the functions of
``migrations/ledger_sql/v1/`` (its files in name order), which are never edited once released (a
later version is a new folder and a new revision). Nothing to do on SQLite, whose path is
Python.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 10:06:00.000000
"""

from collections.abc import Sequence
from pathlib import Path

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

SQL_FOLDER = Path(__file__).resolve().parents[1] / "ledger_sql" / "v1"


def upgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return
    # The driver's cursor without parameters: format()'s %s are not placeholders.
    cursor = conn.connection.dbapi_connection.cursor()
    try:
        for path in sorted(SQL_FOLDER.glob("*.sql")):
            cursor.execute(path.read_text(encoding="utf-8"))
    finally:
        cursor.close()


def downgrade() -> None:
    conn = op.get_bind()
    if conn.dialect.name != "postgresql":
        return
    functions = conn.execute(
        sa.text(
            "SELECT p.oid::regprocedure::text FROM pg_proc p"
            " WHERE p.proname LIKE 'ledger\\_%' AND p.pronamespace = current_schema()::regnamespace"
        )
    ).scalars()
    for signature in list(functions):
        conn.exec_driver_sql(f"DROP FUNCTION {signature}")
    conn.exec_driver_sql("DROP SEQUENCE IF EXISTS ledger_journal_seq")
