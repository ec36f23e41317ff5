"""Alembic environment for the ledger schema.

Where the database is, in order of precedence:

1. a connection a caller put in ``config.attributes["connection"]`` (tests,
   or an application that runs its migrations at start-up);
2. ``sqlalchemy.url`` set on the config by a caller (``Config.set_main_option``);
3. the ``DATABASE_URL`` environment variable.

The target metadata is ``db.base.Base.metadata``, which holds the ledger's tables and the
registry's: both are imported here explicitly.
"""

from __future__ import annotations

import os
from logging.config import fileConfig

from alembic import context
from sqlalchemy import Connection

import ledger.models
import registry.config.models
import registry.maneuvers.models
import registry.reports.models
import registry.vehicles.models
from db.base import Base
from db.engine import make_engine

MODEL_MODULES = (
    ledger.models,
    registry.vehicles.models,
    registry.reports.models,
    registry.maneuvers.models,
    registry.config.models,
)
"""Every module whose tables the migrations manage."""

config = context.config
if config.config_file_name is not None and config.attributes.get("configure_logger", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)

target_metadata = Base.metadata


def database_url() -> str:
    url = config.get_main_option("sqlalchemy.url") or os.environ.get("DATABASE_URL")
    if not url:
        raise SystemExit("set DATABASE_URL (e.g. sqlite:///ledger.sqlite3) to run migrations")
    return url


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_offline() -> None:
    context.configure(
        url=database_url(),
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        return
    engine = make_engine(database_url())
    try:
        with engine.connect() as connection:
            sqlite = connection.dialect.name == "sqlite"
            if sqlite:
                # SQLite rebuilds an altered table (copy, drop, rename): with rows that
                # reference it, its foreign keys must be off meanwhile. The switch only
                # works outside a transaction; they are checked before the commit.
                connection.connection.dbapi_connection.execute("PRAGMA foreign_keys = OFF")  # type: ignore[union-attr]
            _configure(connection)
            if sqlite:
                broken = connection.exec_driver_sql("PRAGMA foreign_key_check").all()
                if broken:
                    raise RuntimeError(f"the migration broke foreign keys: {broken[:5]}")
            connection.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
