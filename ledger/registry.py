"""The SP's registry: vehicles and their credentials, the latest state reports, and the
maneuvers with their per-tick history and the process snapshot that lets any SP process
(or a restarted one) continue a maneuver. No money moves here; tokens live in the ledger
proper (``ledger.service``).

Tables (in the ledger's metadata, so Alembic manages them too):

- ``sp_vehicles``: one row per vehicle: station type, desired speed, the SP's prior of its
  compliance (q_i), the SHA-256 of its credential and when the credential expires.
- ``sp_reports``: each vehicle's latest state report (a newer generation time replaces it).
- ``sp_report_history``: every stored report of the last ``REPORT_HISTORY_S`` seconds of
  each vehicle, so a tick at t_k uses the report nearest t_k even when later ones arrived
  first.
- ``sp_maneuvers``: a lane change by one CAV: participants, phase, the process snapshot
  and a version number for optimistic concurrency between SP processes.
- ``sp_maneuver_ticks``: append-only, one row per tick: time, pair, lateral_go, references.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from sqlalchemy import (
    BigInteger,
    Boolean,
    CheckConstraint,
    Connection,
    Double,
    Engine,
    ForeignKey,
    Integer,
    String,
    Text,
    bindparam,
    delete,
    func,
    insert,
    select,
    update,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Mapped, mapped_column

from ledger.database import READ_ONLY_OPTION
from ledger.errors import AlreadyExists, ConflictingUpdate, InvalidInput, NotFound, Unavailable
from ledger.models import ID_LENGTH, Base
from ledger.validation import MAX_PAGE_SIZE, check_id

R = TypeVar("R")
REPORT_HISTORY_S = 10.0
"""How long each vehicle's reports are kept for the ticks (pruned about once a second)."""
STATION_TYPES = ("CAV", "HDV", "obstacle")


class VehicleRow(Base):
    __tablename__ = "sp_vehicles"

    vehicle_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    station_type: Mapped[str] = mapped_column(String(16))
    desired_speed_mps: Mapped[float | None] = mapped_column(Double)
    proclivity: Mapped[float] = mapped_column(Double)
    credential_sha256: Mapped[str | None] = mapped_column(String(64), unique=True)
    credential_expires_at_us: Mapped[int] = mapped_column(BigInteger)
    created_at_us: Mapped[int] = mapped_column(BigInteger)

    __table_args__ = (
        CheckConstraint("station_type IN ('CAV', 'HDV', 'obstacle')", name="station_type"),
        CheckConstraint("proclivity >= 0 AND proclivity <= 1", name="proclivity"),
    )


class ReportRow(Base):
    __tablename__ = "sp_reports"

    vehicle_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"), primary_key=True
    )
    generation_time_s: Mapped[float] = mapped_column(Double)
    x_m: Mapped[float] = mapped_column(Double)
    y_m: Mapped[float] = mapped_column(Double)
    heading_rad: Mapped[float] = mapped_column(Double)
    speed_mps: Mapped[float] = mapped_column(Double)
    accel_mps2: Mapped[float] = mapped_column(Double)
    received_at_us: Mapped[int] = mapped_column(BigInteger)


class ReportHistoryRow(Base):
    __tablename__ = "sp_report_history"

    vehicle_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"), primary_key=True
    )
    generation_time_s: Mapped[float] = mapped_column(Double, primary_key=True)
    x_m: Mapped[float] = mapped_column(Double)
    y_m: Mapped[float] = mapped_column(Double)
    heading_rad: Mapped[float] = mapped_column(Double)
    speed_mps: Mapped[float] = mapped_column(Double)
    accel_mps2: Mapped[float] = mapped_column(Double)


