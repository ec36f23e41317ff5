"""The service's own bodies: its health and readiness, and the body of every error answer
(whatever the route)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class HealthRead(BaseModel):
    status: Literal["ok"]


class ReadyRead(BaseModel):
    status: str
    """ready; or starting, warming up, clock skewed, push relay down, background part
    failed, database unreachable, migrations behind (with a 503)."""
    revision: str | None = None
    head: str | None = None
    parts: list[str] | None = None
    """The background parts whose loop ended with an error (their cause is in the log)."""


class ErrorRead(BaseModel):
    detail: str
    request_id: str | None = None
    """Quote it when reporting a server error: the log line carries it too."""
    field: str | None = None
    """An idempotency conflict (409): the first field of the body that differs from the
    stored one (``amount_tokens``, ``toll_tokens of hdv-1``, ...)."""
    index: int | None = None
    """A linked batch that failed: the place of the failing transfer (none was applied)."""
    cause: str | None = None
    """A linked batch that failed: what failed it (``insufficient_funds``, ...)."""
