"""The save of ticks (an instant's, or one): each maneuver's version-checked update, the
rows of who joined S(t), its tick's row and the part of another store it carries, in one
write (``ManeuverStore.save_ticks`` says what each tick's save is)."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

from sqlalchemy import Connection, Engine, insert, select, update

from db import transactions
from db.engine import is_sqlite
from db.errors import ConflictingUpdate, StoreError, Unavailable
from db.unit import Part, Rows, joined_calls
from registry.maneuvers import statement
from registry.maneuvers.models import ManeuverRow, ManeuverTickRow, ParticipantRow
from registry.maneuvers.records import ManeuverRecord, StoredTick, TickSave


def _dumps(document: Any) -> str:
    return json.dumps(document, allow_nan=False)


def _moved_on(maneuver: ManeuverRecord) -> ConflictingUpdate:
    return ConflictingUpdate(f"maneuver {maneuver.maneuver_id!r} moved on meanwhile")


@dataclass(frozen=True)
class _Prepared:
    """A tick's save as ``save_ticks`` writes it: the maneuver as read and as saved, the
    tick, the snapshot's text and the part the tick carries."""

    maneuver: ManeuverRecord
    saved: ManeuverRecord
    tick: StoredTick
    text: str
    part: Part[Any] | None

    @functools.cached_property
    def joined(self) -> list[str]:
        """Who joined S(t) at this tick."""
        return sorted(set(self.saved.participants) - set(self.maneuver.participants))


