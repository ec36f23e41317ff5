"""Every read of the ledger: accounts, transfers, periods, the controller's state and
history, the auditors' pages, the totals and the verification; each one read transaction
(``db.transactions.read``). ``ledger.service.Ledger`` adds the writes."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TypeVar

from sqlalchemy import Connection, Engine, or_

from db import transactions
from ledger import checkpoints, queries, sealing
from ledger.accounts import wallet_code
from ledger.checkpoints import Checkpoint
from ledger.errors import InvalidInput, NotFound
from ledger.schemas import (
    AccountEntryRecord,
    AccountRecord,
    BlockRecord,
    ChargedAssessment,
    ControllerState,
    ControllerTickRecord,
    PeriodRecord,
    RecordPage,
    Settlement,
    TransferRecord,
    VerifyReport,
)
from ledger.validation import (
    MAX_TICK,
    check_id,
    check_id_or_derived,
    check_int,
    check_limit,
    check_maneuver_id,
)
from ledger.verify import verify_ledger

R = TypeVar("R")


class LedgerReads:
    """The ledger's reads on its engine (SQLite file or PostgreSQL)."""

    engine: Engine
    _clock: Callable[[], float]

    def get_wallet(self, vehicle_id: str) -> AccountRecord:
        return self.get_account(wallet_code(check_id(vehicle_id, "vehicle_id")))

    def get_account(self, code: str) -> AccountRecord:
        """An account by code: ``escrow``, ``pool``, ``issuance`` or ``wallet:<vehicle_id>``."""
        if not isinstance(code, str):
            raise InvalidInput("account code must be a string")
        found = self._read(lambda conn: queries.account_by_code(conn, code))
        if found is None:
            raise NotFound(f"unknown account {code}")
        return found

    def get_transfer(self, transfer_id: str) -> TransferRecord:
        check_id_or_derived(transfer_id)
        found = self._read(lambda conn: queries.transfer_by_id(conn, transfer_id))
        if found is None:
            raise NotFound(f"unknown transfer {transfer_id}")
        return found

    def get_period(self, period_id: str) -> PeriodRecord:
        check_id(period_id, "period_id")
        found = self._read(lambda conn: queries.period_read(conn, period_id))
        if found is None:
            raise NotFound(f"unknown period {period_id}")
        return found

    def open_trips(self, vehicle_ids: Sequence[str]) -> dict[str, list[str]]:
        """The open periods each listed driver holds a toll in and that have not passed
        their deadline (its trips), the latest opened first; a driver on none is left out."""
        ids = [check_id(v, "vehicle_id") for v in vehicle_ids]
        now = self._now_us()
        return self._read(lambda conn: queries.open_trips(conn, ids, now)) if ids else {}

    def last_tick(self, period_id: str, maneuver_id: str = "") -> int | None:
        """The last tick k of the maneuver assessed in the period (None: none yet)."""
        check_id(period_id, "period_id")
        return self._read(lambda conn: queries.last_k(conn, period_id, maneuver_id))

    def settlement(self, period_id: str) -> Settlement:
        """How a period stands: accrued charges while open, the result once resolved."""
        self.get_period(period_id)
        return self._read(lambda conn: queries.settlement(conn, period_id))

    def controller_state(self, period_id: str | None = None) -> ControllerState:
        """The last C(k) and every driver's last c_i(k), M̄_i, P_i of a period.

        Without ``period_id``: of the period that recorded the latest tick.
        """
        if period_id is not None:
            check_id(period_id, "period_id")
        found = self._read(lambda conn: queries.controller_state(conn, period_id))
        if found is None:
            raise NotFound("no assessment recorded" + (f" for {period_id}" if period_id else ""))
        return found

    def controller_history(
        self,
        period_id: str,
        *,
        after_k: int = -1,
        limit: int = 100,
        maneuver_id: str | None = None,
    ) -> RecordPage[ControllerTickRecord]:
        """C(k) of each recorded tick (of each maneuver, or of one) by k, a page at a time."""
        check_id(period_id, "period_id")
        check_maneuver_id(maneuver_id)
        check_int(after_k, "after_k", -1, MAX_TICK)
        check_limit(limit)
        self.get_period(period_id)
        return self._read(
            lambda conn: queries.controller_history(conn, period_id, after_k, limit, maneuver_id)
        )

    def wallet_entries(
        self, vehicle_id: str, *, after_seq: int = 0, limit: int = 100
    ) -> RecordPage[TransferRecord]:
        """A wallet's transfers in journal order, one page at a time."""
        return self.account_entries(
            wallet_code(check_id(vehicle_id, "vehicle_id")), after_seq=after_seq, limit=limit
        )

    def account_entries(
        self, code: str, *, after_seq: int = 0, limit: int = 100
    ) -> RecordPage[TransferRecord]:
        check_int(after_seq, "after_seq", 0, 2**62)
        check_limit(limit)
        account = self.get_account(code)
        return self._read(
            lambda conn: queries.transfers_page(
                conn,
                or_(
                    queries.TRANSFER.c.debit_account_id == account.id,
                    queries.TRANSFER.c.credit_account_id == account.id,
                ),
                after_seq,
                limit,
            )
        )

    def account_history(
        self, code: str, *, after_seq: int = 0, limit: int = 100
    ) -> RecordPage[AccountEntryRecord]:
        """An account's entries in journal order, each with the balance right after it."""
        account = self.get_account(code)
        page = self.account_entries(code, after_seq=after_seq, limit=limit)
        return RecordPage([queries.entry_read(t, account.id) for t in page.items], page.next_after)

    def wallet_history(
        self, vehicle_id: str, *, after_seq: int = 0, limit: int = 100
    ) -> RecordPage[AccountEntryRecord]:
        return self.account_history(
            wallet_code(check_id(vehicle_id, "vehicle_id")), after_seq=after_seq, limit=limit
        )

    def period_transfers(
        self, period_id: str, *, after_seq: int = 0, limit: int = 100
    ) -> RecordPage[TransferRecord]:
        """A period's commits and settlements in journal order."""
        check_int(after_seq, "after_seq", 0, 2**62)
        check_limit(limit)
        self.get_period(period_id)
        return self._read(
            lambda conn: queries.transfers_page(
                conn, queries.TRANSFER.c.period_id == period_id, after_seq, limit
            )
        )

    def period_assessments(
        self, period_id: str, *, after_seq: int = 0, limit: int = 100
    ) -> RecordPage[ChargedAssessment]:
        """A period's assessments in journal order."""
        check_int(after_seq, "after_seq", 0, 2**62)
        check_limit(limit)
        self.get_period(period_id)
        return self._read(lambda conn: queries.assessments_page(conn, period_id, after_seq, limit))

    def toll_totals(self) -> dict[str, int]:
        """Every human driver's tolls in all: ``committed_tokens``, ``forfeited_tokens``
        (charged so far in an open period) and ``refunded_tokens`` (given back by a
        resolved one)."""
        return self._read(queries.toll_totals)

    def totals(self) -> dict[str, int]:
        """Sum of each counter over all accounts (debits equal credits when sound)."""
        return self._read(queries.totals)

    def latest_block(self) -> BlockRecord | None:
        """The last sealed block (what a checkpoint signs), None before the first seal."""
        return self._read(sealing.latest_block)

    def verify(
        self, *, against: Sequence[Checkpoint] = (), trusted_keys: Sequence[str] = ()
    ) -> VerifyReport:
        """Recompute every row hash, the blocks, the conservation sums and every balance.

        ``against``: signed checkpoints (``ledger.checkpoints.Checkpoint``) made
        earlier and kept outside the database; each must verify by one of
        ``trusted_keys`` (hex public keys, required) and its block must still be stored
        with the same hash. That catches a rewrite that recomputed every hash.
        """
        checkpoints.require_trusted_keys(against, trusted_keys)
        report = self._read(verify_ledger, snapshot=True)
        if not against:
            return report
        return self._read(
            lambda conn: checkpoints.check_checkpoints(
                conn, report, list(against), list(trusted_keys)
            ),
            snapshot=True,
        )

    def _now_us(self) -> int:
        return int(self._clock() * 1_000_000)

    def _read(self, operation: Callable[[Connection], R], *, snapshot: bool = False) -> R:
        return transactions.read(self.engine, operation, snapshot=snapshot)
