"""The drivers' learned models: read one, many or a page; add one maneuver's evidence to
one driver's model in one write (the evidence row is the idempotency key: a maneuver
ended twice, by a replica that took it over, adds nothing the second time)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from typing import Any

from sqlalchemy import Connection, Engine, insert, select, update

from db import transactions
from db.errors import ConstraintViolation
from registry.responses.models import DriverEvidenceRow, DriverModelRow
from registry.responses.records import (
    MAX_PAGE_SIZE,
    DriverModelRecord,
    EvidenceRecord,
    Learned,
)

Update = Callable[[dict[str, Any] | None], Learned]
"""From the driver's current model (None: it has none yet) to the one after the evidence."""


def _model(row: Any) -> DriverModelRecord:
    return DriverModelRecord(
        row.vehicle_id,
        json.loads(row.model_json),
        bool(row.stubborn),
        int(row.maneuvers),
        int(row.updated_at_us),
        int(row.version),
    )


def _evidence(row: Any) -> EvidenceRecord:
    return EvidenceRecord(
        row.vehicle_id,
        row.maneuver_id,
        int(row.seq),
        json.loads(row.evidence_json),
        bool(row.stubborn_after),
        int(row.recorded_at_us),
    )


def _limit(limit: int) -> int:
    return max(1, min(limit, MAX_PAGE_SIZE))


class ResponseStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    def get(self, vehicle_id: str) -> DriverModelRecord | None:
        return self.many([vehicle_id]).get(vehicle_id)

    def many(self, vehicle_ids: Sequence[str]) -> dict[str, DriverModelRecord]:
        def read(conn: Connection) -> dict[str, DriverModelRecord]:
            query = select(DriverModelRow).where(DriverModelRow.vehicle_id.in_(list(vehicle_ids)))
            return {row.vehicle_id: _model(row) for row in conn.execute(query)}

        return transactions.read(self.engine, read) if vehicle_ids else {}

    def page(
        self, after: str | None = None, limit: int = 100, stubborn: bool | None = None
    ) -> list[DriverModelRecord]:
        def read(conn: Connection) -> list[DriverModelRecord]:
            query = select(DriverModelRow).order_by(DriverModelRow.vehicle_id)
            if after is not None:
                query = query.where(DriverModelRow.vehicle_id > after)
            if stubborn is not None:
                query = query.where(DriverModelRow.stubborn == stubborn)
            return [_model(r) for r in conn.execute(query.limit(_limit(limit)))]

        return transactions.read(self.engine, read)

    def evidence(
        self, vehicle_id: str, after_seq: int | None = None, limit: int = 100
    ) -> list[EvidenceRecord]:
        """The driver's evidence, oldest first, a page after ``after_seq``."""

        def read(conn: Connection) -> list[EvidenceRecord]:
            query = (
                select(DriverEvidenceRow)
                .where(DriverEvidenceRow.vehicle_id == vehicle_id)
                .order_by(DriverEvidenceRow.seq)
            )
            if after_seq is not None:
                query = query.where(DriverEvidenceRow.seq > after_seq)
            return [_evidence(r) for r in conn.execute(query.limit(_limit(limit)))]

        return transactions.read(self.engine, read)

    def learn(
        self, vehicle_id: str, maneuver_id: str, evidence: dict[str, Any], learned_from: Update
    ) -> DriverModelRecord:
        """Add one maneuver's evidence to the driver's model (``learned_from`` computes the new
        model from the stored one, inside the write). Evidence already recorded for this
        maneuver leaves the model as it is."""
        now_us = int(self._clock() * 1_000_000)

        def write(conn: Connection) -> DriverModelRecord:
            done = conn.execute(
                select(DriverEvidenceRow.seq).where(
                    DriverEvidenceRow.vehicle_id == vehicle_id,
                    DriverEvidenceRow.maneuver_id == maneuver_id,
                )
            ).first()
            current = conn.execute(
                select(DriverModelRow)
                .where(DriverModelRow.vehicle_id == vehicle_id)
                .with_for_update()  # replicas ending two maneuvers of one driver queue here
            ).first()
            if done is not None:
                assert current is not None, "evidence without its model"
                return _model(current)
            learned = learned_from(None if current is None else json.loads(current.model_json))
            version = 1 if current is None else int(current.version) + 1
            values = {
                "model_json": json.dumps(learned.model, sort_keys=True),
                "stubborn": learned.stubborn,
                "maneuvers": learned.maneuvers,
                "updated_at_us": now_us,
                "version": version,
            }
            if current is None:
                conn.execute(insert(DriverModelRow).values(vehicle_id=vehicle_id, **values))
            else:
                moved = conn.execute(
                    update(DriverModelRow)
                    .where(
                        DriverModelRow.vehicle_id == vehicle_id,
                        DriverModelRow.version == current.version,
                    )
                    .values(**values)
                )
                assert moved.rowcount == 1, "the model moved under a write transaction"
            conn.execute(
                insert(DriverEvidenceRow).values(
                    vehicle_id=vehicle_id,
                    maneuver_id=maneuver_id,
                    seq=version,
                    evidence_json=json.dumps(evidence, sort_keys=True),
                    stubborn_after=learned.stubborn,
                    recorded_at_us=now_us,
                )
            )
            row = conn.execute(
                select(DriverModelRow).where(DriverModelRow.vehicle_id == vehicle_id)
            ).one()
            stored = _model(row)
            assert stored.version == version  # a version moved by exactly one
            return stored

        try:
            return transactions.write(self.engine, write)
        except ConstraintViolation:  # another replica inserted the first model or this
            return transactions.write(self.engine, write)  # evidence: read it back
