"""0019 adds ``ledger_record_batch`` on PostgreSQL (the ticks of one instant assessed in one
call, the one their save makes for the ticks it saved), and goes back; nothing on SQLite."""

from __future__ import annotations

from alembic import command
from sqlalchemy import Engine, text

from db.engine import make_engine
from tests.db.test_migrations import alembic_config


def installed(engine: Engine) -> tuple[int, bool] | None:
    """The functions' version and whether ``ledger_record_batch`` is there (None: SQLite)."""
    if engine.dialect.name != "postgresql":
        return None
    with engine.connect() as conn:
        version = int(conn.execute(text("SELECT ledger_functions_version()")).scalar_one())
        batch = conn.execute(text("SELECT to_regproc('ledger_record_batch')")).scalar()
    return version, batch is not None


def test_0019_adds_the_instants_one_call_and_back(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0018")
    engine = make_engine(empty_url)
    try:
        assert installed(engine) in (None, (6, False))
        command.upgrade(config, "0019")
        assert installed(engine) in (None, (7, True))
        command.downgrade(config, "0018")
        assert installed(engine) in (None, (6, False))
        command.upgrade(config, "head")
        assert installed(engine) in (None, (7, True))
    finally:
        engine.dispose()
