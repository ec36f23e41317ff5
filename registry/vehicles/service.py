"""Stations (vehicles and roadside units) and their credentials (stored as SHA-256
digests), with the keys of their reports' MACs."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, Engine, insert, select, update

from db import transactions
from db.errors import AlreadyExists, InvalidInput, NotFound
from db.ids import check_id
from planner.stations import OBSERVERS, StationType
from registry.vehicles.models import VehicleRow
from registry.vehicles.records import STATION_TYPES, VehicleRecord

MAX_PAGE_SIZE = 1_000


def _record(row: Any) -> VehicleRecord:
    return VehicleRecord(
        row.vehicle_id,
        StationType(row.station_type),
        row.desired_speed_mps,
        row.proclivity,
        row.credential_expires_at_us,
        row.fleet,
        row.position_x_m,
        row.position_y_m,
        row.sensor_range_m,
    )


@dataclass(frozen=True)
class Station:
    """What a registration says of a station besides its credential."""

    vehicle_id: str
    station_type: str
    desired_speed_mps: float | None = None
    proclivity: float = 1.0
    fleet: str | None = None
    position_x_m: float | None = None
    position_y_m: float | None = None
    sensor_range_m: float | None = None

    def check(self) -> None:
        check_id(self.vehicle_id, "vehicle id")
        if self.station_type not in STATION_TYPES:
            raise InvalidInput(f"station type must be one of {STATION_TYPES}")
        _check_priors(self.desired_speed_mps, self.proclivity)
        if self.fleet is not None:
            check_id(self.fleet, "fleet")
            if self.station_type not in OBSERVERS:
                raise InvalidInput("only a CAV or a roadside unit belongs to a fleet")
        placed = (self.position_x_m, self.position_y_m, self.sensor_range_m)
        if self.station_type == StationType.RSU:
            if any(v is None or not math.isfinite(v) for v in placed):
                raise InvalidInput("a roadside unit is registered with its place and range")
            assert self.sensor_range_m is not None
            if self.sensor_range_m <= 0:
                raise InvalidInput("a roadside unit's sensor range must be positive")
        elif any(v is not None for v in placed):
            raise InvalidInput("only a roadside unit is registered with a place and range")


def _check_priors(desired_speed_mps: float | None, proclivity: float) -> None:
    if not (0.0 <= proclivity <= 1.0):
        raise InvalidInput("proclivity must lie in [0, 1]")
    if desired_speed_mps is not None and not (
        math.isfinite(desired_speed_mps) and desired_speed_mps > 0
    ):
        raise InvalidInput("desired speed must be a positive finite number")


class VehicleStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    def register(
        self,
        station: Station,
        credential_sha256: str,
        credential_expires_at_us: int,
        report_key: str | None = None,
    ) -> VehicleRecord:
        station.check()

        def write(conn: Connection) -> VehicleRecord:
            exists = conn.execute(
                select(VehicleRow.vehicle_id).where(VehicleRow.vehicle_id == station.vehicle_id)
            ).first()
            if exists is not None:
                raise AlreadyExists(f"vehicle {station.vehicle_id!r} is registered already")
            conn.execute(
                insert(VehicleRow).values(
                    **dataclasses.asdict(station),
                    credential_sha256=credential_sha256,
                    credential_expires_at_us=credential_expires_at_us,
                    report_key=report_key,
                    created_at_us=int(self._clock() * 1_000_000),
                )
            )
            row = conn.execute(
                select(VehicleRow).where(VehicleRow.vehicle_id == station.vehicle_id)
            ).first()
            return _record(row)

        return transactions.write(self.engine, write, refused=AlreadyExists)

    def update(
        self, vehicle_id: str, desired_speed_mps: float | None, proclivity: float
    ) -> VehicleRecord:
        """Change the SP's prior of a driver (q_i) and its desired speed."""
        _check_priors(desired_speed_mps, proclivity)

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
            return _record(row)

        return transactions.write(self.engine, write)

    def set_credential(
        self,
        vehicle_id: str,
        credential_sha256: str,
        expires_at_us: int,
        report_key: str | None = None,
    ) -> None:
        def write(conn: Connection) -> None:
            done = conn.execute(
                update(VehicleRow)
                .where(VehicleRow.vehicle_id == vehicle_id)
                .values(
                    credential_sha256=credential_sha256,
                    credential_expires_at_us=expires_at_us,
                    report_key=report_key,
                )
            )
            if done.rowcount == 0:
                raise NotFound(f"unknown vehicle {vehicle_id!r}")

        transactions.write(self.engine, write, refused=AlreadyExists)

    def by_credential(self, credential_sha256: str) -> VehicleRecord | None:
        def read(conn: Connection) -> VehicleRecord | None:
            row = conn.execute(
                select(VehicleRow).where(VehicleRow.credential_sha256 == credential_sha256)
            ).first()
            return None if row is None else _record(row)

        return transactions.read(self.engine, read)

    def by_credentials(self, credentials_sha256: Sequence[str]) -> dict[str, VehicleRecord]:
        """The vehicles of the listed credentials (by digest), in one read."""

        def read(conn: Connection) -> dict[str, VehicleRecord]:
            found: dict[str, VehicleRecord] = {}
            for start in range(0, len(credentials_sha256), 500):
                chunk = list(credentials_sha256[start : start + 500])
                query = select(VehicleRow).where(VehicleRow.credential_sha256.in_(chunk))
                for row in conn.execute(query):
                    found[row.credential_sha256] = _record(row)
            return found

        return transactions.read(self.engine, read)

    def report_keys(self, vehicle_ids: Sequence[str]) -> dict[str, str]:
        """The report key of each listed vehicle that has one (hex), in one read."""

        def read(conn: Connection) -> dict[str, str]:
            found: dict[str, str] = {}
            for start in range(0, len(vehicle_ids), 500):
                chunk = list(vehicle_ids[start : start + 500])
                query = select(VehicleRow.vehicle_id, VehicleRow.report_key).where(
                    VehicleRow.vehicle_id.in_(chunk), VehicleRow.report_key.is_not(None)
                )
                found.update({v: str(key) for v, key in conn.execute(query)})
            return found

        return transactions.read(self.engine, read) if vehicle_ids else {}

    def get(self, vehicle_id: str) -> VehicleRecord:
        def read(conn: Connection) -> VehicleRecord:
            row = conn.execute(
                select(VehicleRow).where(VehicleRow.vehicle_id == vehicle_id)
            ).first()
            if row is None:
                raise NotFound(f"unknown vehicle {vehicle_id!r}")
            return _record(row)

        return transactions.read(self.engine, read)

    def many(self, vehicle_ids: list[str]) -> dict[str, VehicleRecord]:
        """The listed vehicles that are registered, by id (one query)."""

        def read(conn: Connection) -> dict[str, VehicleRecord]:
            rows = conn.execute(select(VehicleRow).where(VehicleRow.vehicle_id.in_(vehicle_ids)))
            return {row.vehicle_id: _record(row) for row in rows}

        return transactions.read(self.engine, read) if vehicle_ids else {}

    def page(self, after: str | None = None, limit: int = 100) -> list[VehicleRecord]:
        limit = max(1, min(limit, MAX_PAGE_SIZE))

        def read(conn: Connection) -> list[VehicleRecord]:
            query = select(VehicleRow).order_by(VehicleRow.vehicle_id).limit(limit)
            if after is not None:
                query = query.where(VehicleRow.vehicle_id > after)
            return [_record(r) for r in conn.execute(query)]

        return transactions.read(self.engine, read)
