"""Ledger journal in sealed blocks; pending deadlines; balances after each transfer.

- transfers and assessments lose ``prev_hash`` (the per-row chain, which made every
  writer wait for the one before) and gain ``tx_id`` (the writing transaction; blocks
  seal ranges of it); transfers gain ``expires_at_us`` and the debit and credit
  accounts' posted balance and available tokens after them;
- new tables ``ledger_blocks`` and ``ledger_pending_timeouts``; the chain head gains the
  SQLite counters and the last block;
- periods are found by (status, deadline).

Existing rows get ``tx_id`` 0 (the first seal takes them all), their balances-after by
replaying the journal in ``seq`` order, and their hash in the new format (frozen here,
as ``ledger/journal.py`` has it at this revision). Downgrading drops the new data and
recomputes the old per-row chain.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 10:05:00.000000
"""

import hashlib
import struct
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

GENESIS_HASH = "0" * 64
TRANSFER_FIELDS = (
    "seq",
    "id",
    "kind",
    "debit_account_id",
    "credit_account_id",
    "amount_tokens",
    "pending_id",
    "period_id",
    "created_at_us",
    "expires_at_us",
    "debit_balance_after_tokens",
    "debit_available_after_tokens",
    "credit_balance_after_tokens",
    "credit_available_after_tokens",
)
OLD_TRANSFER_FIELDS = (
    "seq",
    "id",
    "kind",
    "debit_account_id",
    "credit_account_id",
    "amount_tokens",
    "pending_id",
    "period_id",
    "created_at_us",
)
ASSESSMENT_FIELDS = (
    "seq",
    "period_id",
    "vehicle_id",
    "k",
    "global_cost",
    "individual_cost",
    "compliance",
    "compliance_avg",
    "compliance_probability",
    "error",
    "charge_tokens",
    "created_at_us",
)
AFTER_COLUMNS = (
    "debit_balance_after_tokens",
    "debit_available_after_tokens",
    "credit_balance_after_tokens",
    "credit_available_after_tokens",
)


def _canonical(value: Any, float_format: str) -> str:
    if value is None:
        return "~"
    if isinstance(value, float):
        if float_format == "bits":
            return struct.pack(">d", value + 0.0).hex()
        return (value + 0.0).hex()
    return str(value)


def _hash(parts: list[str]) -> str:
    return hashlib.sha256("|".join(parts).encode("ascii")).hexdigest()


def _new_hash(tag: str, fields: tuple[str, ...], row: Any) -> str:
    return _hash([tag, *[_canonical(row[name], "bits") for name in fields]])


def _old_hash(prev: str, tag: str, fields: tuple[str, ...], row: Any) -> str:
    return _hash([prev, tag, *[_canonical(row[name], "hex") for name in fields]])


def _journal(conn: sa.Connection) -> list[tuple[str, dict[str, Any]]]:
    rows = [
        ("T", dict(r)) for r in conn.execute(sa.text("SELECT * FROM ledger_transfers")).mappings()
    ]
    rows += [
        ("A", dict(r)) for r in conn.execute(sa.text("SELECT * FROM ledger_assessments")).mappings()
    ]
    return sorted(rows, key=lambda item: item[1]["seq"])


def _balances_after(transfers: list[dict[str, Any]]) -> None:
    """Replay the transfers in seq order and set each one's balances-after."""
    counters: dict[int, list[int]] = defaultdict(lambda: [0, 0, 0, 0])  # dp, dpo, cp, cpo
    amounts = {t["id"]: t["amount_tokens"] for t in transfers}
    for t in transfers:
        debit, credit = counters[t["debit_account_id"]], counters[t["credit_account_id"]]
        amount = t["amount_tokens"]
        if t["kind"] == "single":
            debit[1] += amount
            credit[3] += amount
        elif t["kind"] == "pending":
            debit[0] += amount
            credit[2] += amount
        else:
            released = amounts.get(t["pending_id"], amount)
            debit[0] -= released
            credit[2] -= released
            if t["kind"] == "post":
                debit[1] += amount
                credit[3] += amount
        for side, c in (("debit", debit), ("credit", credit)):
            t[f"{side}_balance_after_tokens"] = c[3] - c[1]
            t[f"{side}_available_after_tokens"] = c[3] - c[1] - c[0]