class TickSaves:
    """``ManeuverStore.save_ticks``'s writes."""

    def __init__(self, engine: Engine, now_us: Callable[[], int]) -> None:
        self.engine = engine
        self._now_us = now_us

    def save(
        self, saves: Sequence[TickSave], closing: Part[Any] | None = None
    ) -> list[ManeuverRecord | StoreError]:
        prepared = [self._prepared(save) for save in saves]
        if closing is not None:
            return self._save_closing(prepared, closing)
        try:
            return self._save_all(prepared)
        except Unavailable:
            raise
        except StoreError:
            if len(prepared) == 1:
                raise
        return [self._save_alone(one) for one in prepared]

    def _save_alone(self, one: _Prepared) -> ManeuverRecord | StoreError:
        try:
            return self._save_all([one])[0]
        except Unavailable:
            raise
        except StoreError as exc:
            return exc

    def _prepared(self, save: TickSave) -> _Prepared:
        """The maneuver as the save stores it, its snapshot's text and the part it carries."""
        maneuver, snapshot = save.maneuver, save.snapshot
        members = list(maneuver.participants if save.participants is None else save.participants)
        held = maneuver.trips
        saved = replace(
            maneuver,
            participants=members,
            trips={**held, **save.trips} if held is not None and save.trips else held,
            phase=snapshot["phase"],
            next_k=int(snapshot["k"]),
            version=maneuver.version + 1,
            snapshot=snapshot,
        )
        text = save.snapshot_json if save.snapshot_json is not None else _dumps(snapshot)
        part = None if save.carrying is None else save.carrying(saved)
        return _Prepared(maneuver, saved, save.tick, text, part)

    def _save_all(self, prepared: Sequence[_Prepared]) -> list[ManeuverRecord | StoreError]:
        at_once = all(
            (p.part is None or p.part.call is not None) and not p.joined for p in prepared
        )
        if at_once and not is_sqlite(self.engine):  # one statement
            return self._save_at_once(prepared)
        return transactions.write(
            self.engine,
            lambda conn: [self._save_tick_in(conn, p) for p in prepared],
            refused=ConflictingUpdate,
        )

    def _save_closing(
        self, prepared: Sequence[_Prepared], closing: Part[Any]
    ) -> list[ManeuverRecord | StoreError]:
        """The ticks and the part they carry together, in one transaction: all of them,
        or each failed with the write's error (a tick moved on is left out alone)."""

        def write(conn: Connection) -> list[ManeuverRecord | StoreError]:
            closing.run(conn)
            return [self._save_tick_in(conn, p) for p in prepared]

        at_once = closing.rows is not None and all(
            (p.part is None or p.part.call is not None) and not p.joined for p in prepared
        )
        try:
            if at_once and not is_sqlite(self.engine):  # one statement
                return self._save_at_once(prepared, closing.rows)
            return transactions.write(self.engine, write, refused=ConflictingUpdate)
        except Unavailable:
            raise
        except StoreError as exc:
            if len(prepared) == 1:
                raise
            return [exc for _ in prepared]

    def _save_tick_in(self, conn: Connection, one: _Prepared) -> ManeuverRecord | StoreError:
        """One tick's save in the transaction of ``conn``: the maneuver, the rows of who
        joined S(t), the tick's row, then the part it carries (none of them when the
        maneuver moved on meanwhile: its ``ConflictingUpdate``)."""
        maneuver, saved, tick = one.maneuver, one.saved, one.tick
        now = self._now_us()
        values: dict[str, Any] = {
            "phase": saved.phase,
            "next_k": saved.next_k,
            "version": saved.version,
            "snapshot_json": one.text,
            "updated_at_us": now,
        }
        if saved.participants != maneuver.participants:
            values["participants_json"] = _dumps(saved.participants)
        if saved.trips != maneuver.trips:
            values["trips_json"] = _dumps(saved.trips)
        done = conn.execute(
            update(ManeuverRow)
            .where(ManeuverRow.maneuver_id == maneuver.maneuver_id)
            .where(ManeuverRow.version == maneuver.version)
            .values(**values)
        )
        if done.rowcount == 0:
            return _moved_on(maneuver)
        if one.joined:
            self._join(conn, maneuver.maneuver_id, one.joined, saved.trips or {})
        conn.execute(
            insert(ManeuverTickRow).values(
                maneuver_id=tick.maneuver_id,
                k=tick.k,
                time_s=tick.time_s,
                phase=tick.phase,
                lateral_go=tick.lateral_go,
                record_json=tick.record_json,
                created_at_us=now,
            )
        )
        if one.part is not None:
            one.part.run(conn)
        return replace(saved, updated_at_us=now)

    def _save_at_once(
        self, prepared: Sequence[_Prepared], rows: Rows | None = None
    ) -> list[ManeuverRecord | StoreError]:
        """``save_ticks`` in one statement (PostgreSQL, nobody joined S(t)), carrying the
        parts' calls joined as one and the ticks' ``rows`` (``registry.maneuvers.statement``)."""
        now = self._now_us()

        def changed(p: _Prepared) -> str | None:
            members = p.saved.participants
            return _dumps(members) if members != p.maneuver.participants else None

        params = {
            "ids": [p.maneuver.maneuver_id for p in prepared],
            "versions": [p.maneuver.version for p in prepared],
            "phases": [p.saved.phase for p in prepared],
            "next_ks": [p.saved.next_k for p in prepared],
            "snapshots": [p.text for p in prepared],
            "participants": [changed(p) for p in prepared],
            "set_trips": [p.saved.trips != p.maneuver.trips for p in prepared],
            "trips": [None if p.saved.trips is None else _dumps(p.saved.trips) for p in prepared],
            "ks": [p.tick.k for p in prepared],
            "times": [p.tick.time_s for p in prepared],
            "tick_phases": [p.tick.phase for p in prepared],
            "lateral": [p.tick.lateral_go for p in prepared],
            "records": [p.tick.record_json for p in prepared],
            "now": now,
        }
        calls = [p.part.call for p in prepared if p.part is not None and p.part.call is not None]
        saved = statement.save_ticks(
            self.engine, params, joined_calls(calls) if calls else None, rows
        )
        return [
            replace(p.saved, updated_at_us=now)
            if p.maneuver.maneuver_id in saved
            else _moved_on(p.maneuver)
            for p in prepared
        ]

    @staticmethod
    def _join(conn: Connection, maneuver_id: str, joined: list[str], trips: dict[str, str]) -> None:
        """Rows for the vehicles that joined S(t); a vehicle keeps its row once it took
        part (to list its maneuvers), and one that comes back takes its trip now."""
        known = set(
            conn.execute(
                select(ParticipantRow.vehicle_id).where(ParticipantRow.maneuver_id == maneuver_id)
            ).scalars()
        )
        fresh = [v for v in joined if v not in known]
        if fresh:
            conn.execute(
                insert(ParticipantRow),
                [
                    {"vehicle_id": v, "maneuver_id": maneuver_id, "period_id": trips.get(v)}
                    for v in fresh
                ],
            )
        for v in joined:
            if v in known and v in trips:
                conn.execute(
                    update(ParticipantRow)
                    .where(ParticipantRow.maneuver_id == maneuver_id)
                    .where(ParticipantRow.vehicle_id == v)
                    .values(period_id=trips[v])
                )
