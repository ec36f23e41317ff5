"""Alembic builds the schema from nothing, and agrees with the models."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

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
ROW = {
    "vehicle_id": "h1",
    "individual_cost": 0.1,
    "compliance": 0.5,
    "compliance_avg": 0.5,
    "compliance_probability": 0.4,
    "error": 0.2,
}
"""One driver's assessment row, as the migrations' tests record it."""


def _funded_period(engine: Any) -> Ledger:
    """A ledger on ``engine`` with h1's wallet funded and period P holding h1's toll."""
    ledger = Ledger(engine)
    ledger.setup()
    ledger.create_wallet("h1")
    ledger.top_up("h1", 100, transfer_id="t-1")
    ledger.open_period("P", {"h1": 50})
    return ledger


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
    },
    "lateral": None,
    "notes": ["a note"],
    "solve_ms": {"merging_cav": [0.1]},
}


def test_0005_moves_stored_ticks_and_snapshots_to_the_record_vocabulary(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0004")
    engine = make_engine(empty_url)
    snapshot_v1 = {
        "version": 1,
        "phase": "longitudinal",
        "k": 4,
        "compliance": {
            "k": 4,
            "global_cost": 0.07,
            "local_cost": {"4": 0.02},
            "mbar": {"4": 0.6},
            "probability": {"4": 0.33},
            "measured": {"4": 0.4},
            "errors": {"4": 0.12},
        },
    }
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


def _migration(name: str) -> Any:
    path = ROOT / "migrations" / "versions" / name
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


OLD_ACCOUNTS = [  # id, code, kind, vehicle, human, debits pending/posted, credits pending/posted
    (1, "escrow", "escrow", None, False, 0, 0, 0, 0),
    (2, "pool", "pool", None, False, 0, 0, 0, 0),
    (3, "issuance", "issuance", None, False, 0, 100, 0, 0),
    (4, "wallet:h1", "wallet", "h1", True, 0, 20, 0, 100),
    (5, "wallet:h2", "wallet", "h2", True, 0, 0, 0, 20),
    (6, "wallet:c1", "wallet", "c1", False, 0, 0, 0, 0),
]
OLD_TRANSFERS = [  # seq, id, kind, debit, credit, amount, pending
    (1, "t1", "single", 3, 4, 100, None),
    (2, "r1", "pending", 4, 5, 30, None),
    (3, "p1", "post", 4, 5, 20, "r1"),
]


def _write_old_journal(conn: Any, old: Any) -> None:
    for values in OLD_ACCOUNTS:
        conn.execute(
            text("INSERT INTO ledger_accounts VALUES (:a, :b, :c, :d, :e, :f, :g, :h, :i, 0)"),
            dict(zip("abcdefghi", values, strict=True)),
        )
    prev = "0" * 64
    for seq, transfer_id, kind, debit, credit, amount, pending in OLD_TRANSFERS:
        row = {
            "seq": seq,
            "id": transfer_id,
            "kind": kind,
            "debit_account_id": debit,
            "credit_account_id": credit,
            "amount_tokens": amount,
            "pending_id": pending,
            "period_id": None,
            "created_at_us": 7,
        }
        row["hash"] = old._old_hash(prev, "T", old.OLD_TRANSFER_FIELDS, row)
        conn.execute(
            text(
                "INSERT INTO ledger_transfers (id, seq, kind, debit_account_id, credit_account_id,"
                " amount_tokens, pending_id, period_id, created_at_us, prev_hash, hash) VALUES"
                " (:id, :seq, :kind, :debit_account_id, :credit_account_id, :amount_tokens,"
                " :pending_id, :period_id, :created_at_us, :prev, :hash)"
            ),
            {**row, "prev": prev},
        )
        prev = row["hash"]
    conn.execute(
        text(
            "INSERT INTO ledger_periods VALUES ('q', 'open', 0, 10000000000000000, NULL, 1,"
            " 0.1, 1.0, 0.0, false)"
        )
    )
    conn.execute(text("INSERT INTO ledger_period_tolls VALUES ('q', 'c1', 6, false, 0, 0, NULL)"))
    row = {
        "seq": 4,
        "period_id": "q",
        "vehicle_id": "c1",
        "k": 1,
        "global_cost": 0.25,
        "individual_cost": -0.0,
        "compliance": 0.5,
        "compliance_avg": 0.75,
        "compliance_probability": 0.1,
        "error": 1e-300,
        "charge_tokens": 0,
        "created_at_us": 7,
    }
    row["hash"] = old._old_hash(prev, "A", old.ASSESSMENT_FIELDS, row)
    conn.execute(
        text(
            "INSERT INTO ledger_assessments VALUES (:seq, :period_id, :vehicle_id, :k,"
            " :global_cost, :individual_cost, :compliance, :compliance_avg,"
            " :compliance_probability, :error, :charge_tokens, :created_at_us, :prev, :hash)"
        ),
        {**row, "prev": prev},
    )
    conn.execute(text("INSERT INTO ledger_chain_head VALUES (1, 4, :hash)"), {"hash": row["hash"]})


def test_0007_carries_an_existing_journal_over_and_back(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0004")
    old = _migration("0007_ledger_blocks_and_deadlines.py")
    engine = make_engine(empty_url)
    try:
        with engine.begin() as conn:
            _write_old_journal(conn, old)
            before = conn.execute(text("SELECT hash FROM ledger_chain_head")).scalar()
        command.upgrade(config, "head")
        ledger = Ledger(engine)
        ledger.setup()
        report = ledger.verify()
        assert report.clean, report.mismatches
        assert report.journal_rows == 4 and report.unsealed_rows == 4
        assert ledger.seal() is not None and ledger.verify().sealed_rows == 4
        history = [
            (e.transfer_id, e.balance_after_tokens, e.available_after_tokens)
            for e in ledger.wallet_history("h1").items
        ]
        assert history == [("t1", 100, 100), ("r1", 100, 70), ("p1", 80, 80)]
        assert ledger.top_up("h1", 5, "t2").seq == 5  # the journal goes on after seq 4
        with engine.begin() as conn:  # back to 0004: take the new row out first
            conn.execute(text("DELETE FROM ledger_transfers WHERE id = 't2'"))
            conn.execute(
                text(
                    "UPDATE ledger_accounts SET credits_posted_tokens = 100"
                    " WHERE code = 'wallet:h1'"
                )
            )
            conn.execute(
                text(
                    "UPDATE ledger_accounts SET debits_posted_tokens = 100 WHERE code = 'issuance'"
                )
            )
        command.downgrade(config, "0004")
        with engine.connect() as conn:
            after = conn.execute(text("SELECT seq, hash FROM ledger_chain_head")).one()
        assert tuple(after) == (4, before)  # the old chain recomputes to the same head
    finally:
        engine.dispose()


def test_0010_keeps_the_rows_of_no_maneuver_and_refuses_to_merge_two(empty_url: str) -> None:
    """Rows written before maneuver ids (maneuver "") keep their key and hash across 0010
    both ways; once a period holds ticks of two maneuvers, going back is refused."""
    config = alembic_config(empty_url)
    command.upgrade(config, "head")
    engine = make_engine(empty_url)
    try:
        ledger = _funded_period(engine)
        ledger.record_assessments("P", 0, 0.2, [ROW])
        ledger.record_assessments("P", 1, 0.3, [ROW])
        assert ledger.verify().clean
        command.downgrade(config, "0009")
        with engine.connect() as conn:
            keys = conn.execute(
                text("SELECT period_id, vehicle_id, k FROM ledger_assessments ORDER BY seq")
            ).all()
        assert [tuple(key) for key in keys] == [("P", "h1", 0), ("P", "h1", 1)]
        command.upgrade(config, "head")
        ledger = Ledger(engine)
        assert ledger.verify().clean  # the same hashes, recomputed with maneuver ""
        # a trip: two maneuvers number their ticks each from 0 in the same period
        ledger.record_assessments("P", 0, 0.2, [ROW], maneuver_id="m-1")
        ledger.record_assessments("P", 0, 0.2, [ROW], maneuver_id="m-2")
        assert ledger.verify().clean
        try:
            command.downgrade(config, "0009")
        except RuntimeError as exc:
            assert "several maneuvers" in str(exc)
        else:
            raise AssertionError("a downgrade merged the ticks of two maneuvers")
    finally:
        engine.dispose()


def test_0011_keeps_maneuvers_in_their_period_and_refuses_to_drop_drivers_trips(
    empty_url: str,
) -> None:
    """Maneuvers before 0011 assess in their period (no trips); once one assesses its
    drivers in their own trips, going back is refused (it would forget where each was
    charged)."""
    config = alembic_config(empty_url)
    command.upgrade(config, "0010")
    engine = make_engine(empty_url)
    insert_vehicle = text(
        "INSERT INTO sp_vehicles (vehicle_id, station_type, proclivity, credential_expires_at_us,"
        " created_at_us) VALUES ('C', 'CAV', 1.0, 0, 0)"
    )
    insert_maneuver = text(
        "INSERT INTO sp_maneuvers (maneuver_id, cav_id, obstacle_id, period_id,"
        " participants_json, config_json, phase, next_k, version, snapshot_json,"
        " created_at_us, updated_at_us) VALUES (:id, 'C', 'U', 'P', '[\"C\",\"U\"]', '{}',"
        " 'requested', 0, 0, '{}', 0, 0)"
    )
    try:
        with engine.begin() as conn:
            conn.execute(insert_vehicle)
            conn.execute(insert_maneuver, {"id": "m-old"})
            conn.execute(text("INSERT INTO sp_maneuver_participants VALUES ('C', 'm-old')"))
        command.upgrade(config, "head")
        with engine.connect() as conn:
            old = conn.execute(text("SELECT trips_json FROM sp_maneuvers")).scalar()
            where = conn.execute(text("SELECT period_id FROM sp_maneuver_participants")).scalar()
        assert old is None and where is None  # assessed in its period, as before
        command.downgrade(config, "0010")
        command.upgrade(config, "head")
        with engine.begin() as conn:
            conn.execute(insert_maneuver, {"id": "m-trips"})
            trips = "UPDATE sp_maneuvers SET period_id = NULL, trips_json = :trips WHERE"
            conn.execute(text(trips + " maneuver_id = 'm-trips'"), {"trips": '{"h": "trip-h"}'})
        try:
            command.downgrade(config, "0010")
        except RuntimeError as exc:
            assert "own trips" in str(exc)
        else:
            raise AssertionError("a downgrade forgot the trips drivers were charged in")
        with engine.connect() as conn:  # nothing was dropped on the way
            kept = conn.execute(
                text("SELECT trips_json FROM sp_maneuvers WHERE maneuver_id = 'm-trips'")
            ).scalar()
            column = conn.execute(text("SELECT period_id FROM sp_maneuver_participants")).all()
        assert kept == '{"h": "trip-h"}' and column
    finally:
        engine.dispose()


def test_0012_drops_the_tick_rows_key_to_periods_and_back(empty_url: str) -> None:
    """0012 drops ``ledger_assessments``' foreign key (and, on PostgreSQL, installs v3's
    ``ledger_record_tick``); the rows, their hashes and verify() hold both ways."""
    config = alembic_config(empty_url)
    command.upgrade(config, "0011")
    engine = make_engine(empty_url)

    def keys() -> list[str]:
        engine.dispose()  # SQLite: a connection from before the migration reads a stale list
        with engine.connect() as conn:
            found = inspect(conn).get_foreign_keys("ledger_assessments")
        return [key["referred_table"] for key in found]

    def version() -> int | None:
        if engine.dialect.name != "postgresql":
            return None
        with engine.connect() as conn:
            if conn.execute(text("SELECT to_regprocedure('ledger_functions_version()')")).scalar():
                return int(conn.execute(text("SELECT ledger_functions_version()")).scalar_one())
        return 0

    try:
        ledger = _funded_period(engine)
        ledger.record_assessments("P", 0, 0.2, [ROW], maneuver_id="m-1")
        assert keys() == ["ledger_periods"]
        command.upgrade(config, "0012")
        assert keys() == [] and version() in (None, 3)
        ledger = Ledger(engine)
        ledger.record_assessments("P", 1, 0.3, [ROW], maneuver_id="m-1")
        assert ledger.verify().clean
        command.downgrade(config, "0011")
        assert keys() == ["ledger_periods"] and version() in (None, 0)
        ledger = Ledger(engine)
        ledger.record_assessments("P", 2, 0.4, [ROW], maneuver_id="m-1")  # v2's function
        assert ledger.verify().clean
        assert [a.k for a in ledger.period_assessments("P").items] == [0, 1, 2]
    finally:
        engine.dispose()


def test_0013_adds_the_combined_transfers_function_and_back(empty_url: str) -> None:
    """0013 installs v4's ``ledger_apply_each`` on PostgreSQL (nothing on SQLite); the
    downgrade takes it away and leaves v3's set, and the journal verifies both ways."""
    config = alembic_config(empty_url)
    command.upgrade(config, "0012")
    engine = make_engine(empty_url)
    postgres = engine.dialect.name == "postgresql"

    def installed() -> tuple[int, bool, str] | None:
        if not postgres:
            return None
        with engine.connect() as conn:
            version = int(conn.execute(text("SELECT ledger_functions_version()")).scalar_one())
            each = conn.execute(text("SELECT to_regproc('ledger_apply_each')")).scalar()
            language = conn.execute(
                text(
                    "SELECT l.lanname FROM pg_proc p JOIN pg_language l ON l.oid = p.prolang"
                    " WHERE p.oid = to_regproc('ledger_store_pair')"
                )
            ).scalar()
        return version, each is not None, language

    try:
        assert installed() in (None, (3, False, "sql"))
        command.upgrade(config, "0013")
        assert installed() in (None, (4, True, "plpgsql"))
        ledger = _funded_period(engine)
        assert ledger.verify().clean
        command.downgrade(config, "0012")
        assert installed() in (None, (3, False, "sql"))  # v1's account writers again
        Ledger(engine).top_up("h1", 5, transfer_id="t-2")  # v3's set still writes
        assert Ledger(engine).verify().clean
    finally:
        engine.dispose()


