"""Each region's C(k) history: read as an instant finds it, appended in the unit of work
of the tick that closes an instant, paged for the routes."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import Connection, Engine, insert, select

from db import transactions
from db.unit import Part, Rows
from registry.regions.models import RegionCostRow, RegionMeasureRow
from registry.regions.records import Measure, Mover, RegionCost, Standing, instant_us

MAX_PAGE_SIZE = 1_000


def _cost(row: Any) -> RegionCost:
    movers = [Mover(str(a), str(m), float(c)) for a, m, c in json.loads(row.movers_json)]
    return RegionCost(
        row.region_id,
        row.seq,
        row.time_s,
        row.cost_before,
        row.cost_after,
        movers,
        row.closed_by,
    )


def _measure(row: Any) -> Measure:
    measured = {str(a): float(m) for a, m in json.loads(row.measured_json)}
    return Measure(row.region_id, row.time_s, row.maneuver_id, measured)


_COLUMNS = (
    ("region_id", "text"),
    ("instant_us", "int8"),
    ("seq", "int4"),
    ("time_s", "float8"),
    ("cost_before", "float8"),
    ("cost_after", "float8"),
    ("movers_json", "text"),
    ("closed_by", "text"),
)


def _cost_rows(rows: Sequence[dict[str, Any]]) -> Rows:
    """The rows as one INSERT of arrays (``db.unit.Rows``: PostgreSQL's one statement)."""
    names = ", ".join(name for name, _ in _COLUMNS)
    arrays = ", ".join(f"%(r_{name})b::{kind}[]" for name, kind in _COLUMNS)
    sql = (
        f"INSERT INTO {RegionCostRow.__tablename__} ({names}, created_at_us) "
        f"SELECT r.*, %(r_now)s::int8 FROM unnest({arrays}) AS r({names})"
    )
    params: dict[str, Any] = {f"r_{name}": [row[name] for row in rows] for name, _ in _COLUMNS}
    params["r_now"] = rows[0]["created_at_us"] if rows else 0
    return Rows(sql, params)


class RegionStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    def standings(self, region_ids: Sequence[str], time_s: float) -> dict[str, Standing]:
        """Each listed region as the instant ``time_s`` finds it (``Standing``), in one
        read."""
        at_us = instant_us(time_s)

        def read(conn: Connection) -> dict[str, Standing]:
            return {r: self._standing(conn, r, at_us) for r in dict.fromkeys(region_ids)}

        return transactions.read(self.engine, read) if region_ids else {}

    @staticmethod
    def _standing(conn: Connection, region_id: str, at_us: int) -> Standing:
        rows = RegionCostRow
        before = conn.execute(
            select(rows)
            .where(rows.region_id == region_id, rows.instant_us < at_us)
            .order_by(rows.instant_us.desc())
            .limit(1)
        ).first()
        later = conn.execute(
            select(rows)
            .where(rows.region_id == region_id, rows.instant_us >= at_us)
            .order_by(rows.instant_us)
            .limit(1)
        ).first()
        if later is not None:
            at = _cost(later) if later.instant_us == at_us else None
            return Standing(region_id, None if before is None else _cost(before), True, at)
        measures = RegionMeasureRow
        query = (
            select(measures)
            .where(measures.region_id == region_id, measures.instant_us < at_us)
            .order_by(measures.instant_us, measures.maneuver_id)
        )
        if before is not None:
            query = query.where(measures.instant_us > before.instant_us)
        pending = [_measure(row) for row in conn.execute(query)]
        return Standing(region_id, None if before is None else _cost(before), False, None, pending)

    def appending(self, costs: Sequence[RegionCost], measures: Sequence[Measure]) -> Part[None]:
        """The rows of closed instants and the stepped measurements of a tick, as the part
        its save carries (``db.unit``): they commit with the ticks or not at all, and a
        second closer of one instant (or of a region's next row) is refused by the key."""
        now = int(self._clock() * 1_000_000)
        cost_rows = [
            {
                "region_id": c.region_id,
                "instant_us": instant_us(c.time_s),
                "seq": c.seq,
                "time_s": c.time_s,
                "cost_before": c.cost_before,
                "cost_after": c.cost_after,
                "movers_json": json.dumps(
                    [[m.agent_id, m.maneuver_id, m.compliance] for m in c.movers],
                    allow_nan=False,
                ),
                "closed_by": c.closed_by,
                "created_at_us": now,
            }
            for c in costs
        ]
        measure_rows = [
            {
                "region_id": m.region_id,
                "instant_us": instant_us(m.time_s),
                "maneuver_id": m.maneuver_id,
                "time_s": m.time_s,
                "measured_json": json.dumps([[a, v] for a, v in m.measured.items()]),
                "created_at_us": now,
            }
            for m in measures
        ]

        def run(conn: Connection | None) -> None:
            assert conn is not None, "a region's rows are written in the ticks' transaction"
            if cost_rows:
                conn.execute(insert(RegionCostRow), cost_rows)
            if measure_rows:
                conn.execute(insert(RegionMeasureRow), measure_rows)

        return Part(run, rows=None if measure_rows else _cost_rows(cost_rows))

    def page(self, region_id: str, after: int = 0, limit: int = 100) -> list[RegionCost]:
        """The region's closed instants after row ``after`` (``seq``), in order."""
        limit = max(1, min(limit, MAX_PAGE_SIZE))

        def read(conn: Connection) -> list[RegionCost]:
            rows = conn.execute(
                select(RegionCostRow)
                .where(RegionCostRow.region_id == region_id, RegionCostRow.seq > after)
                .order_by(RegionCostRow.seq)
                .limit(limit)
            )
            return [_cost(row) for row in rows]

        return transactions.read(self.engine, read)

    def latest(self, region_ids: Sequence[str]) -> dict[str, RegionCost]:
        """Each listed region's last closed instant (a region with none is left out)."""

        def read(conn: Connection) -> dict[str, RegionCost]:
            found: dict[str, RegionCost] = {}
            for region_id in region_ids:
                row = conn.execute(
                    select(RegionCostRow)
                    .where(RegionCostRow.region_id == region_id)
                    .order_by(RegionCostRow.seq.desc())
                    .limit(1)
                ).first()
                if row is not None:
                    found[region_id] = _cost(row)
            return found

        return transactions.read(self.engine, read) if region_ids else {}
