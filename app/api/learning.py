"""The drivers' learned responses: every driver's model and its evidence for the operator
and the auditors, a driver's own for that driver (docs/learning.md). Read only: the SP
learns them from the ticks, nobody sets them."""

from __future__ import annotations

import math
from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import ERRORS, Auditor, CurrentVehicle, PlannerDep, StationId, own
from app.sp.learning import model_of
from registry import ID_REGEX, DriverModelRecord, EvidenceRecord
from wire.learning import (
    DriverEvidencePage,
    DriverEvidenceRead,
    DriverModelPage,
    DriverModelRead,
    Estimate,
    ResponsePriorRead,
)

router = APIRouter(prefix="/v1", responses=ERRORS, tags=["learning"])
Limit = Annotated[int, Query(ge=1, le=1000)]
AfterSeq = Annotated[int | None, Query(ge=0, description="continue after this version")]


def _read(record: DriverModelRecord) -> DriverModelRead:
    model = model_of(record)
    sd = [math.sqrt(max(model.covariance[n][n], 0.0)) for n in range(3)]
    return DriverModelRead(
        vehicle_id=record.vehicle_id,
        maneuvers=model.maneuvers,
        ticks=model.ticks,
        stubborn=record.stubborn,
        version=record.version,
        updated_at_us=record.updated_at_us,
        prior=ResponsePriorRead.model_validate(model.prior, from_attributes=True),
        proclivity=Estimate(mean=model.mean[0], sd=sd[0]),
        sensitivity_global=Estimate(mean=model.mean[1], sd=sd[1]),
        sensitivity_individual=Estimate(mean=model.mean[2], sd=sd[2]),
        covariance=[list(row) for row in model.covariance],
        compliance_at_zero_costs=model.probability(0.0, 0.0),
        prior_weight=model.prior_weight,
        observed_compliance_rate=model.observed_rate(),
        highest_costs=model.highest_costs,
        converged=model.converged,
    )


def _evidence(record: EvidenceRecord) -> DriverEvidenceRead:
    e = record.evidence
    return DriverEvidenceRead(
        vehicle_id=record.vehicle_id,
        maneuver_id=record.maneuver_id,
        seq=record.seq,
        ticks=e["ticks"],
        global_cost=e["global_cost"],
        individual_cost=e["individual_cost"],
        compliance=e["compliance"],
        stubborn_after=record.stubborn_after,
        recorded_at_us=record.recorded_at_us,
    )


def _evidence_page(
    sp: PlannerDep, station_id: str, after: int | None, limit: int
) -> DriverEvidencePage:
    found = sp.learning.evidence(station_id, after, min(limit, sp.settings.max_page_size))
    return DriverEvidencePage(
        items=[_evidence(e) for e in found.items], next_after=found.next_after
    )


@router.get("/drivers/models", operation_id="list_driver_models")
def list_driver_models(
    sp: PlannerDep,
    _: Auditor,
    after: Annotated[
        str | None, Query(pattern=ID_REGEX, description="continue after this driver id")
    ] = None,
    limit: Limit = 100,
    stubborn: Annotated[bool | None, Query(description="only the flagged (or unflagged)")] = None,
) -> DriverModelPage:
    """Every driver the SP has learned about, in id order."""
    found = sp.learning.page(after, min(limit, sp.settings.max_page_size), stubborn)
    return DriverModelPage(items=[_read(m) for m in found.items], next_after=found.next_after)


@router.get("/drivers/{station_id}/model", operation_id="get_driver_model")
def get_driver_model(station_id: StationId, sp: PlannerDep, _: Auditor) -> DriverModelRead:
    return _read(sp.learning.one(station_id))


@router.get("/drivers/{station_id}/evidence", operation_id="list_driver_evidence")
def list_driver_evidence(
    station_id: StationId, sp: PlannerDep, _: Auditor, after: AfterSeq = None, limit: Limit = 100
) -> DriverEvidencePage:
    """The evidence of each maneuver behind the driver's model, oldest first."""
    return _evidence_page(sp, station_id, after, limit)


@router.get("/vehicles/{station_id}/model", operation_id="get_own_model")
def get_own_model(
    station_id: StationId, sp: PlannerDep, vehicle: CurrentVehicle
) -> DriverModelRead:
    """What the SP has learned of the calling driver (its own only)."""
    own(vehicle, station_id)
    return _read(sp.learning.one(station_id))


@router.get("/vehicles/{station_id}/model/evidence", operation_id="list_own_evidence")
def list_own_evidence(
    station_id: StationId,
    sp: PlannerDep,
    vehicle: CurrentVehicle,
    after: AfterSeq = None,
    limit: Limit = 100,
) -> DriverEvidencePage:
    own(vehicle, station_id)
    return _evidence_page(sp, station_id, after, limit)
