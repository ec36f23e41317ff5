"""0018 adds ``ledger_record_ticks`` on PostgreSQL (a tick's assessment in all its periods
in one call, the one a tick's save makes on its row), and goes back; nothing on SQLite."""

from __future__ import annotations

from alembic import command
from sqlalchemy import Engine, text

from db.engine import make_engine
from ledger.accounts import insert_system_rows
from ledger.schemas import AssessmentRow
from ledger.service import Ledger
from tests.db.test_migrations import alembic_config

ROW = AssessmentRow("h1", 0.1, 0.5, 0.6, 0.7, 1.0)


def installed(engine: Engine) -> tuple[int, bool] | None:
    """The functions' version and whether ``ledger_record_ticks`` is there (None: SQLite)."""
    if engine.dialect.name != "postgresql":
        return None
    with engine.connect() as conn:
        version = int(conn.execute(text("SELECT ledger_functions_version()")).scalar_one())
        ticks = conn.execute(text("SELECT to_regproc('ledger_record_ticks')")).scalar()
    return version, ticks is not None


def test_0018_adds_the_one_call_tick_and_back(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0017")
    engine = make_engine(empty_url)
    try:
        assert installed(engine) in (None, (5, False))
        command.upgrade(config, "0018")
        assert installed(engine) in (None, (6, True))
        with engine.begin() as conn:  # setup() without its functions: the migrations' alone
            insert_system_rows(conn)
        ledger = Ledger(engine)
        ledger.create_wallet("h1")
        ledger.top_up("h1", 100, transfer_id="t-1")
        ledger.open_period("P", {"h1": 50})
        ledger.open_period("Q", {"h1": 20})
        ledger.close_period("Q")
        found = ledger.record_ticks(0, 0.2, {"P": [ROW], "Q": [ROW]}, maneuver_id="m-1")
        assert found["Q"] is None and found["P"] is not None
        again = ledger.record_ticks(0, 0.2, {"P": [ROW]}, maneuver_id="m-1")  # a replay
        assert again == {"P": found["P"]}
        assert [a.k for a in ledger.period_assessments("P").items] == [0]
        assert ledger.verify().clean
        command.downgrade(config, "0017")
        assert installed(engine) in (None, (5, False))
        command.upgrade(config, "0018")
        assert installed(engine) in (None, (6, True))
    finally:
        engine.dispose()
