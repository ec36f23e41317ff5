"""A vehicle's WebSocket stream for the 10 Hz loop: reports in, acks, ticks and advice out.

Messages are JSON objects with a ``type``: ``report`` -> ``ack``, ``tick`` -> ``tick``,
``advice`` -> ``advice``; an error is ``{"type": "error", "status", "detail"}`` and the
stream stays open. Close codes: 4401 no or bad credential, 4403 another vehicle's stream.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from app.api.deps import authenticate
from app.api.vehicle import advice_read, run_tick, store_reports
from app.errors import status_of
from app.metrics import Metrics
from app.reports import ReportWriter
from app.schemas import TickRead, WsAdvice, WsReport, WsTick
from app.settings import Settings
from app.sp import SocialPlanner
from registry import VehicleRecord

log = logging.getLogger("app")
router = APIRouter(prefix="/v1")


class TokenBucket:
    """At most ``rate`` messages per second on average, bursts up to ``burst``."""

    def __init__(
        self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.tokens, self.last = burst, clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


def error_frame(status: int, detail: str) -> dict[str, Any]:
    return {"type": "error", "status": status, "detail": detail}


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
) -> dict[str, Any]:
    if not isinstance(message, dict) or message.get("type") not in ("report", "tick", "advice"):
        return error_frame(422, 'a message is an object with a "type": report, tick or advice')
    try:
        if message["type"] == "report":
            body = WsReport.model_validate(message)
            ack = await store_reports(writer, metrics, vehicle, [body.report])
            answer = {"type": "ack", **ack.model_dump()}
        else:
            answer = await run_in_threadpool(_sync_message, sp, metrics, vehicle, message)
    except ValidationError as exc:
        return error_frame(422, _validation_detail(exc))
    except Exception as exc:  # noqa: BLE001 - mapped like HTTP errors, never a crash
        status = status_of(exc)
        if status == 500:
            log.exception("unexpected error on the stream of %s", vehicle.vehicle_id)
            return error_frame(500, "internal error")
        return error_frame(status, str(exc))
    metrics.websocket_messages.labels("ok").inc()
    return answer


@router.websocket("/vehicles/{station_id}/stream")
async def stream(websocket: WebSocket, station_id: str) -> None:
    """Authenticate with ``Authorization: Bearer <credential>`` (or ``?credential=``).
    Messages over the rate limit are answered with status 429 and dropped."""
    app = websocket.app
    sp: SocialPlanner = app.state.planner
    settings: Settings = app.state.settings
    metrics: Metrics = app.state.metrics
    writer: ReportWriter = app.state.report_writer
    header = websocket.headers.get("authorization", "")
    token = header.removeprefix("Bearer ").strip() or websocket.query_params.get("credential")
    await websocket.accept()
    vehicle = await authenticate(sp, token) if token else None
    if vehicle is None:
        await websocket.close(code=4401, reason="unknown or expired vehicle credential")
        return
    if vehicle.vehicle_id != station_id:
        await websocket.close(code=4403, reason=f"this credential belongs to {vehicle.vehicle_id}")
        return
    bucket = TokenBucket(settings.ws_messages_per_s, settings.ws_burst)
    while True:
        try:
            message = await websocket.receive_json()
        except WebSocketDisconnect:
            return
        except (ValueError, KeyError):
            await websocket.send_json(error_frame(422, "not JSON"))
            continue
        if not bucket.take():
            metrics.websocket_messages.labels("rate_limited").inc()
            await websocket.send_json(error_frame(429, "message rate over the limit"))
            continue
        await websocket.send_json(await _answer(sp, writer, metrics, vehicle, message))
