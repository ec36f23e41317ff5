"""What every client shares: a call described once (method, path, body, the model of its
answer, whether the service makes it idempotent), run by a synchronous or an asynchronous
httpx client with retries, and the answer decoded into the wire contract's models."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from functools import cache
from typing import Any, Generic, TypeVar

import httpx
from pydantic import BaseModel, TypeAdapter

from sim_client.sdk.errors import ServiceUnreachable, error_for
from sim_client.sdk.retry import RetryPolicy

T = TypeVar("T")
DEFAULT_TIMEOUT_S = 10.0


KEEPALIVE_EXPIRY_S = 2.0
"""An idle connection is not reused after this long: under the service's keep-alive
timeout (5 s, ``ccc serve``), so that a request never goes out on a connection the service
is closing at that moment (it would fail with "Server disconnected without sending a
response", and a call that is not idempotent cannot be retried)."""
LIMITS = httpx.Limits(keepalive_expiry=KEEPALIVE_EXPIRY_S)


@dataclass(frozen=True)
class Call(Generic[T]):
    method: str
    path: str
    model: Any
    """The type of the answer (a model of ``wire.schemas``, or ``Page[...]``)."""
    what: str
    """What the call does, for error messages ("report of hdv-4")."""
    body: BaseModel | None = None
    params: dict[str, Any] | None = None
    idempotent: bool = False


@cache
def _adapter(model: Any) -> TypeAdapter[Any]:
    return TypeAdapter(model)


def decode(call: Call[T], response: httpx.Response) -> T:
    """The answer as ``call.model``, or the typed error of its status."""
    if response.is_success:
        value: T = _adapter(call.model).validate_json(response.content)
        return value
    try:
        body = response.json()
        detail = str(body.get("detail", response.text))
    except (ValueError, AttributeError):
        body, detail = {}, response.text
    retry_after = response.headers.get("retry-after")
    error = error_for(
        response.status_code,
        detail,
        call.what,
        response.headers.get("x-request-id"),
        float(retry_after) if retry_after and retry_after.isdigit() else None,
    )
    for name, kind in (("field", str), ("index", int), ("cause", str)):
        given = body.get(name) if isinstance(body, dict) else None
        if isinstance(given, kind) and not isinstance(given, bool):
            setattr(error, name, given)
    raise error


def _request_args(call: Call[Any], headers: dict[str, str]) -> dict[str, Any]:
    content = None if call.body is None else call.body.model_dump_json(exclude_none=True)
    if content is not None:
        headers = {**headers, "Content-Type": "application/json"}
    return {"content": content, "params": call.params, "headers": headers}


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after", "")
    return float(value) if value.isdigit() else None


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


class SyncSession:
    """One caller's credential on an ``httpx.Client`` (its own, or one shared by many
    callers: pass ``http``; then closing this session leaves it open)."""

    def __init__(
        self,
        base_url: str,
        token: str,
        *,
        http: httpx.Client | None = None,
        transport: httpx.BaseTransport | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
    ) -> None:
        self.owns_http = http is None
        self.http = http or httpx.Client(
            base_url=base_url, transport=transport, timeout=timeout_s, limits=LIMITS
        )
        self.headers = bearer(token)
        self.retry = retry or RetryPolicy()

    def run(self, call: Call[T]) -> T:
        args = _request_args(call, self.headers)
        for attempt in range(self.retry.attempts):
            try:
                response = self.http.request(call.method, call.path, **args)
            except httpx.TransportError as exc:
                if self.retry.should_retry_error(attempt, exc, call.idempotent):
                    time.sleep(self.retry.delay_s(attempt))
                    continue
                raise ServiceUnreachable(f"{call.what}: {self.http.base_url}: {exc!r}") from exc
            if self.retry.should_retry_status(attempt, response.status_code, call.idempotent):
                time.sleep(self.retry.delay_s(attempt, _retry_after(response)))
                continue
            return decode(call, response)
        raise AssertionError("unreachable: the last attempt returns or raises")

    def close(self) -> None:
        if self.owns_http:
            self.http.close()


class AsyncSession:
    """``SyncSession`` on an ``httpx.AsyncClient``."""

    def __init__(
        self,
        base_url: str,
        token: str,
        *,
        http: httpx.AsyncClient | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
    ) -> None:
        self.owns_http = http is None
        self.http = http or httpx.AsyncClient(
            base_url=base_url, transport=transport, timeout=timeout_s, limits=LIMITS
        )
        self.headers = bearer(token)
        self.retry = retry or RetryPolicy()

    async def run(self, call: Call[T]) -> T:
        args = _request_args(call, self.headers)
        for attempt in range(self.retry.attempts):
            try:
                response = await self.http.request(call.method, call.path, **args)
            except httpx.TransportError as exc:
                if self.retry.should_retry_error(attempt, exc, call.idempotent):
                    await asyncio.sleep(self.retry.delay_s(attempt))
                    continue
                raise ServiceUnreachable(f"{call.what}: {self.http.base_url}: {exc!r}") from exc
            if self.retry.should_retry_status(attempt, response.status_code, call.idempotent):
                await asyncio.sleep(self.retry.delay_s(attempt, _retry_after(response)))
                continue
            return decode(call, response)
        raise AssertionError("unreachable: the last attempt returns or raises")

    async def close(self) -> None:
        if self.owns_http:
            await self.http.aclose()
