"""One write transaction on SQLite: locked accounts, balance arithmetic, journal rows.

A ``WriteTx`` is created by ``ledger.sqlite_path`` inside a ``BEGIN IMMEDIATE``
transaction (SQLite's writers are serialized by the database itself). Transfers are
applied to in-memory copies of the account rows (checking the no-overdraft rule after
each one), given their sequence number and hash, and written with one multi-row INSERT
and one batched UPDATE at ``flush()``. PostgreSQL does the same in SQL
(``ledger/sql/``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, bindparam, delete, insert, select, update

from ledger.errors import (
    AlreadyResolved,
    CapacityExceeded,
    InsufficientFunds,
    NotFound,
    PendingExpired,
)
from ledger.journal import JournalCursor
from ledger.models import Account, AccountKind, PendingTimeout, Transfer, TransferKind

COUNTERS = (
    "debits_pending_tokens",
    "debits_posted_tokens",
    "credits_pending_tokens",
    "credits_posted_tokens",
)
MAX_COUNTER_TOKENS = 2**62
"""Ceiling of every account counter, half the 64-bit column's range (issuance only grows)."""


@dataclass
class LockedAccount:
    id: int
    code: str
    kind: str
    vehicle_id: str | None
    is_human: bool
    debits_pending_tokens: int
    debits_posted_tokens: int
    credits_pending_tokens: int
    credits_posted_tokens: int
    dirty: bool = False

    @property
    def balance_tokens(self) -> int:
        """The posted balance."""
        return self.credits_posted_tokens - self.debits_posted_tokens

    @property
    def available_tokens(self) -> int:
        return self.balance_tokens - self.debits_pending_tokens

    def check_no_overdraft(self) -> None:
        if self.kind != AccountKind.ISSUANCE and self.available_tokens < 0:
            raise InsufficientFunds(
                f"account {self.code} would be overdrawn by {-self.available_tokens} tokens"
            )

    def check_capacity(self) -> None:
        if any(getattr(self, name) > MAX_COUNTER_TOKENS for name in COUNTERS):
            raise CapacityExceeded(f"account {self.code} would exceed {MAX_COUNTER_TOKENS} tokens")


