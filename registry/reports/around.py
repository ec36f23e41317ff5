"""What ticks read of the reports: for each tick, the latest reports near its C and U and
of its listed vehicles, their history and what was observed of them in its window.

The ticks of one instant are read together (``read``): on PostgreSQL one statement for all
of them (``PG_AROUND``, one snapshot, one round trip), on SQLite one read transaction of
three queries a tick (``read_around``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Engine, select

from db import direct, transactions
from db.engine import is_sqlite
from registry.reports.models import ObservationRow, ReportHistoryRow, ReportRow
from registry.reports.records import Observation, ObservationRecord, StateReport

OBSERVED = ("x_m", "y_m", "speed_mps", "sigma_position_m", "sigma_speed_mps")


@dataclass(frozen=True)
class Near:
    """What one tick reads: the vehicles within [x_C - rear_m, x_U + front_m] of C's and
    U's latest reports and ``also`` wherever they are, with their history and the
    observations of them in [start_s, end_s]."""

    cav_id: str
    obstacle_id: str
    rear_m: float
    front_m: float
    also: Sequence[str]
    start_s: float
    end_s: float


@dataclass(frozen=True)
class Around:
    """A tick's reads: latest reports by vehicle, and each one's history and what was
    observed of it in the measurement window."""

    latest: dict[str, StateReport]
    history: dict[str, list[StateReport]]
    observations: dict[str, list[ObservationRecord]]


PG_AROUND = f"""
WITH q AS (
    SELECT * FROM unnest(%(cavs)b::text[], %(obstacles)b::text[], %(rears)b::float8[],
                         %(fronts)b::float8[], %(starts)b::float8[], %(ends)b::float8[])
        WITH ORDINALITY AS q(cav, obstacle, rear, front, start_s, end_s, n)
),
listed AS (
    SELECT * FROM unnest(%(listed_n)b::int8[], %(listed)b::text[]) AS l(n, vehicle_id)
),
near AS (
    SELECT q.n, q.start_s, q.end_s, r.vehicle_id, r.generation_time_s, r.x_m, r.y_m,
           r.heading_rad, r.speed_mps, r.accel_mps2
    FROM q CROSS JOIN LATERAL (
        SELECT * FROM {ReportRow.__tablename__} r
        WHERE r.vehicle_id IN (SELECT l.vehicle_id FROM listed l WHERE l.n = q.n)
           OR r.x_m BETWEEN (SELECT x_m FROM {ReportRow.__tablename__}
                             WHERE vehicle_id = q.cav) - q.rear
                        AND (SELECT x_m FROM {ReportRow.__tablename__}
                             WHERE vehicle_id = q.obstacle) + q.front
    ) r
)
SELECT 0, n, vehicle_id, NULL::text, generation_time_s, x_m, y_m, heading_rad, speed_mps,
       accel_mps2, NULL::float8, NULL::float8
FROM near
UNION ALL
SELECT 1, near.n, h.vehicle_id, NULL, h.generation_time_s, h.x_m, h.y_m, h.heading_rad,
       h.speed_mps, h.accel_mps2, NULL, NULL
FROM near JOIN {ReportHistoryRow.__tablename__} h ON h.vehicle_id = near.vehicle_id
  AND h.generation_time_s >= near.start_s AND h.generation_time_s <= near.end_s
UNION ALL
SELECT 2, near.n, o.observed_id, o.observer_id, o.generation_time_s, o.x_m, o.y_m, NULL,
       o.speed_mps, NULL, o.sigma_position_m, o.sigma_speed_mps
FROM near JOIN {ObservationRow.__tablename__} o ON o.observed_id = near.vehicle_id
  AND o.generation_time_s >= near.start_s AND o.generation_time_s <= near.end_s
ORDER BY 1, 2, 3, 5
"""
"""``read`` on PostgreSQL in one statement (one snapshot) for every tick of an instant:
the latest reports near each tick's C and U (and its listed vehicles), then their history,
then what was observed of them, each part ordered by tick, vehicle and time. A row: part,
tick (1, 2, ...), vehicle (observed), observer, time, the state."""


def read(engine: Engine, queries: Sequence[Near]) -> list[Around]:
    """Each query's ``Around``, in the order asked, in one read."""
    if not queries:
        return []
    if not is_sqlite(engine):  # one statement, one round trip
        listed = [(n, v) for n, q in enumerate(queries, 1) for v in _listed(q)]
        params = {
            "cavs": [q.cav_id for q in queries],
            "obstacles": [q.obstacle_id for q in queries],
            "rears": [q.rear_m for q in queries],
            "fronts": [q.front_m for q in queries],
            "starts": [q.start_s for q in queries],
            "ends": [q.end_s for q in queries],
            "listed_n": [n for n, _ in listed],
            "listed": [v for _, v in listed],
        }
        return _around_of(direct.read(engine, PG_AROUND, params), len(queries))
    return transactions.read(engine, lambda conn: [read_around(conn, q) for q in queries])