def test_0014_drops_the_journal_and_toll_keys_and_back(empty_url: str) -> None:
    """0014 drops the foreign keys of transfers, tolls and deadlines; a period opened,
    ticked and closed on either side verifies, and the downgrade puts every key back."""
    config = alembic_config(empty_url)
    command.upgrade(config, "0013")
    engine = make_engine(empty_url)
    tables = ("ledger_transfers", "ledger_period_tolls", "ledger_pending_timeouts")

    def keys() -> dict[str, list[str]]:
        engine.dispose()  # SQLite: a connection from before the migration reads a stale list
        inspector = inspect(engine)
        return {
            t: sorted(k["constrained_columns"][0] for k in inspector.get_foreign_keys(t))
            for t in tables
        }

    before = {
        "ledger_transfers": ["credit_account_id", "debit_account_id", "pending_id"],
        "ledger_period_tolls": ["account_id", "pending_transfer_id", "period_id"],
        "ledger_pending_timeouts": ["pending_id"],
    }
    try:
        ledger = _funded_period(engine)
        assert keys() == before
        command.upgrade(config, "0014")
        assert keys() == dict.fromkeys(tables, [])
        ledger = Ledger(engine)
        ledger.record_assessments("P", 1, 0.3, [ROW])
        ledger.close_period("P")
        ledger.top_up("h1", 5, transfer_id="t-2")
        ledger.create_pending("q-1", "wallet:h1", "pool", 3, timeout_s=60.0)
        assert ledger.verify().clean
        command.downgrade(config, "0013")  # every row still names what it refers to
        assert keys() == before
        ledger = Ledger(engine)
        ledger.void_pending("q-2", "q-1")
        ledger.open_period("P2", {"h1": 10})
        assert ledger.verify().clean
    finally:
        engine.dispose()


