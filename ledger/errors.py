"""Domain exceptions of the token ledger.

Every expected operating failure (unknown account, balance too low, clashing
idempotency key, ...) is one of these, so that callers can map them to a
response without parsing messages. Programmer errors stay assertions.
"""


class LedgerError(Exception):
    """Base class of every ledger domain error."""


class InvalidInput(LedgerError, ValueError):
    """An argument is malformed: bad id, non-finite float, out-of-range amount."""


class NotFound(LedgerError, LookupError):
    """An account, period, pending transfer or vehicle is unknown."""


class AlreadyExists(LedgerError):
    """An account exists already with different attributes."""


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


class ConstraintViolation(LedgerError):
    """The database refused a write that the code believed valid.

    This means a bug or a concurrent writer outside the ledger; the write was
    rolled back and nothing was changed.
    """


class Unavailable(LedgerError):
    """The database stayed busy (lock contention) beyond the bounded retries."""


class ConflictingUpdate(LedgerError):
    """Another writer changed the record since it was read (optimistic concurrency)."""
