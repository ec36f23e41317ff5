"""The vehicles' routes: state reports, advice, their own wallet, lane changes and ticks."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response, StreamingResponse
from starlette.background import BackgroundTask

from app.api.deps import (
    ERRORS,
    CurrentVehicle,
    HubDep,
    ManeuverId,
    MetricsDep,
    PlannerDep,
    StationId,
    TimingDep,
    WaitsDep,
    WriterDep,
    own,
)
from app.intake import store_reports
from app.metrics import Metrics
from app.push import Hub, advice_read
from app.sp import SocialPlanner
from app.timing import Timing
from planner.record import TickRecord
from registry import VehicleRecord
from wire.schemas import (
    AdviceRead,
    ManeuverCreate,
    ManeuverRead,
    Page,
    ReportAck,
    ReportBatch,
    ReportCreate,
    TickCreate,
    TickRead,
    WalletRead,
)

router = APIRouter(prefix="/v1", responses=ERRORS, tags=["vehicle"])


def run_tick(
    sp: SocialPlanner, metrics: Metrics, vehicle: VehicleRecord, maneuver_id: str, time_s: float
) -> TickRecord:
    record = sp.maneuvers.tick(vehicle.vehicle_id, maneuver_id, time_s)
    metrics.ticks.labels(record.phase.value).inc()
    for kind, times_ms in record.solve_ms.items():
        for ms in times_ms:
            metrics.solves.labels(kind).observe(ms / 1000)
    return record


@router.post("/vehicles/{station_id}/reports", operation_id="report_state")
async def report_state(
    station_id: StationId,
    body: ReportCreate | ReportBatch,
    writer: WriterDep,
    metrics: MetricsDep,
    vehicle: CurrentVehicle,
) -> ReportAck:
    """One state report or a batch. A report not newer than the stored one (late or
    duplicated) is ignored and counted as such, never an error."""
    own(vehicle, station_id)
    reports = body.reports if isinstance(body, ReportBatch) else [body]
    return await store_reports(writer, metrics, vehicle, reports)


LONG_POLL_MAX_S = 30.0
SSE_KEEPALIVE_S = 15.0


@router.get(
    "/vehicles/{station_id}/advice/{maneuver_id}",
    operation_id="get_advice",
    response_model=AdviceRead,
    responses={204: {"description": "no tick after ``after_k`` within ``wait_s``"}},
)
async def advice(
    station_id: StationId,
    maneuver_id: ManeuverId,
    sp: PlannerDep,
    hub: HubDep,
    waits: WaitsDep,
    timing: TimingDep,
    vehicle: CurrentVehicle,
    k: Annotated[int | None, Query(ge=0, le=10**9, description="that tick's advice")] = None,
    after_k: Annotated[
        int | None, Query(ge=-1, le=10**9, description="long poll: wait for a later tick")
    ] = None,
    wait_s: Annotated[
        float, Query(ge=0.0, le=LONG_POLL_MAX_S, description="how long a long poll waits")
    ] = 10.0,
) -> AdviceRead | Response:
    """The caller's reference, the costs in force, its compliance, and C's lateral_go:
    after the latest tick, or after tick ``k`` (the advice the caller is assessed against
    at tick k + 1). With ``after_k``, a long poll: answered as soon as a tick later than
    ``after_k`` is stored (or the maneuver has ended), 204 when none came in ``wait_s``."""
    own(vehicle, station_id)
    if k is not None or after_k is None:
        found = await run_in_threadpool(sp.views.advice, vehicle.vehicle_id, maneuver_id, k)
        return advice_read(found)
    waits.take(vehicle.vehicle_id)
    try:
        return await _long_poll(sp, hub, timing, vehicle.vehicle_id, maneuver_id, after_k, wait_s)
    finally:
        waits.give_back(vehicle.vehicle_id)


async def _long_poll(
    sp: SocialPlanner,
    hub: Hub,
    timing: Timing,
    vehicle_id: str,
    maneuver_id: str,
    after_k: int,
    wait_s: float,
) -> AdviceRead | Response:
    deadline = timing.monotonic() + wait_s
    while True:
        ticked = hub.next_tick(maneuver_id)
        maneuver = await run_in_threadpool(sp.views.own_maneuver, vehicle_id, maneuver_id)
        if maneuver.next_k - 1 > after_k or (maneuver.phase_ended and maneuver.next_k > 0):
            found = await run_in_threadpool(sp.views.advice, vehicle_id, maneuver_id)
            return advice_read(found)
        left = deadline - timing.monotonic()
        if left <= 0 or maneuver.phase_ended:
            return Response(status_code=204)
        try:  # woken by the tick's push (here, or relayed from another replica)
            await timing.wait_for(ticked.wait(), min(left, POLL_SAFETY_S))
        except TimeoutError:
            pass


POLL_SAFETY_S = 2.0
"""A waiting long poll is woken by the push of the maneuver's next tick; it reads the
maneuver again after this long without one too (a notification between replicas lost
while the database connection was down)."""


@router.get(
    "/vehicles/{station_id}/advice/{maneuver_id}/events",
    operation_id="stream_advice",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}}},
)
async def advice_events(
    station_id: StationId,
    maneuver_id: ManeuverId,
    sp: PlannerDep,
    hub: HubDep,
    waits: WaitsDep,
    timing: TimingDep,
    vehicle: CurrentVehicle,
) -> StreamingResponse:
    """Server-Sent Events: the current advice at once (when there is a tick), then every
    pushed advice of the maneuver (``event: advice``) and its early end (``event:
    ended``); the stream closes when the maneuver has ended."""
    own(vehicle, station_id)
    maneuver = await run_in_threadpool(sp.views.own_maneuver, vehicle.vehicle_id, maneuver_id)
    waits.take(vehicle.vehicle_id)
    subscription = hub.subscribe(vehicle.vehicle_id)
    held = [True]

    def release() -> None:  # once: at the stream's end, or after a client went away
        if held.pop() if held else False:
            hub.unsubscribe(subscription)
            waits.give_back(vehicle.vehicle_id)

    async def events() -> AsyncIterator[str]:
        try:
            if maneuver.next_k > 0:
                found = await run_in_threadpool(sp.views.advice, vehicle.vehicle_id, maneuver_id)
                text = advice_read(found).model_dump_json()
                if maneuver.phase_ended:  # nothing newer can come
                    yield f"event: advice\ndata: {text}\n\n"
                else:  # queued behind any newer push, or dropped: the stream's k only grows
                    hub.catch_up(subscription, maneuver_id, found.record.k, text)
            if maneuver.phase_ended:
                return
            while True:
                try:
                    frame = await timing.wait_for(subscription.queue.get(), SSE_KEEPALIVE_S)
                except TimeoutError:
                    yield ": keep-alive\n\n"
                    continue
                if frame.delivery is not None:
                    frame.delivery.sent()
                if frame.maneuver_id != maneuver_id or frame.kind == "tick":
                    continue
                yield f"event: {frame.kind}\ndata: {frame.text}\n\n"
                if frame.final:
                    return
        finally:
            release()

    return StreamingResponse(
        events(), media_type="text/event-stream", background=BackgroundTask(release)
    )


@router.get("/vehicles/{station_id}/maneuvers", operation_id="list_own_maneuvers")
def own_maneuvers(
    station_id: StationId, sp: PlannerDep, vehicle: CurrentVehicle
) -> Page[ManeuverRead]:
    """The maneuvers the caller takes part in (the newest first, the latest 100)."""
    own(vehicle, station_id)
    found = [
        ManeuverRead.model_validate(m).seen_by(station_id)
        for m in sp.views.maneuvers_of(station_id)
    ]
    return Page[ManeuverRead](items=found, next_after=None)


@router.get("/vehicles/{station_id}/wallet", operation_id="get_own_wallet")
def own_wallet(station_id: StationId, sp: PlannerDep, vehicle: CurrentVehicle) -> WalletRead:
    own(vehicle, station_id)
    return WalletRead.model_validate(sp.views.wallet(station_id))


@router.post("/maneuvers", status_code=201, operation_id="request_lane_change")
def request_lane_change(
    body: ManeuverCreate, sp: PlannerDep, vehicle: CurrentVehicle
) -> ManeuverRead:
    """A CAV asks for a cooperative lane change (Step 1)."""
    maneuver = sp.maneuvers.request(
        vehicle.vehicle_id,
        body.maneuver_id,
        body.obstacle_id,
        body.period_id,
        body.continue_from_period,
        body.clock,
        body.driver_trips,
    )
    return ManeuverRead.model_validate(maneuver).seen_by(vehicle.vehicle_id)


@router.post("/maneuvers/{maneuver_id}/ticks", operation_id="run_tick")
def tick(
    maneuver_id: ManeuverId,
    body: TickCreate,
    sp: PlannerDep,
    metrics: MetricsDep,
    vehicle: CurrentVehicle,
) -> TickRead:
    """The maneuver's CAV runs Steps 3-5 at t_k once every participant has reported."""
    return TickRead.of(maneuver_id, run_tick(sp, metrics, vehicle, maneuver_id, body.time_s))
