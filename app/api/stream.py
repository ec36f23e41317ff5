"""A vehicle's WebSocket stream for the 10 Hz loop: reports in, acks, ticks and advice out.

Messages are JSON objects with a ``type``: ``report`` -> ``ack`` (or ``slow_down`` when
the service cannot store it in time: the report is dropped), ``tick`` -> ``tick``,
``advice`` -> ``advice``; an error is ``{"type": "error", "status", "detail"}`` and the
stream stays open. Close codes: 4401 no or bad credential, 4403 another vehicle's stream.
Pushed without asking (``"pushed": true``): after every tick of a maneuver the vehicle
takes part in, its ``advice`` (and, to the maneuver's CAV, the whole ``tick``); an
``ended`` when a maneuver ends early; on opening, the latest advice of every maneuver
under way that the vehicle takes part in.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import time
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from app.api.deps import authenticate, credential_of
from app.api.vehicle import run_tick
from app.errors import Conflict, Forbidden, Overloaded, Unauthorized, status_of
from app.intake import store_reports
from app.limits import PerVehicle
from app.metrics import Metrics
from app.push import Hub, Subscription, advice_read, pushed_advice
from app.reports import ReportWriter
from app.settings import Settings
from app.sp import SocialPlanner
from app.timing import Timing
from registry import VehicleRecord
from wire.schemas import TickRead, WsAdvice, WsReport, WsSlowDown, WsTick

log = logging.getLogger("app")
router = APIRouter(prefix="/v1")


def error_frame(status: int, detail: str) -> dict[str, Any]:
    return {"type": "error", "status": status, "detail": detail}


@functools.cache
def ack_frame(stored: int, ignored: int) -> str:
    """An ack, built once per count (a report's ack is one of two strings)."""
    return json.dumps({"type": "ack", "stored": stored, "ignored": ignored})


def slow_down_frame(exc: Overloaded) -> str:
    return _slow_down_text(exc.retry_after_s, str(exc))


@functools.cache
def _slow_down_text(retry_after_s: float, detail: str) -> str:
    """A ``slow_down``, built once per reason (past capacity it is most answers)."""
    return WsSlowDown(retry_after_s=retry_after_s, detail=detail).model_dump_json()


REPORT_PREFIXES = ('{"type": "report"', '{"type":"report"')
"""How a report message starts as the SDK (and ``json.dumps``) writes it."""


def _refused_unread(writer: ReportWriter, text: str) -> str | None:
    """Past capacity, a report is refused before it is decoded: the refusal must cost the
    event loop next to nothing, or refusing would not free it (a message that starts
    otherwise takes the full path)."""
    if not text.startswith(REPORT_PREFIXES):
        return None
    try:
        writer.admit(1)
    except Overloaded as exc:
        return slow_down_frame(exc)
    return None


async def _report(
    writer: ReportWriter, metrics: Metrics, vehicle: VehicleRecord, body: WsReport
) -> str:
    """A report's answer: its ack, or ``slow_down`` (the report dropped, not an error)."""
    try:
        ack = await store_reports(writer, metrics, vehicle, [body.report])
    except Overloaded as exc:
        metrics.websocket_messages.labels("slowed_down").inc()
        return slow_down_frame(exc)
    metrics.websocket_messages.labels("ok").inc()
    return ack_frame(ack.stored, ack.ignored)


def _validation_detail(exc: ValidationError) -> str:
    """The first problems in the REST answers' ``loc: msg`` form."""
    return "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()[:3])


def _sync_message(
    sp: SocialPlanner, metrics: Metrics, vehicle: VehicleRecord, message: dict[str, Any]
) -> dict[str, Any]:
    """A tick or advice request (they run in a worker thread)."""
    if message.get("type") == "tick":
        body_tick = WsTick.model_validate(message)
        record = run_tick(sp, metrics, vehicle, body_tick.maneuver_id, body_tick.time_s)
        return {"type": "tick", **TickRead.of(body_tick.maneuver_id, record).model_dump()}
    body_advice = WsAdvice.model_validate(message)
    advice = advice_read(sp.views.advice(vehicle.vehicle_id, body_advice.maneuver_id))
    return {"type": "advice", **advice.model_dump()}


async def _answer(
    sp: SocialPlanner,
    writer: ReportWriter,
    metrics: Metrics,
    vehicle: VehicleRecord,
    message: Any,
) -> dict[str, Any] | str:
    try:
        if isinstance(message, dict) and message.get("type") == "report":
            message = WsReport.model_validate(message)  # a report that is not one: its 422
        if isinstance(message, WsReport):
            return await _report(writer, metrics, vehicle, message)
        if not isinstance(message, dict) or message.get("type") not in ("tick", "advice"):
            return error_frame(422, 'a message is an object with a "type": report, tick or advice')
        answer = await run_in_threadpool(_sync_message, sp, metrics, vehicle, message)
    except Exception as exc:  # noqa: BLE001 - mapped like HTTP errors, never a crash
        return _error_answer(exc, vehicle)
    metrics.websocket_messages.labels("ok").inc()
    return answer


def _error_answer(exc: Exception, vehicle: VehicleRecord) -> dict[str, Any]:
    if isinstance(exc, ValidationError):
        return error_frame(422, _validation_detail(exc))
    status = status_of(exc)
    if status == 500:
        log.exception("unexpected error on the stream of %s", vehicle.vehicle_id)
        return error_frame(500, "internal error")
    return error_frame(status, str(exc))


READ_AHEAD = 32
"""Answers a stream may owe at once: it reads its next messages while its reports wait
for their batch (their wait is then the writer's, which the lost rule accounts for)."""

Answer = dict[str, Any] | str


class Answers:
    """The answers a stream owes, sent in the order of its messages, at most
    ``READ_AHEAD`` owed (then the stream reads no further until one is sent). Only
    reports are owed while the stream reads on; any other message waits until every
    answer before it was sent, and is answered before the stream reads on."""

    def __init__(self, websocket: WebSocket, sending: asyncio.Lock) -> None:
        self.websocket, self.sending = websocket, sending
        self._owed: asyncio.Queue[Answer | asyncio.Future[Answer]] = asyncio.Queue()
        self._room = asyncio.Semaphore(READ_AHEAD)
        self.closed = False
        self._task = asyncio.get_running_loop().create_task(self._send())

    async def owe(self, answer: Answer | Coroutine[Any, Any, Answer]) -> None:
        """Queue the answer (a frame, or the coroutine that makes it); raises
        ``WebSocketDisconnect`` once the stream can take no more answers."""
        await self._room.acquire()
        if self.closed:
            raise WebSocketDisconnect(1006)
        if isinstance(answer, dict | str):  # past capacity most answers are (slow_down)
            self._owed.put_nowait(answer)
        else:
            self._owed.put_nowait(asyncio.ensure_future(answer))

    async def drain(self) -> None:
        """Wait until every owed answer was sent (or the stream closed)."""
        for _ in range(READ_AHEAD):
            await self._room.acquire()
        for _ in range(READ_AHEAD):
            self._room.release()

    async def close(self) -> None:
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass

    async def _send(self) -> None:
        try:
            while True:
                owed = await self._owed.get()
                answer = await owed if isinstance(owed, asyncio.Future) else owed
                try:
                    async with self.sending:
                        if isinstance(answer, str):
                            await self.websocket.send_text(answer)
                        else:
                            await self.websocket.send_json(answer)
                finally:
                    self._room.release()
        except Exception:  # noqa: BLE001 - the stream closed: the receive loop ends it
            pass
        finally:
            self.closed = True
            while not self._owed.empty():
                owed = self._owed.get_nowait()
                if isinstance(owed, asyncio.Future):
                    owed.cancel()
            for _ in range(READ_AHEAD):  # whoever waits for room learns the stream closed
                self._room.release()


class Streams:
    """The open streams of this process, per vehicle, and each vehicle's message budget
    (shared by all its streams)."""

    def __init__(self, settings: Settings, clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.open: dict[str, int] = {}
        self.count = 0
        self.budget = PerVehicle(
            settings.ws_messages_per_s, settings.ws_burst, "messages", clock=clock
        )

    def admit(self, vehicle_id: str) -> bool:
        if self.open.get(vehicle_id, 0) >= self.settings.max_streams_per_vehicle:
            return False
        if self.count >= self.settings.max_streams:
            return False
        self.open[vehicle_id] = self.open.get(vehicle_id, 0) + 1
        self.count += 1
        return True

    def leave(self, vehicle_id: str) -> None:
        self.count -= 1
        self.open[vehicle_id] -= 1
        if not self.open[vehicle_id]:
            del self.open[vehicle_id]


def bearer_of(websocket: WebSocket) -> str | None:
    """A stream's token from ``Authorization: Bearer``, else the ``bearer, <token>``
    subprotocol (both kept out of URLs and access logs)."""
    header = websocket.headers.get("authorization", "")
    if header.startswith("Bearer "):
        return header.removeprefix("Bearer ")
    offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",")]
    if len(offered) == 2 and offered[0] == "bearer":
        return offered[1]
    return None