def _rehash_forward(conn: sa.Connection) -> None:
    journal = _journal(conn)
    transfers = [row for tag, row in journal if tag == "T"]
    _balances_after(transfers)
    for tag, row in journal:
        row["expires_at_us"] = None
        if tag == "T":
            values = {name: row[name] for name in AFTER_COLUMNS}
            values.update(id=row["id"], hash=_new_hash("T", TRANSFER_FIELDS, row))
            conn.execute(
                sa.text(
                    "UPDATE ledger_transfers SET hash = :hash, tx_id = 0,"
                    " debit_balance_after_tokens = :debit_balance_after_tokens,"
                    " debit_available_after_tokens = :debit_available_after_tokens,"
                    " credit_balance_after_tokens = :credit_balance_after_tokens,"
                    " credit_available_after_tokens = :credit_available_after_tokens WHERE id = :id"
                ),
                values,
            )
        else:
            conn.execute(
                sa.text("UPDATE ledger_assessments SET hash = :hash, tx_id = 0 WHERE seq = :seq"),
                {"hash": _new_hash("A", ASSESSMENT_FIELDS, row), "seq": row["seq"]},
            )


def _rehash_backward(conn: sa.Connection) -> None:
    prev = GENESIS_HASH
    for tag, row in _journal(conn):
        table = "ledger_transfers" if tag == "T" else "ledger_assessments"
        fields = OLD_TRANSFER_FIELDS if tag == "T" else ASSESSMENT_FIELDS
        new = _old_hash(prev, tag, fields, row)
        conn.execute(
            sa.text(f"UPDATE {table} SET prev_hash = :prev, hash = :hash WHERE seq = :seq"),
            {"prev": prev, "hash": new, "seq": row["seq"]},
        )
        prev = new
    last = conn.execute(
        sa.text(
            "SELECT count(*) FROM (SELECT seq FROM ledger_transfers"
            " UNION ALL SELECT seq FROM ledger_assessments) AS j"
        )
    ).scalar()
    conn.execute(
        sa.text("UPDATE ledger_chain_head SET seq = :seq, hash = :hash"),
        {"seq": last, "hash": prev},
    )


