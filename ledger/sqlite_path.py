"""The ledger's write operations on SQLite, in Python (``ledger.transfers``,
``ledger.periods``, ``ledger.sealing``) with the same rows and checks as the PL/pgSQL
functions of ``ledger.pg_path``.

SQLite's ``BEGIN IMMEDIATE`` already serializes writers, so the head row's counters hand
out the transaction number and the sequence numbers of the journal.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TypeVar

from sqlalchemy import Connection, Engine, select, update
from sqlalchemy.exc import IntegrityError

from db import transactions
from db.unit import Part
from ledger import periods, sealing
from ledger.errors import ConstraintViolation, NotFound, StoreError
from ledger.journal import JournalCursor
from ledger.models import ChainHead
from ledger.postings import WriteTx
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
from ledger.transfers import apply_transfer

R = TypeVar("R")


class SqlitePath:
    """The ledger's write operations on SQLite (``ledger.backend.Backend``)."""

    def __init__(self, engine: Engine, clock_us: Callable[[], int]) -> None:
        self.engine = engine
        self._clock_us = clock_us

    def install(self, conn: Connection) -> None:
        """Nothing to install: the operations are this module's."""

    def alone(self, part: Part[R]) -> R:
        return transactions.write(self.engine, part.run)

    def apply_single(self, item: TransferOrder) -> TransferRecord:
        return self.apply_transfers([item])[0]

    def apply_transfers(self, items: Sequence[TransferOrder]) -> list[TransferRecord]:
        def operation(tx: WriteTx) -> list[TransferRecord]:
            results = []
            for index, item in enumerate(items):
                try:
                    results.append(apply_transfer(tx, item))
                except StoreError as exc:
                    exc.batch_index = index  # type: ignore[attr-defined]
                    raise
            tx.flush()
            return results

        return self._write(operation)

    def open_period(
        self,
        period_id: str,
        tolls: Mapping[str, int],
        rule: ChargeRule,
        redistribute: bool,
        timeout_s: float,
    ) -> Part[PeriodRecord]:
        return Part(
            lambda conn: self._in(
                conn,
                lambda tx: periods.open_period(tx, period_id, tolls, rule, redistribute, timeout_s),
            )
        )

    def record_tick(
        self,
        period_id: str,
        k: int,
        global_cost: float,
        rows: list[AssessmentRow],
        maneuver_id: str,
    ) -> TickResult:
        return self._write(
            lambda tx: periods.record_tick(tx, period_id, k, global_cost, rows, maneuver_id)
        )

    def record_ticks(
        self, items: dict[str, list[AssessmentRow]], k: int, cost: float, maneuver: str
    ) -> Part[dict[str, TickResult | None]]:
        return Part(
            lambda conn: self._in(
                conn, lambda tx: periods.record_ticks(tx, k, cost, items, maneuver)
            )
        )

    def close_period(self, period_id: str) -> Settlement:
        return self._write(lambda tx: periods.close_period(tx, period_id))

    def expire_period(self, period_id: str) -> Settlement:
        return self._write(lambda tx: periods.expire_period(tx, period_id))

    def expire_due(self, limit: int) -> ExpiredRecord:
        return self._write(lambda tx: periods.expire_due(tx, limit))

    def seal(self, max_rows: int) -> BlockRecord | None:
        return transactions.write(
            self.engine, lambda conn: sealing.seal(conn, self._clock_us(), max_rows)
        )

    def _write(self, operation: Callable[[WriteTx], R]) -> R:
        """Run ``operation`` in one write transaction, with bounded retry."""
        return transactions.write(self.engine, lambda conn: self._in(conn, operation))

    def _in(self, conn: Connection | None, operation: Callable[[WriteTx], R]) -> R:
        """Run ``operation`` in the write transaction of ``conn`` (the ledger's own, or
        another store's that carries the ledger's part of a flow). A write the database
        refuses is the ledger's ``ConstraintViolation`` whoever's write it is in."""
        assert conn is not None, "on SQLite a part runs in its carrier's transaction"
        head = conn.execute(select(ChainHead.seq, ChainHead.tx).where(ChainHead.id == 1)).first()
        if head is None:
            raise NotFound("the ledger is not set up: run setup() first")
        tx = WriteTx(conn, JournalCursor(head.seq, head.tx + 1), self._clock_us())
        try:
            result = operation(tx)
        except IntegrityError as exc:
            raise ConstraintViolation(f"the database refused the write: {exc.orig}") from exc
        if tx.journal.seq != head.seq:
            conn.execute(
                update(ChainHead)
                .where(ChainHead.id == 1)
                .values(seq=tx.journal.seq, tx=tx.journal.tx_id)
            )
        return result
