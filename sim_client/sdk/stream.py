"""A vehicle's WebSocket stream, the fast path of the 10 Hz loop: one connection, a JSON
message each way per report, tick or advice, answers typed as over REST.

>>> with VehicleStream("http://127.0.0.1:8000", "C", credential) as stream:  # doctest: +SKIP
...     stream.report(state_report(0.0, 30.0, 0.0, 0.0, 23.0))   # ReportAck
...     tick = stream.tick("merge-1", 0.0)                          # TickRead
...     tick.record.lateral_go

Frames the service pushes without being asked (``"pushed": true``: each tick's advice,
the whole tick to the maneuver's CAV, a maneuver's early end) are kept aside while an
answer is awaited and read with ``pushed()``. Error frames raise the REST errors
(``InvalidInput``, ``Conflict``, ``RateLimited``, ...); the stream stays open. A
``slow_down`` answer (the service is overloaded and dropped the report) raises
``SlowDown`` and the stream backs off: its next message waits until the answer's
``retry_after_s`` has passed. A refused credential closes it: ``Unauthorized`` (close
code 4401) or ``Forbidden`` (4403, another vehicle's stream).

A stream that drops (its replica died; the load balancer sends the next connection to
another) is opened again with jittered exponential backoff (``RetryPolicy``: at most
``reconnect.attempts`` tries for one call, each success counted in ``reconnects``), by
``VehicleStream`` and ``AsyncVehicleStream`` alike (the latter awaits its backoff), and
the message in flight sent again: a report already stored is ignored as stale (its ack
says ``ignored``), a tick asked for again is the stored one, advice is read only. The
service sends the current advice of every maneuver under way as the stream opens, so a
reconnected vehicle has it at once (``pushed()``). A close on purpose (4401, 4403) is
raised at once; when every try failed, ``ServiceUnreachable``.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections import deque
from collections.abc import Iterator
from typing import Annotated, Any, Generic, TypeVar

from pydantic import Field, TypeAdapter
from websockets.asyncio.client import ClientConnection as AsyncConnection
from websockets.asyncio.client import connect as connect_async
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect

from sim_client.sdk.core import bearer
from sim_client.sdk.errors import (
    Forbidden,
    ServiceUnreachable,
    SlowDown,
    SPError,
    Unauthorized,
    error_for,
)
from sim_client.sdk.retry import RetryPolicy
from wire.schemas import (
    AdviceRead,
    PushedAdvice,
    PushedEnded,
    PushedTick,
    ReportAck,
    ReportCreate,
    TickRead,
)

T = TypeVar("T")
C = TypeVar("C", ClientConnection, AsyncConnection)
Pushed = PushedAdvice | PushedTick | PushedEnded
PUSHED: TypeAdapter[Pushed] = TypeAdapter(
    Annotated[PushedAdvice | PushedTick | PushedEnded, Field(discriminator="type")]
)
CLOSE_CODES: dict[int, type[SPError]] = {4401: Unauthorized, 4403: Forbidden}


def stream_url(base_url: str, station_id: str) -> str:
    scheme, _, rest = base_url.rstrip("/").partition("://")
    ws = {"http": "ws", "https": "wss"}.get(scheme, scheme)
    return f"{ws}://{rest}/v1/vehicles/{station_id}/stream"


def report_message(report: ReportCreate) -> str:
    return json.dumps({"type": "report", "report": report.model_dump(mode="json")})


def tick_message(maneuver_id: str, time_s: float) -> str:
    return json.dumps({"type": "tick", "maneuver_id": maneuver_id, "time_s": time_s})


def advice_message(maneuver_id: str) -> str:
    return json.dumps({"type": "advice", "maneuver_id": maneuver_id})


def answer_of(raw: str | bytes, model: type[T], what: str) -> T:
    """The frame as ``model``; an error frame raised as the REST error of its status."""
    frame: dict[str, Any] = json.loads(raw)
    kind = frame.pop("type", None)
    if kind == "error":
        raise error_for(int(frame.get("status", 500)), str(frame.get("detail", "")), what)
    if kind == "slow_down":
        retry_after_s = float(frame.get("retry_after_s", 1.0))
        raise SlowDown(503, str(frame.get("detail", "")), what, None, retry_after_s)
    return TypeAdapter(model).validate_python(frame)


def pushed_of(raw: str | bytes) -> Pushed | None:
    """The frame as what was pushed, or None when it answers a request."""
    frame: dict[str, Any] = json.loads(raw)
    if frame.get("pushed") is not True:
        return None
    return PUSHED.validate_python(frame)


def closed_error(exc: ConnectionClosed, what: str) -> SPError:
    code = exc.rcvd.code if exc.rcvd is not None else None
    reason = exc.rcvd.reason if exc.rcvd is not None else "connection lost"
    kind = CLOSE_CODES.get(code or 0)
    if kind is Unauthorized or kind is Forbidden:
        return kind(401 if kind is Unauthorized else 403, reason, what)
    return ServiceUnreachable(f"{what}: the stream closed ({code} {reason})")


RECONNECT = RetryPolicy(attempts=8, base_delay_s=0.05, max_delay_s=1.0)
"""A dropped stream's reconnection: up to about 4 s in all, the first try within 50 ms."""


