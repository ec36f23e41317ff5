"""One write transaction: locked accounts, balance arithmetic, journal rows.

A ``WriteTx`` is created by ``Ledger._write`` after the chain head is locked.
Transfers are applied to in-memory copies of the locked account rows (checking
the no-overdraft rule after each one), given their place in the hash chain,
and written with one multi-row INSERT and one batched UPDATE at ``flush()``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection, bindparam, insert, select, update

from ledger.errors import AlreadyResolved, CapacityExceeded, InsufficientFunds, NotFound
from ledger.journal import ChainCursor
from ledger.models import Account, AccountKind, Transfer, TransferKind

_COUNTERS = (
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
    def available_tokens(self) -> int:
        return self.credits_posted_tokens - self.debits_posted_tokens - self.debits_pending_tokens

    def check_no_overdraft(self) -> None:
        if self.kind != AccountKind.ISSUANCE and self.available_tokens < 0:
            raise InsufficientFunds(
                f"account {self.code} would be overdrawn by {-self.available_tokens} tokens"
            )


class WriteTx:
    """The state of one write transaction (accounts locked, chain head locked)."""

    def __init__(self, conn: Connection, chain: ChainCursor, now_us: int) -> None:
        self.conn = conn
        self.chain = chain
        self.now_us = now_us
        self.accounts: dict[str, LockedAccount] = {}
        self._by_id: dict[int, LockedAccount] = {}
        self._rows: list[dict[str, Any]] = []

    def lock_accounts(self, codes: Iterable[str]) -> dict[str, LockedAccount]:
        """Lock the accounts in id order; raise NotFound naming the unknown ones."""
        wanted = sorted(set(codes) - set(self.accounts))
        if wanted:
            rows = self.conn.execute(
                select(
                    Account.id,
                    Account.code,
                    Account.kind,
                    Account.vehicle_id,
                    Account.is_human,
                    *(getattr(Account, name) for name in _COUNTERS),
                )
                .where(Account.code.in_(wanted))
                .order_by(Account.id)
                .with_for_update()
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
        wanted = sorted(set(ids))
        if not wanted:
            return {}
        rows = self.conn.execute(
            select(*Transfer.__table__.columns).where(Transfer.id.in_(wanted))
        ).mappings()
        return {row["id"]: dict(row) for row in rows}

    def resolved_pending_ids(self, pending_ids: Iterable[str]) -> set[str]:
        wanted = sorted(set(pending_ids))
        if not wanted:
            return set()
        found = self.conn.execute(
            select(Transfer.pending_id).where(Transfer.pending_id.in_(wanted))
        ).scalars()
        return {pending_id for pending_id in found if pending_id is not None}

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
    ) -> dict[str, Any]:
        """Apply one transfer to the locked balances and append it to the chain."""
        assert amount_tokens > 0 and debit.id != credit.id
        if kind == TransferKind.SINGLE:
            debit.debits_posted_tokens += amount_tokens
            credit.credits_posted_tokens += amount_tokens
        elif kind == TransferKind.PENDING:
            debit.debits_pending_tokens += amount_tokens
            credit.credits_pending_tokens += amount_tokens
        else:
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
        debit.check_no_overdraft()
        for account in (debit, credit):
            if any(getattr(account, name) > MAX_COUNTER_TOKENS for name in _COUNTERS):
                raise CapacityExceeded(
                    f"account {account.code} would exceed {MAX_COUNTER_TOKENS} tokens"
                )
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
        }
        self.chain.append_transfer(row)
        self._rows.append(row)
        return row

    def flush(self) -> None:
        """Write the new transfers and the changed balances."""
        if self._rows:
            self.conn.execute(insert(Transfer), self._rows)
            self._rows = []
        dirty = [account for account in self._by_id.values() if account.dirty]
        if dirty:
            statement = (
                update(Account)
                .where(Account.id == bindparam("b_id"))
                .values({name: bindparam(f"b_{name}") for name in _COUNTERS})
            )
            params = [
                {"b_id": a.id, **{f"b_{name}": getattr(a, name) for name in _COUNTERS}}
                for a in dirty
            ]
            self.conn.execute(statement, params)
            for account in dirty:
                account.dirty = False


def check_unresolved(tx: WriteTx, pending: dict[str, Any]) -> None:
    if pending["kind"] != TransferKind.PENDING:
        raise NotFound(f"transfer {pending['id']} is not a pending transfer")
    if tx.resolved_pending_ids([pending["id"]]):
        raise AlreadyResolved(f"pending transfer {pending['id']} was resolved before")
