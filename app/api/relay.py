"""The relay's route: many vehicles' state reports in one request.

A roadside unit or a simulator playing a whole road sends, each Delta, what the vehicles
in its range reported, each report with its vehicle's own credential (``wire.relay``).
Per report, the answer is the one the vehicle's own call would have had: stored, ignored
(not newer than the stored one), or refused with the status of that call (401 unknown or
expired credential, 403 another vehicle's credential, 422 an implausible report); the
others of the batch are stored. The batch is one write of the report writer: a few
hundred vehicles cost one request and one commit, not one of each per vehicle.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter

from app.api.deps import ERRORS, MetricsDep, Operator, PlannerDep, WriterDep, authenticate
from app.api.vehicle import state_report
from app.errors import status_of
from app.metrics import Metrics
from app.reports import ReportWriter
from app.sp import SocialPlanner
from registry import Outcome, StateReport, VehicleRecord
from wire.relay import RelayAck, RelayBatch, RelayedReport, RelayRefusal

router = APIRouter(prefix="/v1", tags=["relay"], responses=ERRORS)


async def _vehicles(sp: SocialPlanner, tokens: list[str]) -> list[VehicleRecord | None]:
    """Each credential's vehicle: from the cache, the misses looked up together (one read
    for a batch whose credentials the cache has not seen, or has let expire)."""
    found: list[VehicleRecord | None] = []
    missed: dict[int, str] = {}
    for i, token in enumerate(tokens):
        hit, vehicle = sp.credentials.cached(token)
        found.append(vehicle)
        if not hit:
            missed[i] = token
    if missed:
        looked_up = await asyncio.gather(*(authenticate(sp, t) for t in missed.values()))
        for i, vehicle in zip(missed, looked_up, strict=True):
            found[i] = vehicle
    return found


async def relay_reports(
    sp: SocialPlanner, writer: ReportWriter, metrics: Metrics, items: list[RelayedReport]
) -> RelayAck:
    """Check each report as its vehicle's own would be, store the plausible ones in one
    write (``Overloaded`` when the writer cannot take them: nothing is stored)."""
    refused: list[RelayRefusal] = []
    reports: list[StateReport] = []
    places: list[int] = []
    vehicles = await _vehicles(sp, [item.credential for item in items])
    for index, (item, vehicle) in enumerate(zip(items, vehicles, strict=True)):
        if vehicle is None:
            status, detail = 401, "unknown or expired vehicle credential"
        elif vehicle.vehicle_id != item.station_id:
            status, detail = 403, "this credential is another vehicle's"
        else:
            try:
                reports.append(state_report(vehicle, item.report))
                places.append(index)
                continue
            except Exception as exc:  # noqa: BLE001 - an input the vehicle's call refuses
                status, detail = status_of(exc), str(exc)
                if status >= 500:
                    raise
        refused.append(RelayRefusal(
            index=index, station_id=item.station_id, status=status, detail=detail
        ))  # fmt: skip
    outcomes = await writer.submit(reports) if reports else []
    implausible = 0
    for index, report, outcome in zip(places, reports, outcomes, strict=True):
        if outcome is Outcome.IMPLAUSIBLE:
            implausible += 1
            refused.append(RelayRefusal(
                index=index, station_id=report.vehicle_id, status=422,
                detail=f"generation_time_s: {report.generation_time_s} is too far ahead of "
                "the vehicle's clock",
            ))  # fmt: skip
    refused.sort(key=lambda r: r.index)
    ack = RelayAck(
        stored=outcomes.count(Outcome.STORED), ignored=outcomes.count(Outcome.STALE),
        refused=refused,
    )  # fmt: skip
    metrics.reports.labels("stored").inc(ack.stored)
    metrics.reports.labels("ignored").inc(ack.ignored)
    metrics.reports.labels("implausible").inc(implausible)  # as on the vehicles' own route
    metrics.reports.labels("refused").inc(len(refused) - implausible)
    return ack


@router.post("/relay/reports", operation_id="relay_reports")
async def relay(
    body: RelayBatch,
    sp: PlannerDep,
    writer: WriterDep,
    metrics: MetricsDep,
    _: Operator,
) -> RelayAck:
    """Many vehicles' reports, each with its vehicle's credential (a roadside unit's or a
    simulator's batch; operator scope). Answered once the batch is committed; 503 with
    Retry-After when the service cannot take it (nothing stored)."""
    return await relay_reports(sp, writer, metrics, body.reports)
