"""Domain exceptions of the token ledger.

Every expected operating failure (unknown account, balance too low, clashing idempotency
key, ...) is one of these, so that callers can map them to a response without parsing
messages. Programmer errors stay assertions. The failures any store can report (bad
input, unknown record, database unavailable, ...) are ``db.errors``'s, re-exported here.
"""

from db.errors import (
    AlreadyExists,
    ConflictingUpdate,
    ConstraintViolation,
    InvalidInput,
    NotFound,
    StoreError,
    Unavailable,
)


class LedgerError(StoreError):
    """Base class of the ledger's money-specific errors."""


class InsufficientFunds(LedgerError):
    """A wallet (or the pool) would spend more tokens than it holds."""


class IdempotencyConflict(LedgerError):
    """The same idempotency key was used before with a different body."""


class AlreadyResolved(LedgerError):
    """A pending transfer was posted, voided or expired before."""


class PeriodClosed(LedgerError):
    """The period is closed or expired and takes no further writes."""


class OutOfOrder(LedgerError):
    """An assessment tick is not later than the period's last recorded tick."""


class CapacityExceeded(LedgerError):
    """A transfer would push an account's counter past ``MAX_COUNTER_TOKENS``."""


__all__ = [
    "AlreadyExists",
    "AlreadyResolved",
    "CapacityExceeded",
    "ConflictingUpdate",
    "ConstraintViolation",
    "IdempotencyConflict",
    "InsufficientFunds",
    "InvalidInput",
    "LedgerError",
    "NotFound",
    "OutOfOrder",
    "PeriodClosed",
    "Unavailable",
]
