"""The ledger's write operations, one interface over its two databases.

``ledger.service.Ledger`` checks its inputs and calls these; each backend implements each
operation once: ``ledger.pg_path.PostgresPath`` as one call of a PL/pgSQL function,
``ledger.sqlite_path.SqlitePath`` in Python. A ``Part`` is an operation another store's
write carries (``db.unit``); ``alone`` runs one where nothing carries it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Protocol, TypeVar

from sqlalchemy import Connection, Engine

from db.unit import Part
from ledger.pg_path import PostgresPath
from ledger.rules import ChargeRule
from ledger.schemas import (
    AssessmentRow,
    BlockRecord,
    ExpiredRecord,
    PeriodRecord,
    Settlement,
    TickResult,
    TransferOrder,
    TransferRecord,
)
from ledger.sqlite_path import SqlitePath

R = TypeVar("R")


class Backend(Protocol):
    def install(self, conn: Connection) -> None:
        """What the operations need in the database (in the setup's transaction)."""

    def alone(self, part: Part[R]) -> R:
        """``part`` where no other store's write carries it."""

    def apply_single(self, item: TransferOrder) -> TransferRecord: ...

    def apply_transfers(self, items: Sequence[TransferOrder]) -> list[TransferRecord]:
        """All or nothing; a failure carries the index of the transfer (``batch_index``)."""

    def open_period(
        self,
        period_id: str,
        tolls: Mapping[str, int],
        rule: ChargeRule,
        redistribute: bool,
        timeout_s: float,
    ) -> Part[PeriodRecord]: ...

    def record_tick(
        self,
        period_id: str,
        k: int,
        global_cost: float,
        rows: list[AssessmentRow],
        maneuver_id: str,
    ) -> TickResult: ...

    def record_ticks(
        self, items: dict[str, list[AssessmentRow]], k: int, cost: float, maneuver: str
    ) -> Part[dict[str, TickResult | None]]: ...

    def close_period(self, period_id: str) -> Settlement: ...

    def expire_period(self, period_id: str) -> Settlement: ...

    def expire_due(self, limit: int) -> ExpiredRecord: ...

    def seal(self, max_rows: int) -> BlockRecord | None: ...


def backend_for(engine: Engine, clock_us: Callable[[], int]) -> Backend:
    """The backend of ``engine``'s database."""
    if engine.dialect.name == "postgresql":
        return PostgresPath(engine, clock_us)
    return SqlitePath(engine, clock_us)
