"""The SDK's errors: one class per status the service documents, all ``SPError``s.

>>> try:
...     vehicle.tick("m-1", 0.1)                                    # doctest: +SKIP
... except Conflict as exc:                                         # doctest: +SKIP
...     print(exc.status, exc.detail)     # 409 waiting for state reports ...
"""

from __future__ import annotations


class SPError(Exception):
    """Anything the SDK raises."""


class ServiceUnreachable(SPError):
    """No answer from the service (connection refused, timed out, broken), after retries
    where the call allows them."""


class ServiceError(SPError):
    """The service answered with an error status: ``status``, its ``detail`` and, for a
    server error, the ``request_id`` to quote (the service's log line carries it too).
    An idempotency conflict names the differing ``field``; a failed linked batch the
    ``index`` and ``cause`` of its failing transfer."""

    field: str | None = None
    index: int | None = None
    cause: str | None = None

    def __init__(self, status: int, detail: str, what: str, request_id: str | None = None) -> None:
        super().__init__(f"{what}: {status} {detail}")
        self.status, self.detail, self.what, self.request_id = status, detail, what, request_id


class Unauthorized(ServiceError):
    """401: no credential, a wrong one or an expired one."""


class Forbidden(ServiceError):
    """403: not this caller's to read or change."""


class NotFound(ServiceError):
    """404: unknown vehicle, wallet, period or maneuver."""


class Conflict(ServiceError):
    """409: clashes with the current state or an earlier request (e.g. an id reused with
    another body, a tick asked for before every participant reported)."""


class PayloadTooLarge(ServiceError):
    """413: the request body is over the service's limit."""


class InvalidInput(ServiceError):
    """422: the body or a parameter does not validate (``detail`` is ``loc: msg; ...``)."""


class RateLimited(ServiceError):
    """429: the stream's message rate is over the limit; the message was dropped."""


class Unavailable(ServiceError):
    """503: database unavailable or the service overloaded; ``retry_after_s`` from the
    answer's ``Retry-After``."""

    def __init__(
        self,
        status: int,
        detail: str,
        what: str,
        request_id: str | None = None,
        retry_after_s: float | None = None,
    ) -> None:
        super().__init__(status, detail, what, request_id)
        self.retry_after_s = retry_after_s


class SlowDown(Unavailable):
    """The stream's ``slow_down``: the service could not store the report in time and
    dropped it; the stream sends the next one no sooner than ``retry_after_s`` from now
    (it waits by itself)."""


BY_STATUS: dict[int, type[ServiceError]] = {
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: InvalidInput,
    429: RateLimited,
    503: Unavailable,
}


def error_for(
    status: int,
    detail: str,
    what: str,
    request_id: str | None = None,
    retry_after_s: float | None = None,
) -> ServiceError:
    """The typed error of a status (``ServiceError`` itself for one not documented)."""
    kind = BY_STATUS.get(status, ServiceError)
    if kind is Unavailable:
        return Unavailable(status, detail, what, request_id, retry_after_s)
    return kind(status, detail, what, request_id)
