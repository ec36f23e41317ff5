"""The ledger service: wallets, refundable tolls, assessments, audit and verify.

Usage::

    ledger = create_ledger("sqlite:///ledger.sqlite3")
    ledger.create_wallet("hdv-1")
    ledger.top_up("hdv-1", 100, transfer_id="topup-1")
    ledger.open_period("p1", {"hdv-1": 20, "cav-2": 0})
    ledger.record_assessments("p1", 1, 0.02, [AssessmentRow("hdv-1", 0.01, 0.8, 0.9, 0.7, 1.5)])
    settlement = ledger.close_period("p1")
    assert ledger.verify().clean

Every write runs in one database transaction that first locks the chain-head
row, so writes are serialized and the hash chain never forks. Every write is
idempotent by a key (transfer id, period id, or period id and tick), which
also makes the bounded retry after a lost connection safe. The period life cycle
(open, assess, close, expire) is ``ledger.periods``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from sqlalchemy import Connection, Engine, insert, or_, select, update
from sqlalchemy.exc import IntegrityError

from db import transactions
from db.base import Base
from db.engine import make_engine
from ledger import periods, queries
from ledger.accounts import ESCROW, ISSUANCE, POOL, SYSTEM_ACCOUNTS, new_account, wallet_code
from ledger.errors import IdempotencyConflict, InvalidInput, NotFound
from ledger.journal import GENESIS_HASH, ChainCursor
from ledger.models import Account, AccountKind, ChainHead, TransferKind
from ledger.postings import WriteTx, check_unresolved
from ledger.rules import ChargeRule
from ledger.schemas import (
    AccountRead,
    AssessmentRead,
    AssessmentRow,
    ControllerState,
    ControllerTickRead,
    Page,
    PeriodRead,
    Settlement,
    TickResult,
    TransferRead,
    VerifyReport,
)
from ledger.validation import (
    MAX_PARTICIPANTS,
    MAX_TICK,
    check_float,
    check_id,
    check_int,
    check_limit,
    check_tokens,
)
from ledger.verify import verify_ledger

R = TypeVar("R")


class Ledger:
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

    # ---------------------------------------------------------------- setup

    def create_schema(self) -> None:
        """Create the ledger's tables (embedded use and tests; production runs
        ``alembic upgrade head``)."""
        tables = [t for name, t in Base.metadata.tables.items() if name.startswith("ledger_")]
        Base.metadata.create_all(self.engine, tables=tables)

    def setup(self) -> None:
        """Insert the chain head and the system accounts if they are missing."""
        for attempt in range(transactions.MAX_WRITE_ATTEMPTS):
            try:
                with self.engine.begin() as conn:
                    self._insert_missing_system_rows(conn)
                return
            except IntegrityError:
                if attempt + 1 == transactions.MAX_WRITE_ATTEMPTS:
                    raise
                # A concurrent setup inserted the same rows first; look again.
                time.sleep(0.01 * (attempt + 1))

    def _insert_missing_system_rows(self, conn: Connection) -> None:
        if conn.execute(select(ChainHead.id).where(ChainHead.id == 1)).first() is None:
            conn.execute(insert(ChainHead).values(id=1, seq=0, hash=GENESIS_HASH))
        existing = set(conn.execute(select(Account.code).where(Account.vehicle_id.is_(None))))
        existing_codes = {row[0] for row in existing}
        for code, kind in SYSTEM_ACCOUNTS.items():
            if code not in existing_codes:
                conn.execute(insert(Account).values(new_account(code, kind, None, False, 0)))

    # ------------------------------------------------------------- accounts

    def create_wallet(self, vehicle_id: str, *, is_human: bool = True) -> AccountRead:
        """Create a vehicle's wallet; the same call again returns the same wallet."""
        check_id(vehicle_id, "vehicle_id")
        if not isinstance(is_human, bool):
            raise InvalidInput("is_human must be a bool")

        def operation(tx: WriteTx) -> AccountRead:
            code = wallet_code(vehicle_id)
            row = queries.account_by_code(tx.conn, code)
            if row is not None:
                if row.is_human != is_human:
                    raise IdempotencyConflict(
                        f"wallet {vehicle_id} exists with is_human={row.is_human}"
                    )
                return row
            values = new_account(code, AccountKind.WALLET, vehicle_id, is_human, tx.now_us)
            tx.conn.execute(insert(Account).values(values))
            found = queries.account_by_code(tx.conn, code)
            assert found is not None
            return found

        return self._write(operation)

    def get_wallet(self, vehicle_id: str) -> AccountRead:
        return self.get_account(wallet_code(check_id(vehicle_id, "vehicle_id")))

    def get_account(self, code: str) -> AccountRead:
        """An account by code: ``escrow``, ``pool``, ``issuance`` or ``wallet:<vehicle_id>``."""
        if not isinstance(code, str):
            raise InvalidInput("account code must be a string")
        found = self._read(lambda conn: queries.account_by_code(conn, code))
        if found is None:
            raise NotFound(f"unknown account {code}")
        return found

    # ------------------------------------------------------------ transfers

    def top_up(self, vehicle_id: str, amount_tokens: int, transfer_id: str) -> TransferRead:
        """Issue ``amount_tokens`` new tokens into a wallet (issuance -> wallet)."""
        check_id(vehicle_id, "vehicle_id")
        return self.transfer(transfer_id, ISSUANCE, wallet_code(vehicle_id), amount_tokens)

    def transfer(
        self, transfer_id: str, debit_code: str, credit_code: str, amount_tokens: int
    ) -> TransferRead:
        """A single-phase transfer between two accounts (codes as in ``get_account``)."""
        return self._simple_transfer(
            transfer_id, TransferKind.SINGLE, debit_code, credit_code, amount_tokens
        )

    def create_pending(
        self, transfer_id: str, debit_code: str, credit_code: str, amount_tokens: int
    ) -> TransferRead:
        """Reserve ``amount_tokens`` (first phase of a two-phase transfer)."""
        return self._simple_transfer(
            transfer_id, TransferKind.PENDING, debit_code, credit_code, amount_tokens
        )

    def _simple_transfer(
        self, transfer_id: str, kind: str, debit_code: str, credit_code: str, amount_tokens: int
    ) -> TransferRead:
        check_id(transfer_id, "transfer_id")
        check_tokens(amount_tokens, "amount_tokens")
        if not isinstance(debit_code, str) or not isinstance(credit_code, str):
            raise InvalidInput("account codes must be strings")
        if debit_code == credit_code:
            raise InvalidInput("debit and credit accounts must differ")

        def operation(tx: WriteTx) -> TransferRead:
            existing = tx.find_transfers([transfer_id]).get(transfer_id)
            if existing is not None:  # a replay: compare bodies, whatever the accounts are
                ids = queries.account_ids(tx.conn, [debit_code, credit_code])
                body = (kind, ids.get(debit_code), ids.get(credit_code), amount_tokens, None)
                replay = _replay(tx, transfer_id, body)
                assert replay is not None
                return replay
            accounts = tx.lock_accounts([debit_code, credit_code])
            debit, credit = accounts[debit_code], accounts[credit_code]
            row = tx.add(transfer_id, kind, debit, credit, amount_tokens)
            tx.flush()
            return queries.transfer_read(row)

        return self._write(operation)

    def post_pending(
        self, transfer_id: str, pending_id: str, amount_tokens: int | None = None
    ) -> TransferRead:
        """Post a pending transfer, fully or partially; the rest goes back."""
        check_id(transfer_id, "transfer_id")
        check_id(pending_id, "pending_id")
        if amount_tokens is not None:
            check_tokens(amount_tokens, "amount_tokens")
        return self._resolve(transfer_id, TransferKind.POST, pending_id, amount_tokens)

    def void_pending(self, transfer_id: str, pending_id: str) -> TransferRead:
        """Void a pending transfer: everything it reserved goes back."""
        check_id(transfer_id, "transfer_id")
        check_id(pending_id, "pending_id")
        return self._resolve(transfer_id, TransferKind.VOID, pending_id, None)

    def _resolve(
        self, transfer_id: str, kind: str, pending_id: str, amount_tokens: int | None
    ) -> TransferRead:
        def operation(tx: WriteTx) -> TransferRead:
            found = tx.find_transfers([pending_id, transfer_id])
            pending = found.get(pending_id)
            if pending is None and transfer_id in found:
                raise IdempotencyConflict(f"transfer {transfer_id} exists with another body")
            if pending is None:
                raise NotFound(f"unknown pending transfer {pending_id}")
            amount = pending["amount_tokens"] if amount_tokens is None else amount_tokens
            body = (kind, pending["debit_account_id"], pending["credit_account_id"], amount)
            replay = _replay(tx, transfer_id, (*body, pending_id))
            if replay is not None:
                return replay
            if pending["period_id"] is not None:
                raise InvalidInput(f"{pending_id} is a toll: it is settled by its period")
            check_unresolved(tx, pending)
            if amount > pending["amount_tokens"]:
                raise InvalidInput(
                    f"cannot post {amount} tokens of a {pending['amount_tokens']}-token pending"
                )
            tx.lock_account_ids([pending["debit_account_id"], pending["credit_account_id"]])
            debit = tx.account_by_id(pending["debit_account_id"])
            credit = tx.account_by_id(pending["credit_account_id"])
            row = tx.add(transfer_id, kind, debit, credit, amount, pending=pending)
            tx.flush()
            return queries.transfer_read(row)

        return self._write(operation)

    def get_transfer(self, transfer_id: str) -> TransferRead:
        check_id_or_derived(transfer_id)
        found = self._read(lambda conn: queries.transfer_by_id(conn, transfer_id))
        if found is None:
            raise NotFound(f"unknown transfer {transfer_id}")
        return found

    # -------------------------------------------------------------- periods

    def open_period(
        self,
        period_id: str,
        tolls: Mapping[str, int],
        *,
        rule: ChargeRule | None = None,
        redistribute: bool | None = None,
        timeout_s: float | None = None,
    ) -> PeriodRead:
        """Open a driving period: each human driver commits its toll (wallet -> escrow).

        ``tolls`` maps every participating vehicle to its toll; CAVs commit
        nothing, whatever toll is given for them (their entry is stored as 0).
        ``rule``, ``redistribute`` and ``timeout_s`` default to the ledger's; the
        period keeps them frozen to its end. The same call again returns the
        period; other tolls raise a conflict.
        """
        check_id(period_id, "period_id")
        if not isinstance(tolls, Mapping) or not 1 <= len(tolls) <= MAX_PARTICIPANTS:
            raise InvalidInput(f"tolls must map 1 to {MAX_PARTICIPANTS} vehicle ids to tokens")
        for vehicle_id, toll_tokens in tolls.items():
            check_id(vehicle_id, "vehicle_id")
            check_tokens(toll_tokens, f"toll_tokens of {vehicle_id}", minimum=0)
        timeout = self.period_timeout_s if timeout_s is None else timeout_s
        check_float(timeout, "timeout_s", low=0.0)
        if rule is not None and not isinstance(rule, ChargeRule):
            raise InvalidInput("rule must be a ChargeRule")
        frozen_rule = self.charge_rule if rule is None else rule
        shared = self.redistribute if redistribute is None else bool(redistribute)
        return self._write(
            lambda tx: periods.open_period(tx, period_id, tolls, frozen_rule, shared, timeout)
        )

    def get_period(self, period_id: str) -> PeriodRead:
        check_id(period_id, "period_id")
        found = self._read(lambda conn: queries.period_read(conn, period_id))
        if found is None:
            raise NotFound(f"unknown period {period_id}")
        return found

    def record_assessments(
        self,
        period_id: str,
        k: int,
        global_cost: float,
        rows: Sequence[AssessmentRow | Mapping[str, Any]],
    ) -> TickResult:
        """Append tick k's assessment of each listed driver and charge the toll.

        ``global_cost`` is C after the tick's update; each row has c_i after it, M_i(k),
        M̄_i(k), P_i(k) and the error (docs/ledger.md, "Controller state").
        The ledger computes each tick's charge with the period's ``ChargeRule``.
        The same (period, k) again with the same rows returns the first result.
        """
        check_id(period_id, "period_id")
        check_int(k, "k", 0, MAX_TICK)
        global_cost = check_float(global_cost, "global_cost")
        inputs = periods.check_rows(rows)
        return self._write(lambda tx: periods.record_tick(tx, period_id, k, global_cost, inputs))

    def close_period(self, period_id: str) -> Settlement:
        """Settle a period: charges posted and moved to the pool, the rest voided back.

        A driver that complied with every request gets its whole toll back.
        With redistribution on, the collected charges go back out of the pool
        (see ``ledger.rules``). Closing a closed period returns its settlement.
        """
        check_id(period_id, "period_id")
        return self._write(lambda tx: periods.close_period(tx, period_id))

    def expire_period(self, period_id: str) -> Settlement:
        """Expire an open period now: every toll goes back in full."""
        check_id(period_id, "period_id")
        return self._write(lambda tx: periods.expire_period(tx, period_id))

    def expire_due_periods(self, *, limit: int = 100) -> list[str]:
        """Expire (full refund) up to ``limit`` open periods past their deadline."""
        check_limit(limit)
        return self._write(lambda tx: periods.expire_due(tx, limit))

    def settlement(self, period_id: str) -> Settlement:
        """How a period stands: accrued charges while open, the result once resolved."""
        self.get_period(period_id)
        return self._read(lambda conn: queries.settlement(conn, period_id))

    # ----------------------------------------------------------- controller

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
        self, period_id: str, *, after_k: int = -1, limit: int = 100
    ) -> Page[ControllerTickRead]:
        """C(k) of each recorded tick, in order, one page at a time."""
        check_id(period_id, "period_id")
        check_int(after_k, "after_k", -1, MAX_TICK)
        check_limit(limit)
        self.get_period(period_id)
        return self._read(lambda conn: queries.controller_history(conn, period_id, after_k, limit))

    # ---------------------------------------------------------------- audit

    def wallet_entries(
        self, vehicle_id: str, *, after_seq: int = 0, limit: int = 100
    ) -> Page[TransferRead]:
        """A wallet's transfers in journal order, one page at a time."""
        return self.account_entries(
            wallet_code(check_id(vehicle_id, "vehicle_id")), after_seq=after_seq, limit=limit
        )

    def account_entries(
        self, code: str, *, after_seq: int = 0, limit: int = 100
    ) -> Page[TransferRead]:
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

    def period_transfers(
        self, period_id: str, *, after_seq: int = 0, limit: int = 100
    ) -> Page[TransferRead]:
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
    ) -> Page[AssessmentRead]:
        """A period's assessments in journal order."""
        check_int(after_seq, "after_seq", 0, 2**62)
        check_limit(limit)
        self.get_period(period_id)
        return self._read(lambda conn: queries.assessments_page(conn, period_id, after_seq, limit))

    def totals(self) -> dict[str, int]:
        """Sum of each counter over all accounts (debits equal credits when sound)."""
        return self._read(queries.totals)

    def verify(self) -> VerifyReport:
        """Recompute the hash chain, the conservation sums and every balance."""
        return self._read(verify_ledger, snapshot=True)

    # ------------------------------------------------------------ machinery

    def _now_us(self) -> int:
        return int(self._clock() * 1_000_000)

    def _read(self, operation: Callable[[Connection], R], *, snapshot: bool = False) -> R:
        return transactions.read(self.engine, operation, snapshot=snapshot)

    def _write(self, operation: Callable[[WriteTx], R]) -> R:
        """Run ``operation`` in one transaction holding the chain head, with bounded retry."""

        def transaction(conn: Connection) -> R:
            head = conn.execute(
                select(ChainHead.seq, ChainHead.hash).where(ChainHead.id == 1).with_for_update()
            ).first()
            if head is None:
                raise NotFound("the ledger is not set up: run setup() first")
            tx = WriteTx(conn, ChainCursor(head.seq, head.hash), self._now_us())
            result = operation(tx)
            if tx.chain.seq != head.seq:
                conn.execute(
                    update(ChainHead)
                    .where(ChainHead.id == 1)
                    .values(seq=tx.chain.seq, hash=tx.chain.hash)
                )
            return result

        return transactions.write(self.engine, transaction)


