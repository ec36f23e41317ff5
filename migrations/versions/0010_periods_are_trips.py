"""Periods are trips: a period spans many maneuvers, and a tick is keyed by (period,
maneuver, k).

``ledger_assessments.maneuver_id`` ("" for a row of no maneuver: every row written before
this revision keeps "", its key and its hash), the unique key and the index with it;
``sp_maneuvers.period_id`` is no longer unique (many maneuvers run in one period). On
PostgreSQL the functions of ``migrations/ledger_sql/v2/`` replace v1's ``ledger_record_tick`` and
``ledger_check_same_tick`` (v1's files stay as released).

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-16 18:00:00
"""

from collections.abc import Sequence
from pathlib import Path

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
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
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("maneuver_id", sa.String(length=64), server_default="", nullable=False)
        )
        batch_op.drop_constraint("uq_ledger_assessments_period_id", type_="unique")
        batch_op.drop_index("ix_ledger_assessments_period_k")
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.create_unique_constraint(
            "uq_ledger_assessments_period_id", ["period_id", "maneuver_id", "vehicle_id", "k"]
        )
        batch_op.create_index(
            "ix_ledger_assessments_period_maneuver_k", ["period_id", "maneuver_id", "k"]
        )
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.drop_constraint("uq_sp_maneuvers_period_id", type_="unique")
        batch_op.create_index("ix_sp_maneuvers_period_id", ["period_id"])
    if op.get_bind().dialect.name == "postgresql":
        _run_sql(sorted((SQL_FOLDER / "v2").glob("*.sql")))


def downgrade() -> None:
    """Back to one maneuver per period: refused while a period holds ticks of two
    maneuvers (the old key could not tell them apart)."""
    conn = op.get_bind()
    shared = conn.execute(
        sa.text(
            "SELECT period_id FROM ledger_assessments GROUP BY period_id"
            " HAVING count(DISTINCT maneuver_id) > 1 LIMIT 1"
        )
    ).scalar()
    if shared is not None:
        raise RuntimeError(f"period {shared} holds ticks of several maneuvers: no downgrade")
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.drop_index("ix_sp_maneuvers_period_id")
        batch_op.create_unique_constraint("uq_sp_maneuvers_period_id", ["period_id"])
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.drop_index("ix_ledger_assessments_period_maneuver_k")
        batch_op.drop_constraint("uq_ledger_assessments_period_id", type_="unique")
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.create_unique_constraint(
            "uq_ledger_assessments_period_id", ["period_id", "vehicle_id", "k"]
        )
        batch_op.create_index("ix_ledger_assessments_period_k", ["period_id", "k"])
        batch_op.drop_column("maneuver_id")
    if conn.dialect.name == "postgresql":
        conn.exec_driver_sql(
            "DROP FUNCTION IF EXISTS ledger_record_tick(text, text, int, float8, text[],"
            " float8[], float8[], float8[], float8[], float8[], bigint)"
        )
        conn.exec_driver_sql(
            "DROP FUNCTION IF EXISTS ledger_check_same_tick(text, text, int, float8, text[],"
            " float8[], float8[], float8[], float8[], float8[])"
        )
        conn.exec_driver_sql(
            "DROP FUNCTION IF EXISTS ledger_assessment_hash(bigint, text, text, int, float8,"
            " float8, float8, float8, float8, float8, bigint, bigint, text)"
        )
        _run_sql([SQL_FOLDER / "v1" / "03_periods.sql"])
