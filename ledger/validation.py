"""Input checks that turn bad arguments into ``InvalidInput``."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from db.ids import check_id
from ledger.errors import InvalidInput

MAX_AMOUNT_TOKENS = 10**15
MAX_PARTICIPANTS = 1_000
MAX_PAGE_SIZE = 1_000
MAX_TICK = 10**9
MAX_BATCH_TRANSFERS = 1_000
MAX_TIMEOUT_S = 10.0**8
"""Longest deadline of a pending transfer (about three years)."""
CLIENT_KINDS = ("single", "pending", "post", "void")


def check_tokens(value: Any, what: str, *, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInput(f"{what} must be an integer number of tokens, got {value!r}")
    if not minimum <= value <= MAX_AMOUNT_TOKENS:
        raise InvalidInput(f"{what} must be in [{minimum}, {MAX_AMOUNT_TOKENS}], got {value}")
    return value


def check_int(value: Any, what: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise InvalidInput(f"{what} must be an integer in [{low}, {high}], got {value!r}")
    return value


def check_float(
    value: Any, what: str, *, low: float | None = None, high: float | None = None
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(f"{what} must be a number, got {value!r}")
    # + 0.0 turns -0.0 into 0.0: SQLite stores both as 0, and hashes must recompute.
    number = float(value) + 0.0
    if not math.isfinite(number):
        raise InvalidInput(f"{what} must be finite, got {number}")
    if (low is not None and number < low) or (high is not None and number > high):
        raise InvalidInput(f"{what} must be in [{low}, {high}], got {number}")
    return number


def check_batch(transfers: Any) -> list[Any]:
    """A linked batch: 1 to ``MAX_BATCH_TRANSFERS`` transfers, each checked, no id twice."""
    if isinstance(transfers, str | bytes) or not isinstance(transfers, Sequence):
        raise InvalidInput("transfers must be a sequence of TransferOrder")
    if not 1 <= len(transfers) <= MAX_BATCH_TRANSFERS:
        raise InvalidInput(f"a batch has 1 to {MAX_BATCH_TRANSFERS} transfers")
    items = [check_transfer_create(item) for item in transfers]
    ids = [item.id for item in items]
    if len(set(ids)) != len(ids):
        raise InvalidInput("a batch lists a transfer id more than once")
    return items


def check_tolls(tolls: Any) -> None:
    """A period's tolls: 1 to ``MAX_PARTICIPANTS`` vehicle ids, each to whole tokens."""
    if not isinstance(tolls, Mapping) or not 1 <= len(tolls) <= MAX_PARTICIPANTS:
        raise InvalidInput(f"tolls must map 1 to {MAX_PARTICIPANTS} vehicle ids to tokens")
    for vehicle_id, toll_tokens in tolls.items():
        check_id(vehicle_id, "vehicle_id")
        check_tokens(toll_tokens, f"toll_tokens of {vehicle_id}", minimum=0)


def check_limit(value: Any) -> int:
    return check_int(value, "limit", 1, MAX_PAGE_SIZE)


def check_transfer_create(item: Any) -> Any:
    """A ``ledger.schemas.TransferOrder`` whose fields fit its kind."""
    from ledger.schemas import TransferOrder

    if not isinstance(item, TransferOrder):
        raise InvalidInput(f"not a TransferOrder: {item!r}")
    check_id(item.id, "transfer_id")
    if item.kind not in CLIENT_KINDS:
        raise InvalidInput(f"kind must be one of {CLIENT_KINDS}, got {item.kind!r}")
    if item.kind in ("single", "pending"):
        if not isinstance(item.debit_code, str) or not isinstance(item.credit_code, str):
            raise InvalidInput("account codes must be strings")
        if item.debit_code == item.credit_code:
            raise InvalidInput("debit and credit accounts must differ")
        check_tokens(item.amount_tokens, "amount_tokens")
        if item.pending_id is not None:
            raise InvalidInput(f"a {item.kind} transfer names no pending transfer")
    else:
        check_id(item.pending_id, "pending_id")
        if item.debit_code is not None or item.credit_code is not None:
            raise InvalidInput(f"a {item.kind} takes its accounts from the pending transfer")
        if item.amount_tokens is not None:
            if item.kind == "void":
                raise InvalidInput("a void releases the whole pending amount: give no amount")
            check_tokens(item.amount_tokens, "amount_tokens")
    if item.timeout_s is not None:
        if item.kind != "pending":
            raise InvalidInput("only a pending transfer takes a timeout")
        timeout = check_float(item.timeout_s, "timeout_s", low=0.0, high=MAX_TIMEOUT_S)
        if round(timeout * 1_000_000) < 1:
            raise InvalidInput("timeout_s must be at least one microsecond")
    return item


__all__ = [
    "check_float",
    "check_id",
    "check_int",
    "check_limit",
    "check_tokens",
    "check_transfer_create",
]


def check_id_or_derived(transfer_id: Any) -> str:
    """Client ids, or the ledger's own ``period:kind:vehicle`` ids."""
    if not isinstance(transfer_id, str) or not transfer_id:
        raise InvalidInput("transfer_id must be a non-empty string")
    for part in transfer_id.split(":"):
        check_id(part, "transfer_id part")
    return transfer_id


def check_maneuver_id(value: Any) -> None:
    """A maneuver id, or "" (or None where allowed) for none."""
    if value is not None and value != "":
        check_id(value, "maneuver_id")
