"""A maneuver may assess each human driver in that driver's own trip (its open period)
instead of in one period for all: ``sp_maneuvers.trips_json`` (NULL: one period, or none,
as every maneuver before this revision) maps each measured driver to its trip, and
``sp_maneuver_participants.period_id`` keeps the same per participant, indexed, so that
closing a trip finds the maneuvers that assess in it.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-16 23:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("trips_json", sa.Text(), nullable=True))
    with op.batch_alter_table("sp_maneuver_participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("period_id", sa.String(length=64), nullable=True))
        batch_op.create_index("ix_sp_maneuver_participants_period_id", ["period_id"])


def downgrade() -> None:
    """Refused while a maneuver assesses its drivers in their own trips (the old schema
    could not say in which period each was charged)."""
    conn = op.get_bind()
    used = conn.execute(
        sa.text("SELECT maneuver_id FROM sp_maneuvers WHERE trips_json IS NOT NULL LIMIT 1")
    ).scalar()
    if used is not None:
        raise RuntimeError(f"maneuver {used} assesses its drivers in their own trips: no downgrade")
    with op.batch_alter_table("sp_maneuver_participants", schema=None) as batch_op:
        batch_op.drop_index("ix_sp_maneuver_participants_period_id")
        batch_op.drop_column("period_id")
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.drop_column("trips_json")
