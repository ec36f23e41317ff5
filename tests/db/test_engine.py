"""The engine's per-connection settings on PostgreSQL."""

from __future__ import annotations

import pytest
from sqlalchemy import Engine, text


def test_postgresql_connections_compile_no_plan(engine: Engine) -> None:
    """JIT off: a plan the planner overestimates is run, not compiled first."""
    if engine.dialect.name != "postgresql":
        pytest.skip("a PostgreSQL setting")
    with engine.connect() as conn:
        assert conn.execute(text("SHOW jit")).scalar() == "off"
