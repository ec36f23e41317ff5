"""Ticks at the database's speed: ``ledger_assessments`` loses its foreign key to
``ledger_periods``, and on PostgreSQL ``migrations/ledger_sql/v3/`` replaces ``ledger_record_tick``
(same signature, rows, checks and journal; docs/ledger.md, "Schema and migrations").

The key cost every row of a tick a lookup of its period (a quarter of a tick's time on
PostgreSQL, measured) and guarded nothing the writers do not: each tick is written under
its period's row lock, a period is never deleted, and ``verify()`` checks that every
assessment belongs to a toll of its period (the key checked only the period).

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-17 02:00:00
"""

from collections.abc import Sequence
from pathlib import Path

from alembic import op

revision: str = "0012"
down_revision: str | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

SQL_FOLDER = Path(__file__).resolve().parents[1] / "ledger_sql"
KEY = "fk_ledger_assessments_period_id_ledger_periods"


def _run_sql(paths: list[Path]) -> None:
    # The driver's cursor without parameters: format()'s %s are not placeholders.
    cursor = op.get_bind().connection.dbapi_connection.cursor()
    try:
        for path in paths:
            cursor.execute(path.read_text(encoding="utf-8"))
    finally:
        cursor.close()


def upgrade() -> None:
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.drop_constraint(KEY, type_="foreignkey")
    if op.get_bind().dialect.name == "postgresql":
        _run_sql(sorted((SQL_FOLDER / "v3").glob("*.sql")))


def downgrade() -> None:
    """Back to the key (refused by the database if an assessment names no period) and,
    on PostgreSQL, to v2's ``ledger_record_tick``."""
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.create_foreign_key(KEY, "ledger_periods", ["period_id"], ["id"])
    if op.get_bind().dialect.name == "postgresql":
        _run_sql(sorted((SQL_FOLDER / "v2").glob("*.sql")))
        op.execute("DROP FUNCTION IF EXISTS ledger_functions_version()")
