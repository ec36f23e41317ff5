"""Retries with jittered exponential backoff, for the calls the service makes idempotent.

Idempotent calls (a report: a replayed one is ignored as stale; a tick: asked for again it
returns the recorded one; a top-up, a period opened or closed: by their ids; ``PUT``) are
retried after a broken connection, a timeout or a 502/503/504. Any call is retried when
the connection could not even be opened (nothing was sent). Everything else is raised at
once: a retry could do twice what was asked once.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import httpx

RETRY_STATUSES = frozenset({502, 503, 504})


@dataclass(frozen=True)
class RetryPolicy:
    """At most ``attempts`` tries; before try n+1 a delay drawn uniformly from
    [0, min(max_delay_s, base_delay_s * 2**n)] ("full jitter"), or the service's
    ``Retry-After`` when it names a longer one (capped at ``max_delay_s``)."""

    attempts: int = 4
    base_delay_s: float = 0.1
    max_delay_s: float = 2.0
    rng: random.Random = field(default_factory=random.Random, compare=False, repr=False)

    def __post_init__(self) -> None:
        assert self.attempts >= 1 and 0 <= self.base_delay_s <= self.max_delay_s

    def delay_s(self, attempt: int, retry_after_s: float | None = None) -> float:
        """How long to wait after failed try number ``attempt`` (0-based)."""
        ceiling = min(self.max_delay_s, self.base_delay_s * 2**attempt)
        drawn = self.rng.uniform(0.0, ceiling)
        if retry_after_s is not None:
            drawn = max(drawn, min(retry_after_s, self.max_delay_s))
        return drawn

    def should_retry_error(self, attempt: int, exc: Exception, idempotent: bool) -> bool:
        if attempt + 1 >= self.attempts:
            return False
        if isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout):
            return True  # nothing reached the service
        return idempotent and isinstance(exc, httpx.TransportError)

    def should_retry_status(self, attempt: int, status: int, idempotent: bool) -> bool:
        return idempotent and status in RETRY_STATUSES and attempt + 1 < self.attempts


NO_RETRY = RetryPolicy(attempts=1, base_delay_s=0.0, max_delay_s=0.0)
"""One try only (tests, or a caller with its own retry loop)."""
