"""Single transfers of concurrent callers in one call: on PostgreSQL ``migrations/ledger_sql/v4/``
adds ``ledger_apply_each`` (independent transfers, each answered its own row or error;
docs/ledger.md, "Group commit"). No table changes; nothing to do on SQLite.

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-17 05:00:00
"""

from collections.abc import Sequence
from pathlib import Path

from alembic import op

revision: str = "0013"
down_revision: str | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

SQL_FOLDER = Path(__file__).resolve().parents[1] / "ledger_sql"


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
        _run_sql(sorted((SQL_FOLDER / "v4").glob("*.sql")))


def downgrade() -> None:
    """Back to the set of 0012 (v1 to v3 again, so v1's account writers too), without
    v4's new functions."""
    if op.get_bind().dialect.name == "postgresql":
        for signature in (
            "ledger_apply_each(text[], text[], text[], text[], bigint[], text[], bigint[],"
            " bigint, bigint)",
            "ledger_flush_each(text[], bigint[], text[], int[], int[], bigint[], bigint[],"
            " bigint[], bigint[], bigint[], bigint[], bigint, int[], bigint[], bigint[],"
            " bigint[], bigint[])",
            "ledger_lock_ids(text[], text[])",
        ):
            op.execute(f"DROP FUNCTION IF EXISTS {signature}")
        _run_sql([path for v in (1, 2, 3) for path in sorted((SQL_FOLDER / f"v{v}").glob("*.sql"))])
