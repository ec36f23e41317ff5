"""What vehicles, operators and auditors read: advice, wallets, periods, journal pages,
maneuvers and their ticks, the configuration and the ledger's verdict."""

from __future__ import annotations

import math
from dataclasses import dataclass

from app.errors import Conflict, Forbidden
from app.sp.parameters import Parameters
from ledger.errors import NotFound
from ledger.schemas import (
    AccountEntryRecord,
    AccountRecord,
    ChargedAssessment,
    ControllerTickRecord,
    PeriodRecord,
    RecordPage,
    TransferRecord,
    VerifyReport,
)
from ledger.service import Ledger
from planner.record import TickRecord, TrajectoryRecord
from planner.regions import DEFAULT_REGION
from registry import ManeuverRecord, RegionCost, Registry, VehicleRecord


@dataclass(frozen=True)
class Advice:
    """What the SP tells one vehicle after the latest tick of a maneuver."""

    maneuver: ManeuverRecord
    vehicle_id: str
    record: TickRecord
    role: str

    @property
    def advised_trajectory(self) -> TrajectoryRecord | None:
        return self.record.references.get(self.vehicle_id)

    @property
    def individual_cost(self) -> float:
        return self.record.costs_in_force.individual_cost.get(self.vehicle_id, 0.0)

    @property
    def compliance_avg(self) -> float | None:
        assessment = self.record.assessment
        if assessment is None or self.vehicle_id not in assessment.agents:
            return None
        return assessment.agents[self.vehicle_id].compliance_avg

    @property
    def lateral_go(self) -> bool | None:
        """C's go; None for every other vehicle."""
        return self.record.lateral_go if self.vehicle_id == self.maneuver.cav_id else None


@dataclass(frozen=True)
class RegionView:
    """A region of road and its last closed instant (None: none yet)."""

    region_id: str
    road: str | None
    x_start_m: float | None
    x_end_m: float | None
    last: RegionCost | None

    @property
    def global_cost(self) -> float | None:
        return None if self.last is None else self.last.cost_after

    @property
    def closed_instants(self) -> int:
        return 0 if self.last is None else self.last.seq


@dataclass(frozen=True)
class OwnManeuver:
    next_k: int
    phase_ended: bool


class Views:
    def __init__(self, ledger: Ledger, registry: Registry, parameters: Parameters) -> None:
        self.ledger, self.registry, self.parameters = ledger, registry, parameters

    # -- vehicles and maneuvers ---------------------------------------------------------

    def vehicle(self, vehicle_id: str) -> VehicleRecord:
        return self.registry.vehicles.get(vehicle_id)

    def maneuver(self, maneuver_id: str) -> ManeuverRecord:
        return self.registry.maneuvers.get(maneuver_id)

    def own_maneuver(self, vehicle_id: str, maneuver_id: str) -> OwnManeuver:
        """Where a participant's maneuver stands (Forbidden to anyone else)."""
        maneuver = self.registry.maneuvers.get(maneuver_id)
        if vehicle_id not in maneuver.participants:
            raise Forbidden(f"{vehicle_id!r} takes no part in maneuver {maneuver_id!r}")
        return OwnManeuver(maneuver.next_k, maneuver.phase in ("completed", "failed"))

    def maneuvers_of(self, vehicle_id: str) -> list[ManeuverRecord]:
        return self.registry.maneuvers.of_vehicle(vehicle_id)

    def ticks(self, maneuver_id: str, after_k: int, limit: int) -> RecordPage[TickRecord]:
        self.registry.maneuvers.get(maneuver_id)  # NotFound when unknown
        stored = self.registry.maneuvers.ticks(maneuver_id, after_k, limit)
        items = [TickRecord.from_dict(t.record) for t in stored]
        return RecordPage(items, items[-1].k if len(items) == limit else None)

    def latest_tick(self, maneuver: ManeuverRecord) -> TickRecord | None:
        if maneuver.next_k == 0:
            return None
        stored = self.registry.maneuvers.tick(maneuver.maneuver_id, maneuver.next_k - 1)
        return None if stored is None else TickRecord.from_dict(stored.record)

    def advice(self, vehicle_id: str, maneuver_id: str, k: int | None = None) -> Advice:
        maneuver = self.registry.maneuvers.get(maneuver_id)
        if vehicle_id not in maneuver.participants:
            raise Forbidden(f"{vehicle_id!r} takes no part in maneuver {maneuver_id!r}")
        if k is None:
            record = self.latest_tick(maneuver)
            if record is None:
                raise Conflict("no tick yet: the maneuver's CAV has not started it")
        else:
            stored = self.registry.maneuvers.tick(maneuver_id, k)
            if stored is None:
                raise NotFound(f"maneuver {maneuver_id!r} has no tick {k}")
            record = TickRecord.from_dict(stored.record)
        role = record.role_of(vehicle_id, maneuver.cav_id, maneuver.obstacle_id)
        return Advice(maneuver, vehicle_id, record, role)

    def config(self) -> tuple[int, dict[str, object]]:
        return self.parameters.current()

    # -- regions of road -----------------------------------------------------------------

    def regions(self) -> list[RegionView]:
        """The default region and the operator's regions now, each with its last C."""
        declared = self.parameters.setup(self.parameters.current()[1]).regions.regions
        latest = self.registry.regions.latest(declared.ids())
        found = [RegionView(DEFAULT_REGION, None, None, None, latest.get(DEFAULT_REGION))]
        for r in declared.regions:
            end = None if math.isinf(r.x_end_m) else r.x_end_m
            found.append(RegionView(r.region_id, r.road, r.x_start_m, end, latest.get(r.region_id)))
        return found

    def region_costs(self, region_id: str, after: int, limit: int) -> RecordPage[RegionCost]:
        """A region's closed instants after row ``after`` (a region neither declared now
        nor with any history is unknown)."""
        declared = self.parameters.setup(self.parameters.current()[1]).regions.regions
        items = self.registry.regions.page(region_id, after, limit)
        if region_id not in declared.ids() and not items and after == 0:
            raise NotFound(f"unknown region {region_id!r}")
        return RecordPage(items, items[-1].seq if len(items) == limit else None)

    # -- the ledger ----------------------------------------------------------------------

    def wallet(self, vehicle_id: str) -> AccountRecord:
        return self.ledger.get_wallet(vehicle_id)

    def period(self, period_id: str) -> PeriodRecord:
        return self.ledger.get_period(period_id)

    def wallet_entries(self, vehicle_id: str, after: int, limit: int) -> RecordPage[TransferRecord]:
        return self.ledger.wallet_entries(vehicle_id, after_seq=after, limit=limit)

    def wallet_history(
        self, vehicle_id: str, after: int, limit: int
    ) -> RecordPage[AccountEntryRecord]:
        return self.ledger.wallet_history(vehicle_id, after_seq=after, limit=limit)

    def period_assessments(
        self, period_id: str, after: int, limit: int
    ) -> RecordPage[ChargedAssessment]:
        return self.ledger.period_assessments(period_id, after_seq=after, limit=limit)

    def period_transfers(
        self, period_id: str, after: int, limit: int
    ) -> RecordPage[TransferRecord]:
        return self.ledger.period_transfers(period_id, after_seq=after, limit=limit)

    def controller_history(
        self, period_id: str, after_k: int, limit: int, maneuver_id: str | None = None
    ) -> RecordPage[ControllerTickRecord]:
        return self.ledger.controller_history(
            period_id, after_k=after_k, limit=limit, maneuver_id=maneuver_id
        )

    def verify(self) -> VerifyReport:
        return self.ledger.verify()
