"""State reports: the latest of each vehicle, and the history the ticks look up.

A report whose generation time is not later than the stored one is ignored (late or
duplicated messages never move a vehicle back in time). Two SP processes may store the
same vehicle's reports at once: the latest row takes the newer report whoever writes
first, a history row written twice is kept once, and rows are written in vehicle order so
two writers lock them in the same order (no deadlock).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import Connection, Engine, bindparam, delete, select

from db import transactions
from db.upsert import insert_or
from registry.reports.models import ReportHistoryRow, ReportRow
from registry.reports.records import REPORT_HISTORY_S, StateReport

_IN_CHUNK = 500
_FIELDS = ("generation_time_s", "x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")
_PRUNE_HISTORY = delete(ReportHistoryRow).where(
    ReportHistoryRow.vehicle_id == bindparam("b_vehicle_id"),
    ReportHistoryRow.generation_time_s < bindparam("b_before_s"),
)


def _values(report: StateReport) -> dict[str, Any]:
    return {"vehicle_id": report.vehicle_id} | {name: getattr(report, name) for name in _FIELDS}


def _record(row: Any) -> StateReport:
    return StateReport(
        row.vehicle_id,
        row.generation_time_s,
        row.x_m,
        row.y_m,
        row.heading_rad,
        row.speed_mps,
        row.accel_mps2,
    )


def _stored_times(conn: Connection, vehicle_ids: list[str]) -> dict[str, float]:
    """The generation time of each listed vehicle's latest stored report."""
    found: dict[str, float] = {}
    for start in range(0, len(vehicle_ids), _IN_CHUNK):
        chunk = vehicle_ids[start : start + _IN_CHUNK]
        query = select(ReportRow.vehicle_id, ReportRow.generation_time_s).where(
            ReportRow.vehicle_id.in_(chunk)
        )
        found.update({row.vehicle_id: row.generation_time_s for row in conn.execute(query)})
    return found


def _newer(
    reports: Sequence[StateReport], before: dict[str, float]
) -> tuple[list[bool], dict[str, StateReport], list[dict[str, Any]]]:
    """Which reports are newer than what is stored (and than the batch's earlier ones):
    (stored flags, the latest per vehicle, the history rows to add)."""
    latest: dict[str, StateReport] = {}
    stored: list[bool] = []
    history: list[dict[str, Any]] = []
    for report in reports:
        current = latest.get(report.vehicle_id)
        newest = before.get(report.vehicle_id) if current is None else current.generation_time_s
        if newest is not None and report.generation_time_s <= newest:
            stored.append(False)
            continue
        stored.append(True)
        latest[report.vehicle_id] = report
        history.append(_values(report))
    history.sort(key=lambda row: (row["vehicle_id"], row["generation_time_s"]))
    return stored, latest, history


def _upsert_latest(conn: Connection, rows: list[dict[str, Any]]) -> None:
    insert_row = insert_or(conn, ReportRow)
    conn.execute(
        insert_row.on_conflict_do_update(
            index_elements=[ReportRow.vehicle_id],
            set_={name: insert_row.excluded[name] for name in (*_FIELDS, "received_at_us")},
            where=ReportRow.generation_time_s < insert_row.excluded.generation_time_s,
        ),
        rows,
    )


class ReportStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    def record(self, reports: Sequence[StateReport]) -> list[bool]:
        """Store each report unless an equal or newer one is stored (then it is ignored).
        True = stored."""

        def write(conn: Connection) -> list[bool]:
            before = _stored_times(conn, sorted({r.vehicle_id for r in reports}))
            stored, latest, history = _newer(reports, before)
            now = int(self._clock() * 1_000_000)
            order = sorted(latest)  # vehicle order: two writers lock rows in the same order
            rows = [_values(latest[v]) | {"received_at_us": now} for v in order]
            pruned = [
                {"b_vehicle_id": v, "b_before_s": latest[v].generation_time_s - REPORT_HISTORY_S}
                for v in order
                if v in before and math.floor(latest[v].generation_time_s) > math.floor(before[v])
            ]
            if rows:
                _upsert_latest(conn, rows)
            if pruned:
                conn.execute(_PRUNE_HISTORY, pruned)
            if history:
                conn.execute(insert_or(conn, ReportHistoryRow).on_conflict_do_nothing(), history)
            return stored

        return transactions.write(self.engine, write)

    def latest(self, vehicle_ids: Sequence[str] | None = None) -> dict[str, StateReport]:
        """The latest report of each listed vehicle (of every vehicle without a list)."""

        def read(conn: Connection) -> dict[str, StateReport]:
            query = select(ReportRow)
            if vehicle_ids is not None:
                query = query.where(ReportRow.vehicle_id.in_(vehicle_ids))
            return {r.vehicle_id: _record(r) for r in conn.execute(query)}

        return transactions.read(self.engine, read)

    def between(
        self, vehicle_ids: Sequence[str], start_s: float, end_s: float
    ) -> dict[str, list[StateReport]]:
        """The listed vehicles' stored reports generated in [start_s, end_s], oldest first
        (reports older than ``REPORT_HISTORY_S`` before a vehicle's latest are gone)."""

        def read(conn: Connection) -> dict[str, list[StateReport]]:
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
                found.setdefault(r.vehicle_id, []).append(_record(r))
            return found

        return transactions.read(self.engine, read)
