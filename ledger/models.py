"""SQLAlchemy 2 models of the token ledger.

Tables:

- ``ledger_accounts``: wallets (one per vehicle), the toll escrow, the planner's
  pool and the issuance account, each with four integer counters.
- ``ledger_transfers``: immutable, append-only money moves; the primary key is
  the client-chosen idempotency key.
- ``ledger_periods`` / ``ledger_period_tolls``: driving periods and the toll
  each participant committed.
- ``ledger_assessments``: one row per driver per tick with C(k), c_i(k), M_i,
  M̄_i, P_i, the error and the tokens charged for that tick.
- ``ledger_pending_timeouts``: the unresolved pending transfers that carry a
  deadline (a row leaves when its transfer is posted, voided or expired).
- ``ledger_blocks``: the journal sealed in blocks, each block's hash chained to the
  previous one (``ledger.journal``); writers never touch it, one sealer appends.
- ``ledger_chain_head``: one row: on SQLite the last sequence number and transaction
  number handed out (SQLite serializes its writers anyway); on both, the last block.
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Boolean,
    CheckConstraint,
    Double,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column

from db.base import Base
from db.base import in_values as _in
from db.ids import ID_LENGTH

TRANSFER_ID_LENGTH = 160
"""Longest stored transfer id (derived ids are ``period:kind:vehicle``)."""

HASH_LENGTH = 64


class AccountKind:
    WALLET = "wallet"
    ESCROW = "escrow"
    POOL = "pool"
    ISSUANCE = "issuance"
    ALL = (WALLET, ESCROW, POOL, ISSUANCE)


class TransferKind:
    SINGLE = "single"
    PENDING = "pending"
    POST = "post"
    VOID = "void"
    EXPIRE = "expire"
    RESOLVING = (POST, VOID, EXPIRE)
    ALL = (SINGLE, PENDING, POST, VOID, EXPIRE)


class PeriodStatus:
    OPEN = "open"
    CLOSED = "closed"
    EXPIRED = "expired"
    ALL = (OPEN, CLOSED, EXPIRED)


class Account(Base):
    """An account; balances are debits/credits x pending/posted (TigerBeetle style).

    Every account except issuance may never spend what it does not have:
    ``debits_pending + debits_posted <= credits_posted`` (a CHECK constraint).
    """

    __tablename__ = "ledger_accounts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    code: Mapped[str] = mapped_column(String(80), unique=True)
    kind: Mapped[str] = mapped_column(String(16))
    vehicle_id: Mapped[str | None] = mapped_column(String(ID_LENGTH))
    is_human: Mapped[bool] = mapped_column(Boolean)
    debits_pending_tokens: Mapped[int] = mapped_column(BigInteger)
    debits_posted_tokens: Mapped[int] = mapped_column(BigInteger)
    credits_pending_tokens: Mapped[int] = mapped_column(BigInteger)
    credits_posted_tokens: Mapped[int] = mapped_column(BigInteger)
    created_at_us: Mapped[int] = mapped_column(BigInteger)

    __table_args__ = (
        CheckConstraint(_in("kind", AccountKind.ALL), name="kind"),
        CheckConstraint(
            "debits_pending_tokens >= 0 AND debits_posted_tokens >= 0"
            " AND credits_pending_tokens >= 0 AND credits_posted_tokens >= 0",
            name="counters_non_negative",
        ),
        CheckConstraint(
            "kind = 'issuance'"
            " OR debits_pending_tokens + debits_posted_tokens <= credits_posted_tokens",
            name="no_overdraft",
        ),
    )


class Transfer(Base):
    """An immutable journal row moving ``amount_tokens`` from debit to credit.

    ``tx_id`` is the writing transaction (PostgreSQL's transaction id, SQLite's
    counter): it says which block seals the row. ``expires_at_us`` is a pending
    transfer's deadline (TigerBeetle's timeout). The four ``*_after_tokens`` are the
    debit and credit accounts' posted balance and available tokens right after it.
    """

    __tablename__ = "ledger_transfers"

    id: Mapped[str] = mapped_column(String(TRANSFER_ID_LENGTH), primary_key=True)
    seq: Mapped[int] = mapped_column(BigInteger, unique=True)
    tx_id: Mapped[int] = mapped_column(BigInteger)
    kind: Mapped[str] = mapped_column(String(16))
    debit_account_id: Mapped[int] = mapped_column(Integer, index=True)
    """No foreign keys on a transfer's references (migration 0014, as 0012 for the
    assessments): every writer locks the accounts and the pending transfer it names
    before it writes, nothing is ever deleted, and ``verify()`` checks each reference."""
    credit_account_id: Mapped[int] = mapped_column(Integer, index=True)
    amount_tokens: Mapped[int] = mapped_column(BigInteger)
    pending_id: Mapped[str | None] = mapped_column(String(TRANSFER_ID_LENGTH), unique=True)
    period_id: Mapped[str | None] = mapped_column(String(ID_LENGTH), index=True)
    created_at_us: Mapped[int] = mapped_column(BigInteger)
    expires_at_us: Mapped[int | None] = mapped_column(BigInteger)
    debit_balance_after_tokens: Mapped[int] = mapped_column(BigInteger)
    debit_available_after_tokens: Mapped[int] = mapped_column(BigInteger)
    credit_balance_after_tokens: Mapped[int] = mapped_column(BigInteger)
    credit_available_after_tokens: Mapped[int] = mapped_column(BigInteger)
    hash: Mapped[str] = mapped_column(String(HASH_LENGTH))

    __table_args__ = (
        Index("ix_ledger_transfers_tx_id", "tx_id", postgresql_using="brin"),
        CheckConstraint(_in("kind", TransferKind.ALL), name="kind"),
        CheckConstraint(
            "expires_at_us IS NULL OR kind = 'pending'", name="timeout_only_on_pending"
        ),
        CheckConstraint("amount_tokens > 0", name="amount_positive"),
        CheckConstraint("debit_account_id <> credit_account_id", name="distinct_accounts"),
        CheckConstraint(
            f"({_in('kind', TransferKind.RESOLVING)}) = (pending_id IS NOT NULL)",
            name="pending_reference",
        ),
    )


class Period(Base):
    """A driving period; the charge-rule parameters are frozen at open."""

    __tablename__ = "ledger_periods"

    id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    status: Mapped[str] = mapped_column(String(16))
    opened_at_us: Mapped[int] = mapped_column(BigInteger)
    expires_at_us: Mapped[int] = mapped_column(BigInteger)
    resolved_at_us: Mapped[int | None] = mapped_column(BigInteger)
    last_k: Mapped[int | None] = mapped_column(Integer)
    charge_fraction_per_tick: Mapped[float] = mapped_column(Double)
    deviation_exponent: Mapped[float] = mapped_column(Double)
    cost_weight: Mapped[float] = mapped_column(Double)
    redistribute: Mapped[bool] = mapped_column(Boolean)

    __table_args__ = (
        Index("ix_ledger_periods_status_expires", "status", "expires_at_us"),
        CheckConstraint(_in("status", PeriodStatus.ALL), name="status"),
    )


class PeriodToll(Base):
    """A participant of a period and the toll it committed (0 for a CAV)."""

    __tablename__ = "ledger_period_tolls"

    period_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    """No foreign keys (migration 0014): a toll is written under its period's lock and
    its wallet's, and ``verify()`` checks its period, wallet and commit transfer."""
    vehicle_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    account_id: Mapped[int] = mapped_column(Integer)
    is_human: Mapped[bool] = mapped_column(Boolean)
    toll_tokens: Mapped[int] = mapped_column(BigInteger)
    charged_tokens: Mapped[int] = mapped_column(BigInteger)
    pending_transfer_id: Mapped[str | None] = mapped_column(String(TRANSFER_ID_LENGTH))

    __table_args__ = (
        CheckConstraint("toll_tokens >= 0", name="toll_non_negative"),
        CheckConstraint(
            "charged_tokens >= 0 AND charged_tokens <= toll_tokens", name="charge_within_toll"
        ),
    )


