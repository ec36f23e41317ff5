"""Maneuvers: created at a CAV's request, advanced one tick at a time under optimistic
concurrency (a version number), with every tick appended."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

from sqlalchemy import Connection, Engine, func, insert, select, update

from db import transactions
from db.errors import (
    AlreadyExists,
    ConflictingUpdate,
    Forbidden,
    NotFound,
    StoreError,
)
from db.ids import check_id
from db.unit import Part
from registry.maneuvers.models import (
    ManeuverRow,
    ManeuverTickRow,
    ParticipantRow,
    PeriodCavRow,
)
from registry.maneuvers.records import (
    ManeuverRecord,
    ScheduledManeuver,
    StoredTick,
    TickSave,
)
from registry.maneuvers.saves import TickSaves

MAX_PAGE_SIZE = 1_000


ENDED_PHASES = ("completed", "failed")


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
        row.ended_reason,
        row.updated_at_us,
        row.clock,
        None if row.trips_json is None else json.loads(row.trips_json),
        row.region_id,
        row.region_cost,
    )


def _tick(row: Any) -> StoredTick:
    return StoredTick(
        row.maneuver_id, row.k, row.time_s, row.phase, row.lateral_go, row.record_json
    )


def _latest_tick(row: Any) -> StoredTick | None:
    """The tick columns of a maneuver row joined with its latest tick (None: no tick)."""
    if row.tick_k is None:
        return None
    return StoredTick(
        row.maneuver_id,
        row.tick_k,
        row.tick_time_s,
        row.tick_phase,
        row.tick_lateral_go,
        row.tick_record_json,
    )


def _dumps(document: Any) -> str:
    return json.dumps(document, allow_nan=False)


def _row_of(record: ManeuverRecord, now_us: int) -> dict[str, Any]:
    """The row of a new maneuver."""
    return {
        "maneuver_id": record.maneuver_id,
        "cav_id": record.cav_id,
        "obstacle_id": record.obstacle_id,
        "period_id": record.period_id,
        "participants_json": _dumps(record.participants),
        "config_json": _dumps(record.config),
        "phase": record.phase,
        "next_k": record.next_k,
        "version": 0,
        "snapshot_json": _dumps(record.snapshot),
        "created_at_us": now_us,
        "updated_at_us": now_us,
        "clock": record.clock,
        "start_s": float(record.snapshot["start_s"]),
        "trips_json": None if record.trips is None else _dumps(record.trips),
        "region_id": record.region_id,
        "region_cost": record.region_cost,
    }


class ManeuverStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock
        self._saves = TickSaves(engine, self._now_us)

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
        clock: str = "stepped",
        trips: dict[str, str] | None = None,
        region_id: str = "default",
        region_cost: bool = False,
    ) -> ManeuverRecord:
        """A new maneuver; ``trips``: each measured driver's own trip it is assessed in
        (instead of ``period_id``); ``region_id``: the region of road C is in, whose C
        its ticks read when ``region_cost``."""
        check_id(maneuver_id, "maneuver id")
        record = ManeuverRecord(
            maneuver_id,
            cav_id,
            obstacle_id,
            period_id,
            list(participants),
            snapshot["phase"],
            int(snapshot["k"]),
            0,
            snapshot,
            config,
            clock=clock,
            trips=None if trips is None else dict(trips),
            region_id=region_id,
            region_cost=region_cost,
        )

        def write(conn: Connection) -> ManeuverRecord:
            if conn.execute(
                select(ManeuverRow.maneuver_id).where(ManeuverRow.maneuver_id == maneuver_id)
            ).first():
                raise AlreadyExists(f"maneuver {maneuver_id!r} exists already")
            now = self._now_us()
            bound = conn.execute(
                select(PeriodCavRow.cav_id).where(PeriodCavRow.period_id == period_id)
            ).scalar()
            if period_id is not None and bound is not None and bound != cav_id:
                raise Forbidden(f"period {period_id!r} is opened for another CAV")
            conn.execute(insert(ManeuverRow).values(**_row_of(record, now)))
            conn.execute(
                insert(ParticipantRow),
                [
                    {"vehicle_id": v, "maneuver_id": maneuver_id, "period_id": (trips or {}).get(v)}
                    for v in sorted(set(participants))
                ],
            )
            return replace(record, updated_at_us=now)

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

    def many(self, maneuver_ids: Sequence[str]) -> dict[str, ManeuverRecord]:
        """The listed maneuvers that exist, by id, in one read."""

        def read(conn: Connection) -> dict[str, ManeuverRecord]:
            rows = conn.execute(
                select(ManeuverRow).where(ManeuverRow.maneuver_id.in_(maneuver_ids))
            )
            return {row.maneuver_id: _record(row) for row in rows}

        return transactions.read(self.engine, read) if maneuver_ids else {}

    def find(self, maneuver_id: str) -> ManeuverRecord | None:
        try:
            return self.get(maneuver_id)
        except NotFound:
            return None

    def save_tick(
        self,
        maneuver: ManeuverRecord,
        snapshot: dict[str, Any],
        tick: StoredTick,
        participants: Sequence[str] | None = None,
        trips: dict[str, str] | None = None,
        snapshot_json: str | None = None,
        carrying: Callable[[ManeuverRecord], Part[Any] | None] | None = None,
    ) -> ManeuverRecord:
        """``save_ticks`` of one tick (``TickSave`` says what each argument is):
        ``ConflictingUpdate`` when somebody else ticked in between (reload and decide
        again); a part the other store refuses raises its error."""
        save = TickSave(maneuver, snapshot, tick, participants, trips, snapshot_json, carrying)
        found = self.save_ticks([save])[0]
        if isinstance(found, StoreError):
            raise found
        return found

    def save_ticks(
        self, saves: Sequence[TickSave], closing: Part[Any] | None = None
    ) -> list[ManeuverRecord | StoreError]:
        """Append each tick and store its new snapshot (and the participants, when S(t)
        changed, and the trips of drivers who joined) in one write with the parts they
        carry: on PostgreSQL one statement when nobody joined (the parts one call,
        ``registry.maneuvers.statement``), else one transaction. Each tick is whole or
        absent: one whose maneuver somebody else ticked in between is left out alone
        (its ``ConflictingUpdate`` in its place), and should the write fail on one tick's
        part (the other store refused it), each tick is saved alone, with its own error.
        The maneuvers as saved, in the order given. ``closing``: another part all the
        ticks carry together (``app.sp.regional``: their regions' C(k) rows), in the same
        transaction: then the ticks are saved together or each fails with the write's
        error (they share what the part wrote)."""
        return self._saves.save(saves, closing)

    def end(self, maneuver: ManeuverRecord, reason: str) -> ManeuverRecord:
        """End a maneuver early (phase failed, the reason kept), if nobody ticked it in
        between."""

        def write(conn: Connection) -> ManeuverRecord:
            snapshot = {**maneuver.snapshot, "phase": "failed"}
            done = conn.execute(
                update(ManeuverRow)
                .where(ManeuverRow.maneuver_id == maneuver.maneuver_id)
                .where(ManeuverRow.version == maneuver.version)
                .values(
                    phase="failed",
                    version=maneuver.version + 1,
                    snapshot_json=_dumps(snapshot),
                    ended_reason=reason[:200],
                    updated_at_us=self._now_us(),
                )
            )
            if done.rowcount == 0:
                raise ConflictingUpdate(f"maneuver {maneuver.maneuver_id!r} moved on meanwhile")
            return replace(
                maneuver,
                phase="failed",
                version=maneuver.version + 1,
                snapshot=snapshot,
                ended_reason=reason[:200],
            )

        return transactions.write(self.engine, write, refused=ConflictingUpdate)

    def active_count(self, cav_id: str) -> int:
        """How many of the CAV's maneuvers have not ended."""

        def read(conn: Connection) -> int:
            query = (
                select(func.count())
                .select_from(ManeuverRow)
                .where(ManeuverRow.cav_id == cav_id, ManeuverRow.phase.not_in(ENDED_PHASES))
            )
            return int(conn.execute(query).scalar_one())

        return transactions.read(self.engine, read)

    def elsewhere(self, vehicle_ids: Sequence[str], maneuver_id: str) -> dict[str, str]:
        """Of the listed vehicles, those in the S(t) of another maneuver under way, each
        with that maneuver's id."""

        def read(conn: Connection) -> dict[str, str]:
            rows = conn.execute(
                select(
                    ParticipantRow.vehicle_id,
                    ManeuverRow.maneuver_id,
                    ManeuverRow.participants_json,
                )
                .join(ManeuverRow, ManeuverRow.maneuver_id == ParticipantRow.maneuver_id)
                .where(
                    ParticipantRow.vehicle_id.in_(vehicle_ids),
                    ManeuverRow.maneuver_id != maneuver_id,
                    ManeuverRow.phase.not_in(ENDED_PHASES),
                )
                .order_by(ManeuverRow.maneuver_id)
            )
            found: dict[str, str] = {}
            for vehicle_id, other, members in rows:
                if vehicle_id in json.loads(members):  # a member now, not one who left
                    found.setdefault(vehicle_id, other)
            return found

        return transactions.read(self.engine, read) if vehicle_ids else {}

    def idle(self, before_us: int, limit: int = 100) -> list[ManeuverRecord]:
        """Maneuvers that have not ended and were last changed before ``before_us``."""

        def read(conn: Connection) -> list[ManeuverRecord]:
            query = (
                select(ManeuverRow)
                .where(ManeuverRow.phase.not_in(ENDED_PHASES))
                .where(ManeuverRow.updated_at_us < before_us)
                .order_by(ManeuverRow.updated_at_us)
                .limit(limit)
            )
            return [_record(r) for r in conn.execute(query)]

        return transactions.read(self.engine, read)

    def on_clock(self, limit: int = 10_000) -> list[ScheduledManeuver]:
        """The wall-clock maneuvers that have not ended, the oldest first."""

        def read(conn: Connection) -> list[ScheduledManeuver]:
            query = (
                select(
                    ManeuverRow.maneuver_id,
                    ManeuverRow.next_k,
                    ManeuverRow.start_s,
                    ManeuverRow.config_json,
                )
                .where(ManeuverRow.clock == "wall", ManeuverRow.phase.not_in(ENDED_PHASES))
                .order_by(ManeuverRow.created_at_us, ManeuverRow.maneuver_id)
                .limit(limit)
            )
            return [
                ScheduledManeuver(r.maneuver_id, r.next_k, r.start_s, json.loads(r.config_json))
                for r in conn.execute(query)
                if r.start_s is not None
            ]

        return transactions.read(self.engine, read)

    def of_vehicle(self, vehicle_id: str, limit: int = 100) -> list[ManeuverRecord]:
        """The maneuvers the vehicle takes part in, the newest first."""

        def read(conn: Connection) -> list[ManeuverRecord]:
            query = (
                select(ManeuverRow)
                .join(ParticipantRow, ParticipantRow.maneuver_id == ManeuverRow.maneuver_id)
                .where(ParticipantRow.vehicle_id == vehicle_id)
                .order_by(ManeuverRow.created_at_us.desc(), ManeuverRow.maneuver_id)
                .limit(max(1, min(limit, MAX_PAGE_SIZE)))
            )
            return [_record(r) for r in conn.execute(query)]

        return transactions.read(self.engine, read)

    def of_period(self, period_id: str) -> list[ManeuverRecord]:
        """The maneuvers that run (or ran) in the period (a trip), oldest first: those of
        the period, and those that assess a driver in it as its own trip."""

        def read(conn: Connection) -> list[ManeuverRecord]:
            in_trip = select(ParticipantRow.maneuver_id).where(
                ParticipantRow.period_id == period_id
            )
            rows = conn.execute(
                select(ManeuverRow)
                .where((ManeuverRow.period_id == period_id) | ManeuverRow.maneuver_id.in_(in_trip))
                .order_by(ManeuverRow.created_at_us, ManeuverRow.maneuver_id)
            )
            return [_record(row) for row in rows]

        return transactions.read(self.engine, read)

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

    def page(
        self, ended: bool | None = None, after: str | None = None, limit: int = 100
    ) -> list[tuple[ManeuverRecord, StoredTick | None]]:
        """Maneuvers by id after ``after`` (under way, ended, or all: ``ended`` None),
        each with its latest tick, in one read."""
        limit = max(1, min(limit, MAX_PAGE_SIZE))

        def read(conn: Connection) -> list[tuple[ManeuverRecord, StoredTick | None]]:
            tick = ManeuverTickRow
            query = (
                select(
                    ManeuverRow,
                    tick.k.label("tick_k"),
                    tick.time_s.label("tick_time_s"),
                    tick.phase.label("tick_phase"),
                    tick.lateral_go.label("tick_lateral_go"),
                    tick.record_json.label("tick_record_json"),
                )
                .outerjoin(
                    ManeuverTickRow,
                    (ManeuverTickRow.maneuver_id == ManeuverRow.maneuver_id)
                    & (ManeuverTickRow.k == ManeuverRow.next_k - 1),
                )
                .order_by(ManeuverRow.maneuver_id)
                .limit(limit)
            )
            if ended is not None:
                phase = ManeuverRow.phase
                query = query.where(
                    phase.in_(ENDED_PHASES) if ended else phase.not_in(ENDED_PHASES)
                )
            if after is not None:
                query = query.where(ManeuverRow.maneuver_id > after)
            return [(_record(row), _latest_tick(row)) for row in conn.execute(query)]

        return transactions.read(self.engine, read)
