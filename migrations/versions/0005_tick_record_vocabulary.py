"""Stored tick records and process snapshots in one vocabulary (planner.record).

Each stored tick's record moves from the names it was written with (``compliance`` with
``local_cost``, ``mbar``, ``probability``, ``measured``, ``errors``; ``costs_in_force`` with
``local_cost``) to the tick record's: ``assessment`` with one entry per agent
(``compliance``, ``compliance_avg``, ``compliance_probability``, ``error``,
``individual_cost``) and ``costs_in_force.individual_cost``. A record written before the
records kept S(t_0)'s numbering gets an empty one; a pair member without a number of
S(t_0) is numbered -1. Snapshots move from version 1 to 2 the same way (the service reads
both). The conversion is its own here, frozen with the revision.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 10:40:00
"""

import json
from collections.abc import Callable, Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_STATE_NAMES = {
    "local_cost": "individual_cost",
    "mbar": "compliance_avg",
    "probability": "compliance_probability",
    "measured": "compliance",
    "errors": "error",
}
BATCH = 500


def _record_forward(old: dict[str, Any]) -> dict[str, Any]:
    if "assessment" in old:  # written by a newer service already
        return old
    new = dict(old)
    costs = old["costs_in_force"]
    new["costs_in_force"] = {
        "global_cost": costs["global_cost"],
        "individual_cost": costs["local_cost"],
    }
    state = new.pop("compliance")
    new["assessment"] = None
    if state is not None:
        new["assessment"] = {
            "global_cost": state["global_cost"],
            "agents": {
                v: {
                    "compliance": state["measured"].get(v, 1.0),
                    "compliance_avg": state["mbar"][v],
                    "compliance_probability": state["probability"][v],
                    "error": state["errors"].get(v, 0.0),
                    "individual_cost": state["local_cost"][v],
                }
                for v in state["mbar"]
            },
        }
    pair = old.get("pair")
    if pair is not None:
        new["pair"] = {**pair, "numbering": [-1 if n is None else n for n in pair["numbering"]]}
    new.setdefault("numbering", {})
    return new


def _record_back(new: dict[str, Any]) -> dict[str, Any]:
    if "compliance" in new:
        return new
    old = dict(new)
    costs = new["costs_in_force"]
    old["costs_in_force"] = {
        "global_cost": costs["global_cost"],
        "local_cost": costs["individual_cost"],
    }
    assessment = old.pop("assessment")
    old.pop("numbering", None)
    old["compliance"] = None
    if assessment is not None:
        agents = assessment["agents"]
        old["compliance"] = {
            "global_cost": assessment["global_cost"],
            "local_cost": {v: a["individual_cost"] for v, a in agents.items()},
            "mbar": {v: a["compliance_avg"] for v, a in agents.items()},
            "probability": {v: a["compliance_probability"] for v, a in agents.items()},
            "measured": {v: a["compliance"] for v, a in agents.items()},
            "errors": {v: a["error"] for v, a in agents.items()},
        }
    return old


def _snapshot(data: dict[str, Any], version: int) -> dict[str, Any]:
    if data.get("version") not in (1, 2) or data["version"] == version:
        return data
    names = _STATE_NAMES if version == 2 else {v: k for k, v in _STATE_NAMES.items()}
    state = {names.get(k, k): v for k, v in data["compliance"].items()}
    return {**data, "version": version, "compliance": state}


def _rewrite(
    table: str, keys: tuple[str, ...], column: str, convert: Callable[[dict[str, Any]], Any]
) -> None:
    conn = op.get_bind()
    rows = sa.table(table, *(sa.column(k) for k in keys), sa.column(column))
    where = sa.and_(*(rows.c[k] == sa.bindparam(f"b_{k}") for k in keys))
    statement = sa.update(rows).where(where).values({column: sa.bindparam("b_document")})
    found = conn.execute(sa.select(*(rows.c[k] for k in keys), rows.c[column])).all()
    for start in range(0, len(found), BATCH):
        params = [
            {
                **{f"b_{k}": getattr(row, k) for k in keys},
                "b_document": json.dumps(convert(json.loads(getattr(row, column)))),
            }
            for row in found[start : start + BATCH]
        ]
        if params:
            conn.execute(statement, params)


def upgrade() -> None:
    _rewrite("sp_maneuver_ticks", ("maneuver_id", "k"), "record_json", _record_forward)
    _rewrite("sp_maneuvers", ("maneuver_id",), "snapshot_json", lambda d: _snapshot(d, 2))


def downgrade() -> None:
    _rewrite("sp_maneuver_ticks", ("maneuver_id", "k"), "record_json", _record_back)
    _rewrite("sp_maneuvers", ("maneuver_id",), "snapshot_json", lambda d: _snapshot(d, 1))
