"""Each human driver's learned response to the costs (docs/learning.md): the model and the
evidence of every maneuver behind it.

* ``sp_driver_models``: one row per driver the SP has learned about: the prior it started
  from and the posterior (JSON), the stubborn flag, the maneuvers seen, a version moved
  by one at every update.
* ``sp_driver_evidence``: one row per driver and maneuver (the maneuver's costs and
  compliance per tick, what the model predicted): a maneuver's evidence is added once.

Revision ID: 0017
Revises: 0016
Create Date: 2026-12-25 02:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0017"
down_revision: str | None = "0016"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "sp_driver_models",
        sa.Column("vehicle_id", sa.String(length=64), nullable=False),
        sa.Column("model_json", sa.Text(), nullable=False),
        sa.Column("stubborn", sa.Boolean(), nullable=False),
        sa.Column("maneuvers", sa.BigInteger(), nullable=False),
        sa.Column("updated_at_us", sa.BigInteger(), nullable=False),
        sa.Column("version", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("vehicle_id", name=op.f("pk_sp_driver_models")),
    )
    op.create_table(
        "sp_driver_evidence",
        sa.Column("vehicle_id", sa.String(length=64), nullable=False),
        sa.Column("maneuver_id", sa.String(length=64), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("evidence_json", sa.Text(), nullable=False),
        sa.Column("stubborn_after", sa.Boolean(), nullable=False),
        sa.Column("recorded_at_us", sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint("vehicle_id", "maneuver_id", name=op.f("pk_sp_driver_evidence")),
    )
    op.create_index(
        "ix_sp_driver_evidence_vehicle_seq", "sp_driver_evidence", ["vehicle_id", "seq"]
    )


def downgrade() -> None:
    """Back to 0016: what was learned is dropped (the ticks it was learned from stay in
    the ledger's assessments)."""
    op.drop_index("ix_sp_driver_evidence_vehicle_seq", table_name="sp_driver_evidence")
    op.drop_table("sp_driver_evidence")
    op.drop_table("sp_driver_models")