def stream_credential(websocket: WebSocket) -> str | None:
    """A vehicle's credential: ``bearer_of``, else ``?credential=`` (for clients that can
    do neither)."""
    return bearer_of(websocket) or websocket.query_params.get("credential")


def _parse(text: str, limit: int) -> tuple[Any, dict[str, Any] | None]:
    """(message, None) or (None, an error frame). A report, the stream's commonest message,
    is decoded and validated in one pass (a ``WsReport``); anything else is decoded again
    as JSON, to be told apart and described."""
    if len(text) > limit:
        return None, error_frame(413, f"message over {limit} bytes")
    try:
        return WsReport.model_validate_json(text), None
    except ValidationError:
        pass
    try:
        return json.loads(text), None
    except (ValueError, RecursionError):
        return None, error_frame(422, "not JSON (or nested too deeply)")


@router.websocket("/vehicles/{station_id}/stream")
async def stream(websocket: WebSocket, station_id: str) -> None:
    """Authenticate with ``Authorization: Bearer <credential>`` (or the ``bearer``
    subprotocol, or ``?credential=``). Messages over the vehicle's rate are answered with
    status 429 and dropped; the credential is checked again every few seconds (rotated or
    expired: closed with 4401); a vehicle holds at most a few streams (4429)."""
    app = websocket.app
    sp: SocialPlanner = app.state.planner
    settings: Settings = app.state.settings
    streams: Streams = app.state.streams
    raw = stream_credential(websocket)
    offered = websocket.headers.get("sec-websocket-protocol", "")
    # The verdict comes before the handshake's answer: a client that opens its streams one
    # after another learns of each in turn (the third of three is the one refused).
    vehicle = await _vehicle_of(sp, raw)
    refusal: tuple[int, str] | None = None
    if vehicle is None:
        refusal = (4401, "unknown or expired vehicle credential")
    elif vehicle.vehicle_id != station_id:
        refusal = (4403, f"this credential belongs to {vehicle.vehicle_id}")
    elif not streams.admit(vehicle.vehicle_id):
        refusal = (4429, "too many streams for this vehicle, or in all: try again")
    if refusal is not None or vehicle is None:
        await websocket.accept(subprotocol="bearer" if offered.startswith("bearer") else None)
        code, reason = refusal or (4401, "unknown or expired vehicle credential")
        await websocket.close(code=code, reason=reason)
        return
    try:
        await websocket.accept(subprotocol="bearer" if offered.startswith("bearer") else None)
        await _serve(websocket, sp, settings, streams, vehicle, raw or "")
    finally:
        streams.leave(vehicle.vehicle_id)


