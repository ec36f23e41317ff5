"""Domain errors of the service and the one table that maps every expected failure to an
HTTP status. Anything else is a bug: a logged 500 that names its request id."""

from __future__ import annotations

from app.limits import RateLimited
from ledger import errors as store
from registry import errors as records
from sim.scenario import ScenarioError


class Unauthorized(Exception):
    """No credential, a wrong one or an expired one."""


class Forbidden(Exception):
    """The caller may not act on this resource."""


class Conflict(Exception):
    """The request clashes with the current state (e.g. reports missing for a tick)."""


class Overloaded(Exception):
    """More work queued than the service holds: try again after ``retry_after_s``."""

    def __init__(self, message: str, retry_after_s: float = 1.0) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


STATUS: list[tuple[type[Exception], int]] = [
    (Unauthorized, 401),
    (Forbidden, 403),
    (records.Forbidden, 403),
    (store.NotFound, 404),
    (store.AlreadyExists, 409),
    (store.ConflictingUpdate, 409),
    (store.IdempotencyConflict, 409),
    (store.AlreadyResolved, 409),
    (store.PeriodClosed, 409),
    (store.OutOfOrder, 409),
    (store.InsufficientFunds, 409),
    (store.CapacityExceeded, 409),
    (Conflict, 409),
    (RateLimited, 429),
    (store.InvalidInput, 422),
    (ScenarioError, 422),
    (Overloaded, 503),
    (store.Unavailable, 503),
]
"""Expected failures, most specific first. ``ConstraintViolation`` (the database refused
what the code believed valid) is deliberately absent: it is a bug, a 500."""


def status_of(exc: Exception) -> int:
    for kind, status in STATUS:
        if isinstance(exc, kind):
            return status
    return 500
