"""One maneuver per period: a unique period_id on sp_maneuvers.

A database that holds several maneuvers of one period (possible before this revision) keeps
the period on the earliest of them (by creation time, then id); the later ones lose their
period_id (their ticks and the ledger's entries stay as they are).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15 04:54:44.365986
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.execute(
        "UPDATE sp_maneuvers SET period_id = NULL WHERE period_id IS NOT NULL AND EXISTS ("
        "SELECT 1 FROM sp_maneuvers AS earlier WHERE earlier.period_id = sp_maneuvers.period_id"
        " AND (earlier.created_at_us < sp_maneuvers.created_at_us"
        " OR (earlier.created_at_us = sp_maneuvers.created_at_us"
        " AND earlier.maneuver_id < sp_maneuvers.maneuver_id)))"
    )
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.create_unique_constraint(batch_op.f("uq_sp_maneuvers_period_id"), ["period_id"])


def downgrade() -> None:
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("uq_sp_maneuvers_period_id"), type_="unique")
