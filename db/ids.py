"""Ids of vehicles, periods, maneuvers and client transfers: one pattern everywhere."""

from __future__ import annotations

import re
from typing import Any

from db.errors import InvalidInput

ID_LENGTH = 64
"""Longest vehicle id, period id, maneuver id or client transfer id."""

ID_REGEX = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
"""The pattern as text, for request schemas. No ':' so that the ids the ledger derives
(``period:commit:vehicle``) can never clash with a client's."""

ID_PATTERN = re.compile(ID_REGEX)


def check_id(value: Any, what: str) -> str:
    if not isinstance(value, str) or not ID_PATTERN.fullmatch(value):
        raise InvalidInput(
            f"{what} must be 1-64 characters of letters, digits, '.', '_' or '-', got {value!r}"
        )
    return value
