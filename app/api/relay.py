"""The relay's route: many vehicles' state reports in one request.

A roadside unit (a station of type RSU), or a simulator playing a whole road as one,
sends each Delta what the vehicles in its range reported: each report the JSON text its
vehicle wrote, with the vehicle's MAC over it (``wire.relay``, ``wire.signing``). The
relay authenticates with its own credential and may do nothing else; it holds no
vehicle's credential, and a report it altered or made up fails its MAC. Per report, the
answer is the one the vehicle's own call would have had: stored, ignored (not newer than
the stored one), or refused (401 a vehicle unknown or without a report key, 403 a MAC
that is not the vehicle's, 422 a report the vehicle's own call would refuse); the others
of the batch are stored. The batch is one write of the report writer: a few hundred
vehicles cost one request and one commit, not one of each per vehicle.
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from app.api.deps import ERRORS, CurrentVehicle, MetricsDep, PlannerDep, WriterDep
from app.errors import Forbidden
from app.intake import Item, Refusal, take
from app.metrics import Metrics
from app.reports import ReportWriter
from app.sp import SocialPlanner
from app.sp.credentials import Signer
from planner.stations import StationType
from registry import Outcome
from wire.relay import RelayAck, RelayBatch, RelayRefusal, SignedReport
from wire.schemas import ReportCreate
from wire.signing import mac_valid

router = APIRouter(prefix="/v1", tags=["relay"], responses=ERRORS)


async def _signers(sp: SocialPlanner, items: list[SignedReport]) -> dict[str, Signer]:
    """The vehicles of the batch with their report keys: from the cache, else in one
    read in a worker thread."""
    ids = sorted({item.station_id for item in items})
    cached = sp.credentials.cached_signers(ids)
    if cached is not None:
        return cached
    return await run_in_threadpool(sp.credentials.signers, ids)


def _checked(item: SignedReport, signer: Signer | None) -> Item:
    """The vehicle's report, or why its MAC or its text does not make it one."""
    if signer is None:
        return Refusal(401, "unknown vehicle, expired credential or no report key")
    if not mac_valid(signer.report_key, item.station_id, item.report, item.mac):
        return Refusal(403, "the MAC is not the vehicle's: the report was altered or forged")
    try:
        return signer.vehicle, ReportCreate.model_validate_json(item.report)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "report"
        return Refusal(422, f"report.{where}: {first['msg']}")


async def relay_reports(
    sp: SocialPlanner, writer: ReportWriter, metrics: Metrics, items: list[SignedReport]
) -> RelayAck:
    """Check each report's MAC; the intake does the rest, in one write (``Overloaded``
    when the writer cannot take them: nothing is stored)."""
    signers = await _signers(sp, items)
    checked = [_checked(item, signers.get(item.station_id)) for item in items]
    results = await take(writer, metrics, checked)
    refused = [
        RelayRefusal(index=i, station_id=items[i].station_id, status=r.status, detail=r.detail)
        for i, r in enumerate(results)
        if isinstance(r, Refusal)
    ]
    stored, ignored = results.count(Outcome.STORED), results.count(Outcome.STALE)
    return RelayAck(stored=stored, ignored=ignored, refused=refused)


@router.post("/relay/reports", operation_id="relay_reports")
async def relay(
    body: RelayBatch,
    sp: PlannerDep,
    writer: WriterDep,
    metrics: MetricsDep,
    station: CurrentVehicle,
) -> RelayAck:
    """Many vehicles' reports, each the JSON text its vehicle wrote with the vehicle's
    MAC (a roadside unit's batch: the credential of a station of type RSU). Answered once
    the batch is committed; 503 with Retry-After when the service cannot take it (nothing
    stored)."""
    if station.station_type != StationType.RSU:
        raise Forbidden("only a roadside unit (a station of type RSU) relays reports")
    return await relay_reports(sp, writer, metrics, body.reports)
