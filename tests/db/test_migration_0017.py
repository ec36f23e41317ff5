"""0017 adds the drivers' learned models and their evidence, and goes back."""

from __future__ import annotations

from alembic import command
from sqlalchemy import inspect

from db.engine import make_engine
from registry import Learned, Registry
from tests.db.test_migrations import alembic_config

TABLES = {"sp_driver_models", "sp_driver_evidence"}


def test_0017_adds_the_learned_models_and_back(empty_url: str) -> None:
    config = alembic_config(empty_url)
    command.upgrade(config, "0016")
    engine = make_engine(empty_url)
    try:
        assert not TABLES & set(inspect(engine).get_table_names())
        command.upgrade(config, "0017")
        engine.dispose()
        assert TABLES <= set(inspect(engine).get_table_names())
        registry = Registry(engine)
        learned = Learned({"format": 1}, stubborn=False, maneuvers=1)
        registry.responses.learn("h1", "m1", {"ticks": 1}, lambda _: learned)
        assert registry.responses.get("h1") is not None
        command.downgrade(config, "0016")
        engine.dispose()
        assert not TABLES & set(inspect(engine).get_table_names())
        command.upgrade(config, "head")  # and up again, empty
        engine.dispose()
        assert Registry(engine).responses.get("h1") is None
    finally:
        engine.dispose()
