"""What an attacker with SQL access does to the ledger: rewrite one amount, fix the
balances, recompute every later row hash, every block and the head. ``verify()`` alone
passes; only checkpoints kept outside the database catch it (the ledger's, the service's
and the CLI's tests share this one rewrite)."""

from __future__ import annotations

from sqlalchemy import Connection, select, update

from ledger.journal import GENESIS_HASH, block_hash, rows_digest, transfer_hash
from ledger.models import Account, Block, ChainHead, Transfer
from ledger.queries import TRANSFER


def rewrite_everything(conn: Connection, transfer_id: str, amount_tokens: int) -> None:
    """What an attacker with SQL access does: a consistent journal, made up."""
    old = conn.execute(select(TRANSFER).where(TRANSFER.c.id == transfer_id)).mappings().one()
    delta = amount_tokens - old["amount_tokens"]
    conn.execute(
        update(Transfer).where(Transfer.id == transfer_id).values(amount_tokens=amount_tokens)
    )
    for account_id, column in (
        (old["debit_account_id"], Account.debits_posted_tokens),
        (old["credit_account_id"], Account.credits_posted_tokens),
    ):
        conn.execute(
            update(Account).where(Account.id == account_id).values({column: column + delta})
        )
    rows = [dict(r) for r in conn.execute(select(TRANSFER).order_by(TRANSFER.c.seq)).mappings()]
    running: dict[int, list[int]] = {}
    for row in rows:  # balances after, then the row hash
        for side, sign in (("debit", -1), ("credit", 1)):
            counters = running.setdefault(row[f"{side}_account_id"], [0, 0])
            if row["kind"] == "single":
                counters[0] += sign * row["amount_tokens"]
            row[f"{side}_balance_after_tokens"] = counters[0]
            row[f"{side}_available_after_tokens"] = counters[0]
        row["hash"] = transfer_hash(row)
        conn.execute(
            update(Transfer)
            .where(Transfer.id == row["id"])
            .values(
                hash=row["hash"],
                **{
                    f"{s}_{k}_after_tokens": row[f"{s}_{k}_after_tokens"]
                    for s in ("debit", "credit")
                    for k in ("balance", "available")
                },
            )
        )
    prev = GENESIS_HASH
    blocks = [
        dict(b) for b in conn.execute(select(Block.__table__).order_by(Block.number)).mappings()
    ]
    for block in blocks:
        members = sorted(
            (r["seq"], r["hash"]) for r in rows if block["tx_from"] <= r["tx_id"] < block["tx_to"]
        )
        block.update(rows_digest=rows_digest(h for _, h in members), prev_hash=prev)
        block["hash"] = prev = block_hash(prev, block)
        conn.execute(
            update(Block)
            .where(Block.number == block["number"])
            .values(
                rows_digest=block["rows_digest"], prev_hash=block["prev_hash"], hash=block["hash"]
            )
        )
    conn.execute(update(ChainHead).where(ChainHead.id == 1).values(hash=prev))
