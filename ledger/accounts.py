"""The accounts the ledger keeps: one wallet per vehicle and three system accounts."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Connection, insert, select

from ledger.journal import GENESIS_HASH
from ledger.models import Account, AccountKind, ChainHead

ESCROW = "escrow"
"""Holds the tolls committed in open periods."""
POOL = "pool"
"""The planner's pool: what non-compliant drivers forfeited."""
ISSUANCE = "issuance"
"""Where new tokens come from (the only account that may go negative)."""
SYSTEM_ACCOUNTS = {
    ESCROW: AccountKind.ESCROW,
    POOL: AccountKind.POOL,
    ISSUANCE: AccountKind.ISSUANCE,
}


def wallet_code(vehicle_id: str) -> str:
    return f"wallet:{vehicle_id}"


def new_account(
    code: str, kind: str, vehicle_id: str | None, is_human: bool, now_us: int
) -> dict[str, Any]:
    """The row of an account with every counter at zero."""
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


def insert_system_rows(conn: Connection) -> None:
    """The chain head and the system accounts, where they are missing."""
    if conn.execute(select(ChainHead.id).where(ChainHead.id == 1)).first() is None:
        conn.execute(
            insert(ChainHead).values(id=1, seq=0, tx=0, block=0, tx_to=0, hash=GENESIS_HASH)
        )
    existing = {
        row[0] for row in conn.execute(select(Account.code).where(Account.vehicle_id.is_(None)))
    }
    for code, kind in SYSTEM_ACCOUNTS.items():
        if code not in existing:
            conn.execute(insert(Account).values(new_account(code, kind, None, False, 0)))
