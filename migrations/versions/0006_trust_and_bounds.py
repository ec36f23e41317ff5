"""What the SP needs to believe reports and bound what one vehicle can start.

- ``sp_reports.history_at_s``: the generation time of the vehicle's newest history row (the
  history keeps one report per spacing); an index on ``received_at_us`` (the road's clock).
- ``sp_observations``: what CAVs observe of their neighbours (position and speed with
  their uncertainties), kept like the report history.
- ``sp_maneuver_participants``: who takes part in which maneuver (filled from the stored
  participants), so a vehicle can list its maneuvers.
- ``sp_maneuvers.ended_reason`` (abandoned, aborted) and an index on ``updated_at_us``.
- ``sp_period_cavs``: the CAV a period is opened for.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 12:20:00
"""

import json
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("sp_reports", schema=None) as batch_op:
        batch_op.add_column(sa.Column("history_at_s", sa.Double(), nullable=True))
        batch_op.create_index(
            batch_op.f("ix_sp_reports_received_at_us"), ["received_at_us"], unique=False
        )
    op.execute("UPDATE sp_reports SET history_at_s = generation_time_s")
    op.create_table(
        "sp_observations",
        sa.Column("observer_id", sa.String(length=64), nullable=False),
        sa.Column("observed_id", sa.String(length=64), nullable=False),
        sa.Column("generation_time_s", sa.Double(), nullable=False),
        sa.Column("x_m", sa.Double(), nullable=False),
        sa.Column("y_m", sa.Double(), nullable=False),
        sa.Column("speed_mps", sa.Double(), nullable=False),
        sa.Column("sigma_position_m", sa.Double(), nullable=False),
        sa.Column("sigma_speed_mps", sa.Double(), nullable=False),
        sa.ForeignKeyConstraint(
            ["observer_id"],
            ["sp_vehicles.vehicle_id"],
            name=op.f("fk_sp_observations_observer_id_sp_vehicles"),
        ),
        sa.PrimaryKeyConstraint(
            "observer_id", "observed_id", "generation_time_s", name=op.f("pk_sp_observations")
        ),
    )
    op.create_index(
        "ix_sp_observations_observed_time",
        "sp_observations",
        ["observed_id", "generation_time_s"],
        unique=False,
    )
    op.create_table(
        "sp_maneuver_participants",
        sa.Column("vehicle_id", sa.String(length=64), nullable=False),
        sa.Column("maneuver_id", sa.String(length=64), nullable=False),
        sa.ForeignKeyConstraint(
            ["maneuver_id"],
            ["sp_maneuvers.maneuver_id"],
            name=op.f("fk_sp_maneuver_participants_maneuver_id_sp_maneuvers"),
        ),
        sa.PrimaryKeyConstraint(
            "vehicle_id", "maneuver_id", name=op.f("pk_sp_maneuver_participants")
        ),
    )
    conn = op.get_bind()
    rows = conn.execute(sa.text("SELECT maneuver_id, participants_json FROM sp_maneuvers")).all()
    pairs = [
        {"vehicle_id": vehicle_id, "maneuver_id": row.maneuver_id}
        for row in rows
        for vehicle_id in sorted(set(json.loads(row.participants_json)))
    ]
    if pairs:
        conn.execute(
            sa.text(
                "INSERT INTO sp_maneuver_participants (vehicle_id, maneuver_id)"
                " VALUES (:vehicle_id, :maneuver_id)"
            ),
            pairs,
        )
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("ended_reason", sa.String(length=200), nullable=True))
        batch_op.create_index(
            batch_op.f("ix_sp_maneuvers_updated_at_us"), ["updated_at_us"], unique=False
        )
    op.create_table(
        "sp_period_cavs",
        sa.Column("period_id", sa.String(length=64), nullable=False),
        sa.Column("cav_id", sa.String(length=64), nullable=False),
        sa.Column("created_at_us", sa.BigInteger(), nullable=False),
        sa.ForeignKeyConstraint(
            ["cav_id"],
            ["sp_vehicles.vehicle_id"],
            name=op.f("fk_sp_period_cavs_cav_id_sp_vehicles"),
        ),
        sa.PrimaryKeyConstraint("period_id", name=op.f("pk_sp_period_cavs")),
    )


def downgrade() -> None:
    op.drop_table("sp_period_cavs")
    with op.batch_alter_table("sp_maneuvers", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_sp_maneuvers_updated_at_us"))
        batch_op.drop_column("ended_reason")
    op.drop_table("sp_maneuver_participants")
    op.drop_index("ix_sp_observations_observed_time", table_name="sp_observations")
    op.drop_table("sp_observations")
    with op.batch_alter_table("sp_reports", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_sp_reports_received_at_us"))
        batch_op.drop_column("history_at_s")
