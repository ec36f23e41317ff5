"""Where a maneuver assesses its human drivers: in one period named by its request (the
paper's setting: a period opened for the drivers of one cooperation request), or each
driver in its own trip (``driver_trips``): the period the driver committed its toll in when
it entered the road, which every maneuver it takes part in assesses it in, and which is
settled when it leaves.

A driver's trip is its latest opened period that is open, before its deadline, holds a
toll of the driver and is opened for no CAV (or for the maneuver's own), and, when the
operator named the fleets it admits, admits the fleet of the maneuver's CAV. Each driver's c_i
and M̄_i carry on from where its trip left them, in whatever maneuver that was.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from ledger.errors import NotFound
from ledger.schemas import AssessmentRow, ControllerState
from ledger.service import Ledger
from registry import ManeuverRecord, Registry


def drivers_among(registry: Registry, vehicle_ids: Sequence[str]) -> list[str]:
    """The human drivers (station type HDV) of the listed vehicles, in their order."""
    found = registry.vehicles.many(list(vehicle_ids))
    return [v for v in vehicle_ids if v in found and found[v].station_type == "HDV"]


def find_trips(
    ledger: Ledger, registry: Registry, cav_id: str, drivers: Sequence[str]
) -> dict[str, str]:
    """Each listed driver's trip (see the module); a driver on none is left out."""
    found = ledger.open_trips(drivers)
    candidates = sorted({p for ps in found.values() for p in ps})
    bound = registry.periods.cavs(candidates)
    fleets = registry.periods.fleets(candidates)
    fleet = registry.vehicles.get(cav_id).fleet if fleets else None
    trips: dict[str, str] = {}
    for driver, periods in found.items():
        usable = [
            p
            for p in periods
            if bound.get(p) in (None, cav_id) and (p not in fleets or fleet in fleets[p])
        ]
        if usable:
            trips[driver] = usable[0]
    return trips


def periods_of(maneuver: ManeuverRecord, drivers: Sequence[str]) -> dict[str, str]:
    """The period each listed driver is assessed in by this maneuver (a driver in none,
    e.g. a maneuver without a period, is left out)."""
    if maneuver.trips is not None:
        return {v: maneuver.trips[v] for v in drivers if v in maneuver.trips}
    if maneuver.period_id is None:
        return {}
    return dict.fromkeys(drivers, maneuver.period_id)


def by_period(
    rows: Sequence[AssessmentRow], periods: Mapping[str, str]
) -> dict[str, list[AssessmentRow]]:
    """A tick's assessment rows, grouped by the period each driver is assessed in."""
    groups: dict[str, list[AssessmentRow]] = {}
    for row in rows:
        if row.vehicle_id in periods:
            groups.setdefault(periods[row.vehicle_id], []).append(row)
    return groups


class Carried:
    """What the drivers' trips left of the feedback loop: each driver's last c_i and M̄_i
    there (C is not a trip's but the region's: ``app.sp.regional``)."""

    def __init__(self, ledger: Ledger, trips: Mapping[str, str]) -> None:
        states: dict[str, ControllerState] = {}
        for period in sorted(set(trips.values())):
            try:
                states[period] = ledger.controller_state(period)
            except NotFound:
                continue  # a trip nothing assessed yet: its drivers start fresh
        self.individual_cost: dict[str, float] = {}
        self.compliance_avg: dict[str, float] = {}
        for driver, period in trips.items():
            state = states.get(period)
            if state is not None and driver in state.individual_cost:
                self.individual_cost[driver] = state.individual_cost[driver]
                self.compliance_avg[driver] = state.compliance_avg[driver]

    def of(self, driver: str) -> tuple[float, float] | None:
        """The driver's c_i and M̄_i, or None when its trip assessed it nowhere yet."""
        if driver not in self.individual_cost:
            return None
        return self.individual_cost[driver], self.compliance_avg[driver]