class Assessment(Base):
    """One driver's compliance assessment at tick k, a journal row."""

    __tablename__ = "ledger_assessments"

    seq: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    tx_id: Mapped[int] = mapped_column(BigInteger)
    period_id: Mapped[str] = mapped_column(String(ID_LENGTH))
    """No foreign key (migration 0012): a tick is written under its period's row lock, a
    period is never deleted, and ``verify()`` checks each row's toll in its period."""
    vehicle_id: Mapped[str] = mapped_column(String(ID_LENGTH))
    maneuver_id: Mapped[str] = mapped_column(String(ID_LENGTH), server_default="")
    """The maneuver whose tick k this is ("" for a tick of no maneuver): a period is a
    driver's trip and spans many maneuvers, each numbering its ticks from 0."""
    k: Mapped[int] = mapped_column(Integer)
    global_cost: Mapped[float] = mapped_column(Double)
    individual_cost: Mapped[float] = mapped_column(Double)
    compliance: Mapped[float] = mapped_column(Double)
    compliance_avg: Mapped[float] = mapped_column(Double)
    compliance_probability: Mapped[float] = mapped_column(Double)
    error: Mapped[float] = mapped_column(Double)
    charge_tokens: Mapped[int] = mapped_column(BigInteger)
    created_at_us: Mapped[int] = mapped_column(BigInteger)
    hash: Mapped[str] = mapped_column(String(HASH_LENGTH))

    __table_args__ = (
        Index("ix_ledger_assessments_tx_id", "tx_id", postgresql_using="brin"),
        UniqueConstraint("period_id", "maneuver_id", "vehicle_id", "k"),
        Index("ix_ledger_assessments_period_maneuver_k", "period_id", "maneuver_id", "k"),
        CheckConstraint("charge_tokens >= 0", name="charge_non_negative"),
    )


