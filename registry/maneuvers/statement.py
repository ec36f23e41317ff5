"""The save of an instant's ticks on PostgreSQL as one statement: the version-checked
update of every maneuver and the row of each tick whose update held (``PG_SAVE_TICKS``),
carrying another store's part of them as one call for the ticks saved
(``PG_SAVE_TICKS_CARRYING``, ``db.unit.Call``: the ledger's assessments of them). One
statement commits whole or not at all, in one round trip, however many ticks it saves; a
maneuver another writer moved on is left out of it alone. The columns go as arrays in the
binary format (``%(name)b``): in the text format every quote of a snapshot's JSON is
escaped in Python, which cost a tick more than the rest of its save.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Engine
from sqlalchemy.exc import DBAPIError

from db import direct
from db.errors import ConflictingUpdate
from db.unit import Call, Rows
from registry.maneuvers.models import ManeuverRow, ManeuverTickRow

_INPUT = """input AS (
    SELECT * FROM unnest(%(ids)b::text[], %(versions)b::int[], %(phases)b::text[],
                         %(next_ks)b::int[], %(snapshots)b::text[], %(participants)b::text[],
                         %(set_trips)b::bool[], %(trips)b::text[], %(ks)b::int[],
                         %(times)b::float8[], %(tick_phases)b::text[], %(lateral)b::bool[],
                         %(records)b::text[])
        AS i(id, version, phase, next_k, snapshot, participants, set_trips, trips, k, time_s,
             tick_phase, lateral_go, record)
)"""
_MOVED = f"""moved AS (
    UPDATE {ManeuverRow.__tablename__} m
    SET phase = i.phase, next_k = i.next_k, version = i.version + 1,
        snapshot_json = i.snapshot, updated_at_us = %(now)s,
        participants_json = coalesce(i.participants, m.participants_json),
        trips_json = CASE WHEN i.set_trips THEN i.trips ELSE m.trips_json END
    FROM input i
    WHERE m.maneuver_id = i.id AND m.version = i.version
    RETURNING m.maneuver_id
)"""
_SAVED = f"""saved AS (
    INSERT INTO {ManeuverTickRow.__tablename__}
        (maneuver_id, k, time_s, phase, lateral_go, record_json, created_at_us)
    SELECT i.id, i.k, i.time_s, i.tick_phase, i.lateral_go, i.record, %(now)s
    FROM input i JOIN moved ON moved.maneuver_id = i.id
    RETURNING maneuver_id
)"""
PG_SAVE_TICKS = f"WITH {_INPUT},\n{_MOVED},\n{_SAVED}\nSELECT maneuver_id FROM saved"
"""``ManeuverStore.save_ticks`` on PostgreSQL in one statement when nobody joined any
S(t): each maneuver's version-checked update and its tick's row, both or neither (the
ids back: the maneuvers saved; one missing was moved on by another writer)."""
PG_SAVE_TICKS_CARRYING = (
    f"WITH {_INPUT},\n{_MOVED},\n{_SAVED},\n"
    "carried AS (SELECT count(*) AS n FROM {call})\n"
    "SELECT saved.maneuver_id FROM saved, carried"
)
"""``PG_SAVE_TICKS`` carrying another store's part of the ticks (``db.unit.Call``, with
``{call}`` to fill in: the ledger's assessments) as one call for the ticks saved: still
one statement, so each tick and its assessment commit together or not at all, and a tick
refused by its version takes none."""
SAVED_IDS = "ARRAY(SELECT maneuver_id FROM saved)"


def save_ticks(
    engine: Engine, params: dict[str, Any], call: Call | None, rows: Rows | None = None
) -> set[str]:
    """The ticks saved (and ``call`` made for them, and ``rows`` written beside them: the
    regions' C(k) rows): the ids of their maneuvers (one not among them was moved on by
    another writer); a failure of the call is its store's error, a key ``rows`` violates
    a ``ConflictingUpdate`` of them all."""
    sql = PG_SAVE_TICKS
    if call is not None:
        sql = PG_SAVE_TICKS_CARRYING.format(call=call.sql.format(saved=SAVED_IDS))
        params = {**params, **call.params}
    if rows is not None:  # one more data-modifying WITH clause, run whether read or not
        sql = sql.replace(f"{_SAVED}", f"{_SAVED},\nbeside AS ({rows.sql})", 1)
        params = {**params, **rows.params}
    try:
        return {row[0] for row in direct.write(engine, sql, params, refused=ConflictingUpdate)}
    except DBAPIError as exc:
        translated = None if call is None else call.translate(exc)
        if translated is None:
            raise
        raise translated from None
