"""The auditors' read-only routes (the operator may read them too)."""

from __future__ import annotations

from typing import Annotated, Any, TypeVar

from fastapi import APIRouter, Query
from pydantic import BaseModel

from app.api.deps import (
    ERRORS,
    Auditor,
    ManeuverId,
    PageDep,
    PeriodId,
    PlannerDep,
    RegionId,
    StationId,
    TickPageDep,
)
from app.api.operator import vehicle_read
from registry import ID_REGEX
from wire.config import ConfigRead, ConfigUpdate
from wire.regions import RegionCostRead, RegionRead
from wire.schemas import (
    AccountEntryRead,
    AssessmentRead,
    CheckpointRead,
    ControllerTickRead,
    ManeuverRead,
    Page,
    PeriodRead,
    PublicKeyRead,
    TickRead,
    TransferRead,
    VehicleRead,
    VerifyCreate,
    VerifyRead,
    WalletRead,
)

M = TypeVar("M", bound=BaseModel)
router = APIRouter(prefix="/v1", responses=ERRORS, tags=["auditor"])


def page_of(page: Any, model: type[M]) -> Page[M]:
    """A ledger or registry page as ``Page[model]``."""
    items = [model.model_validate(item) for item in page.items]
    # the model is a value here: pydantic builds Page[model] at run time
    return Page[model](items=items, next_after=page.next_after)  # type: ignore[valid-type]


@router.get("/vehicles/{station_id}", operation_id="get_vehicle")
def get_vehicle(station_id: StationId, sp: PlannerDep, _: Auditor) -> VehicleRead:
    return vehicle_read(sp.views.vehicle(station_id))


@router.get("/wallets/{station_id}", operation_id="get_wallet")
def get_wallet(station_id: StationId, sp: PlannerDep, _: Auditor) -> WalletRead:
    return WalletRead.model_validate(sp.views.wallet(station_id))


@router.get("/wallets/{station_id}/entries", operation_id="list_wallet_entries")
def wallet_entries(
    station_id: StationId, sp: PlannerDep, page: PageDep, _: Auditor
) -> Page[TransferRead]:
    """A wallet's transfers in journal order, one page at a time."""
    found = sp.views.wallet_entries(station_id, page.after, page.limit)
    return page_of(found, TransferRead)


@router.get("/wallets/{station_id}/history", operation_id="list_wallet_history")
def wallet_history(
    station_id: StationId, sp: PlannerDep, page: PageDep, _: Auditor
) -> Page[AccountEntryRead]:
    """A wallet's entries in journal order, each with its running balance after it."""
    found = sp.views.wallet_history(station_id, page.after, page.limit)
    return page_of(found, AccountEntryRead)


@router.get("/periods/{period_id}", operation_id="get_period")
def get_period(period_id: PeriodId, sp: PlannerDep, _: Auditor) -> PeriodRead:
    return PeriodRead.model_validate(sp.views.period(period_id))


@router.get("/periods/{period_id}/assessments", operation_id="list_period_assessments")
def period_assessments(
    period_id: PeriodId, sp: PlannerDep, page: PageDep, _: Auditor
) -> Page[AssessmentRead]:
    """Every tick's assessment of every driver of the period, with the tokens charged."""
    found = sp.views.period_assessments(period_id, page.after, page.limit)
    return page_of(found, AssessmentRead)


@router.get("/periods/{period_id}/transfers", operation_id="list_period_transfers")
def period_transfers(
    period_id: PeriodId, sp: PlannerDep, page: PageDep, _: Auditor
) -> Page[TransferRead]:
    """The period's settlements: tolls committed, charges posted, remainders voided."""
    found = sp.views.period_transfers(period_id, page.after, page.limit)
    return page_of(found, TransferRead)


