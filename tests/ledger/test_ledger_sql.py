"""The ledger's PostgreSQL functions: the live set (``ledger/sql/``, what
``Ledger.setup()`` installs) is what the migrations' history makes of a database."""

from __future__ import annotations

import re

from sqlalchemy import create_engine, text

from db.schema import upgrade_to_head
from ledger import functions
from ledger.service import create_ledger
from tests.databases import postgres_schema

DEFINITIONS = text(
    "SELECT p.oid::regprocedure::text, pg_get_functiondef(p.oid) FROM pg_proc p"
    " WHERE p.proname LIKE 'ledger\\_%' AND p.pronamespace = current_schema()::regnamespace"
)


OVERLOADS = {"ledger_assessment_hash", "ledger_insert_transfer_rows"}
"""Defined for two signatures each: the hash of an assessment of no maneuver and of one;
journal rows without a deadline and with one (a period's commits)."""


def _definitions(url: str) -> dict[str, str]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            schema = conn.execute(text("SELECT current_schema()")).scalar_one()
            rows = conn.execute(DEFINITIONS).all()
    finally:
        engine.dispose()
    found: dict[str, str] = {}
    for signature, definition in rows:
        found[signature.replace(f"{schema}.", "")] = definition.replace(f"{schema}.", "")
    return found


def test_the_live_set_is_what_the_migrations_make() -> None:
    with postgres_schema() as migrated, postgres_schema() as live:
        upgrade_to_head(migrated)
        create_ledger(live).engine.dispose()
        history, current = _definitions(migrated), _definitions(live)
    assert sorted(current) == sorted(history)
    differing = [name for name in history if history[name] != current[name]]
    assert differing == [], differing


def test_each_signature_has_one_live_definition() -> None:
    names = re.findall(r"^CREATE OR REPLACE FUNCTION (\w+)\(", functions.functions_sql(), re.M)
    overloads = {name for name in names if names.count(name) > 1}
    assert overloads == OVERLOADS and len(names) == len(set(names)) + len(OVERLOADS)
    version = re.search(
        r"ledger_functions_version\(\).*?SELECT (\d+)", functions.functions_sql(), re.S
    )
    assert version is not None and int(version.group(1)) == functions.FUNCTIONS_VERSION
