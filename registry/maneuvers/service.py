"""Maneuvers: created at a CAV's request, advanced one tick at a time under optimistic
concurrency (a version number), with every tick appended."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from sqlalchemy import Connection, Engine, insert, select, update

from db import transactions
from db.errors import AlreadyExists, ConflictingUpdate, NotFound
from db.ids import check_id
from registry.maneuvers.models import ManeuverRow, ManeuverTickRow
from registry.maneuvers.records import ManeuverRecord, StoredTick

MAX_PAGE_SIZE = 1_000


def _record(row: Any) -> ManeuverRecord:
    return ManeuverRecord(
        row.maneuver_id,
        row.cav_id,
        row.obstacle_id,
        row.period_id,
        json.loads(row.participants_json),
        row.phase,
        row.next_k,
        row.version,
        json.loads(row.snapshot_json),
        json.loads(row.config_json),
    )


def _tick(row: Any) -> StoredTick:
    return StoredTick(
        row.maneuver_id, row.k, row.time_s, row.phase, row.lateral_go, json.loads(row.record_json)
    )


def _dumps(document: Any) -> str:
    return json.dumps(document, allow_nan=False)


class ManeuverStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    def _now_us(self) -> int:
        return int(self._clock() * 1_000_000)

    def create(
        self,
        maneuver_id: str,
        cav_id: str,
        obstacle_id: str,
        period_id: str | None,
        participants: Sequence[str],
        snapshot: dict[str, Any],
        config: dict[str, Any],
    ) -> ManeuverRecord:
        check_id(maneuver_id, "maneuver id")
        record = ManeuverRecord(
            maneuver_id, cav_id, obstacle_id, period_id, list(participants),
            snapshot["phase"], int(snapshot["k"]), 0, snapshot, config,
        )  # fmt: skip

        def write(conn: Connection) -> ManeuverRecord:
            if conn.execute(
                select(ManeuverRow.maneuver_id).where(ManeuverRow.maneuver_id == maneuver_id)
            ).first():
                raise AlreadyExists(f"maneuver {maneuver_id!r} exists already")
            if period_id is not None:
                other = conn.execute(
                    select(ManeuverRow.maneuver_id).where(ManeuverRow.period_id == period_id)
                ).first()
                if other is not None:  # the ledger numbers a period's ticks by one maneuver's k
                    raise AlreadyExists(
                        f"period {period_id!r} belongs to maneuver {other.maneuver_id!r}"
                    )
            now = self._now_us()
            conn.execute(
                insert(ManeuverRow).values(
                    maneuver_id=maneuver_id,
                    cav_id=cav_id,
                    obstacle_id=obstacle_id,
                    period_id=period_id,
                    participants_json=_dumps(record.participants),
                    config_json=_dumps(config),
                    phase=record.phase,
                    next_k=record.next_k,
                    version=0,
                    snapshot_json=_dumps(snapshot),
                    created_at_us=now,
                    updated_at_us=now,
                )
            )
            return record

        return transactions.write(self.engine, write, refused=AlreadyExists)

    def get(self, maneuver_id: str) -> ManeuverRecord:
        def read(conn: Connection) -> ManeuverRecord:
            row = conn.execute(
                select(ManeuverRow).where(ManeuverRow.maneuver_id == maneuver_id)
            ).first()
            if row is None:
                raise NotFound(f"unknown maneuver {maneuver_id!r}")
            return _record(row)

        return transactions.read(self.engine, read)

    def find(self, maneuver_id: str) -> ManeuverRecord | None:
        try:
            return self.get(maneuver_id)
        except NotFound:
            return None

    def save_tick(
        self, maneuver: ManeuverRecord, snapshot: dict[str, Any], tick: StoredTick
    ) -> ManeuverRecord:
        """Append the tick and store the new snapshot, if nobody else ticked in between
        (``ConflictingUpdate`` otherwise: reload and decide again)."""

        def write(conn: Connection) -> ManeuverRecord:
            now = self._now_us()
            done = conn.execute(
                update(ManeuverRow)
                .where(ManeuverRow.maneuver_id == maneuver.maneuver_id)
                .where(ManeuverRow.version == maneuver.version)
                .values(
                    phase=snapshot["phase"],
                    next_k=int(snapshot["k"]),
                    version=maneuver.version + 1,
                    snapshot_json=_dumps(snapshot),
                    updated_at_us=now,
                )
            )
            if done.rowcount == 0:
                raise ConflictingUpdate(f"maneuver {maneuver.maneuver_id!r} moved on meanwhile")
            conn.execute(
                insert(ManeuverTickRow).values(
                    maneuver_id=tick.maneuver_id,
                    k=tick.k,
                    time_s=tick.time_s,
                    phase=tick.phase,
                    lateral_go=tick.lateral_go,
                    record_json=_dumps(tick.record),
                    created_at_us=now,
                )
            )
            return replace(
                maneuver,
                phase=snapshot["phase"],
                next_k=int(snapshot["k"]),
                version=maneuver.version + 1,
                snapshot=snapshot,
            )

        return transactions.write(self.engine, write, refused=ConflictingUpdate)

    def ticks(self, maneuver_id: str, after_k: int = -1, limit: int = 100) -> list[StoredTick]:
        """The maneuver's ticks after ``after_k``, in order, at most ``limit``."""
        limit = max(1, min(limit, MAX_PAGE_SIZE))

        def read(conn: Connection) -> list[StoredTick]:
            rows = conn.execute(
                select(ManeuverTickRow)
                .where(ManeuverTickRow.maneuver_id == maneuver_id)
                .where(ManeuverTickRow.k > after_k)
                .order_by(ManeuverTickRow.k)
                .limit(limit)
            )
            return [_tick(r) for r in rows]

        return transactions.read(self.engine, read)

    def tick(self, maneuver_id: str, k: int) -> StoredTick | None:
        """Tick k of the maneuver, if it is stored."""
        found = self.ticks(maneuver_id, after_k=k - 1, limit=1)
        return found[0] if found and found[0].k == k else None