def _listed(query: Near) -> list[str]:
    """The vehicles a tick reads wherever they are: C, U and its listed ones."""
    return list(dict.fromkeys([query.cav_id, query.obstacle_id, *query.also]))


def read_around(conn: Connection, q: Near) -> Around:
    """One tick's ``Around`` as three queries in the caller's transaction (SQLite's)."""
    latest = _near(conn, q.cav_id, q.obstacle_id, q.rear_m, q.front_m, q.also)
    ids = sorted(latest)
    return Around(
        latest, between(conn, ids, q.start_s, q.end_s), observed(conn, ids, q.start_s, q.end_s)
    )


def _around_of(rows: list[tuple[Any, ...]], count: int) -> list[Around]:
    found = [Around({}, {}, {}) for _ in range(count)]
    for part, n, vehicle_id, observer_id, t, x, y, heading, speed, accel, sx, sv in rows:
        around = found[n - 1]
        if part == 0:
            around.latest[vehicle_id] = StateReport(vehicle_id, t, x, y, heading, speed, accel)
        elif part == 1:
            report = StateReport(vehicle_id, t, x, y, heading, speed, accel)
            around.history.setdefault(vehicle_id, []).append(report)
        else:
            seen = Observation(vehicle_id, x, y, speed, sx, sv)
            record = ObservationRecord(observer_id, t, seen)
            around.observations.setdefault(vehicle_id, []).append(record)
    return found


def report_of(row: Any) -> StateReport:
    return StateReport(
        row.vehicle_id,
        row.generation_time_s,
        row.x_m,
        row.y_m,
        row.heading_rad,
        row.speed_mps,
        row.accel_mps2,
    )


def _near(
    conn: Connection,
    cav_id: str,
    obstacle_id: str,
    rear_m: float,
    front_m: float,
    also: Sequence[str],
) -> dict[str, StateReport]:
    def x_of(vehicle_id: str) -> Any:
        return (select(ReportRow.x_m).where(ReportRow.vehicle_id == vehicle_id)).scalar_subquery()

    query = select(ReportRow).where(
        ReportRow.vehicle_id.in_([cav_id, obstacle_id, *also])
        | ReportRow.x_m.between(x_of(cav_id) - rear_m, x_of(obstacle_id) + front_m)
    )
    return {r.vehicle_id: report_of(r) for r in conn.execute(query)}


def between(
    conn: Connection, vehicle_ids: Sequence[str], start_s: float, end_s: float
) -> dict[str, list[StateReport]]:
    """The listed vehicles' history in [start_s, end_s], by vehicle, oldest first."""
    query = (
        select(ReportHistoryRow)
        .where(
            ReportHistoryRow.vehicle_id.in_(vehicle_ids),
            ReportHistoryRow.generation_time_s >= start_s,
            ReportHistoryRow.generation_time_s <= end_s,
        )
        .order_by(ReportHistoryRow.vehicle_id, ReportHistoryRow.generation_time_s)
    )
    found: dict[str, list[StateReport]] = {}
    for r in conn.execute(query):
        found.setdefault(r.vehicle_id, []).append(report_of(r))
    return found


def observed(
    conn: Connection, observed_ids: Sequence[str], start_s: float, end_s: float
) -> dict[str, list[ObservationRecord]]:
    """What was observed of the listed vehicles in [start_s, end_s], by observed id."""
    query = (
        select(ObservationRow)
        .where(
            ObservationRow.observed_id.in_(observed_ids),
            ObservationRow.generation_time_s >= start_s,
            ObservationRow.generation_time_s <= end_s,
        )
        .order_by(ObservationRow.observed_id, ObservationRow.generation_time_s)
    )
    found: dict[str, list[ObservationRecord]] = {}
    for r in conn.execute(query):
        seen = Observation(r.observed_id, *(getattr(r, name) for name in OBSERVED))
        found.setdefault(r.observed_id, []).append(
            ObservationRecord(r.observer_id, r.generation_time_s, seen)
        )
    return found
