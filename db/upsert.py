"""INSERT ... ON CONFLICT on both backends."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Connection
from sqlalchemy.dialects import postgresql, sqlite


def insert_or(conn: Connection, table: Any) -> Any:
    """An INSERT of the connection's dialect, with ``on_conflict_do_update/nothing``."""
    if conn.dialect.name == "postgresql":
        return postgresql.insert(table)
    return sqlite.insert(table)
