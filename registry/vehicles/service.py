"""Vehicles and their credentials (stored as SHA-256 digests)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import Connection, Engine, insert, select, update

from db import transactions
from db.errors import AlreadyExists, InvalidInput, NotFound
from db.ids import check_id
from registry.vehicles.models import VehicleRow
from registry.vehicles.records import STATION_TYPES, VehicleRecord

MAX_PAGE_SIZE = 1_000


def _record(row: Any) -> VehicleRecord:
    return VehicleRecord(
        row.vehicle_id,
        row.station_type,
        row.desired_speed_mps,
        row.proclivity,
        row.credential_expires_at_us,
    )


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
        _check_priors(desired_speed_mps, proclivity)

        def write(conn: Connection) -> VehicleRecord:
            exists = conn.execute(
                select(VehicleRow.vehicle_id).where(VehicleRow.vehicle_id == vehicle_id)
            ).first()
            if exists is not None:
                raise AlreadyExists(f"vehicle {vehicle_id!r} is registered already")
            conn.execute(
                insert(VehicleRow).values(
                    vehicle_id=vehicle_id,
                    station_type=station_type,
                    desired_speed_mps=desired_speed_mps,
                    proclivity=proclivity,
                    credential_sha256=credential_sha256,
                    credential_expires_at_us=credential_expires_at_us,
                    created_at_us=int(self._clock() * 1_000_000),
                )
            )
            return VehicleRecord(
                vehicle_id, station_type, desired_speed_mps, proclivity, credential_expires_at_us
            )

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

    def set_credential(self, vehicle_id: str, credential_sha256: str, expires_at_us: int) -> None:
        def write(conn: Connection) -> None:
            done = conn.execute(
                update(VehicleRow)
                .where(VehicleRow.vehicle_id == vehicle_id)
                .values(credential_sha256=credential_sha256, credential_expires_at_us=expires_at_us)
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
