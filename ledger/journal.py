"""The journal's hashes: one per row, and a chain of sealed blocks over them.

Each journal row (a transfer or an assessment) carries ``hash`` = SHA-256 of its own
fields joined by '|' behind a tag ('T' or 'A'): integers in decimal, floats as the
16 hex digits of their IEEE-754 bits (big-endian, -0.0 as 0.0), None as '~'. The
row hash does not depend on any other row, so writers that touch different accounts
never wait for each other.

Order and completeness come from the blocks: the sealer takes the rows of every
transaction that has finished (``tx_id < tx_to``) and not yet been sealed, and
appends block n with ``rows_digest`` = SHA-256 of their hashes in ``seq`` order and
``hash`` = SHA-256 of the previous block's hash and this block's fields. Rewriting,
removing, adding or reordering a sealed row changes its block's digest and so every
later block hash; an attacker who recomputes all of them is caught by a signed
checkpoint of an earlier head kept outside the database (``ledger.checkpoints``).

PostgreSQL computes the same hashes in SQL (``ledger/sql/``); the
tests check that both give the same rows.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterable, Mapping
from typing import Any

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

ASSESSMENT_MANEUVER_FIELDS = (*ASSESSMENT_FIELDS, "maneuver_id")

BLOCK_FIELDS = ("number", "row_count", "first_seq", "last_seq", "rows_digest")
"""What a block hash covers besides the previous hash. The transaction bounds are
left out: they differ between databases, and the digest already pins the rows."""


def _canonical(value: Any) -> str:
    if value is None:
        return "~"
    if isinstance(value, float):
        # The IEEE bits, as PostgreSQL's float8send gives them; -0.0 and 0.0 hash alike.
        return struct.pack(">d", value + 0.0).hex()
    return str(value)


def row_hash(tag: str, fields: tuple[str, ...], row: Mapping[str, Any]) -> str:
    """SHA-256 of ``tag|field|field|...``.

    The separator '|' and the None marker '~' cannot occur in ids (see
    ``db.ids.ID_PATTERN``), kinds, integers or hex digits, so the text is unambiguous.
    """
    text = "|".join([tag, *[_canonical(row[name]) for name in fields]])
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def transfer_hash(row: Mapping[str, Any]) -> str:
    return row_hash("T", TRANSFER_FIELDS, row)


def assessment_hash(row: Mapping[str, Any]) -> str:
    """The row's hash; a row of a maneuver (``maneuver_id`` not "") also covers its
    maneuver, appended last (the rows of no maneuver, older than maneuver ids in the
    ledger, keep the hash they were written with)."""
    if row.get("maneuver_id"):
        return row_hash("A", ASSESSMENT_MANEUVER_FIELDS, row)
    return row_hash("A", ASSESSMENT_FIELDS, row)


def rows_digest(hashes_in_seq_order: Iterable[str]) -> str:
    """SHA-256 of the concatenated row hashes (64 hex digits each)."""
    digest = hashlib.sha256()
    for value in hashes_in_seq_order:
        digest.update(value.encode("ascii"))
    return digest.hexdigest()


def block_hash(prev_hash: str, block: Mapping[str, Any]) -> str:
    text = "|".join([prev_hash, "B", *[_canonical(block[name]) for name in BLOCK_FIELDS]])
    return hashlib.sha256(text.encode("ascii")).hexdigest()


class JournalCursor:
    """SQLite's counters inside one write transaction (its writers are serialized).

    ``tx_id`` is this transaction's number; ``seq`` the last sequence number used.
    """

    def __init__(self, seq: int, tx_id: int) -> None:
        self.seq = seq
        self.tx_id = tx_id

    def append_transfer(self, row: dict[str, Any]) -> None:
        """Give ``row`` its sequence number, transaction and hash."""
        self.seq += 1
        row["seq"] = self.seq
        row["tx_id"] = self.tx_id
        row["hash"] = transfer_hash(row)

    def append_assessment(self, row: dict[str, Any]) -> None:
        self.seq += 1
        row["seq"] = self.seq
        row["tx_id"] = self.tx_id
        row["hash"] = assessment_hash(row)