@router.get("/periods/{period_id}/controller", operation_id="list_period_controller")
def controller_history(
    period_id: PeriodId,
    sp: PlannerDep,
    page: TickPageDep,
    _: Auditor,
    maneuver_id: Annotated[
        str | None, Query(pattern=ID_REGEX, description="only this maneuver's ticks")
    ] = None,
) -> Page[ControllerTickRead]:
    """C(k) of the period, tick by tick (a period is a trip: each of its maneuvers has its
    ticks k = 0, 1, ...; a page holds whole k's)."""
    found = sp.views.controller_history(period_id, page.after, page.limit, maneuver_id)
    return page_of(found, ControllerTickRead)


@router.get("/maneuvers/{maneuver_id}", operation_id="get_maneuver")
def get_maneuver(maneuver_id: ManeuverId, sp: PlannerDep, _: Auditor) -> ManeuverRead:
    return ManeuverRead.model_validate(sp.views.maneuver(maneuver_id))


@router.get("/maneuvers/{maneuver_id}/ticks", operation_id="list_maneuver_ticks")
def maneuver_ticks(
    maneuver_id: ManeuverId, sp: PlannerDep, page: TickPageDep, _: Auditor
) -> Page[TickRead]:
    """The maneuver's tick records in order, one page at a time."""
    found = sp.views.ticks(maneuver_id, page.after, page.limit)
    return Page[TickRead](
        items=[TickRead.of(maneuver_id, record) for record in found.items],
        next_after=found.next_after,
    )


@router.get("/regions", operation_id="list_regions")
def list_regions(sp: PlannerDep, _: Auditor) -> Page[RegionRead]:
    """The regions of road, the default one first, each with C after its last closed
    instant (one page: the configuration holds at most ``MAX_REGIONS``)."""
    items = [RegionRead.model_validate(region) for region in sp.views.regions()]
    return Page[RegionRead](items=items, next_after=None)


@router.get("/regions/{region_id}/costs", operation_id="list_region_costs")
def region_costs(
    region_id: RegionId, sp: PlannerDep, page: PageDep, _: Auditor
) -> Page[RegionCostRead]:
    """The region's C(k) instant by instant (``after``: the last ``seq`` read), each with
    the agents whose compliance moved it."""
    return page_of(sp.views.region_costs(region_id, page.after, page.limit), RegionCostRead)


@router.get("/config", operation_id="get_config", response_model_exclude_none=True)
def get_config(sp: PlannerDep, _: Auditor) -> ConfigRead:
    version, values = sp.views.config()
    return ConfigRead(version=version, values=ConfigUpdate.model_validate(values))


@router.get("/ledger/verify", operation_id="verify_ledger")
def verify(sp: PlannerDep, _: Auditor) -> VerifyRead:
    """Recompute the journal's hash chain, the conservation sums and every balance."""
    return VerifyRead.model_validate(sp.views.verify())


@router.post("/ledger/verify", operation_id="verify_ledger_against_checkpoints")
def verify_against(body: VerifyCreate, sp: PlannerDep, _: Auditor) -> VerifyRead:
    """``GET /v1/ledger/verify``, and every checkpoint given: its signature (by one of
    ``trusted_keys``) and its block, still stored with the signed hash. A rewrite
    that recomputed every hash and fixed the balances fails here."""
    return VerifyRead.model_validate(sp.audit.verify(body.checkpoints, body.trusted_keys))


@router.get("/ledger/checkpoint", operation_id="get_ledger_checkpoint")
def checkpoint(sp: PlannerDep, _: Auditor) -> CheckpointRead:
    """Seal the journal's finished rows and sign the head block (Ed25519): keep the answer
    outside the service's database and give it back to ``POST /v1/ledger/verify``. 503 when
    the service was started without ``CCC_LEDGER_SIGNING_KEY``."""
    return CheckpointRead.model_validate(sp.audit.checkpoint())


@router.get("/ledger/public-key", operation_id="get_ledger_public_key")
def public_key(sp: PlannerDep, _: Auditor) -> PublicKeyRead:
    """The key the checkpoints are signed with: publish it, and trust only it."""
    return PublicKeyRead(algorithm="Ed25519", public_key=sp.audit.public_key())
