"""Domain errors of the service and the one table that maps every expected failure to an
HTTP status: no request ends in a 500."""

from __future__ import annotations

from ledger import errors as ledger_errors
from planner.scenario import ScenarioError


class Unauthorized(Exception):
    """No credential, a wrong one or an expired one."""


class Forbidden(Exception):
    """The caller may not act on this resource."""


class Conflict(Exception):
    """The request clashes with the current state (e.g. reports missing for a tick)."""


class RateLimited(Exception):
    """More messages than the per-connection rate allows."""


STATUS = [
    (Unauthorized, 401),
    (RateLimited, 429),
    (Forbidden, 403),
    (ledger_errors.NotFound, 404),
    (ledger_errors.AlreadyExists, 409),
    (ledger_errors.IdempotencyConflict, 409),
    (ledger_errors.AlreadyResolved, 409),
    (ledger_errors.PeriodClosed, 409),
    (ledger_errors.OutOfOrder, 409),
    (ledger_errors.ConflictingUpdate, 409),
    (ledger_errors.InsufficientFunds, 409),
    (ledger_errors.CapacityExceeded, 409),
    (Conflict, 409),
    (ledger_errors.InvalidInput, 422),
    (ScenarioError, 422),
    (ValueError, 422),
    (ledger_errors.Unavailable, 503),
    (ledger_errors.LedgerError, 409),
]


def status_of(exc: Exception) -> int:
    for kind, status in STATUS:
        if isinstance(exc, kind):
            return status
    return 500
