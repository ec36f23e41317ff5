"""The ticks of one instant assessed in one call: on PostgreSQL ``migrations/ledger_sql/v7/`` adds
``ledger_record_batch``, the call the save of an instant's ticks makes once for the ticks
it saved, so that the whole instant is one statement (docs/service.md, "One unit of
work"). No table changes; nothing to do on SQLite.

Revision ID: 0019
Revises: 0018
Create Date: 2026-12-25 09:00:00
"""

from collections.abc import Sequence
from pathlib import Path

from alembic import op

revision: str = "0019"
down_revision: str | None = "0018"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

SQL_FOLDER = Path(__file__).resolve().parents[1] / "ledger_sql"
RECORD_BATCH = (
    "ledger_record_batch(text[], text[], int[], float8[], text[], text[], float8[], float8[],"
    " float8[], float8[], float8[], bigint)"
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
        _run_sql(sorted((SQL_FOLDER / "v7").glob("*.sql")))


def downgrade() -> None:
    """Back to the set of 0018 (v6), without v7's function."""
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"DROP FUNCTION IF EXISTS {RECORD_BATCH}")
        op.execute(
            "CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int"
            " LANGUAGE sql IMMUTABLE AS $$ SELECT 6 $$"
        )
