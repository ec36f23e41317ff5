"""Transfers and tolls at the database's speed: the journal's transfers, the periods'
tolls and the deadline table lose their foreign keys, as the assessments did in 0012
(docs/ledger.md, "Schema and migrations").

Each key cost every row it guards a lookup of the row it names: on PostgreSQL a trigger
call per row and key, 0.03-0.1 ms each here, three of them for every toll and two or three
for every transfer (measured: a period of 100 tolls opened in 13.0 against 18.6 ms and
closed in 10.4 against 13.7 ms without them). They guard nothing the writers do not: every
write goes through the ledger's functions (or its SQLite path), which lock the accounts,
the period and the pending transfer they name before they write; accounts, periods and
journal rows are never deleted; and ``verify()`` checks every reference the keys checked
(each transfer's accounts exist, each resolving transfer names a pending transfer of the
same accounts, the deadline table holds exactly the unresolved pending transfers with a
deadline, each toll's period, wallet and commit transfer exist and agree).

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-17 10:30:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0014"
down_revision: str | None = "0013"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

KEYS: tuple[tuple[str, str, str, str], ...] = (
    # (table, column, referred table, referred column), referring tables first: SQLite
    # rebuilds each table, and a rebuilt ledger_transfers must not be referred to.
    ("ledger_pending_timeouts", "pending_id", "ledger_transfers", "id"),
    ("ledger_period_tolls", "period_id", "ledger_periods", "id"),
    ("ledger_period_tolls", "account_id", "ledger_accounts", "id"),
    ("ledger_period_tolls", "pending_transfer_id", "ledger_transfers", "id"),
    ("ledger_transfers", "debit_account_id", "ledger_accounts", "id"),
    ("ledger_transfers", "credit_account_id", "ledger_accounts", "id"),
    ("ledger_transfers", "pending_id", "ledger_transfers", "id"),
)


def _name(table: str, column: str, referred: str) -> str:
    return f"fk_{table}_{column}_{referred}"


def upgrade() -> None:
    for table in dict.fromkeys(key[0] for key in KEYS):
        with op.batch_alter_table(table, schema=None) as batch_op:
            for _, column, referred, _ in (key for key in KEYS if key[0] == table):
                batch_op.drop_constraint(_name(table, column, referred), type_="foreignkey")


def downgrade() -> None:
    """Back to the keys (refused by the database if a row names nothing)."""
    for table in dict.fromkeys(key[0] for key in reversed(KEYS)):
        with op.batch_alter_table(table, schema=None) as batch_op:
            for _, column, referred, target in (key for key in KEYS if key[0] == table):
                batch_op.create_foreign_key(
                    _name(table, column, referred), referred, [column], [target]
                )
