"""The hash chain over transfers and assessments.

Each journal row's ``hash`` is SHA-256 over the previous row's hash and the
row's own fields, joined by '|' (floats as ``float.hex`` so that the hash is
exact and the same on every database; None as '~'). The first row's previous hash is
``GENESIS_HASH``. The chain head row stores the last sequence number and hash.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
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


def _canonical(value: Any) -> str:
    if value is None:
        return "~"
    if isinstance(value, float):
        return (value + 0.0).hex()  # -0.0 and 0.0 hash alike (SQLite keeps no sign of 0)
    return str(value)


def row_hash(prev_hash: str, tag: str, fields: tuple[str, ...], row: Mapping[str, Any]) -> str:
    """SHA-256 of ``prev_hash|tag|field|field|...``.

    The separator '|' and the None marker '~' cannot occur in ids (see
    ``ledger.validation.ID_PATTERN``), kinds, integers or hex floats, so the
    text is unambiguous.
    """
    text = "|".join([prev_hash, tag, *[_canonical(row[name]) for name in fields]])
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def transfer_hash(prev_hash: str, row: Mapping[str, Any]) -> str:
    return row_hash(prev_hash, "T", TRANSFER_FIELDS, row)


def assessment_hash(prev_hash: str, row: Mapping[str, Any]) -> str:
    return row_hash(prev_hash, "A", ASSESSMENT_FIELDS, row)


class ChainCursor:
    """The head of the chain inside one write transaction."""

    def __init__(self, seq: int, head_hash: str) -> None:
        self.seq = seq
        self.hash = head_hash

    def append_transfer(self, row: dict[str, Any]) -> None:
        """Give ``row`` its sequence number and hashes, and advance the head."""
        self.seq += 1
        row["seq"] = self.seq
        row["prev_hash"] = self.hash
        row["hash"] = self.hash = transfer_hash(self.hash, row)

    def append_assessment(self, row: dict[str, Any]) -> None:
        self.seq += 1
        row["seq"] = self.seq
        row["prev_hash"] = self.hash
        row["hash"] = self.hash = assessment_hash(self.hash, row)
