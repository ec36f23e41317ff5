"""What the operator's live view reads: the vehicles with their latest states, the
maneuvers with their latest tick, and the money of their trips."""

from __future__ import annotations

from collections.abc import Sequence

from ledger.errors import NotFound
from ledger.schemas import PeriodRecord
from ledger.service import Ledger
from planner.record import TickRecord
from registry import ManeuverRecord, Registry, StateReport, StoredTick
from wire.live import (
    LiveManeuverPage,
    LiveManeuverRead,
    LiveVehiclePage,
    LiveVehicleRead,
    ManeuverState,
    MoneyRead,
    PairIds,
    TripMoney,
    VehicleStateRead,
)


def state_of(report: StateReport) -> VehicleStateRead:
    return VehicleStateRead(
        time_s=report.generation_time_s,
        x_m=report.x_m,
        y_m=report.y_m,
        heading_rad=report.heading_rad,
        speed_mps=report.speed_mps,
    )


class Overview:
    def __init__(self, ledger: Ledger, registry: Registry) -> None:
        self.ledger, self.registry = ledger, registry

    def vehicles(self, after: str | None, limit: int) -> LiveVehiclePage:
        """A page of stations by id, each with its latest report (roadside units too)."""
        found = self.registry.vehicles.page(after, limit)
        latest = self.registry.reports.latest([v.vehicle_id for v in found])
        items = [
            LiveVehicleRead(
                station_id=v.vehicle_id,
                station_type=v.station_type,  # type: ignore[arg-type]
                proclivity=v.proclivity,
                state=state_of(latest[v.vehicle_id]) if v.vehicle_id in latest else None,
            )
            for v in found
        ]
        return LiveVehiclePage(items=items, next_after=_next(found, limit, "vehicle_id"))

    def maneuvers(
        self, state: ManeuverState | None, after: str | None, limit: int
    ) -> LiveManeuverPage:
        ended = None if state is None else state is ManeuverState.ENDED
        found = self.registry.maneuvers.page(ended, after, limit)
        items = [maneuver_read(m, t) for m, t in found]
        return LiveManeuverPage(
            items=items, next_after=_next([m for m, _ in found], limit, "maneuver_id")
        )

    def money(self, after: str | None, limit: int) -> MoneyRead:
        """The trips of a page of maneuvers (by id), each trip once, and the sums over
        every trip the ledger holds. An open trip has refunded nothing yet: what it
        forfeits is what was charged so far."""
        found = self.registry.maneuvers.page(None, after, limit)
        period_ids = sorted(
            {p for m, _ in found for p in [m.period_id, *(m.trips or {}).values()] if p}
        )
        trips = []
        for period_id in period_ids:
            try:
                trips.append(trip_money(self.ledger.get_period(period_id)))
            except NotFound:
                continue  # bound to a maneuver, never opened in the ledger
        return MoneyRead(trips=trips, **self.ledger.toll_totals())


def _next(items: Sequence[object], limit: int, name: str) -> str | None:
    return str(getattr(items[-1], name)) if items and len(items) == limit else None


def trip_money(period: PeriodRecord) -> TripMoney:
    humans = [t for t in period.tolls if t.is_human]
    committed = sum(t.toll_tokens for t in humans)
    forfeited = sum(t.charged_tokens for t in humans)
    return TripMoney(
        period_id=period.id,
        status=period.status,
        committed_tokens=committed,
        forfeited_tokens=forfeited,
        refunded_tokens=0 if period.is_open else committed - forfeited,
    )


def maneuver_read(maneuver: ManeuverRecord, tick: StoredTick | None) -> LiveManeuverRead:
    record = None if tick is None else TickRecord.from_dict(tick.record)
    pair = None
    if record is not None and record.pair is not None:
        pair = PairIds(front_id=record.pair.front_id, rear_id=record.pair.rear_id)
    return LiveManeuverRead(
        maneuver_id=maneuver.maneuver_id,
        cav_id=maneuver.cav_id,
        obstacle_id=maneuver.obstacle_id,
        period_id=maneuver.period_id,
        phase=maneuver.phase,  # type: ignore[arg-type]
        participants=list(maneuver.participants),
        pair=pair,
        k=None if record is None else record.k,
        time_s=None if record is None else record.time_s,
        global_cost=None if record is None else record.costs_in_force.global_cost,
        lateral_go=False if record is None else record.lateral_go,
        ended_reason=maneuver.ended_reason,
    )
