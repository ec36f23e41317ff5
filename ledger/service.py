"""The ledger service: wallets, refundable tolls, assessments, audit and verify (its
reads in ``ledger.reads``, its writes here).

Usage::

    ledger = create_ledger("sqlite:///ledger.sqlite3")
    ledger.create_wallet("hdv-1")
    ledger.top_up("hdv-1", 100, transfer_id="topup-1")
    ledger.open_period("p1", {"hdv-1": 20, "cav-2": 0})
    ledger.record_assessments("p1", 1, 0.02, [AssessmentRow("hdv-1", 0.01, 0.8, 0.9, 0.7, 1.5)])
    settlement = ledger.close_period("p1")
    ledger.seal()  # what a scheduler does every second or so
    assert ledger.verify().clean

The service checks its inputs and hands each write to its database's backend
(``ledger.backend``), which implements each operation once: on PostgreSQL one call of a
PL/pgSQL function (``ledger.pg_path``): one round trip, locking only the rows it changes;
on SQLite, whose writers the database serializes anyway, in Python
(``ledger.sqlite_path`` over ``ledger.transfers`` and ``ledger.periods``) with the same
rows and the same checks.
Every write is idempotent by a key (transfer id, period id, or period id and tick),
which also makes the bounded retry after a lost connection safe. The journal is
sealed in blocks (``ledger.journal``, ``seal()``) and its head can be signed
(``ledger.checkpoints``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from sqlalchemy import Connection, Engine
from sqlalchemy.exc import IntegrityError

from db import transactions
from db.base import Base
from db.engine import make_engine
from db.unit import Part
from db.upsert import insert_or
from ledger import checkpoints, periods, queries, sealing
from ledger.accounts import ESCROW, ISSUANCE, POOL, insert_system_rows, new_account, wallet_code
from ledger.backend import backend_for
from ledger.checkpoints import Checkpoint
from ledger.errors import (
    BatchFailed,
    IdempotencyConflict,
    InvalidInput,
    NotFound,
    StoreError,
)
from ledger.models import Account, AccountKind, TransferKind
from ledger.reads import LedgerReads
from ledger.rules import ChargeRule
from ledger.schemas import (
    AccountRecord,
    AssessmentRow,
    BlockRecord,
    ExpiredRecord,
    PeriodRecord,
    Settlement,
    TickResult,
    TransferOrder,
    TransferRecord,
)
from ledger.validation import (
    MAX_TICK,
    check_batch,
    check_float,
    check_id,
    check_int,
    check_limit,
    check_maneuver_id,
    check_tolls,
    check_transfer_create,
)

R = TypeVar("R")


class Ledger(LedgerReads):
    """The token ledger on one SQLAlchemy engine (SQLite file or PostgreSQL)."""

    def __init__(
        self,
        engine: Engine,
        *,
        charge_rule: ChargeRule | None = None,
        redistribute: bool = False,
        period_timeout_s: float = 3600.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.engine = engine
        self.charge_rule = charge_rule or ChargeRule()
        self.redistribute = redistribute
        self.period_timeout_s = check_float(period_timeout_s, "period_timeout_s", low=0.0)
        self._clock = clock
        self._backend = backend_for(engine, self._now_us)

    # ---------------------------------------------------------------- setup

    def create_schema(self) -> None:
        """Create the ledger's tables (embedded use and tests; production runs
        ``alembic upgrade head``)."""
        tables = [t for name, t in Base.metadata.tables.items() if name.startswith("ledger_")]
        Base.metadata.create_all(self.engine, tables=tables)

    def setup(self) -> None:
        """Insert the chain head and the system accounts if they are missing; on
        PostgreSQL, create the ledger's functions if they are missing."""
        for attempt in range(transactions.MAX_WRITE_ATTEMPTS):
            try:
                with self.engine.begin() as conn:
                    insert_system_rows(conn)
                    self._backend.install(conn)
                return
            except IntegrityError:
                if attempt + 1 == transactions.MAX_WRITE_ATTEMPTS:
                    raise
                # A concurrent setup inserted the same rows first; look again.
                time.sleep(0.01 * (attempt + 1))

    # ------------------------------------------------------------- accounts

    def create_wallet(self, vehicle_id: str, *, is_human: bool = True) -> AccountRecord:
        """Create a vehicle's wallet; the same call again returns the same wallet."""
        check_id(vehicle_id, "vehicle_id")
        if not isinstance(is_human, bool):
            raise InvalidInput("is_human must be a bool")
        code = wallet_code(vehicle_id)

        def transaction(conn: Connection) -> AccountRecord:
            row = queries.account_by_code(conn, code)
            if row is None:
                values = new_account(code, AccountKind.WALLET, vehicle_id, is_human, self._now_us())
                conn.execute(insert_or(conn, Account).values(values).on_conflict_do_nothing())
                row = queries.account_by_code(conn, code)
                assert row is not None
            if row.is_human != is_human:
                raise IdempotencyConflict(
                    f"wallet {vehicle_id} exists with is_human={row.is_human}", field="is_human"
                )
            return row

        return transactions.write(self.engine, transaction)

    # ------------------------------------------------------------ transfers

    def top_up(self, vehicle_id: str, amount_tokens: int, transfer_id: str) -> TransferRecord:
        """Issue ``amount_tokens`` new tokens into a wallet (issuance -> wallet)."""
        check_id(vehicle_id, "vehicle_id")
        return self.transfer(transfer_id, ISSUANCE, wallet_code(vehicle_id), amount_tokens)

    def transfer(
        self, transfer_id: str, debit_code: str, credit_code: str, amount_tokens: int
    ) -> TransferRecord:
        """A single-phase transfer between two accounts (codes as in ``get_account``)."""
        item = TransferOrder(
            transfer_id, TransferKind.SINGLE, debit_code, credit_code, amount_tokens
        )
        return self._one(item)

    def create_pending(
        self,
        transfer_id: str,
        debit_code: str,
        credit_code: str,
        amount_tokens: int,
        *,
        timeout_s: float | None = None,
    ) -> TransferRecord:
        """Reserve ``amount_tokens`` (first phase of a two-phase transfer).

        With ``timeout_s`` the reservation has a deadline (TigerBeetle's timeout): from
        then on it can no longer be posted or voided (``PendingExpired``), and
        ``expire_due`` gives everything back.
        """
        item = TransferOrder(
            transfer_id,
            TransferKind.PENDING,
            debit_code,
            credit_code,
            amount_tokens,
            timeout_s=timeout_s,
        )
        return self._one(item)

    def post_pending(
        self, transfer_id: str, pending_id: str, amount_tokens: int | None = None
    ) -> TransferRecord:
        """Post a pending transfer, fully or partially; the rest goes back."""
        item = TransferOrder(
            transfer_id, TransferKind.POST, pending_id=pending_id, amount_tokens=amount_tokens
        )
        return self._one(item)

    def void_pending(self, transfer_id: str, pending_id: str) -> TransferRecord:
        """Void a pending transfer: everything it reserved goes back."""
        return self._one(TransferOrder(transfer_id, TransferKind.VOID, pending_id=pending_id))

    def transfer_batch(self, transfers: Sequence[TransferOrder]) -> list[TransferRecord]:
        """Apply up to ``MAX_BATCH_TRANSFERS`` transfers all or nothing (a linked chain).

        They apply in order, so a later one may post or void a pending transfer made by
        an earlier one. A transfer whose id exists with the same body is a replay (it
        returns the stored transfer, no new effect), so the whole call can be retried.
        If any fails, none is applied: ``BatchFailed`` names its index and its error.
        """
        items = check_batch(transfers)
        try:
            return self._backend.apply_transfers(items)
        except StoreError as exc:
            index = getattr(exc, "batch_index", None)
            if index is None:  # not one transfer's failure (Unavailable, ...)
                raise
            raise BatchFailed(index, exc) from exc

    def _one(self, item: TransferOrder) -> TransferRecord:
        # on PostgreSQL combined with concurrent callers' (ledger.combine)
        return self._backend.apply_single(check_transfer_create(item))

    # -------------------------------------------------------------- periods

    def open_period(
        self,
        period_id: str,
        tolls: Mapping[str, int],
        *,
        rule: ChargeRule | None = None,
        redistribute: bool | None = None,
        timeout_s: float | None = None,
    ) -> PeriodRecord:
        """Open a driving period: each human driver commits its toll (wallet -> escrow).

        ``tolls`` maps every participating vehicle to its toll; CAVs commit
        nothing, whatever toll is given for them (their entry is stored as 0).
        ``rule``, ``redistribute`` and ``timeout_s`` default to the ledger's; the
        period keeps them frozen to its end. The same call again returns the
        period; other tolls raise a conflict naming the first difference.
        """
        opening = self.opening(
            period_id, tolls, rule=rule, redistribute=redistribute, timeout_s=timeout_s
        )
        return self._backend.alone(opening)

    def opening(
        self,
        period_id: str,
        tolls: Mapping[str, int],
        *,
        rule: ChargeRule | None = None,
        redistribute: bool | None = None,
        timeout_s: float | None = None,
    ) -> Part[PeriodRecord]:
        """``open_period`` as the part another store's write carries (``db.unit``): the
        period opens in that write's transaction, or not at all."""
        check_id(period_id, "period_id")
        check_tolls(tolls)
        timeout = self.period_timeout_s if timeout_s is None else timeout_s
        check_float(timeout, "timeout_s", low=0.0)
        if rule is not None and not isinstance(rule, ChargeRule):
            raise InvalidInput("rule must be a ChargeRule")
        frozen_rule = self.charge_rule if rule is None else rule
        shared = self.redistribute if redistribute is None else bool(redistribute)
        return self._backend.open_period(period_id, tolls, frozen_rule, shared, timeout)

    def record_assessments(
        self,
        period_id: str,
        k: int,
        global_cost: float,
        rows: Sequence[AssessmentRow | Mapping[str, Any]],
        *,
        maneuver_id: str = "",
    ) -> TickResult:
        """Append tick k (of ``maneuver_id``) of each listed driver and charge the toll.

        ``global_cost`` is C after the tick's update; each row has c_i after it, M_i(k),
        M̄_i(k), P_i(k) and the error (docs/ledger.md, "Controller state").
        The ledger computes each tick's charge with the period's ``ChargeRule``.
        A period is a trip: a tick is keyed by (period, maneuver, k) (maneuver "": none),
        each maneuver's ticks in order; the same key and rows again give the first result.
        From the period's deadline on it takes no charge: ``PeriodExpired``.
        """
        check_id(period_id, "period_id")
        check_maneuver_id(maneuver_id)
        check_int(k, "k", 0, MAX_TICK)
        global_cost = check_float(global_cost, "global_cost")
        inputs = periods.check_rows(rows)
        return self._backend.record_tick(period_id, k, global_cost, inputs, maneuver_id)

    def record_ticks(
        self,
        k: int,
        global_cost: float,
        groups: Mapping[str, Sequence[AssessmentRow]],
        *,
        maneuver_id: str = "",
    ) -> dict[str, TickResult | None]:
        """Tick k of one maneuver in several periods (its drivers' own trips), each as
        ``record_assessments`` records it, in one transaction; a period closed or past its
        deadline takes none (None)."""
        assessing = self.assessing(k, global_cost, groups, maneuver_id=maneuver_id)
        return self._backend.alone(assessing)

    def assessing(
        self,
        k: int,
        global_cost: float,
        groups: Mapping[str, Sequence[AssessmentRow]],
        *,
        maneuver_id: str = "",
    ) -> Part[dict[str, TickResult | None]]:
        """``record_ticks`` as the part a tick's save carries (``db.unit``): the tick and
        its assessment commit together; on PostgreSQL also as the function call the save's
        statement makes for the ticks it saved (an instant's ticks' calls joined as one:
        ``ledger_record_batch``)."""
        check_maneuver_id(maneuver_id)
        check_int(k, "k", 0, MAX_TICK)
        cost = check_float(global_cost, "global_cost")
        items = {check_id(p, "period_id"): periods.check_rows(rows) for p, rows in groups.items()}
        return self._backend.record_ticks(items, k, cost, maneuver_id)

    def close_period(self, period_id: str) -> Settlement:
        """Settle a period: charges posted and moved to the pool, the rest voided back.

        A driver that complied with every request gets its whole toll back.
        With redistribution on, the collected charges go back out of the pool
        (see ``ledger.rules``). Closing a closed period returns its settlement.
        From the period's deadline on, closing it expires it instead: the
        settlement's status is ``expired`` and every toll goes back in full.
        """
        check_id(period_id, "period_id")
        return self._backend.close_period(period_id)

    def expire_period(self, period_id: str) -> Settlement:
        """Expire an open period now: every toll goes back in full."""
        check_id(period_id, "period_id")
        return self._backend.expire_period(period_id)

    def expire_due(self, *, limit: int = 100) -> ExpiredRecord:
        """The scheduler's call: expire (full refund) up to ``limit`` open periods and up
        to ``limit`` client pending transfers past their deadline, oldest first.

        Call it every second or so; several processes may call it at once.
        """
        check_limit(limit)
        return self._backend.expire_due(limit)

    # -------------------------------------------------------------- journal

    def seal(self, *, max_rows: int = sealing.MAX_BLOCK_ROWS) -> BlockRecord | None:
        """Seal the journal rows of every finished transaction into the next block.

        None when there was nothing new. Call it every second or so (one block per
        call); writers never wait for it. Rows become tamper-evident once sealed.
        """
        check_int(max_rows, "max_rows", 1, sealing.MAX_BLOCK_ROWS)
        return self._backend.seal(max_rows)

    def checkpoint(self, signing_key: Ed25519PrivateKey) -> Checkpoint:
        """Seal, then sign the head block (``ledger.checkpoints``): publish the result
        outside the database and pass it to ``verify(against=...)`` later."""
        self.seal()
        block = self.latest_block()
        if block is None:
            raise NotFound("nothing to checkpoint: the journal is empty")
        return checkpoints.sign_block(block, signing_key, self._now_us())


def create_ledger(url: str, *, create_schema: bool = True, **options: Any) -> Ledger:
    """A ready ledger on ``url``; ``create_schema=False`` when Alembic manages it."""
    ledger = Ledger(make_engine(url), **options)
    if create_schema:
        ledger.create_schema()
    ledger.setup()
    return ledger


__all__ = [
    "ESCROW",
    "ISSUANCE",
    "POOL",
    "AssessmentRow",
    "ChargeRule",
    "Ledger",
    "TransferOrder",
    "create_ledger",
]
