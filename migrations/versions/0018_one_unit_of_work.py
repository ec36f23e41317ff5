"""A tick's assessment in one call for every period it is assessed in: on PostgreSQL
``migrations/ledger_sql/v6/`` adds ``ledger_record_ticks``, the call a tick's save makes on
the row it saved, so that the tick and its assessment are one statement (docs/service.md, "One unit
of work"). No table changes; nothing to do on SQLite.

Revision ID: 0018
Revises: 0017
Create Date: 2026-12-25 06:00:00
"""

from collections.abc import Sequence
from pathlib import Path

from alembic import op

revision: str = "0018"
down_revision: str | None = "0017"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

SQL_FOLDER = Path(__file__).resolve().parents[1] / "ledger_sql"
RECORD_TICKS = (
    "ledger_record_ticks(text, int, float8, text[], text[], float8[], float8[], float8[],"
    " float8[], float8[], bigint)"
)


def _run_sql(paths: list[Path]) -> None:
    # The driver's cursor without parameters: format()'s %s are not placeholders.
    cursor = op.get_bind().connection.dbapi_connection.cursor()
    try:
        for path in paths:
            cursor.execute(path.read_text(encoding="utf-8"))
    finally:
        cursor.close()


def upgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        _run_sql(sorted((SQL_FOLDER / "v6").glob("*.sql")))


def downgrade() -> None:
    """Back to the set of 0017 (v5), without v6's function."""
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"DROP FUNCTION IF EXISTS {RECORD_TICKS}")
        op.execute(
            "CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int"
            " LANGUAGE sql IMMUTABLE AS $$ SELECT 5 $$"
        )
