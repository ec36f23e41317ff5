"""Ledger schema: accounts, transfers, periods, tolls, assessments, chain head.

Revision ID: 0001
Revises:
Create Date: 2026-12-13 01:31:55.563399
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "ledger_accounts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("code", sa.String(length=80), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("vehicle_id", sa.String(length=64), nullable=True),
        sa.Column("is_human", sa.Boolean(), nullable=False),
        sa.Column("debits_pending_tokens", sa.BigInteger(), nullable=False),
        sa.Column("debits_posted_tokens", sa.BigInteger(), nullable=False),
        sa.Column("credits_pending_tokens", sa.BigInteger(), nullable=False),
        sa.Column("credits_posted_tokens", sa.BigInteger(), nullable=False),
        sa.Column("created_at_us", sa.BigInteger(), nullable=False),
        sa.CheckConstraint(
            "kind = 'issuance'"
            " OR debits_pending_tokens + debits_posted_tokens <= credits_posted_tokens",
            name=op.f("ck_ledger_accounts_no_overdraft"),
        ),
        sa.CheckConstraint(
            "kind IN ('wallet', 'escrow', 'pool', 'issuance')", name=op.f("ck_ledger_accounts_kind")
        ),
        sa.CheckConstraint(
            "debits_pending_tokens >= 0 AND debits_posted_tokens >= 0"
            " AND credits_pending_tokens >= 0 AND credits_posted_tokens >= 0",
            name=op.f("ck_ledger_accounts_counters_non_negative"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_ledger_accounts")),
        sa.UniqueConstraint("code", name=op.f("uq_ledger_accounts_code")),
    )
    op.create_table(
        "ledger_chain_head",
        sa.Column("id", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("hash", sa.String(length=64), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_ledger_chain_head")),
    )
    op.create_table(
        "ledger_periods",
        sa.Column("id", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("opened_at_us", sa.BigInteger(), nullable=False),
        sa.Column("expires_at_us", sa.BigInteger(), nullable=False),
        sa.Column("resolved_at_us", sa.BigInteger(), nullable=True),
        sa.Column("last_k", sa.Integer(), nullable=True),
        sa.Column("charge_fraction_per_tick", sa.Double(), nullable=False),
        sa.Column("deviation_exponent", sa.Double(), nullable=False),
        sa.Column("cost_weight", sa.Double(), nullable=False),
        sa.Column("redistribute", sa.Boolean(), nullable=False),
        sa.CheckConstraint(
            "status IN ('open', 'closed', 'expired')", name=op.f("ck_ledger_periods_status")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_ledger_periods")),
    )
    with op.batch_alter_table("ledger_periods", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_ledger_periods_expires_at_us"), ["expires_at_us"], unique=False
        )

    op.create_table(
        "ledger_assessments",
        sa.Column("seq", sa.BigInteger(), autoincrement=False, nullable=False),
        sa.Column("period_id", sa.String(length=64), nullable=False),
        sa.Column("vehicle_id", sa.String(length=64), nullable=False),
        sa.Column("k", sa.Integer(), nullable=False),
        sa.Column("global_cost", sa.Double(), nullable=False),
        sa.Column("individual_cost", sa.Double(), nullable=False),
        sa.Column("compliance", sa.Double(), nullable=False),
        sa.Column("compliance_avg", sa.Double(), nullable=False),
        sa.Column("compliance_probability", sa.Double(), nullable=False),
        sa.Column("error", sa.Double(), nullable=False),
        sa.Column("charge_tokens", sa.BigInteger(), nullable=False),
        sa.Column("created_at_us", sa.BigInteger(), nullable=False),
        sa.Column("prev_hash", sa.String(length=64), nullable=False),
        sa.Column("hash", sa.String(length=64), nullable=False),
        sa.CheckConstraint(
            "charge_tokens >= 0", name=op.f("ck_ledger_assessments_charge_non_negative")
        ),
        sa.ForeignKeyConstraint(
            ["period_id"],
            ["ledger_periods.id"],
            name=op.f("fk_ledger_assessments_period_id_ledger_periods"),
        ),
        sa.PrimaryKeyConstraint("seq", name=op.f("pk_ledger_assessments")),
        sa.UniqueConstraint(
            "period_id", "vehicle_id", "k", name=op.f("uq_ledger_assessments_period_id")
        ),
    )
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.create_index("ix_ledger_assessments_period_k", ["period_id", "k"], unique=False)

    op.create_table(
        "ledger_transfers",
        sa.Column("id", sa.String(length=160), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("debit_account_id", sa.Integer(), nullable=False),
        sa.Column("credit_account_id", sa.Integer(), nullable=False),
        sa.Column("amount_tokens", sa.BigInteger(), nullable=False),
        sa.Column("pending_id", sa.String(length=160), nullable=True),
        sa.Column("period_id", sa.String(length=64), nullable=True),
        sa.Column("created_at_us", sa.BigInteger(), nullable=False),
        sa.Column("prev_hash", sa.String(length=64), nullable=False),
        sa.Column("hash", sa.String(length=64), nullable=False),
        sa.CheckConstraint(
            "(kind IN ('post', 'void', 'expire')) = (pending_id IS NOT NULL)",
            name=op.f("ck_ledger_transfers_pending_reference"),
        ),
        sa.CheckConstraint(
            "kind IN ('single', 'pending', 'post', 'void', 'expire')",
            name=op.f("ck_ledger_transfers_kind"),
        ),
        sa.CheckConstraint("amount_tokens > 0", name=op.f("ck_ledger_transfers_amount_positive")),
        sa.CheckConstraint(
            "debit_account_id <> credit_account_id",
            name=op.f("ck_ledger_transfers_distinct_accounts"),
        ),
        sa.ForeignKeyConstraint(
            ["credit_account_id"],
            ["ledger_accounts.id"],
            name=op.f("fk_ledger_transfers_credit_account_id_ledger_accounts"),
        ),
        sa.ForeignKeyConstraint(
            ["debit_account_id"],
            ["ledger_accounts.id"],
            name=op.f("fk_ledger_transfers_debit_account_id_ledger_accounts"),
        ),
        sa.ForeignKeyConstraint(
            ["pending_id"],
            ["ledger_transfers.id"],
            name=op.f("fk_ledger_transfers_pending_id_ledger_transfers"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_ledger_transfers")),
        sa.UniqueConstraint("pending_id", name=op.f("uq_ledger_transfers_pending_id")),
        sa.UniqueConstraint("seq", name=op.f("uq_ledger_transfers_seq")),
    )
    with op.batch_alter_table("ledger_transfers", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_ledger_transfers_credit_account_id"), ["credit_account_id"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_ledger_transfers_debit_account_id"), ["debit_account_id"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_ledger_transfers_period_id"), ["period_id"], unique=False
        )

    op.create_table(
        "ledger_period_tolls",
        sa.Column("period_id", sa.String(length=64), nullable=False),
        sa.Column("vehicle_id", sa.String(length=64), nullable=False),
        sa.Column("account_id", sa.Integer(), nullable=False),
        sa.Column("is_human", sa.Boolean(), nullable=False),
        sa.Column("toll_tokens", sa.BigInteger(), nullable=False),
        sa.Column("charged_tokens", sa.BigInteger(), nullable=False),
        sa.Column("pending_transfer_id", sa.String(length=160), nullable=True),
        sa.CheckConstraint(
            "charged_tokens >= 0 AND charged_tokens <= toll_tokens",
            name=op.f("ck_ledger_period_tolls_charge_within_toll"),
        ),
        sa.CheckConstraint(
            "toll_tokens >= 0", name=op.f("ck_ledger_period_tolls_toll_non_negative")
        ),
        sa.ForeignKeyConstraint(
            ["account_id"],
            ["ledger_accounts.id"],
            name=op.f("fk_ledger_period_tolls_account_id_ledger_accounts"),
        ),
        sa.ForeignKeyConstraint(
            ["pending_transfer_id"],
            ["ledger_transfers.id"],
            name=op.f("fk_ledger_period_tolls_pending_transfer_id_ledger_transfers"),
        ),
        sa.ForeignKeyConstraint(
            ["period_id"],
            ["ledger_periods.id"],
            name=op.f("fk_ledger_period_tolls_period_id_ledger_periods"),
        ),
        sa.PrimaryKeyConstraint("period_id", "vehicle_id", name=op.f("pk_ledger_period_tolls")),
    )


def downgrade() -> None:
    op.drop_table("ledger_period_tolls")
    with op.batch_alter_table("ledger_transfers", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_ledger_transfers_period_id"))
        batch_op.drop_index(batch_op.f("ix_ledger_transfers_debit_account_id"))
        batch_op.drop_index(batch_op.f("ix_ledger_transfers_credit_account_id"))

    op.drop_table("ledger_transfers")
    with op.batch_alter_table("ledger_assessments", schema=None) as batch_op:
        batch_op.drop_index("ix_ledger_assessments_period_k")

    op.drop_table("ledger_assessments")
    with op.batch_alter_table("ledger_periods", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_ledger_periods_expires_at_us"))

    op.drop_table("ledger_periods")
    op.drop_table("ledger_chain_head")
    op.drop_table("ledger_accounts")