class ManeuverRow(Base):
    __tablename__ = "sp_maneuvers"

    maneuver_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    cav_id: Mapped[str] = mapped_column(String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"))
    obstacle_id: Mapped[str] = mapped_column(String(ID_LENGTH))
    period_id: Mapped[str | None] = mapped_column(String(ID_LENGTH), unique=True)
    """One maneuver per period: the ledger numbers a period's ticks by its k."""
    participants_json: Mapped[str] = mapped_column(Text)
    config_json: Mapped[str] = mapped_column(Text)
    """The parameters in force when the maneuver started; it keeps them to the end."""
    phase: Mapped[str] = mapped_column(String(16))
    next_k: Mapped[int] = mapped_column(Integer)
    version: Mapped[int] = mapped_column(Integer)
    snapshot_json: Mapped[str] = mapped_column(Text)
    created_at_us: Mapped[int] = mapped_column(BigInteger)
    updated_at_us: Mapped[int] = mapped_column(BigInteger)


class ManeuverTickRow(Base):
    __tablename__ = "sp_maneuver_ticks"

    maneuver_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_maneuvers.maneuver_id"), primary_key=True
    )
    k: Mapped[int] = mapped_column(Integer, primary_key=True)
    time_s: Mapped[float] = mapped_column(Double)
    phase: Mapped[str] = mapped_column(String(16))
    lateral_go: Mapped[bool] = mapped_column(Boolean)
    record_json: Mapped[str] = mapped_column(Text)
    created_at_us: Mapped[int] = mapped_column(BigInteger)


class ConfigRow(Base):
    __tablename__ = "sp_config"

    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    version: Mapped[int] = mapped_column(Integer)
    values_json: Mapped[str] = mapped_column(Text)
    updated_at_us: Mapped[int] = mapped_column(BigInteger)


@dataclass(frozen=True)
class VehicleRecord:
    vehicle_id: str
    station_type: str
    desired_speed_mps: float | None
    proclivity: float
    credential_expires_at_us: int


@dataclass(frozen=True)
class StateReport:
    vehicle_id: str
    generation_time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float = 0.0


@dataclass(frozen=True)
class ManeuverRecord:
    maneuver_id: str
    cav_id: str
    obstacle_id: str
    period_id: str | None
    participants: list[str]
    phase: str
    next_k: int
    version: int
    snapshot: dict[str, Any]
    config: dict[str, Any]


@dataclass(frozen=True)
class TickRecord:
    maneuver_id: str
    k: int
    time_s: float
    phase: str
    lateral_go: bool
    record: dict[str, Any]


def _vehicle(row: Any) -> VehicleRecord:
    return VehicleRecord(
        row.vehicle_id,
        row.station_type,
        row.desired_speed_mps,
        row.proclivity,
        row.credential_expires_at_us,
    )


_IN_CHUNK = 500
_REPORT_FIELDS = ("generation_time_s", "x_m", "y_m", "heading_rad", "speed_mps", "accel_mps2")
_PRUNE_HISTORY = delete(ReportHistoryRow).where(
    ReportHistoryRow.vehicle_id == bindparam("b_vehicle_id"),
    ReportHistoryRow.generation_time_s < bindparam("b_before_s"),
)


def _insert(conn: Connection, table: type[Base]) -> Any:
    """INSERT with ON CONFLICT support on both backends."""
    if conn.dialect.name == "postgresql":
        return postgresql.insert(table)
    return sqlite.insert(table)


def _report_values(report: StateReport) -> dict[str, Any]:
    return {"vehicle_id": report.vehicle_id} | {
        name: getattr(report, name) for name in _REPORT_FIELDS
    }


def _report(row: Any) -> StateReport:
    return StateReport(
        row.vehicle_id,
        row.generation_time_s,
        row.x_m,
        row.y_m,
        row.heading_rad,
        row.speed_mps,
        row.accel_mps2,
    )


def _maneuver(row: Any) -> ManeuverRecord:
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