class PendingTimeout(Base):
    """An unresolved pending transfer with a deadline; ``expire_due`` finds it here."""

    __tablename__ = "ledger_pending_timeouts"

    pending_id: Mapped[str] = mapped_column(String(TRANSFER_ID_LENGTH), primary_key=True)
    """No foreign key (migration 0014): ``verify()`` checks that this table holds exactly
    the unresolved pending transfers that have a deadline."""
    expires_at_us: Mapped[int] = mapped_column(BigInteger, index=True)


class Block(Base):
    """A sealed block: the journal rows of the transactions that had finished when it was
    sealed and were not in an earlier block.

    After block n the sealed transactions are those below ``tx_to`` except
    ``pending_txs`` (comma-separated ids still running at the seal; a later block takes
    them when they have finished). ``rows_digest`` is SHA-256 over the rows' hashes in
    ``seq`` order and ``hash`` chains the block to the previous one
    (``ledger.journal.block_hash``).
    """

    __tablename__ = "ledger_blocks"

    number: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    tx_from: Mapped[int] = mapped_column(BigInteger)
    tx_to: Mapped[int] = mapped_column(BigInteger)
    row_count: Mapped[int] = mapped_column(BigInteger)
    first_seq: Mapped[int] = mapped_column(BigInteger)
    last_seq: Mapped[int] = mapped_column(BigInteger)
    rows_digest: Mapped[str] = mapped_column(String(HASH_LENGTH))
    pending_txs: Mapped[str] = mapped_column(Text)
    sealed_at_us: Mapped[int] = mapped_column(BigInteger)
    prev_hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
    hash: Mapped[str] = mapped_column(String(HASH_LENGTH))

    __table_args__ = (CheckConstraint("tx_from <= tx_to AND row_count > 0", name="not_empty"),)


class ChainHead(Base):
    """One row (id 1): the last block, and SQLite's sequence and transaction counters.

    PostgreSQL writers never touch it: they take ``seq`` from the sequence
    ``ledger_journal_seq`` and ``tx_id`` from their transaction id. Only the sealer
    updates it there.
    """

    __tablename__ = "ledger_chain_head"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    seq: Mapped[int] = mapped_column(BigInteger)
    tx: Mapped[int] = mapped_column(BigInteger, server_default=text("0"))
    block: Mapped[int] = mapped_column(BigInteger, server_default=text("0"))
    tx_to: Mapped[int] = mapped_column(BigInteger, server_default=text("0"))
    pending_txs: Mapped[str] = mapped_column(Text, server_default=text("''"))
    hash: Mapped[str] = mapped_column(String(HASH_LENGTH))