def create_ledger(url: str, *, create_schema: bool = True, **options: Any) -> Ledger:
    """A ready ledger on ``url``; ``create_schema=False`` when Alembic manages it."""
    ledger = Ledger(make_engine(url), **options)
    if create_schema:
        ledger.create_schema()
    ledger.setup()
    return ledger


def check_id_or_derived(transfer_id: Any) -> str:
    """Client ids, or the ledger's own ``period:kind:vehicle`` ids."""
    if not isinstance(transfer_id, str) or not transfer_id:
        raise InvalidInput("transfer_id must be a non-empty string")
    for part in transfer_id.split(":"):
        check_id(part, "transfer_id part")
    return transfer_id


def _replay(tx: WriteTx, transfer_id: str, body: tuple[Any, ...]) -> TransferRead | None:
    """The first result for a replayed id with the same body; conflict otherwise.

    None when the id is new.
    """
    existing = tx.find_transfers([transfer_id]).get(transfer_id)
    if existing is None:
        return None
    stored = (
        existing["kind"],
        existing["debit_account_id"],
        existing["credit_account_id"],
        existing["amount_tokens"],
        existing["pending_id"],
    )
    if stored != body:
        raise IdempotencyConflict(f"transfer {transfer_id} exists with another body")
    return queries.transfer_read(existing)


__all__ = ["ESCROW", "ISSUANCE", "POOL", "AssessmentRow", "ChargeRule", "Ledger", "create_ledger"]
