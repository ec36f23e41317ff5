"""A latest report replaced in place: ``sp_reports`` loses its index on
``received_at_us`` and, on PostgreSQL, keeps 30 % of each page free (fillfactor 70), so
that replacing a vehicle's report is a HOT update (docs/service.md, "Persistence").

Each vehicle's row is replaced ten times a second. With an indexed column among those
replaced, PostgreSQL could not update in place: every report wrote a new entry in both
indexes and left a dead row version for vacuum (measured: 0 of 17,216 updates HOT in 8 s
at 300 vehicles, 17,216 dead versions; without the index and with room on the pages,
15,585 of 15,888 HOT, 587 dead). The index served only the road's clock, which a
vehicle's first report asks for; it now reads the table.

Revision ID: 0015
Revises: 0014
Create Date: 2026-12-17 10:45:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0015"
down_revision: str | None = "0014"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

INDEX = "ix_sp_reports_received_at_us"


def upgrade() -> None:
    op.drop_index(INDEX, table_name="sp_reports")
    if op.get_bind().dialect.name == "postgresql":
        # New and rewritten pages keep the room; the existing ones as they fill.
        op.execute("ALTER TABLE sp_reports SET (fillfactor = 70)")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("ALTER TABLE sp_reports RESET (fillfactor)")
    op.create_index(INDEX, "sp_reports", ["received_at_us"], unique=False)
