"""Domain errors of the service and the one table that maps every expected failure to an
HTTP status. Anything else is a bug: a logged 500 that names its request id."""

from __future__ import annotations

import logging
import math
import re
from typing import Any

from starlette.responses import JSONResponse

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


class ClockSkewed(Exception):
    """This replica's clock is off the database's past the bound (``app.agreed_clock``):
    it starts no wall maneuver; another replica does (503, try again)."""

    retry_after_s = 1.0


class NotConfigured(Exception):
    """The service was started without what this request needs (e.g. no signing key for
    checkpoints): 503 without Retry-After, since waiting does not help."""

    retry_after_s = None


STATUS: list[tuple[type[Exception], int]] = [
    (Unauthorized, 401),
    (Forbidden, 403),
    (records.Forbidden, 403),
    (store.NotFound, 404),
    (store.AlreadyExists, 409),
    (store.ConflictingUpdate, 409),
    (store.IdempotencyConflict, 409),
    (store.AlreadyResolved, 409),
    (store.PeriodExpired, 409),
    (store.PeriodClosed, 409),
    (store.PendingExpired, 409),
    (store.OutOfOrder, 409),
    (store.InsufficientFunds, 409),
    (store.CapacityExceeded, 409),
    (Conflict, 409),
    (RateLimited, 429),
    (store.InvalidInput, 422),
    (ScenarioError, 422),
    (Overloaded, 503),
    (NotConfigured, 503),
    (ClockSkewed, 503),
    (store.Unavailable, 503),
]
"""Expected failures, most specific first. ``ConstraintViolation`` (the database refused
what the code believed valid) is deliberately absent: it is a bug, a 500."""

EXPECTED: tuple[type[Exception], ...] = (*(kind for kind, _ in STATUS), store.BatchFailed)
"""Every exception class answered by its status (a batch by its failing transfer's)."""


def status_of(exc: Exception) -> int:
    if isinstance(exc, store.BatchFailed):  # a linked batch answers as its failing transfer
        return status_of(exc.cause)
    for kind, status in STATUS:
        if isinstance(exc, kind):
            return status
    return 500


def cause_name(exc: Exception) -> str:
    """``InsufficientFunds`` -> ``insufficient_funds``."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", type(exc).__name__).lower()


def error_body(exc: Exception) -> dict[str, Any]:
    """``{"detail"}``, with the differing ``field`` of an idempotency conflict and the
    ``index`` and ``cause`` of a failed linked batch (``wire.service.ErrorRead``)."""
    body: dict[str, Any] = {"detail": str(exc)}
    cause = exc.cause if isinstance(exc, store.BatchFailed) else None
    if isinstance(exc, store.BatchFailed):
        body.update(index=exc.index, cause=cause_name(exc.cause))
    conflict = cause if cause is not None else exc
    if isinstance(conflict, store.IdempotencyConflict) and conflict.field is not None:
        body["field"] = conflict.field
    return body


def error_response(exc: Exception, request_id: str | None) -> JSONResponse:
    """The answer to a failure: its status, ``error_body`` and headers (a logged 500 that
    names its request id for anything unexpected)."""
    status = status_of(exc)
    if status == 500:
        logging.getLogger("app").exception("unexpected error (request %s)", request_id)
        return JSONResponse({"detail": "internal error", "request_id": request_id}, status_code=500)
    headers: dict[str, str] = {}
    if status == 401:
        headers["WWW-Authenticate"] = "Bearer"
    retry = getattr(exc, "retry_after_s", 1.0)
    if status in (429, 503) and retry is not None:
        headers["Retry-After"] = str(max(1, math.ceil(retry)))
    return JSONResponse(error_body(exc), status_code=status, headers=headers)