def refused(exc: ConnectionClosed) -> bool:
    """The service closed the stream on purpose (a credential): reconnecting is futile."""
    return exc.rcvd is not None and exc.rcvd.code in CLOSE_CODES


class _Stream(Generic[C]):
    """What both streams share: where they connect, the frames pushed meanwhile, a
    ``slow_down``'s back-off, and the reconnection (its policy, its count, its tries)."""

    def __init__(
        self,
        base_url: str,
        station_id: str,
        credential: str,
        open_timeout_s: float = 10.0,
        reconnect: RetryPolicy = RECONNECT,
    ) -> None:
        self.url, self.station_id = stream_url(base_url, station_id), station_id
        self.credential, self.open_timeout_s = credential, open_timeout_s
        self.reconnect = reconnect
        self.reconnects = 0
        """How often the stream was opened again after it dropped."""
        self.connection: C | None = None
        self.pushes: deque[Pushed] = deque(maxlen=64)
        self.not_before = 0.0
        """No message before this ``time.monotonic()`` (set by a ``slow_down``)."""

    def _unreachable(self, exc: Exception) -> ServiceUnreachable:
        return ServiceUnreachable(f"stream of {self.station_id}: {self.url}: {exc!r}")

    def _tries(self) -> Iterator[int]:
        """The reconnection tries of one call: ``reconnect.attempts`` in all, whether the
        stream could not be opened again or was opened and dropped again before answering
        (a service that accepts and closes at once is not tried for ever)."""
        return iter(range(self.reconnect.attempts))

    def _delays(self, exc: ConnectionClosed, what: str, tries: Iterator[int]) -> Iterator[float]:
        """The waits before each try left, or the SDK's error at once when the service closed
        the stream on purpose."""
        if refused(exc):
            raise closed_error(exc, what) from exc
        return (self.reconnect.delay_s(attempt) for attempt in tries)

    def _gave_up(self, what: str, last: Exception) -> ServiceUnreachable:
        tried = self.reconnect.attempts
        return ServiceUnreachable(
            f"{what}: the stream dropped and could not be opened again in {tried} tries "
            f"(the last: {last})"
        )

    def _back_off_s(self) -> float:
        """How long the next message waits (what is left of a ``slow_down``'s back-off)."""
        return max(0.0, self.not_before - time.monotonic())

    def _slowed_down(self, exc: SlowDown) -> None:
        self.not_before = time.monotonic() + (exc.retry_after_s or 0.0)

    def _answer(self, raw: str | bytes, model: type[T], what: str) -> T | None:
        """The frame as the answer awaited, or None when it was pushed (kept aside)."""
        pushed = pushed_of(raw)
        if pushed is None:
            return answer_of(raw, model, what)
        self.pushes.append(pushed)
        return None


def _left_s(deadline: float | None) -> float | None:
    return None if deadline is None else max(0.0, deadline - time.monotonic())


def _deadline(timeout_s: float | None) -> float | None:
    return None if timeout_s is None else time.monotonic() + timeout_s


