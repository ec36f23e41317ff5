"""The engine's per-connection settings: PostgreSQL's, and SQLite's durability."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from sqlalchemy import Engine, text

from app.main import create_app
from db.engine import make_engine
from db.errors import InvalidInput
from tests.app.conftest import make_settings


def test_postgresql_connections_compile_no_plan(engine: Engine) -> None:
    """JIT off: a plan the planner overestimates is run, not compiled first."""
    if engine.dialect.name != "postgresql":
        pytest.skip("a PostgreSQL setting")
    with engine.connect() as conn:
        assert conn.execute(text("SHOW jit")).scalar() == "off"


@pytest.mark.parametrize(("chosen", "pragma"), [(None, 2), ("FULL", 2), ("NORMAL", 1)])
def test_sqlite_syncs_every_commit_unless_told_the_database_is_scratch(
    tmp_path: Path, chosen: str | None, pragma: int
) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite3'}"
    engine = make_engine(url) if chosen is None else make_engine(url, sqlite_synchronous=chosen)
    with engine.connect() as conn:
        assert conn.execute(text("PRAGMA synchronous")).scalar() == pragma
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
    engine.dispose()


def test_an_unknown_sqlite_durability_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="sqlite_synchronous must be one of FULL, NORMAL"):
        make_engine(f"sqlite:///{tmp_path / 'db.sqlite3'}", sqlite_synchronous="OFF")


@pytest.mark.parametrize(("setting", "pragma"), [("full", 2), ("normal", 1)])
def test_the_service_opens_its_database_as_told(tmp_path: Path, setting: str, pragma: int) -> None:
    settings = make_settings(tmp_path / "sp.sqlite3", sqlite_synchronous=setting)
    with TestClient(create_app(settings)) as client:
        engine = client.app.state.planner.registry.engine  # type: ignore[attr-defined]
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA synchronous")).scalar() == pragma


def test_an_unknown_service_durability_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="sqlite_synchronous"):
        make_settings(tmp_path / "sp.sqlite3", sqlite_synchronous="off")
