"""Alembic builds the schema from nothing, and agrees with the models."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.migration import MigrationContext
from sqlalchemy import CheckConstraint, inspect, text

from db.base import Base
from db.engine import make_engine
from ledger.service import Ledger

ROOT = Path(__file__).resolve().parents[2]


def alembic_config(url: str) -> Config:
    config = Config(str(ROOT / "alembic.ini"))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    config.attributes["configure_logger"] = False
    return config


def test_upgrade_head_from_nothing_matches_the_models(empty_url: str) -> None:
    command.upgrade(alembic_config(empty_url), "head")
    engine = make_engine(empty_url)
    try:
        tables = set(inspect(engine).get_table_names())
        assert set(Base.metadata.tables) <= tables
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        assert diff == []
        # autogenerate does not compare CHECK constraints: compare their names here
        inspector = inspect(engine)
        for table in Base.metadata.sorted_tables:
            expected = {c.name for c in table.constraints if isinstance(c, CheckConstraint)}
            found = {c["name"] for c in inspector.get_check_constraints(table.name)}
            assert found == expected, table.name
        ledger = Ledger(engine)
        ledger.setup()
        ledger.create_wallet("h1")
        ledger.top_up("h1", 10, transfer_id="t-1")
        assert ledger.verify().clean
    finally:
        engine.dispose()
    command.downgrade(alembic_config(empty_url), "base")
    engine = make_engine(empty_url)
    try:
        assert not set(Base.metadata.tables) & set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def test_compare_detects_a_drift(empty_url: str) -> None:
    """The comparison above can fail: a missing index shows up as a difference."""
    command.upgrade(alembic_config(empty_url), "head")
    engine = make_engine(empty_url)
    try:
        with engine.begin() as conn:
            conn.exec_driver_sql("DROP INDEX ix_ledger_transfers_period_id")
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        assert diff and diff[0][0] == "add_index"
    finally:
        engine.dispose()


def test_0004_keeps_a_period_on_its_earliest_maneuver(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0003")
    engine = make_engine(empty_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO sp_vehicles (vehicle_id, station_type, proclivity,"
                    " credential_expires_at_us, created_at_us) VALUES ('C', 'CAV', 1, 0, 0)"
                )
            )
            for maneuver_id, period_id, created in (
                ("m2", "p1", 5),
                ("m1", "p1", 5),
                ("m3", "p1", 9),
                ("m4", "p2", 1),
                ("m5", None, 1),
            ):
                conn.execute(
                    text(
                        "INSERT INTO sp_maneuvers (maneuver_id, cav_id, obstacle_id, period_id,"
                        " participants_json, config_json, phase, next_k, version,"
                        " snapshot_json, created_at_us, updated_at_us) VALUES (:m, 'C', 'U', :p,"
                        " '[]', '{}', 'longitudinal', 0, 0, '{}', :t, :t)"
                    ),
                    {"m": maneuver_id, "p": period_id, "t": created},
                )
        command.upgrade(config, "head")
        with engine.connect() as conn:
            periods = dict(
                conn.execute(text("SELECT maneuver_id, period_id FROM sp_maneuvers")).all()
            )
        assert periods == {"m1": "p1", "m2": None, "m3": None, "m4": "p2", "m5": None}
    finally:
        engine.dispose()
