"""A tick's save on PostgreSQL as one statement: the version-checked update of the
maneuver and its tick's row (``PG_SAVE_TICK``), carrying another store's part of the tick
as a lateral call on the saved row (``PG_SAVE_TICK_CARRYING``, ``db.unit.Call``: the
ledger's assessment of it). One statement commits whole or not at all, in one round trip.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import Engine
from sqlalchemy.exc import DBAPIError

from db import direct
from db.errors import ConflictingUpdate
from db.unit import Call
from registry.maneuvers.models import ManeuverRow, ManeuverTickRow

_MOVED = f"""moved AS (
    UPDATE {ManeuverRow.__tablename__}
    SET phase = %(phase)s, next_k = %(next_k)s, version = %(version)s + 1,
        snapshot_json = %(snapshot)s, updated_at_us = %(now)s,
        participants_json = coalesce(%(participants)s, participants_json),
        trips_json = CASE WHEN %(set_trips)s THEN %(trips)s ELSE trips_json END
    WHERE maneuver_id = %(id)s AND version = %(version)s
    RETURNING maneuver_id
)"""
_SAVED = f"""INSERT INTO {ManeuverTickRow.__tablename__}
    (maneuver_id, k, time_s, phase, lateral_go, record_json, created_at_us)
SELECT maneuver_id, %(k)s, %(time_s)s, %(tick_phase)s, %(lateral_go)s, %(record)s, %(now)s
FROM moved
RETURNING k"""
PG_SAVE_TICK = f"WITH {_MOVED}\n{_SAVED}"
"""``ManeuverStore.save_tick`` on PostgreSQL in one statement when nobody joined S(t):
the version-checked update of the maneuver and its tick's row, or neither (no row
back: another writer moved the version on)."""
PG_SAVE_TICK_CARRYING = (
    f"WITH {_MOVED},\nsaved AS (\n{_SAVED}\n)\n"
    "SELECT saved.k FROM saved LEFT JOIN LATERAL {call} AS carried ON true"
)
"""``PG_SAVE_TICK`` carrying another store's part of the tick (``db.unit.Call``, with
``{call}`` to fill in: the ledger's assessment of the tick) as a lateral call on the saved
tick's row: still one statement, so the tick and its assessment commit together or not at
all, and a save refused by the version makes no call."""


def save_tick(engine: Engine, params: dict[str, Any], call: Call | None) -> bool:
    """The tick saved (and ``call`` made on its row), or nothing (False: another writer
    moved the maneuver's version on); a failure of the call is its store's error."""
    sql = PG_SAVE_TICK
    if call is not None:
        sql = PG_SAVE_TICK_CARRYING.format(call=call.sql.format(k="saved.k"))
        params = {**params, **call.params}
    try:
        return bool(direct.write(engine, sql, params, refused=ConflictingUpdate))
    except DBAPIError as exc:
        translated = None if call is None else call.translate(exc)
        if translated is None:
            raise
        raise translated from None