class Registry:
    """Vehicles, reports and maneuvers on the ledger's engine (SQLite or PostgreSQL)."""

    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    # -- vehicles ------------------------------------------------------------------------

    def register_vehicle(
        self,
        vehicle_id: str,
        station_type: str,
        credential_sha256: str,
        credential_expires_at_us: int,
        desired_speed_mps: float | None = None,
        proclivity: float = 1.0,
    ) -> VehicleRecord:
        check_id(vehicle_id, "vehicle id")
        if station_type not in STATION_TYPES:
            raise InvalidInput(f"station type must be one of {STATION_TYPES}")
        if not (0.0 <= proclivity <= 1.0):
            raise InvalidInput("proclivity must lie in [0, 1]")
        if desired_speed_mps is not None and not (
            math.isfinite(desired_speed_mps) and desired_speed_mps > 0
        ):
            raise InvalidInput("desired speed must be a positive finite number")

        def write(conn: Connection) -> VehicleRecord:
            exists = conn.execute(
                select(VehicleRow.vehicle_id).where(VehicleRow.vehicle_id == vehicle_id)
            ).first()
            if exists is not None:
                raise AlreadyExists(f"vehicle {vehicle_id!r} is registered already")
            now = self._now_us()
            conn.execute(
                insert(VehicleRow).values(
                    vehicle_id=vehicle_id,
                    station_type=station_type,
                    desired_speed_mps=desired_speed_mps,
                    proclivity=proclivity,
                    credential_sha256=credential_sha256,
                    credential_expires_at_us=credential_expires_at_us,
                    created_at_us=now,
                )
            )
            return VehicleRecord(
                vehicle_id, station_type, desired_speed_mps, proclivity, credential_expires_at_us
            )

        return self._write(write)

    def update_vehicle(
        self, vehicle_id: str, desired_speed_mps: float | None, proclivity: float
    ) -> VehicleRecord:
        """Change the SP's prior of a driver (q_i) and its desired speed."""
        if not (0.0 <= proclivity <= 1.0):
            raise InvalidInput("proclivity must lie in [0, 1]")

        def write(conn: Connection) -> VehicleRecord:
            done = conn.execute(
                update(VehicleRow)
                .where(VehicleRow.vehicle_id == vehicle_id)
                .values(desired_speed_mps=desired_speed_mps, proclivity=proclivity)
            )
            if done.rowcount == 0:
                raise NotFound(f"unknown vehicle {vehicle_id!r}")
            row = conn.execute(
                select(VehicleRow).where(VehicleRow.vehicle_id == vehicle_id)
            ).first()
            return _vehicle(row)

        return self._write(write)

    def set_credential(self, vehicle_id: str, credential_sha256: str, expires_at_us: int) -> None:
        def write(conn: Connection) -> None:
            done = conn.execute(
                update(VehicleRow)
                .where(VehicleRow.vehicle_id == vehicle_id)
                .values(credential_sha256=credential_sha256, credential_expires_at_us=expires_at_us)
            )
            if done.rowcount == 0:
                raise NotFound(f"unknown vehicle {vehicle_id!r}")

        self._write(write)

    def vehicle_by_credential(self, credential_sha256: str) -> VehicleRecord | None:
        def read(conn: Connection) -> VehicleRecord | None:
            row = conn.execute(
                select(VehicleRow).where(VehicleRow.credential_sha256 == credential_sha256)
            ).first()
            return None if row is None else _vehicle(row)

        return self._read(read)

    def get_vehicle(self, vehicle_id: str) -> VehicleRecord:
        def read(conn: Connection) -> VehicleRecord:
            row = conn.execute(
                select(VehicleRow).where(VehicleRow.vehicle_id == vehicle_id)
            ).first()
            if row is None:
                raise NotFound(f"unknown vehicle {vehicle_id!r}")
            return _vehicle(row)

        return self._read(read)

    def vehicles(self, after: str | None = None, limit: int = 100) -> list[VehicleRecord]:
        limit = max(1, min(limit, MAX_PAGE_SIZE))

        def read(conn: Connection) -> list[VehicleRecord]:
            query = select(VehicleRow).order_by(VehicleRow.vehicle_id).limit(limit)
            if after is not None:
                query = query.where(VehicleRow.vehicle_id > after)
            return [_vehicle(r) for r in conn.execute(query)]

        return self._read(read)

    # -- reports -------------------------------------------------------------------------

    def record_reports(self, reports: Sequence[StateReport]) -> list[bool]:
        """Store each report unless an equal or newer one is stored (then it is ignored:
        late or duplicated messages never move a vehicle back in time). True = stored."""

        def write(conn: Connection) -> list[bool]:
            ids = sorted({r.vehicle_id for r in reports})
            before: dict[str, float] = {}
            for start in range(0, len(ids), _IN_CHUNK):
                chunk = ids[start : start + _IN_CHUNK]
                query = select(ReportRow.vehicle_id, ReportRow.generation_time_s).where(
                    ReportRow.vehicle_id.in_(chunk)
                )
                before.update(
                    {row.vehicle_id: row.generation_time_s for row in conn.execute(query)}
                )
            latest: dict[str, StateReport] = {}
            values: dict[str, dict[str, Any]] = {}  # of the latest, as they are written
            stored: list[bool] = []
            history: list[dict[str, Any]] = []
            for report in reports:
                current = latest.get(report.vehicle_id)
                newest = (
                    before.get(report.vehicle_id) if current is None else current.generation_time_s
                )
                if newest is not None and report.generation_time_s <= newest:
                    stored.append(False)
                    continue
                stored.append(True)
                latest[report.vehicle_id] = report
                values[report.vehicle_id] = _report_values(report)
                history.append(values[report.vehicle_id])
            now = self._now_us()
            # rows in vehicle order, so two writers lock them in the same order (no deadlock)
            order = sorted(latest)
            rows = [values[v] | {"received_at_us": now} for v in order]
            pruned = [
                {"b_vehicle_id": v, "b_before_s": latest[v].generation_time_s - REPORT_HISTORY_S}
                for v in order
                if v in before and math.floor(latest[v].generation_time_s) > math.floor(before[v])
            ]
            history.sort(key=lambda row: (row["vehicle_id"], row["generation_time_s"]))
            # another SP process may store the same vehicle's reports at the same time: the
            # latest row takes the newer report whoever writes first, a history row written
            # twice is kept once
            if rows:
                insert_row = _insert(conn, ReportRow)
                conn.execute(
                    insert_row.on_conflict_do_update(
                        index_elements=[ReportRow.vehicle_id],
                        set_={
                            name: insert_row.excluded[name]
                            for name in (*_REPORT_FIELDS, "received_at_us")
                        },
                        where=ReportRow.generation_time_s < insert_row.excluded.generation_time_s,
                    ),
                    rows,
                )
            if pruned:
                conn.execute(_PRUNE_HISTORY, pruned)
            if history:
                conn.execute(_insert(conn, ReportHistoryRow).on_conflict_do_nothing(), history)
            return stored

        return self._write(write)

    def latest_reports(self, vehicle_ids: Sequence[str] | None = None) -> dict[str, StateReport]:
        """The latest report of each listed vehicle (of every vehicle without a list)."""

        def read(conn: Connection) -> dict[str, StateReport]:
            query = select(ReportRow)
            if vehicle_ids is not None:
                query = query.where(ReportRow.vehicle_id.in_(vehicle_ids))
            return {r.vehicle_id: _report(r) for r in conn.execute(query)}

        return self._read(read)

    def all_reports(self) -> dict[str, StateReport]:
        return self.latest_reports(None)

    def reports_between(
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
                found.setdefault(r.vehicle_id, []).append(_report(r))
            return found

        return self._read(read)

    # -- maneuvers -----------------------------------------------------------------------

    def create_maneuver(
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
                    participants_json=json.dumps(list(participants)),
                    config_json=json.dumps(config, allow_nan=False),
                    phase=snapshot["phase"],
                    next_k=int(snapshot["k"]),
                    version=0,
                    snapshot_json=json.dumps(snapshot, allow_nan=False),
                    created_at_us=now,
                    updated_at_us=now,
                )
            )
            return ManeuverRecord(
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
            )

        return self._write(write)

    def get_maneuver(self, maneuver_id: str) -> ManeuverRecord:
        def read(conn: Connection) -> ManeuverRecord:
            row = conn.execute(
                select(ManeuverRow).where(ManeuverRow.maneuver_id == maneuver_id)
            ).first()
            if row is None:
                raise NotFound(f"unknown maneuver {maneuver_id!r}")
            return _maneuver(row)

        return self._read(read)

    def save_tick(
        self,
        maneuver: ManeuverRecord,
        snapshot: dict[str, Any],
        tick: TickRecord,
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
                    snapshot_json=json.dumps(snapshot, allow_nan=False),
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
                    record_json=json.dumps(tick.record, allow_nan=False),
                    created_at_us=now,
                )
            )
            return ManeuverRecord(
                maneuver.maneuver_id,
                maneuver.cav_id,
                maneuver.obstacle_id,
                maneuver.period_id,
                maneuver.participants,
                snapshot["phase"],
                int(snapshot["k"]),
                maneuver.version + 1,
                snapshot,
                maneuver.config,
            )

        return self._write(write)

    def ticks(self, maneuver_id: str, after_k: int = -1, limit: int = 100) -> list[TickRecord]:
        limit = max(1, min(limit, MAX_PAGE_SIZE))

        def read(conn: Connection) -> list[TickRecord]:
            rows = conn.execute(
                select(ManeuverTickRow)
                .where(ManeuverTickRow.maneuver_id == maneuver_id)
                .where(ManeuverTickRow.k > after_k)
                .order_by(ManeuverTickRow.k)
                .limit(limit)
            )
            return [
                TickRecord(
                    r.maneuver_id, r.k, r.time_s, r.phase, r.lateral_go, json.loads(r.record_json)
                )
                for r in rows
            ]

        return self._read(read)

    def get_config(self) -> tuple[int, dict[str, Any]]:
        """(version, values) of the operator's parameter overrides; (0, {}) when unset."""

        def read(conn: Connection) -> tuple[int, dict[str, Any]]:
            row = conn.execute(select(ConfigRow).where(ConfigRow.name == "current")).first()
            return (0, {}) if row is None else (row.version, json.loads(row.values_json))

        return self._read(read)

    def set_config(self, values: dict[str, Any]) -> int:
        """Replace the overrides; returns the new version."""

        def write(conn: Connection) -> int:
            row = conn.execute(select(ConfigRow.version).where(ConfigRow.name == "current")).first()
            now = self._now_us()
            text = json.dumps(values, allow_nan=False, sort_keys=True)
            if row is None:
                conn.execute(
                    insert(ConfigRow).values(
                        name="current", version=1, values_json=text, updated_at_us=now
                    )
                )
                return 1
            conn.execute(
                update(ConfigRow)
                .where(ConfigRow.name == "current")
                .values(version=row.version + 1, values_json=text, updated_at_us=now)
            )
            return int(row.version) + 1

        return self._write(write)

    def count_vehicles(self) -> int:
        return self._read(
            lambda conn: int(
                conn.execute(select(func.count()).select_from(VehicleRow)).scalar_one()
            )
        )

    # -- transactions --------------------------------------------------------------------

    def _now_us(self) -> int:
        return int(self._clock() * 1_000_000)

    def _read(self, operation: Callable[[Connection], R]) -> R:
        try:
            with self.engine.connect() as conn:
                conn = conn.execution_options(**{READ_ONLY_OPTION: True})
                with conn.begin():
                    return operation(conn)
        except OperationalError as exc:
            raise Unavailable(f"database unavailable: {exc.orig}") from exc

    def _write(self, operation: Callable[[Connection], R]) -> R:
        try:
            with self.engine.begin() as conn:
                return operation(conn)
        except IntegrityError as exc:
            raise AlreadyExists(f"the database refused the write: {exc.orig}") from exc
        except OperationalError as exc:
            raise Unavailable(f"database unavailable: {exc.orig}") from exc
