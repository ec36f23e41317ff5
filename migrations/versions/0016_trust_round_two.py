"""Trust, round two (docs/security.md): roadside units as stations of their own, the key
of the MAC on a relayed report, a CAV's fleet, the fleets a trip admits, the observers'
standing, and a period's deadline carried in the journal by its tolls' commits.

* ``sp_vehicles``: station type ``RSU`` (a roadside unit: a relay that holds no vehicle's
  credential, and an observer at a fixed place), ``fleet``, ``report_key`` (derived from
  the credential, ``wire.signing``: the vehicles registered before this revision get one
  at their next credential), ``position_x_m``, ``position_y_m``, ``sensor_range_m``.
* ``sp_period_fleets``: a trip opened for no CAV may admit only some fleets' maneuvers.
* ``sp_observer_standing``: each observer's agreements and disagreements with the others.
* PostgreSQL: ``migrations/ledger_sql/v5/`` (a toll's commit carries its period's deadline, hashed
  with it; verify() compares the two). The periods opened before keep commits without
  one, which verify() accepts.

Revision ID: 0016
Revises: 0015
Create Date: 2026-12-24 23:00:00
"""

from collections.abc import Sequence
from pathlib import Path

import sqlalchemy as sa
from alembic import op

revision: str = "0016"
down_revision: str | None = "0015"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

SQL_FOLDER = Path(__file__).resolve().parents[1] / "ledger_sql"
WITH_RSU = "station_type IN ('CAV', 'HDV', 'obstacle', 'RSU')"
WITHOUT_RSU = "station_type IN ('CAV', 'HDV', 'obstacle')"


def _run_sql(paths: list[Path]) -> None:
    # The driver's cursor without parameters: format()'s %s are not placeholders.
    cursor = op.get_bind().connection.dbapi_connection.cursor()
    try:
        for path in paths:
            cursor.execute(path.read_text(encoding="utf-8"))
    finally:
        cursor.close()


def upgrade() -> None:
    with op.batch_alter_table("sp_vehicles", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_sp_vehicles_station_type"), type_="check")
        batch_op.create_check_constraint("station_type", WITH_RSU)
        batch_op.add_column(sa.Column("fleet", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("report_key", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("position_x_m", sa.Double(), nullable=True))
        batch_op.add_column(sa.Column("position_y_m", sa.Double(), nullable=True))
        batch_op.add_column(sa.Column("sensor_range_m", sa.Double(), nullable=True))
    op.create_table(
        "sp_period_fleets",
        sa.Column("period_id", sa.String(length=64), nullable=False),
        sa.Column("fleet", sa.String(length=64), nullable=False),
        sa.PrimaryKeyConstraint("period_id", "fleet", name=op.f("pk_sp_period_fleets")),
    )
    op.create_table(
        "sp_observer_standing",
        sa.Column("observer_id", sa.String(length=64), nullable=False),
        sa.Column("agreed_count", sa.BigInteger(), nullable=False),
        sa.Column("disagreed_count", sa.BigInteger(), nullable=False),
        sa.Column("contested_count", sa.BigInteger(), nullable=False),
        sa.Column("last_disagreed_at_us", sa.BigInteger(), nullable=True),
        sa.Column("restored_at_us", sa.BigInteger(), nullable=True),
        sa.PrimaryKeyConstraint("observer_id", name=op.f("pk_sp_observer_standing")),
    )
    if op.get_bind().dialect.name == "postgresql":
        _run_sql(sorted((SQL_FOLDER / "v5").glob("*.sql")))


def downgrade() -> None:
    """Back to 0015: refused while a roadside unit is registered (its rows would break the
    station type's check); v4's functions again on PostgreSQL."""
    bind = op.get_bind()
    units = bind.execute(sa.text("SELECT count(*) FROM sp_vehicles WHERE station_type = 'RSU'"))
    if units.scalar():
        raise RuntimeError("roadside units are registered: remove them before downgrading")
    if bind.dialect.name == "postgresql":
        op.execute(
            "DROP FUNCTION IF EXISTS ledger_insert_transfer_rows(text[], text[], int[], int[],"
            " bigint[], text[], text, bigint, bigint[], bigint[], bigint[], bigint[], bigint)"
        )
        paths = [*sorted((SQL_FOLDER / "v1").glob("*.sql"))]
        for version in ("v2", "v3", "v4"):
            paths += sorted((SQL_FOLDER / version).glob("*.sql"))
        _run_sql(paths)
    op.drop_table("sp_observer_standing")
    op.drop_table("sp_period_fleets")
    with op.batch_alter_table("sp_vehicles", schema=None) as batch_op:
        batch_op.drop_column("sensor_range_m")
        batch_op.drop_column("position_y_m")
        batch_op.drop_column("position_x_m")
        batch_op.drop_column("report_key")
        batch_op.drop_column("fleet")
        batch_op.drop_constraint(op.f("ck_sp_vehicles_station_type"), type_="check")
        batch_op.create_check_constraint("station_type", WITHOUT_RSU)