def test_0015_lets_a_latest_report_be_replaced_in_place_and_back(empty_url: str) -> None:
    """0015 drops the index on ``sp_reports.received_at_us`` and, on PostgreSQL, leaves room
    on its pages (fillfactor 70); the downgrade restores both."""
    config = alembic_config(empty_url)
    command.upgrade(config, "0014")
    engine = make_engine(empty_url)
    postgres = engine.dialect.name == "postgresql"

    def state() -> tuple[list[str], Any]:
        engine.dispose()
        indexes = sorted(i["name"] for i in inspect(engine).get_indexes("sp_reports"))
        if not postgres:
            return indexes, None
        with engine.connect() as conn:
            query = "SELECT reloptions FROM pg_class WHERE oid = 'sp_reports'::regclass"
            options = conn.execute(text(query)).scalar()
        return indexes, options

    try:
        assert state() == (["ix_sp_reports_received_at_us"], None)
        command.upgrade(config, "0015")
        assert state() == ([], ["fillfactor=70"] if postgres else None)
        command.downgrade(config, "0014")
        assert state() == (["ix_sp_reports_received_at_us"], None)
    finally:
        engine.dispose()


def test_0016_adds_roadside_units_fleets_standing_and_committed_deadlines_and_back(
    empty_url: str,
) -> None:
    """0016: a period opened after it carries its deadline in its commits (a deadline
    moved in the periods table is a finding); a roadside unit registers; the downgrade
    refuses while one is registered, and then goes back with the journal verifying."""
    config = alembic_config(empty_url)
    command.upgrade(config, "0015")
    engine = make_engine(empty_url)
    try:
        ledger = _funded_period(engine)  # period P, opened under 0015
        command.upgrade(config, "0016")
        ledger = Ledger(engine)
        ledger.setup()
        ledger.open_period("Q", {"h1": 20})
        with engine.connect() as conn:
            commits = dict(
                conn.execute(
                    text(
                        "SELECT period_id, expires_at_us FROM ledger_transfers"
                        " WHERE kind = 'pending'"
                    )
                ).all()
            )
            deadline = conn.execute(
                text("SELECT expires_at_us FROM ledger_periods WHERE id = 'Q'")
            ).scalar_one()
        assert commits["Q"] == deadline
        assert ledger.verify().clean
        with engine.begin() as conn:  # a deadline moved a year later, in the table alone
            conn.execute(
                text(
                    "UPDATE ledger_periods SET expires_at_us = expires_at_us + 31536000000000"
                    " WHERE id = 'Q'"
                )
            )
        moved = ledger.verify()
        assert not moved.clean
        assert "is not the one its toll committed to" in moved.mismatches[0]
        with engine.begin() as conn:
            conn.execute(
                text("UPDATE ledger_periods SET expires_at_us = :d WHERE id = 'Q'"), {"d": deadline}
            )
            conn.execute(
                text(
                    "INSERT INTO sp_vehicles (vehicle_id, station_type, proclivity,"
                    " credential_expires_at_us, created_at_us, position_x_m, position_y_m,"
                    " sensor_range_m) VALUES ('rsu-1', 'RSU', 1.0, 0, 0, 500.0, -6.0, 300.0)"
                )
            )
        try:
            command.downgrade(config, "0015")
            raise AssertionError("the downgrade went through with a roadside unit registered")
        except RuntimeError as exc:
            assert "roadside units are registered" in str(exc)
        with engine.begin() as conn:
            conn.execute(text("DELETE FROM sp_vehicles WHERE vehicle_id = 'rsu-1'"))
        command.downgrade(config, "0015")
        assert Ledger(engine).verify().clean
        Ledger(engine).open_period("R", {"h1": 5})  # the functions of 0015 still write
        assert Ledger(engine).verify().clean
    finally:
        engine.dispose()
