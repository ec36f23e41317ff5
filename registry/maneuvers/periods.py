"""The periods the maneuvers may use, as the registry keeps them: the CAV a period is
opened for and the fleets it admits (the ledger keeps its money). A period's binding
commits with the ledger's opening of it (``db.unit``)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TypeVar

from sqlalchemy import Connection, Engine, insert, select

from db import transactions
from db.errors import AlreadyExists
from db.unit import Part
from registry.maneuvers.models import PeriodCavRow, PeriodFleetRow

R = TypeVar("R")


class PeriodStore:
    def __init__(self, engine: Engine, clock: Callable[[], float] = time.time) -> None:
        self.engine = engine
        self._clock = clock

    def _now_us(self) -> int:
        return int(self._clock() * 1_000_000)

    def open(
        self, period_id: str, cav_id: str | None, fleets: Sequence[str], carrying: Part[R]
    ) -> R:
        """The period opened for this CAV (None: for any), admitting these fleets' CAVs
        only (none: every fleet), and ``carrying``, the ledger's opening of it
        (``db.unit``), in one transaction: all of it or nothing. The same binding and
        fleets again are no change; others are a conflict (``AlreadyExists``)."""

        def write(conn: Connection) -> R:
            if cav_id is not None:
                self._bind(conn, period_id, cav_id)
            if fleets:
                self._admit(conn, period_id, fleets)
            return carrying.run(conn)

        return transactions.write(self.engine, write, refused=AlreadyExists)

    def _bind(self, conn: Connection, period_id: str, cav_id: str) -> None:
        bound = conn.execute(
            select(PeriodCavRow.cav_id).where(PeriodCavRow.period_id == period_id)
        ).scalar()
        if bound is None:
            conn.execute(
                insert(PeriodCavRow).values(
                    period_id=period_id, cav_id=cav_id, created_at_us=self._now_us()
                )
            )
        elif bound != cav_id:
            raise AlreadyExists(f"period {period_id!r} is opened for CAV {bound!r}")

    @staticmethod
    def _admit(conn: Connection, period_id: str, fleets: Sequence[str]) -> None:
        stored = set(
            conn.execute(
                select(PeriodFleetRow.fleet).where(PeriodFleetRow.period_id == period_id)
            ).scalars()
        )
        if stored and stored != set(fleets):
            raise AlreadyExists(f"period {period_id!r} admits fleets {sorted(stored)}")
        if not stored:
            rows = [{"period_id": period_id, "fleet": f} for f in sorted(set(fleets))]
            conn.execute(insert(PeriodFleetRow), rows)

    def fleets(self, period_ids: Sequence[str]) -> dict[str, frozenset[str]]:
        """The fleets each listed trip admits (trips that admit every fleet left out)."""

        def read(conn: Connection) -> dict[str, frozenset[str]]:
            rows = conn.execute(
                select(PeriodFleetRow.period_id, PeriodFleetRow.fleet).where(
                    PeriodFleetRow.period_id.in_(period_ids)
                )
            )
            found: dict[str, set[str]] = {}
            for period_id, fleet in rows:
                found.setdefault(period_id, set()).add(fleet)
            return {p: frozenset(f) for p, f in found.items()}

        return transactions.read(self.engine, read) if period_ids else {}

    def cav(self, period_id: str) -> str | None:
        def read(conn: Connection) -> str | None:
            found = conn.execute(
                select(PeriodCavRow.cav_id).where(PeriodCavRow.period_id == period_id)
            ).scalar()
            return None if found is None else str(found)

        return transactions.read(self.engine, read)

    def cavs(self, period_ids: Sequence[str]) -> dict[str, str]:
        """The CAV each listed period is opened for (periods opened for none left out)."""

        def read(conn: Connection) -> dict[str, str]:
            rows = conn.execute(
                select(PeriodCavRow.period_id, PeriodCavRow.cav_id).where(
                    PeriodCavRow.period_id.in_(period_ids)
                )
            )
            return {period_id: cav_id for period_id, cav_id in rows}

        return transactions.read(self.engine, read) if period_ids else {}
