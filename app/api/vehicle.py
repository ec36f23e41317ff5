"""The vehicles' routes: state reports, advice, their own wallet, lane changes and ticks."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import (
    ERRORS,
    CurrentVehicle,
    ManeuverId,
    MetricsDep,
    PlannerDep,
    StationId,
    WriterDep,
    own,
)
from app.metrics import Metrics
from app.reports import ReportWriter
from app.sp import SocialPlanner
from app.sp.views import Advice
from ledger.errors import InvalidInput
from planner.record import TickRecord
from registry import Observation, Outcome, StateReport, VehicleRecord
from wire.schemas import (
    AdviceRead,
    ManeuverCreate,
    ManeuverRead,
    Page,
    ReportAck,
    ReportBatch,
    ReportCreate,
    Role,
    TickCreate,
    TickRead,
    WalletRead,
)

router = APIRouter(prefix="/v1", responses=ERRORS, tags=["vehicle"])


def state_report(vehicle: VehicleRecord, report: ReportCreate) -> StateReport:
    if report.observations and vehicle.station_type != "CAV":
        raise InvalidInput("only a CAV reports what it observes of its neighbours")
    observations = tuple(
        Observation(
            o.station_id,
            o.position.x_m,
            o.position.y_m,
            o.speed_mps,
            o.position_sigma_m,
            o.speed_sigma_mps,
        )  # fmt: skip
        for o in report.observations
        if o.station_id != vehicle.vehicle_id
    )
    return StateReport(
        vehicle.vehicle_id,
        report.generation_time_s,
        report.position.x_m,
        report.position.y_m,
        report.heading_rad,
        report.speed_mps,
        report.acceleration_mps2,
        observations,
    )


async def store_reports(
    writer: ReportWriter,
    metrics: Metrics,
    vehicle: VehicleRecord,
    reports: list[ReportCreate],
) -> ReportAck:
    """Queue the reports for the next batch write; answered once it is committed. A report
    too far ahead of the vehicle's clock is refused (422) and the plausible ones of the
    same request are stored."""
    outcomes = await writer.submit([state_report(vehicle, r) for r in reports])
    ack = ReportAck(stored=outcomes.count(Outcome.STORED), ignored=outcomes.count(Outcome.STALE))
    metrics.reports.labels("stored").inc(ack.stored)
    metrics.reports.labels("ignored").inc(ack.ignored)
    refused = [r for r, o in zip(reports, outcomes, strict=True) if o is Outcome.IMPLAUSIBLE]
    if refused:
        metrics.reports.labels("implausible").inc(len(refused))
        raise InvalidInput(
            f"generation_time_s: {refused[0].generation_time_s} is too far ahead of the "
            f"vehicle's clock ({len(refused)} report(s) refused, {ack.stored} stored)"
        )
    return ack


def advice_read(advice: Advice) -> AdviceRead:
    record = advice.record
    return AdviceRead(
        maneuver_id=advice.maneuver.maneuver_id,
        station_id=advice.vehicle_id,
        k=record.k,
        time_s=record.time_s,
        phase=record.phase,
        role=Role(advice.role),
        advised_trajectory=advice.advised_trajectory,
        global_cost=record.costs_in_force.global_cost,
        individual_cost=advice.individual_cost,
        compliance_avg=advice.compliance_avg,
        lateral_go=advice.lateral_go,
        lateral=record.lateral,
        references=record.references,
    )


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


@router.get("/vehicles/{station_id}/advice/{maneuver_id}", operation_id="get_advice")
def advice(
    station_id: StationId,
    maneuver_id: ManeuverId,
    sp: PlannerDep,
    vehicle: CurrentVehicle,
    k: Annotated[int | None, Query(ge=0, le=10**9, description="that tick's advice")] = None,
) -> AdviceRead:
    """The caller's reference, the costs in force, its compliance, and C's lateral_go:
    after the latest tick, or after tick ``k`` (the advice the caller is assessed against
    at tick k + 1)."""
    own(vehicle, station_id)
    return advice_read(sp.views.advice(vehicle.vehicle_id, maneuver_id, k))


@router.get("/vehicles/{station_id}/maneuvers", operation_id="list_own_maneuvers")
def own_maneuvers(
    station_id: StationId, sp: PlannerDep, vehicle: CurrentVehicle
) -> Page[ManeuverRead]:
    """The maneuvers the caller takes part in (the newest first, the latest 100)."""
    own(vehicle, station_id)
    found = [ManeuverRead.model_validate(m) for m in sp.views.maneuvers_of(station_id)]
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
    )
    return ManeuverRead.model_validate(maneuver)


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