class WriteTx:
    """The state of one write transaction."""

    def __init__(self, conn: Connection, journal: JournalCursor, now_us: int) -> None:
        self.conn = conn
        self.journal = journal
        self.now_us = now_us
        self.accounts: dict[str, LockedAccount] = {}
        self._by_id: dict[int, LockedAccount] = {}
        self._rows: list[dict[str, Any]] = []
        self._timeouts: list[dict[str, Any]] = []
        self._resolved_timeouts: list[str] = []

    def lock_accounts(self, codes: Iterable[str]) -> dict[str, LockedAccount]:
        """Read the accounts (the transaction holds SQLite's write lock); raise NotFound
        naming the unknown ones."""
        codes = list(codes)
        wanted = sorted(set(codes) - set(self.accounts))
        if wanted:
            rows = self.conn.execute(
                select(
                    Account.id,
                    Account.code,
                    Account.kind,
                    Account.vehicle_id,
                    Account.is_human,
                    *(getattr(Account, name) for name in COUNTERS),
                )
                .where(Account.code.in_(wanted))
                .order_by(Account.id)
            ).all()
            for row in rows:
                account = LockedAccount(**row._asdict())
                self.accounts[account.code] = account
                self._by_id[account.id] = account
        missing = sorted(set(codes) - set(self.accounts))
        if missing:
            raise NotFound(f"unknown account(s): {', '.join(missing[:10])}")
        return {code: self.accounts[code] for code in codes}

    def account_by_id(self, account_id: int) -> LockedAccount:
        return self._by_id[account_id]

    def lock_account_ids(self, ids: Iterable[int]) -> None:
        wanted = sorted(set(ids) - set(self._by_id))
        if wanted:
            codes = self.conn.execute(select(Account.code).where(Account.id.in_(wanted))).scalars()
            self.lock_accounts(list(codes))

    def find_transfers(self, ids: Iterable[str]) -> dict[str, dict[str, Any]]:
        """Stored transfers by id, and those added in this transaction."""
        wanted = sorted(set(ids))
        if not wanted:
            return {}
        found = {row["id"]: row for row in self._rows if row["id"] in wanted}
        rows = self.conn.execute(
            select(*Transfer.__table__.columns).where(Transfer.id.in_(wanted))
        ).mappings()
        found.update({row["id"]: dict(row) for row in rows})
        return found

    def resolution_kind(self, pending_id: str) -> str | None:
        """How a pending transfer was resolved (post, void, expire), None if it was not."""
        for row in self._rows:
            if row["pending_id"] == pending_id:
                return str(row["kind"])
        return self.conn.execute(
            select(Transfer.kind).where(Transfer.pending_id == pending_id)
        ).scalar()

    def add(
        self,
        transfer_id: str,
        kind: str,
        debit: LockedAccount,
        credit: LockedAccount,
        amount_tokens: int,
        *,
        pending: dict[str, Any] | None = None,
        period_id: str | None = None,
        expires_at_us: int | None = None,
        timed: bool = True,
    ) -> dict[str, Any]:
        """Apply one transfer to the balances and append it to the journal. A pending
        transfer with ``expires_at_us`` gets a row of the deadline table (``timed``) for
        the expiry scan; a toll's commit carries its period's deadline in the journal but
        is resolved by its period, never on its own (``timed`` False)."""
        assert amount_tokens > 0 and debit.id != credit.id
        assert expires_at_us is None or kind == TransferKind.PENDING
        _apply(kind, debit, credit, amount_tokens, pending)
        debit.check_no_overdraft()
        debit.check_capacity()
        credit.check_capacity()
        debit.dirty = credit.dirty = True
        row: dict[str, Any] = {
            "id": transfer_id,
            "kind": kind,
            "debit_account_id": debit.id,
            "credit_account_id": credit.id,
            "amount_tokens": amount_tokens,
            "pending_id": None if pending is None else pending["id"],
            "period_id": period_id,
            "created_at_us": self.now_us,
            "expires_at_us": expires_at_us,
            "debit_balance_after_tokens": debit.balance_tokens,
            "debit_available_after_tokens": debit.available_tokens,
            "credit_balance_after_tokens": credit.balance_tokens,
            "credit_available_after_tokens": credit.available_tokens,
        }
        self.journal.append_transfer(row)
        self._rows.append(row)
        if expires_at_us is not None and timed:
            self._timeouts.append({"pending_id": transfer_id, "expires_at_us": expires_at_us})
        if pending is not None and pending.get("expires_at_us") is not None:
            self._resolved_timeouts.append(pending["id"])
        return row

    def flush(self) -> None:
        """Write the new transfers, the changed balances and the pending deadlines."""
        if self._rows:
            self.conn.execute(insert(Transfer), self._rows)
            self._rows = []
        if self._timeouts:
            self.conn.execute(insert(PendingTimeout), self._timeouts)
            self._timeouts = []
        if self._resolved_timeouts:
            self.conn.execute(
                delete(PendingTimeout).where(PendingTimeout.pending_id.in_(self._resolved_timeouts))
            )
            self._resolved_timeouts = []
        dirty = [account for account in self._by_id.values() if account.dirty]
        if dirty:
            statement = (
                update(Account)
                .where(Account.id == bindparam("b_id"))
                .values({name: bindparam(f"b_{name}") for name in COUNTERS})
            )
            params = [
                {"b_id": a.id, **{f"b_{name}": getattr(a, name) for name in COUNTERS}}
                for a in dirty
            ]
            self.conn.execute(statement, params)
            for account in dirty:
                account.dirty = False


def _apply(
    kind: str,
    debit: LockedAccount,
    credit: LockedAccount,
    amount_tokens: int,
    pending: dict[str, Any] | None,
) -> None:
    if kind == TransferKind.SINGLE:
        debit.debits_posted_tokens += amount_tokens
        credit.credits_posted_tokens += amount_tokens
        return
    if kind == TransferKind.PENDING:
        debit.debits_pending_tokens += amount_tokens
        credit.credits_pending_tokens += amount_tokens
        return
    assert pending is not None and kind in TransferKind.RESOLVING
    assert pending["debit_account_id"] == debit.id
    assert pending["credit_account_id"] == credit.id
    released_tokens = pending["amount_tokens"]
    debit.debits_pending_tokens -= released_tokens
    credit.credits_pending_tokens -= released_tokens
    if kind == TransferKind.POST:
        assert amount_tokens <= released_tokens
        debit.debits_posted_tokens += amount_tokens
        credit.credits_posted_tokens += amount_tokens
    else:
        assert amount_tokens == released_tokens


def check_unresolved(tx: WriteTx, pending: dict[str, Any]) -> None:
    if pending["kind"] != TransferKind.PENDING:
        raise NotFound(f"transfer {pending['id']} is not a pending transfer")
    resolution = tx.resolution_kind(pending["id"])
    if resolution == TransferKind.EXPIRE:
        raise PendingExpired(f"pending transfer {pending['id']} expired")
    if resolution is not None:
        raise AlreadyResolved(f"pending transfer {pending['id']} was resolved before")
