"""A maneuver's clock: ``stepped`` (its CAV asks for each t_k, as every maneuver before
this revision did) or ``wall`` (the SP ticks it on the road's clock by itself); and its t_0, so
that the clock finds what is due without reading every snapshot.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-16 14:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("clock", sa.String(length=8), server_default="stepped", nullable=False)
        )
        batch_op.add_column(sa.Column("start_s", sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.drop_column("start_s")
        batch_op.drop_column("clock")
