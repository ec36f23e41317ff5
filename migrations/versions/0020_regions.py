"""One C(k) per region of road (docs/service.md, "Regions of road").

* ``sp_maneuvers.region_id``: the region C was in at t_0; every maneuver stored before
  this revision is in the region ``default`` (the one region of an SP without regions).
  ``sp_maneuvers.region_cost``: whether its ticks read the region's C; for a maneuver
  stored before, by the rule of ``app.sp.regional.reads_region``: on its drivers' trips,
  or on the wall clock and not in a period opened for its CAV.
* ``sp_region_costs``: each region's C(k) history, one row per closed instant (append-only;
  the key (region, instant) and the unique (region, seq) let one SP process only close an
  instant, or append a region's next row).
* ``sp_region_measures``: what the stepped ticks measured at an instant of their region,
  until the region's next instant closes it.

Revision ID: 0020
Revises: 0019
Create Date: 2026-12-25 12:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0020"
down_revision: str | None = "0019"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("region_id", sa.String(length=64), server_default="default", nullable=False)
        )
        batch_op.create_index("ix_sp_maneuvers_region_id", ["region_id"])
        batch_op.add_column(
            sa.Column("region_cost", sa.Boolean(), server_default="0", nullable=False)
        )
    op.execute(
        "UPDATE sp_maneuvers SET region_cost = (trips_json IS NOT NULL OR (clock = 'wall'"
        " AND NOT EXISTS (SELECT 1 FROM sp_period_cavs c WHERE"
        " c.period_id = sp_maneuvers.period_id AND c.cav_id = sp_maneuvers.cav_id)))"
    )
    op.create_table(
        "sp_region_costs",
        sa.Column("region_id", sa.String(length=64), nullable=False),
        sa.Column("instant_us", sa.BigInteger(), nullable=False),
        sa.Column("seq", sa.Integer(), nullable=False),
        sa.Column("time_s", sa.Double(), nullable=False),
        sa.Column("cost_before", sa.Double(), nullable=False),
        sa.Column("cost_after", sa.Double(), nullable=False),
        sa.Column("movers_json", sa.Text(), nullable=False),
        sa.Column("closed_by", sa.String(length=64), nullable=False),
        sa.Column("created_at_us", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("region_id", "instant_us", name=op.f("pk_sp_region_costs")),
        sa.UniqueConstraint("region_id", "seq", name=op.f("uq_sp_region_costs_region_id")),
    )
    op.create_table(
        "sp_region_measures",
        sa.Column("region_id", sa.String(length=64), nullable=False),
        sa.Column("instant_us", sa.BigInteger(), nullable=False),
        sa.Column("maneuver_id", sa.String(length=64), nullable=False),
        sa.Column("time_s", sa.Double(), nullable=False),
        sa.Column("measured_json", sa.Text(), nullable=False),
        sa.Column("created_at_us", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint(
            "region_id", "instant_us", "maneuver_id", name=op.f("pk_sp_region_measures")
        ),
    )


def downgrade() -> None:
    """Back to 0019: the regions' histories are dropped (each tick's record keeps the C it
    was decided with, and the ledger's assessments the C after it); every maneuver keeps
    its own C again."""
    op.drop_table("sp_region_measures")
    op.drop_table("sp_region_costs")
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.drop_column("region_cost")
        batch_op.drop_index("ix_sp_maneuvers_region_id")
        batch_op.drop_column("region_id")