class VehicleStream(_Stream[ClientConnection]):
    """The stream of one vehicle, synchronous (``websockets.sync``)."""

    def open(self) -> VehicleStream:
        try:
            # entered as a context manager (websockets 17 asks it; earlier ones allow it)
            self.connection = connect(
                self.url,
                additional_headers=bearer(self.credential),
                open_timeout=self.open_timeout_s,
                proxy=None,
            ).__enter__()
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            raise self._unreachable(exc) from exc
        return self

    def _reopen(self, exc: ConnectionClosed, what: str, tries: Iterator[int]) -> None:
        """Open the dropped stream again (with backoff), or raise why not."""
        delays = self._delays(exc, what, tries)
        self.close()
        last: Exception = exc
        for delay in delays:
            time.sleep(delay)
            try:
                self.open()
            except ServiceUnreachable as failed:
                last = failed
                continue
            self.reconnects += 1
            return
        raise self._gave_up(what, last)

    def _exchange(self, message: str, model: type[T], what: str) -> T:
        assert self.connection is not None, "open the stream first (or use it in a with)"
        time.sleep(self._back_off_s())
        tries = self._tries()
        while True:
            try:
                return self._once(message, model, what)
            except ConnectionClosed as exc:
                self._reopen(exc, what, tries)  # the message is sent again (see the docstring)

    def _once(self, message: str, model: type[T], what: str) -> T:
        assert self.connection is not None
        try:
            self.connection.send(message)
            answer = None
            while answer is None:  # pushed frames are kept aside
                answer = self._answer(self.connection.recv(), model, what)
            return answer
        except SlowDown as exc:
            self._slowed_down(exc)
            raise

    def pushed(self, timeout_s: float | None = None) -> Pushed | None:
        """The oldest pushed frame not read yet, waiting at most ``timeout_s`` for one
        (None when none came)."""
        assert self.connection is not None, "open the stream first (or use it in a with)"
        if self.pushes:
            return self.pushes.popleft()
        deadline, tries = _deadline(timeout_s), self._tries()
        while True:
            try:
                while True:
                    assert self.connection is not None
                    pushed = pushed_of(self.connection.recv(timeout=_left_s(deadline)))
                    if pushed is not None:
                        return pushed
            except TimeoutError:
                return None
            except ConnectionClosed as exc:  # opened again: the current advice comes first
                self._reopen(exc, f"pushes to {self.station_id}", tries)

    def report(self, report: ReportCreate) -> ReportAck:
        return self._exchange(report_message(report), ReportAck, f"report of {self.station_id}")

    def tick(self, maneuver_id: str, time_s: float) -> TickRead:
        return self._exchange(tick_message(maneuver_id, time_s), TickRead, f"tick {maneuver_id}")

    def advice(self, maneuver_id: str) -> AdviceRead:
        return self._exchange(advice_message(maneuver_id), AdviceRead, f"advice {maneuver_id}")

    def close(self) -> None:
        if self.connection is not None:
            self.connection.close()
            self.connection = None

    def __enter__(self) -> VehicleStream:
        return self.open()

    def __exit__(self, *_: object) -> None:
        self.close()


class AsyncVehicleStream(_Stream[AsyncConnection]):
    """``VehicleStream`` on asyncio (``websockets.asyncio``), reconnecting the same way
    (its backoff awaited with ``asyncio.sleep``)."""

    async def open(self) -> AsyncVehicleStream:
        try:
            self.connection = await connect_async(
                self.url,
                additional_headers=bearer(self.credential),
                open_timeout=self.open_timeout_s,
                proxy=None,
            )
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            raise self._unreachable(exc) from exc
        return self

    async def _reopen(self, exc: ConnectionClosed, what: str, tries: Iterator[int]) -> None:
        """Open the dropped stream again (with backoff), or raise why not."""
        delays = self._delays(exc, what, tries)
        await self.aclose()
        last: Exception = exc
        for delay in delays:
            await asyncio.sleep(delay)
            try:
                await self.open()
            except ServiceUnreachable as failed:
                last = failed
                continue
            self.reconnects += 1
            return
        raise self._gave_up(what, last)

    async def _exchange(self, message: str, model: type[T], what: str) -> T:
        assert self.connection is not None, "open the stream first (or use it in an async with)"
        await asyncio.sleep(self._back_off_s())
        tries = self._tries()
        while True:
            try:
                return await self._once(message, model, what)
            except ConnectionClosed as exc:
                await self._reopen(exc, what, tries)  # the message is sent again

    async def _once(self, message: str, model: type[T], what: str) -> T:
        assert self.connection is not None
        try:
            await self.connection.send(message)
            answer = None
            while answer is None:  # pushed frames are kept aside
                answer = self._answer(await self.connection.recv(), model, what)
            return answer
        except SlowDown as exc:
            self._slowed_down(exc)
            raise

    async def pushed(self, timeout_s: float | None = None) -> Pushed | None:
        """The oldest pushed frame not read yet, waiting at most ``timeout_s`` for one
        (None when none came)."""
        assert self.connection is not None, "open the stream first (or use it in an async with)"
        if self.pushes:
            return self.pushes.popleft()
        deadline, tries = _deadline(timeout_s), self._tries()
        while True:
            try:
                async with asyncio.timeout(_left_s(deadline)):
                    while True:
                        assert self.connection is not None
                        pushed = pushed_of(await self.connection.recv())
                        if pushed is not None:
                            return pushed
            except TimeoutError:
                return None
            except ConnectionClosed as exc:  # opened again: the current advice comes first
                await self._reopen(exc, f"pushes to {self.station_id}", tries)

    async def report(self, report: ReportCreate) -> ReportAck:
        what = f"report of {self.station_id}"
        return await self._exchange(report_message(report), ReportAck, what)

    async def tick(self, maneuver_id: str, time_s: float) -> TickRead:
        what = f"tick {maneuver_id}"
        return await self._exchange(tick_message(maneuver_id, time_s), TickRead, what)

    async def advice(self, maneuver_id: str) -> AdviceRead:
        what = f"advice {maneuver_id}"
        return await self._exchange(advice_message(maneuver_id), AdviceRead, what)

    async def aclose(self) -> None:
        if self.connection is not None:
            await self.connection.close()
            self.connection = None

    async def __aenter__(self) -> AsyncVehicleStream:
        return await self.open()

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()