async def _vehicle_of(sp: SocialPlanner, raw: str | None) -> VehicleRecord | None:
    if not raw:
        return None
    try:
        token = credential_of(raw)
    except Unauthorized:
        return None
    return await authenticate(sp, token)


async def _serve(
    websocket: WebSocket,
    sp: SocialPlanner,
    settings: Settings,
    streams: Streams,
    vehicle: VehicleRecord,
    raw: str,
) -> None:
    metrics: Metrics = websocket.app.state.metrics
    writer: ReportWriter = websocket.app.state.report_writer
    hub: Hub = websocket.app.state.hub
    sending = asyncio.Lock()
    subscription = hub.subscribe(vehicle.vehicle_id)
    pusher = asyncio.get_running_loop().create_task(_push(websocket, sending, subscription))
    try:
        for maneuver_id, k, text in await run_in_threadpool(
            _current_advice, sp, vehicle.vehicle_id
        ):  # queued behind any newer push, or dropped: the stream's k only grows
            hub.catch_up(subscription, maneuver_id, k, text)
        answers = Answers(websocket, sending)
        watch = asyncio.get_running_loop().create_task(
            _watch(websocket, sp, settings, vehicle, raw, answers)
        )
        try:
            await _read(websocket, sp, settings, streams, vehicle, metrics, writer, answers)
        finally:
            watch.cancel()
            await answers.close()
    except WebSocketDisconnect:
        pass  # the vehicle went away while it was being answered: a normal end
    finally:
        pusher.cancel()
        hub.unsubscribe(subscription)


