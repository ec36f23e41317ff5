"""The live stream of the SP for the operator and the auditors: every tick of every
maneuver (all replicas) with its participants' states, the vehicles' latest states and
the service's health, as typed frames (``wire.live``).

>>> async with LiveStream("http://127.0.0.1:8000", auditor_token) as live:   # doctest: +SKIP
...     async for frame in live:
...         if frame.type == "tick":
...             print(frame.maneuver_id, frame.record.k, frame.record.costs_in_force.global_cost)

The stream is read-only and bounded: a viewer that reads slower than the road moves is
dropped by the service (close code 4408; ``Dropped``), never slowing a tick.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

from pydantic import TypeAdapter
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as connect_async
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from sim_client.sdk.core import bearer
from sim_client.sdk.errors import ServiceUnreachable, SPError, Unauthorized
from wire.live import LiveFrame

FRAMES: TypeAdapter[Any] = TypeAdapter(LiveFrame)
DROPPED = 4408
REFUSED = 4401


class Dropped(SPError):
    """The service dropped this viewer: it read its frames too slowly."""


def live_url(base_url: str) -> str:
    scheme, _, rest = base_url.rstrip("/").partition("://")
    return f"{'wss' if scheme == 'https' else 'ws'}://{rest}/v1/live/stream"


class LiveStream:
    """The live stream, asynchronous: iterate it for frames (``RoadFrame`` first)."""

    def __init__(self, base_url: str, token: str, open_timeout_s: float = 10.0) -> None:
        self.url, self.token, self.open_timeout_s = live_url(base_url), token, open_timeout_s
        self.connection: ClientConnection | None = None

    async def __aenter__(self) -> LiveStream:
        try:
            self.connection = await connect_async(
                self.url,
                additional_headers=bearer(self.token),
                open_timeout=self.open_timeout_s,
                proxy=None,
                max_size=2**24,
            )
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            raise ServiceUnreachable(f"live stream: {self.url}: {exc!r}") from exc
        return self

    async def __aexit__(self, *_: object) -> None:
        if self.connection is not None:
            await self.connection.close()

    async def __aiter__(self) -> AsyncIterator[Any]:
        assert self.connection is not None, "use the stream in an async with"
        try:
            async for text in self.connection:
                yield FRAMES.validate_json(text)
        except ConnectionClosed as exc:
            raise _closed(exc) from exc
        if self.connection.close_code not in (None, 1000):
            raise _closed_code(self.connection.close_code, self.connection.close_reason)


def _closed(exc: ConnectionClosed) -> SPError:
    received = exc.rcvd
    if received is None:
        return ServiceUnreachable(f"live stream closed: {exc!r}")
    return _closed_code(received.code, received.reason)


def _closed_code(code: int | None, reason: str | None) -> SPError:
    if code == REFUSED:
        return Unauthorized(401, reason or "refused", "the live stream")
    if code == DROPPED:
        return Dropped(reason or "dropped: too slow")
    return ServiceUnreachable(f"live stream closed ({code}): {reason}")
