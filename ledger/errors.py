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
    """The same idempotency key was used before with a different body.

    ``field`` names the first field that differs (``amount_tokens``,
    ``debit_account``, ``toll_tokens of hdv-1``, ...); the message says both values.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class AlreadyResolved(LedgerError):
    """A pending transfer was posted, voided or expired before."""


class PeriodClosed(LedgerError):
    """The period is closed or expired and takes no further writes."""


class PeriodExpired(PeriodClosed):
    """The period's deadline has passed: it takes no charge and expires to a full refund."""


class PendingExpired(LedgerError):
    """A pending transfer's deadline has passed: it can no longer be posted or voided."""


class BatchFailed(LedgerError):
    """One transfer of a linked batch failed, so none was applied.

    ``index`` is the failing transfer's place in the batch and ``cause`` its error.
    """

    def __init__(self, index: int, cause: StoreError) -> None:
        super().__init__(f"transfer {index} of the batch failed: {type(cause).__name__}: {cause}")
        self.index = index
        self.cause = cause


class OutOfOrder(LedgerError):
    """An assessment tick is not later than the period's last recorded tick."""


class CapacityExceeded(LedgerError):
    """A transfer would push an account's counter past ``MAX_COUNTER_TOKENS``."""


__all__ = [
    "AlreadyExists",
    "AlreadyResolved",
    "BatchFailed",
    "CapacityExceeded",
    "ConflictingUpdate",
    "ConstraintViolation",
    "IdempotencyConflict",
    "InsufficientFunds",
    "InvalidInput",
    "LedgerError",
    "NotFound",
    "OutOfOrder",
    "PendingExpired",
    "PeriodClosed",
    "PeriodExpired",
    "Unavailable",
]
