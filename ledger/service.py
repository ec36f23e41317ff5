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
also makes the bounded retry after a lost connection safe.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from sqlalchemy import Connection, Engine, insert, or_, select, update
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError

from ledger import queries
from ledger.database import READ_ONLY_OPTION, is_sqlite, make_engine
from ledger.errors import (
    ConstraintViolation,
    IdempotencyConflict,
    InvalidInput,
    NotFound,
    OutOfOrder,
    PeriodClosed,
    Unavailable,
)
from ledger.journal import GENESIS_HASH, ChainCursor
from ledger.models import (
    Account,
    AccountKind,
    Assessment,
    Base,
    ChainHead,
    Period,
    PeriodStatus,
    PeriodToll,
    TransferKind,
)
from ledger.postings import LockedAccount, WriteTx, check_unresolved
from ledger.rules import ChargeRule, redistribution_shares
from ledger.schemas import (
    AccountRead,
    AssessmentRead,
    AssessmentRow,
    ControllerState,
    Page,
    PeriodRead,
    Settlement,
    TickRead,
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

ESCROW = "escrow"
POOL = "pool"
ISSUANCE = "issuance"
SYSTEM_ACCOUNTS = {
    ESCROW: AccountKind.ESCROW,
    POOL: AccountKind.POOL,
    ISSUANCE: AccountKind.ISSUANCE,
}

MAX_WRITE_ATTEMPTS = 8
"""Bounded retry of a write on lock contention or a lost connection."""

_TRANSIENT_SQLSTATES = {"40001", "40P01", "55P03"}


def wallet_code(vehicle_id: str) -> str:
    return f"wallet:{vehicle_id}"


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
        """Create the tables (embedded use; production runs ``alembic upgrade head``)."""
        Base.metadata.create_all(self.engine)

    def setup(self) -> None:
        """Insert the chain head and the system accounts if they are missing."""
        for attempt in range(MAX_WRITE_ATTEMPTS):
            try:
                with self.engine.begin() as conn:
                    self._insert_missing_system_rows(conn)
                return
            except IntegrityError:
                if attempt + 1 == MAX_WRITE_ATTEMPTS:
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
                conn.execute(insert(Account).values(_new_account(code, kind, None, False, 0)))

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
            values = _new_account(code, AccountKind.WALLET, vehicle_id, is_human, tx.now_us)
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
        self, period_id: str, tolls: Mapping[str, int], *, timeout_s: float | None = None
    ) -> PeriodRead:
        """Open a driving period: each human driver commits its toll (wallet -> escrow).

        ``tolls`` maps every participating vehicle to its toll; CAVs commit
        nothing, whatever toll is given for them (their entry is stored as 0).
        The same call again returns the period; other tolls raise a conflict.
        """
        check_id(period_id, "period_id")
        if not isinstance(tolls, Mapping) or not 1 <= len(tolls) <= MAX_PARTICIPANTS:
            raise InvalidInput(f"tolls must map 1 to {MAX_PARTICIPANTS} vehicle ids to tokens")
        for vehicle_id, toll_tokens in tolls.items():
            check_id(vehicle_id, "vehicle_id")
            check_tokens(toll_tokens, f"toll_tokens of {vehicle_id}", minimum=0)
        timeout = self.period_timeout_s if timeout_s is None else timeout_s
        check_float(timeout, "timeout_s", low=0.0)

        def operation(tx: WriteTx) -> PeriodRead:
            existing = queries.period_read(tx.conn, period_id)
            if existing is not None:
                stored = {toll.vehicle_id: toll for toll in existing.tolls}
                same = set(stored) == set(tolls) and all(
                    stored[v].toll_tokens == (toll if stored[v].is_human else 0)
                    for v, toll in tolls.items()
                )
                if not same:
                    raise IdempotencyConflict(f"period {period_id} was opened with other tolls")
                return existing
            codes = [wallet_code(vehicle_id) for vehicle_id in sorted(tolls)]
            wallets = tx.lock_accounts(codes)
            committed = {
                vehicle_id: (toll if wallets[wallet_code(vehicle_id)].is_human else 0)
                for vehicle_id, toll in tolls.items()
            }
            self._insert_period(tx, period_id, timeout)
            escrow = tx.lock_accounts([ESCROW])[ESCROW]
            toll_rows = []
            for vehicle_id in sorted(committed):
                wallet = wallets[wallet_code(vehicle_id)]
                pending_id = None
                if committed[vehicle_id] > 0:
                    pending_id = f"{period_id}:commit:{vehicle_id}"
                    tx.add(
                        pending_id,
                        TransferKind.PENDING,
                        wallet,
                        escrow,
                        committed[vehicle_id],
                        period_id=period_id,
                    )
                toll_rows.append(_toll_row(period_id, wallet, committed[vehicle_id], pending_id))
            tx.flush()
            tx.conn.execute(insert(PeriodToll), toll_rows)
            found = queries.period_read(tx.conn, period_id)
            assert found is not None
            return found

        return self._write(operation)

    def _insert_period(self, tx: WriteTx, period_id: str, timeout_s: float) -> None:
        rule = self.charge_rule
        tx.conn.execute(
            insert(Period).values(
                id=period_id,
                status=PeriodStatus.OPEN,
                opened_at_us=tx.now_us,
                expires_at_us=tx.now_us + int(timeout_s * 1_000_000),
                resolved_at_us=None,
                last_k=None,
                charge_fraction_per_tick=rule.charge_fraction_per_tick,
                deviation_exponent=rule.deviation_exponent,
                cost_weight=rule.cost_weight,
                redistribute=self.redistribute,
            )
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
        inputs = _check_assessment_rows(rows)

        def operation(tx: WriteTx) -> TickResult:
            period = tx.conn.execute(select(Period).where(Period.id == period_id)).first()
            if period is None:
                raise NotFound(f"unknown period {period_id}")
            stored = queries.tick_rows(tx.conn, period_id, k)
            if stored:
                return _replay_tick(period_id, k, global_cost, inputs, stored)
            if period.status != PeriodStatus.OPEN:
                raise PeriodClosed(f"period {period_id} is {period.status}")
            if period.last_k is not None and k <= period.last_k:
                raise OutOfOrder(f"tick {k} is not after the last tick {period.last_k}")
            return self._append_tick(tx, period, k, global_cost, inputs)

        return self._write(operation)

    def _append_tick(
        self, tx: WriteTx, period: Any, k: int, global_cost: float, inputs: list[AssessmentRow]
    ) -> TickResult:
        tolls = queries.period_tolls(tx.conn, period.id)
        unknown = sorted(row.vehicle_id for row in inputs if row.vehicle_id not in tolls)
        if unknown:
            raise NotFound(f"not participants of {period.id}: {', '.join(unknown[:10])}")
        rule = ChargeRule(
            period.charge_fraction_per_tick, period.deviation_exponent, period.cost_weight
        )
        charges: dict[str, int] = {}
        records = []
        for row in inputs:
            toll = tolls[row.vehicle_id]
            charge = rule.charge_tokens(
                toll.toll_tokens, toll.charged_tokens, row.compliance, row.individual_cost
            )
            charges[row.vehicle_id] = charge
            record: dict[str, Any] = {
                "period_id": period.id, "vehicle_id": row.vehicle_id, "k": k,
                "global_cost": global_cost, "individual_cost": row.individual_cost,
                "compliance": row.compliance, "compliance_avg": row.compliance_avg,
                "compliance_probability": row.compliance_probability, "error": row.error,
                "charge_tokens": charge, "created_at_us": tx.now_us,
            }  # fmt: skip
            tx.chain.append_assessment(record)
            records.append(record)
        tx.conn.execute(insert(Assessment), records)
        charged = [
            {"b_vehicle_id": vehicle_id, "b_charged": tolls[vehicle_id].charged_tokens + charge}
            for vehicle_id, charge in charges.items()
            if charge > 0
        ]
        if charged:
            queries.update_charged(tx.conn, period.id, charged)
        tx.conn.execute(update(Period).where(Period.id == period.id).values(last_k=k))
        return TickResult(period.id, k, charges)

    def close_period(self, period_id: str) -> Settlement:
        """Settle a period: charges posted and moved to the pool, the rest voided back.

        A driver that complied with every request gets its whole toll back.
        With redistribution on, the collected charges go back out of the pool
        (see ``ledger.rules``). Closing a closed period returns its settlement.
        """
        check_id(period_id, "period_id")

        def operation(tx: WriteTx) -> Settlement:
            period = tx.conn.execute(select(Period).where(Period.id == period_id)).first()
            if period is None:
                raise NotFound(f"unknown period {period_id}")
            if period.status == PeriodStatus.CLOSED:
                return queries.settlement(tx.conn, period_id)
            if period.status != PeriodStatus.OPEN:
                raise PeriodClosed(f"period {period_id} is {period.status}")
            self._settle(tx, period)
            return queries.settlement(tx.conn, period_id)

        return self._write(operation)

    def _settle(self, tx: WriteTx, period: Any) -> None:
        tolls = queries.period_tolls(tx.conn, period.id)
        tx.lock_account_ids([t.account_id for t in tolls.values()])
        escrow, pool = (tx.lock_accounts([ESCROW, POOL])[code] for code in (ESCROW, POOL))
        # An open period's tolls are unresolved: only the period resolves them, and
        # the UNIQUE pending_id would refuse a second resolution anyway.
        pendings = _toll_pendings(tolls, escrow)
        collected_tokens = 0
        kept_tokens: dict[str, int] = {}
        for vehicle_id, toll in sorted(tolls.items()):
            if toll.pending_transfer_id is None:
                continue
            wallet = tx.account_by_id(toll.account_id)
            pending = pendings[toll.pending_transfer_id]
            if toll.charged_tokens > 0:
                tx.add(f"{period.id}:post:{vehicle_id}", TransferKind.POST, wallet, escrow,
                       toll.charged_tokens, pending=pending, period_id=period.id)  # fmt: skip
            else:
                tx.add(f"{period.id}:void:{vehicle_id}", TransferKind.VOID, wallet, escrow,
                       toll.toll_tokens, pending=pending, period_id=period.id)  # fmt: skip
            collected_tokens += toll.charged_tokens
            kept_tokens[vehicle_id] = toll.toll_tokens - toll.charged_tokens
        if collected_tokens > 0:
            tx.add(f"{period.id}:pool", TransferKind.SINGLE, escrow, pool, collected_tokens,
                   period_id=period.id)  # fmt: skip
        if period.redistribute:
            shares = redistribution_shares(collected_tokens, kept_tokens)
            for vehicle_id, share in shares.items():
                wallet = tx.account_by_id(tolls[vehicle_id].account_id)
                tx.add(f"{period.id}:share:{vehicle_id}", TransferKind.SINGLE, pool, wallet,
                       share, period_id=period.id)  # fmt: skip
        tx.flush()
        _mark_resolved(tx, period.id, PeriodStatus.CLOSED)

    def expire_period(self, period_id: str) -> Settlement:
        """Expire an open period now: every toll goes back in full."""
        check_id(period_id, "period_id")

        def operation(tx: WriteTx) -> Settlement:
            period = tx.conn.execute(select(Period).where(Period.id == period_id)).first()
            if period is None:
                raise NotFound(f"unknown period {period_id}")
            if period.status == PeriodStatus.EXPIRED:
                return queries.settlement(tx.conn, period_id)
            if period.status != PeriodStatus.OPEN:
                raise PeriodClosed(f"period {period_id} is {period.status}")
            self._expire(tx, period_id)
            return queries.settlement(tx.conn, period_id)

        return self._write(operation)

    def expire_due_periods(self, *, limit: int = 100) -> list[str]:
        """Expire (full refund) up to ``limit`` open periods past their deadline."""
        check_limit(limit)

        def operation(tx: WriteTx) -> list[str]:
            due = list(
                tx.conn.execute(
                    select(Period.id)
                    .where(Period.status == PeriodStatus.OPEN)
                    .where(Period.expires_at_us <= tx.now_us)
                    .order_by(Period.expires_at_us, Period.id)
                    .limit(limit)
                ).scalars()
            )
            for period_id in due:
                self._expire(tx, period_id)
            return due

        return self._write(operation)

    def _expire(self, tx: WriteTx, period_id: str) -> None:
        tolls = queries.period_tolls(tx.conn, period_id)
        tx.lock_account_ids([t.account_id for t in tolls.values()])
        escrow = tx.lock_accounts([ESCROW])[ESCROW]
        pendings = _toll_pendings(tolls, escrow)
        for vehicle_id, toll in sorted(tolls.items()):
            if toll.pending_transfer_id is None:
                continue
            wallet = tx.account_by_id(toll.account_id)
            tx.add(f"{period_id}:expire:{vehicle_id}", TransferKind.EXPIRE, wallet, escrow,
                   toll.toll_tokens, pending=pendings[toll.pending_transfer_id],
                   period_id=period_id)  # fmt: skip
        tx.flush()
        _mark_resolved(tx, period_id, PeriodStatus.EXPIRED)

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
    ) -> Page[TickRead]:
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
        try:
            with self.engine.connect() as conn:
                conn = conn.execution_options(**{READ_ONLY_OPTION: True})
                if snapshot and not is_sqlite(self.engine):
                    conn = conn.execution_options(isolation_level="REPEATABLE READ")
                with conn.begin():
                    return operation(conn)
        except OperationalError as exc:
            raise Unavailable(f"database unavailable: {exc.orig}") from exc

    def _write(self, operation: Callable[[WriteTx], R]) -> R:
        """Run ``operation`` in one transaction holding the chain head, with bounded retry."""
        for attempt in range(MAX_WRITE_ATTEMPTS):
            try:
                with self.engine.begin() as conn:
                    head = conn.execute(
                        select(ChainHead.seq, ChainHead.hash)
                        .where(ChainHead.id == 1)
                        .with_for_update()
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
            except IntegrityError as exc:
                raise ConstraintViolation(f"the database refused the write: {exc.orig}") from exc
            except OperationalError as exc:
                if not _transient(exc):
                    raise Unavailable(f"database unavailable: {exc.orig}") from exc
                if attempt + 1 == MAX_WRITE_ATTEMPTS:
                    raise Unavailable(f"database busy after {attempt + 1} attempts") from exc
                time.sleep(random.uniform(0.005, 0.02) * (2**attempt))
        raise AssertionError("unreachable")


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


def _transient(exc: DBAPIError) -> bool:
    if exc.connection_invalidated:
        return True
    if getattr(exc.orig, "sqlstate", None) in _TRANSIENT_SQLSTATES:
        return True
    message = str(exc.orig).lower()
    return "database is locked" in message or "database is busy" in message


def _new_account(
    code: str, kind: str, vehicle_id: str | None, is_human: bool, now_us: int
) -> dict[str, Any]:
    return {
        "code": code,
        "kind": kind,
        "vehicle_id": vehicle_id,
        "is_human": is_human,
        "debits_pending_tokens": 0,
        "debits_posted_tokens": 0,
        "credits_pending_tokens": 0,
        "credits_posted_tokens": 0,
        "created_at_us": now_us,
    }


def _toll_row(
    period_id: str, wallet: LockedAccount, toll_tokens: int, pending_id: str | None
) -> dict[str, Any]:
    assert wallet.vehicle_id is not None
    return {
        "period_id": period_id,
        "vehicle_id": wallet.vehicle_id,
        "account_id": wallet.id,
        "is_human": wallet.is_human,
        "toll_tokens": toll_tokens,
        "charged_tokens": 0,
        "pending_transfer_id": pending_id,
    }


def _toll_pendings(tolls: Mapping[str, Any], escrow: LockedAccount) -> dict[str, dict[str, Any]]:
    """The pending transfers of a period's tolls, rebuilt from the toll rows."""
    return {
        toll.pending_transfer_id: {
            "id": toll.pending_transfer_id,
            "kind": TransferKind.PENDING,
            "debit_account_id": toll.account_id,
            "credit_account_id": escrow.id,
            "amount_tokens": toll.toll_tokens,
        }
        for toll in tolls.values()
        if toll.pending_transfer_id is not None
    }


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


def _check_assessment_rows(
    rows: Sequence[AssessmentRow | Mapping[str, Any]],
) -> list[AssessmentRow]:
    if isinstance(rows, str | bytes) or not isinstance(rows, Sequence):
        raise InvalidInput("rows must be a sequence of assessment rows")
    if not 1 <= len(rows) <= MAX_PARTICIPANTS:
        raise InvalidInput(f"a tick has 1 to {MAX_PARTICIPANTS} rows, got {len(rows)}")
    checked = []
    for raw in rows:
        if isinstance(raw, Mapping):
            raw = AssessmentRow.from_mapping(raw)
        if not isinstance(raw, AssessmentRow):
            raise InvalidInput(f"not an assessment row: {raw!r}")
        checked.append(
            AssessmentRow(
                vehicle_id=check_id(raw.vehicle_id, "vehicle_id"),
                individual_cost=check_float(raw.individual_cost, "c_i"),
                compliance=check_float(raw.compliance, "M_i", low=0.0, high=1.0),
                compliance_avg=check_float(raw.compliance_avg, "Mbar_i", low=0.0, high=1.0),
                compliance_probability=check_float(
                    raw.compliance_probability, "P_i", low=0.0, high=1.0
                ),
                error=check_float(raw.error, "error", low=0.0),
            )
        )
    vehicle_ids = [row.vehicle_id for row in checked]
    if len(set(vehicle_ids)) != len(vehicle_ids):
        raise InvalidInput("a tick lists a vehicle more than once")
    return checked


def _replay_tick(
    period_id: str,
    k: int,
    global_cost: float,
    inputs: list[AssessmentRow],
    stored: list[AssessmentRead],
) -> TickResult:
    def key(row: AssessmentRow | AssessmentRead) -> tuple[Any, ...]:
        return (row.vehicle_id, row.individual_cost, row.compliance, row.compliance_avg,
                row.compliance_probability, row.error)  # fmt: skip

    same = sorted(map(key, inputs)) == sorted(map(key, stored)) and all(
        row.global_cost == global_cost for row in stored
    )
    if not same:
        raise IdempotencyConflict(f"tick {k} of {period_id} was recorded with other values")
    return TickResult(period_id, k, {row.vehicle_id: row.charge_tokens for row in stored})


def _mark_resolved(tx: WriteTx, period_id: str, status: str) -> None:
    tx.conn.execute(
        update(Period).where(Period.id == period_id).values(status=status, resolved_at_us=tx.now_us)
    )


__all__ = ["ESCROW", "ISSUANCE", "POOL", "AssessmentRow", "ChargeRule", "Ledger", "create_ledger"]