def upgrade() -> None:
    op.create_table(
        "ledger_blocks",
        sa.Column("number", sa.BigInteger(), autoincrement=False, nullable=False),
        sa.Column("tx_from", sa.BigInteger(), nullable=False),
        sa.Column("tx_to", sa.BigInteger(), nullable=False),
        sa.Column("row_count", sa.BigInteger(), nullable=False),
        sa.Column("first_seq", sa.BigInteger(), nullable=False),
        sa.Column("last_seq", sa.BigInteger(), nullable=False),
        sa.Column("rows_digest", sa.String(length=64), nullable=False),
        sa.Column("pending_txs", sa.Text(), nullable=False),
        sa.Column("sealed_at_us", sa.BigInteger(), nullable=False),
        sa.Column("prev_hash", sa.String(length=64), nullable=False),
        sa.Column("hash", sa.String(length=64), nullable=False),
        sa.CheckConstraint(
            "tx_from <= tx_to AND row_count > 0", name=op.f("ck_ledger_blocks_not_empty")
        ),
        sa.PrimaryKeyConstraint("number", name=op.f("pk_ledger_blocks")),
    )
    op.create_table(
        "ledger_pending_timeouts",
        sa.Column("pending_id", sa.String(length=160), nullable=False),
        sa.Column("expires_at_us", sa.BigInteger(), nullable=False),
        sa.ForeignKeyConstraint(
            ["pending_id"],
            ["ledger_transfers.id"],
            name=op.f("fk_ledger_pending_timeouts_pending_id_ledger_transfers"),
        ),
        sa.PrimaryKeyConstraint("pending_id", name=op.f("pk_ledger_pending_timeouts")),
    )
    with op.batch_alter_table("ledger_pending_timeouts", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_ledger_pending_timeouts_expires_at_us"), ["expires_at_us"]
        )
    with op.batch_alter_table("ledger_chain_head", schema=None) as batch_op:
        for name in ("tx", "block", "tx_to"):
            batch_op.add_column(
                sa.Column(name, sa.BigInteger(), server_default=sa.text("0"), nullable=False)
            )
        batch_op.add_column(
            sa.Column("pending_txs", sa.Text(), server_default=sa.text("''"), nullable=False)
        )
    with op.batch_alter_table("ledger_transfers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("tx_id", sa.BigInteger(), nullable=True))
        batch_op.add_column(sa.Column("expires_at_us", sa.BigInteger(), nullable=True))
        for name in AFTER_COLUMNS:
            batch_op.add_column(sa.Column(name, sa.BigInteger(), nullable=True))
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.add_column(sa.Column("tx_id", sa.BigInteger(), nullable=True))
    conn = op.get_bind()
    _rehash_forward(conn)
    conn.execute(sa.text(f"UPDATE ledger_chain_head SET hash = '{GENESIS_HASH}'"))
    brin = {"postgresql_using": "brin"}
    with op.batch_alter_table("ledger_transfers", schema=None) as batch_op:
        batch_op.drop_column("prev_hash")
        for name in ("tx_id", *AFTER_COLUMNS):
            batch_op.alter_column(name, existing_type=sa.BigInteger(), nullable=False)
        batch_op.create_index("ix_ledger_transfers_tx_id", ["tx_id"], **brin)
        batch_op.create_check_constraint(
            "timeout_only_on_pending", "expires_at_us IS NULL OR kind = 'pending'"
        )
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.drop_column("prev_hash")
        batch_op.alter_column("tx_id", existing_type=sa.BigInteger(), nullable=False)
        batch_op.create_index("ix_ledger_assessments_tx_id", ["tx_id"], **brin)
    with op.batch_alter_table("ledger_periods", schema=None) as batch_op:
        batch_op.drop_index("ix_ledger_periods_expires_at_us")
        batch_op.create_index("ix_ledger_periods_status_expires", ["status", "expires_at_us"])


def downgrade() -> None:
    with op.batch_alter_table("ledger_periods", schema=None) as batch_op:
        batch_op.drop_index("ix_ledger_periods_status_expires")
        batch_op.create_index("ix_ledger_periods_expires_at_us", ["expires_at_us"])
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.drop_index("ix_ledger_assessments_tx_id")
        batch_op.add_column(sa.Column("prev_hash", sa.String(length=64), nullable=True))
    with op.batch_alter_table("ledger_transfers", schema=None) as batch_op:
        batch_op.drop_constraint("timeout_only_on_pending", type_="check")
        batch_op.drop_index("ix_ledger_transfers_tx_id")
        batch_op.add_column(sa.Column("prev_hash", sa.String(length=64), nullable=True))
    op.drop_table("ledger_pending_timeouts")
    op.drop_table("ledger_blocks")
    conn = op.get_bind()
    _rehash_backward(conn)
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.drop_column("tx_id")
        batch_op.alter_column("prev_hash", existing_type=sa.String(length=64), nullable=False)
    with op.batch_alter_table("ledger_transfers", schema=None) as batch_op:
        for name in ("tx_id", "expires_at_us", *AFTER_COLUMNS):
            batch_op.drop_column(name)
        batch_op.alter_column("prev_hash", existing_type=sa.String(length=64), nullable=False)
    with op.batch_alter_table("ledger_chain_head", schema=None) as batch_op:
        for name in ("tx", "block", "tx_to", "pending_txs"):
            batch_op.drop_column(name)
