"""Input checks that turn bad arguments into ``InvalidInput``."""

from __future__ import annotations

import math
from typing import Any

from db.ids import check_id
from ledger.errors import InvalidInput

MAX_AMOUNT_TOKENS = 10**15
MAX_PARTICIPANTS = 1_000
MAX_PAGE_SIZE = 1_000
MAX_TICK = 10**9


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


def check_limit(value: Any) -> int:
    return check_int(value, "limit", 1, MAX_PAGE_SIZE)


__all__ = ["check_float", "check_id", "check_int", "check_limit", "check_tokens"]
