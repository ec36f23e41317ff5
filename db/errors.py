"""The failures every store (the ledger, the registry) can report.

Expected operating failures are these exceptions, so callers map them to a response
without parsing messages; programmer errors stay assertions. The ledger adds its own
money-specific ones (``ledger.errors``).
"""


class StoreError(Exception):
    """Base class of every store's domain error."""


class InvalidInput(StoreError, ValueError):
    """An argument is malformed: bad id, non-finite float, out-of-range amount."""


class NotFound(StoreError, LookupError):
    """A record (account, period, vehicle, maneuver, ...) is unknown."""


class AlreadyExists(StoreError):
    """A record exists already (with other attributes)."""


class ConflictingUpdate(StoreError):
    """Another writer changed the record since it was read (optimistic concurrency)."""


class ConstraintViolation(StoreError):
    """The database refused a write that the code believed valid.

    This means a bug or a concurrent writer outside the store; the write was rolled back
    and nothing was changed.
    """


class Unavailable(StoreError):
    """The database is unreachable, or stayed busy beyond the bounded retries."""


class Forbidden(StoreError):
    """The record belongs to someone else (a period opened for another CAV)."""
