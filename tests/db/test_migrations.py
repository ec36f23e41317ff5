"""Alembic builds the schema from nothing, and agrees with the models."""

from __future__ import annotations

import json
from pathlib import Path

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.migration import MigrationContext
from sqlalchemy import CheckConstraint, inspect, text

from db.base import Base
from db.engine import make_engine
from ledger.service import Ledger
from planner.record import AgentAssessment, TickRecord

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


OLD_RECORD = {
    "k": 3,
    "time_s": 0.3,
    "phase": "longitudinal",
    "pair": {"front_id": "3", "rear_id": "4", "numbering": [3, 4]},
    "lateral_go": False,
    "t_lateral_s": None,
    "maneuver_time_s": None,
    "costs_in_force": {"global_cost": 0.05, "local_cost": {"4": 0.01, "C": 0.0}},
    "compliance": {
        "global_cost": 0.07,
        "local_cost": {"4": 0.02, "C": 0.0},
        "mbar": {"4": 0.6, "C": 1.0},
        "probability": {"4": 0.33, "C": 1.0},
        "measured": {"4": 0.4, "C": 1.0},
        "errors": {"4": 0.12, "C": 0.0},
    },
    "fresh_references": True,
    "references": {
        "4": {
            "start_s": 0.3,
            "step_s": 0.2,
            "x0_m": 27.0,
            "v0_mps": 25.0,
            "accel_mps2": [-1.0, 0.5],
        }
    },  # fmt: skip
    "lateral": None,
    "notes": ["a note"],
    "solve_ms": {"merging_cav": [0.1]},
}


def test_0005_moves_stored_ticks_and_snapshots_to_the_record_vocabulary(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0004")
    engine = make_engine(empty_url)
    snapshot_v1 = {"version": 1, "phase": "longitudinal", "k": 4,
                   "compliance": {"k": 4, "global_cost": 0.07, "local_cost": {"4": 0.02},
                                  "mbar": {"4": 0.6}, "probability": {"4": 0.33},
                                  "measured": {"4": 0.4}, "errors": {"4": 0.12}}}  # fmt: skip
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO sp_vehicles (vehicle_id, station_type, proclivity,"
                    " credential_expires_at_us, created_at_us) VALUES ('C', 'CAV', 1, 0, 0)"
                )
            )
            conn.execute(
                text(
                    "INSERT INTO sp_maneuvers (maneuver_id, cav_id, obstacle_id, period_id,"
                    " participants_json, config_json, phase, next_k, version, snapshot_json,"
                    " created_at_us, updated_at_us) VALUES ('m1', 'C', 'U', NULL, '[]', '{}',"
                    " 'longitudinal', 4, 4, :snapshot, 0, 0)"
                ),
                {"snapshot": json.dumps(snapshot_v1)},
            )
            conn.execute(
                text(
                    "INSERT INTO sp_maneuver_ticks (maneuver_id, k, time_s, phase, lateral_go,"
                    " record_json, created_at_us) VALUES ('m1', 3, 0.3, 'longitudinal', false,"
                    " :record, 0)"
                ),
                {"record": json.dumps(OLD_RECORD)},
            )
        command.upgrade(config, "head")
        with engine.connect() as conn:
            stored = conn.execute(text("SELECT record_json FROM sp_maneuver_ticks")).scalar_one()
            snapshot = conn.execute(text("SELECT snapshot_json FROM sp_maneuvers")).scalar_one()
        record = TickRecord.from_dict(json.loads(stored))
        assert record.assessment is not None
        assert record.assessment.agents["4"] == AgentAssessment(0.4, 0.6, 0.33, 0.12, 0.02)
        assert record.costs_in_force.individual_cost == {"4": 0.01, "C": 0.0}
        assert record.pair is not None and record.pair.numbering == (3, 4)
        assert record.numbering == {}
        assert json.loads(snapshot)["compliance"]["compliance_avg"] == {"4": 0.6}
        command.downgrade(config, "0004")
        with engine.connect() as conn:
            back = conn.execute(text("SELECT record_json FROM sp_maneuver_ticks")).scalar_one()
            snapshot = conn.execute(text("SELECT snapshot_json FROM sp_maneuvers")).scalar_one()
        assert json.loads(back) == OLD_RECORD
        assert json.loads(snapshot) == snapshot_v1
    finally:
        engine.dispose()
