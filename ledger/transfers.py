"""Client transfers on SQLite, inside one ``WriteTx``: single, pending, post, void.

The same checks, in the same order, as ``ledger_apply_transfers`` in
``ledger/sql/`` (PostgreSQL), so both databases give the same rows
and the same errors:

1. a known id is a replay: the same body returns the stored transfer, another body
   raises ``IdempotencyConflict`` naming the first field that differs;
2. single/pending: both accounts must exist, the debit account must have the tokens;
3. post/void: the pending transfer must exist, be a client's (not a period's toll),
   be a pending transfer, be unresolved, be before its deadline, and a post moves at
   most its amount.
"""

from __future__ import annotations

from typing import Any

from ledger import queries
from ledger.errors import IdempotencyConflict, InvalidInput, NotFound, PendingExpired
from ledger.models import TransferKind
from ledger.postings import WriteTx, check_unresolved
from ledger.schemas import TransferOrder, TransferRecord

BODY_FIELDS = (
    "kind",
    "debit_account",
    "credit_account",
    "amount_tokens",
    "pending_id",
    "timeout_us",
)
"""The fields an idempotent replay must repeat, in the order a conflict names them."""


def timeout_us(item: TransferOrder) -> int | None:
    return None if item.timeout_s is None else round(item.timeout_s * 1_000_000)


def stored_body(row: Any) -> dict[str, Any]:
    expires = row["expires_at_us"]
    return {
        "kind": row["kind"],
        "debit_account": row["debit_account_id"],
        "credit_account": row["credit_account_id"],
        "amount_tokens": row["amount_tokens"],
        "pending_id": row["pending_id"],
        "timeout_us": None if expires is None else expires - row["created_at_us"],
    }


def check_replay(transfer_id: str, stored: Any, wanted: dict[str, Any]) -> TransferRecord:
    """The stored transfer if ``wanted`` repeats its body; a conflict naming the field."""
    have = stored_body(stored)
    for name in BODY_FIELDS:
        if have[name] != wanted[name]:
            raise IdempotencyConflict(
                f"transfer {transfer_id} exists with {name} {have[name]!r}, not {wanted[name]!r}",
                field=name,
            )
    return queries.transfer_read(stored)


def apply_transfer(tx: WriteTx, item: TransferOrder) -> TransferRecord:
    if item.kind in (TransferKind.SINGLE, TransferKind.PENDING):
        return _apply_simple(tx, item)
    return _apply_resolve(tx, item)


def _apply_simple(tx: WriteTx, item: TransferOrder) -> TransferRecord:
    assert item.debit_code is not None and item.credit_code is not None
    assert item.amount_tokens is not None
    existing = tx.find_transfers([item.id]).get(item.id)
    if existing is not None:  # a replay: compare bodies, whatever the accounts are
        ids = queries.account_ids(tx.conn, [item.debit_code, item.credit_code])
        wanted = {
            "kind": item.kind,
            "debit_account": ids.get(item.debit_code),
            "credit_account": ids.get(item.credit_code),
            "amount_tokens": item.amount_tokens,
            "pending_id": None,
            "timeout_us": timeout_us(item),
        }
        return check_replay(item.id, existing, wanted)
    accounts = tx.lock_accounts([item.debit_code, item.credit_code])
    debit, credit = accounts[item.debit_code], accounts[item.credit_code]
    timeout = timeout_us(item)
    expires_at_us = None if timeout is None else tx.now_us + timeout
    row = tx.add(item.id, item.kind, debit, credit, item.amount_tokens, expires_at_us=expires_at_us)
    return queries.transfer_read(row)


def _apply_resolve(tx: WriteTx, item: TransferOrder) -> TransferRecord:
    assert item.pending_id is not None
    found = tx.find_transfers([item.pending_id, item.id])
    pending = found.get(item.pending_id)
    existing = found.get(item.id)
    if existing is not None:
        amount = item.amount_tokens
        if amount is None and pending is not None:
            amount = pending["amount_tokens"]
        wanted = {
            "kind": item.kind,
            "debit_account": existing["debit_account_id"],
            "credit_account": existing["credit_account_id"],
            "amount_tokens": amount,
            "pending_id": item.pending_id,
            "timeout_us": None,
        }
        return check_replay(item.id, existing, wanted)
    if pending is None:
        raise NotFound(f"unknown pending transfer {item.pending_id}")
    if pending["period_id"] is not None:
        raise InvalidInput(f"{item.pending_id} is a toll: it is settled by its period")
    check_unresolved(tx, pending)
    expires = pending["expires_at_us"]
    if expires is not None and tx.now_us >= expires:
        raise PendingExpired(f"pending transfer {item.pending_id} expired at {expires} us")
    amount = pending["amount_tokens"] if item.amount_tokens is None else item.amount_tokens
    if amount > pending["amount_tokens"]:
        raise InvalidInput(
            f"cannot post {amount} tokens of a {pending['amount_tokens']}-token pending"
        )
    tx.lock_account_ids([pending["debit_account_id"], pending["credit_account_id"]])
    debit = tx.account_by_id(pending["debit_account_id"])
    credit = tx.account_by_id(pending["credit_account_id"])
    row = tx.add(item.id, item.kind, debit, credit, amount, pending=pending)
    return queries.transfer_read(row)


def expire_pending(tx: WriteTx, pending: dict[str, Any]) -> None:
    """Write the ``expire`` of a client pending transfer past its deadline."""
    tx.lock_account_ids([pending["debit_account_id"], pending["credit_account_id"]])
    debit = tx.account_by_id(pending["debit_account_id"])
    credit = tx.account_by_id(pending["credit_account_id"])
    tx.add(
        f"{pending['id']}:expire",
        TransferKind.EXPIRE,
        debit,
        credit,
        pending["amount_tokens"],
        pending=pending,
    )