def _current_advice(sp: SocialPlanner, vehicle_id: str) -> list[tuple[str, int, str]]:
    """The latest advice of each maneuver under way that the vehicle takes part in now (a
    stream that reconnects mid-maneuver is up to date at once; one the vehicle has left,
    S(t) having moved on, is listed among its maneuvers but advises it no longer)."""
    texts = []
    for maneuver in sp.views.maneuvers_of(vehicle_id):
        if maneuver.phase in ("completed", "failed") or maneuver.next_k == 0:
            continue
        if vehicle_id not in maneuver.participants:
            continue
        try:
            advice = pushed_advice(sp.views.advice(vehicle_id, maneuver.maneuver_id))
        except (Forbidden, Conflict):
            continue  # it left S(t), or the maneuver moved on, since it was listed
        texts.append((advice.maneuver_id, advice.k, advice.model_dump_json()))
    return texts


async def _push(websocket: WebSocket, sending: asyncio.Lock, subscription: Subscription) -> None:
    """Send what the hub pushes, as it comes (the receive loop runs beside it)."""
    while True:
        frame = await subscription.queue.get()
        try:
            async with sending:
                await websocket.send_text(frame.text)
        except Exception:  # noqa: BLE001 - the stream closed: the receive loop ends it
            return
        finally:
            if frame.delivery is not None:
                frame.delivery.sent()


async def _watch(
    websocket: WebSocket,
    sp: SocialPlanner,
    settings: Settings,
    vehicle: VehicleRecord,
    raw: str,
    answers: Answers,
) -> None:
    """Check the credential again every ``credential_recheck_s``: rotated or expired, the
    answers owed are sent and the stream is closed with 4401 (one timer per stream, not
    one per message; the read loop then ends on the close). Every stream of the process
    re-checks on one grid of the loop's clock, so that the cache misses of a re-check come
    together and are one database read (``deps.Lookups``), not one read per stream."""
    timing: Timing = websocket.app.state.timing
    while True:
        await timing.sleep(recheck_delay(timing.monotonic(), settings.credential_recheck_s))
        again = await _vehicle_of(sp, raw)
        if again is None or again.vehicle_id != vehicle.vehicle_id:
            await answers.drain()
            async with answers.sending:
                await websocket.close(code=4401, reason="the credential was rotated or expired")
            return


def recheck_delay(now: float, period: float) -> float:
    """Seconds from ``now`` to the next instant of the re-check grid (the multiples of
    ``period`` on the loop's clock), the same for every stream of the process; a timer
    that woke a hair before its instant waits for the next one, not for a hair."""
    delay = period - now % period
    return delay if delay > period / 1000 else delay + period


async def _read(
    websocket: WebSocket,
    sp: SocialPlanner,
    settings: Settings,
    streams: Streams,
    vehicle: VehicleRecord,
    metrics: Metrics,
    writer: ReportWriter,
    answers: Answers,
) -> None:
    while True:
        try:
            text = await websocket.receive_text()
        except WebSocketDisconnect:
            return
        except KeyError:  # a binary frame
            await answers.owe(error_frame(422, "not JSON"))
            continue
        refusal = _refused_unread(writer, text)
        if refusal is not None:
            metrics.websocket_messages.labels("slowed_down").inc()
            await answers.owe(refusal)
            continue
        message, problem = _parse(text, settings.ws_max_message_bytes)
        if problem is None and not streams.budget.take(vehicle.vehicle_id):
            metrics.websocket_messages.labels("rate_limited").inc()
            problem = error_frame(429, "message rate over the limit")
        if problem is not None:
            await answers.owe(problem)
            continue
        if isinstance(message, WsReport) or (
            isinstance(message, dict) and message.get("type") == "report"
        ):  # reports are stored in order by the writer: the stream reads on meanwhile
            await answers.owe(_answer(sp, writer, metrics, vehicle, message))
            continue
        await answers.drain()  # a tick or advice request follows every report before it
        await answers.owe(await _answer(sp, writer, metrics, vehicle, message))
