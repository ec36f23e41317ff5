"""Step 1's admission of a lane change: the period it may charge, who takes part in
S(t_0), where each driver is assessed, and whether anything corroborates where C says
it is."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from app.errors import Conflict, Forbidden
from app.settings import Settings
from app.sp.measure import Measurer
from app.sp.parameters import ManeuverSetup, Parameters
from app.sp.trips import drivers_among, find_trips
from ledger.schemas import PeriodRecord
from ledger.service import Ledger
from planner.merging import candidate_set
from planner.vehicles import FAST_LANE, lane_index
from registry import Registry


class Admission:
    def __init__(
        self,
        ledger: Ledger,
        registry: Registry,
        parameters: Parameters,
        settings: Settings,
        measurer: Measurer,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.ledger, self.registry, self.parameters = ledger, registry, parameters
        self.settings, self.measurer, self.clock = settings, measurer, clock

    def open_period(self, period_id: str, cav_id: str) -> PeriodRecord:
        period = self.ledger.get_period(period_id)  # NotFound when unknown
        bound = self.registry.periods.cav(period_id)
        if bound is not None and bound != cav_id:  # None: a period any CAV's maneuver uses
            raise Forbidden(f"period {period_id!r} is not opened for {cav_id!r}")
        if not period.is_open:
            raise Conflict(f"period {period_id!r} is {period.status}")
        if period.expires_at_us <= int(self.clock() * 1_000_000):
            raise Conflict(f"period {period_id!r} is past its deadline (it expires to a refund)")
        return period

    def bound(self, period_id: str | None, cav_id: str) -> bool:
        return period_id is not None and self.registry.periods.cav(period_id) == cav_id

    def corroborate(self, cav_id: str, start_s: float, setup: ManeuverSetup) -> None:
        """A maneuver that charges drivers on their own trips, or in a period any CAV of a
        fleet may use, starts only where another source corroborates C's position (a
        rogue CAV that reports itself where the real C is charges nobody)."""
        if not self.settings.corroborate_requests:
            return
        limits = setup.params.planner.limits
        why = self.measurer.uncorroborated(cav_id, start_s, setup.sampling_period_s, limits)
        if why is not None:
            raise Forbidden(
                f"{cav_id!r} cannot start a maneuver that charges drivers: nothing "
                f"corroborates its position at t_0 ({why})"
            )

    def participants(
        self, cav_id: str, obstacle_id: str, config: dict[str, Any]
    ) -> tuple[float, list[str]]:
        """t_0 (C's latest report) and S(t_0) with C and U: the fast-lane vehicles heard
        from around t_0 within [x_C - L_r, x_U + L_f] (eq. 12)."""
        setup = self.parameters.setup(config)
        reports = self.registry.reports.latest()
        if cav_id not in reports:
            raise Conflict(f"no state report from {cav_id!r} yet")
        c = reports[cav_id]
        # one silent for longer than Delta/2 is not known to be there, and could never be
        # ticked
        oldest = c.generation_time_s - setup.sampling_period_s / 2
        heard = {vid: r for vid, r in reports.items() if r.generation_time_s >= oldest}
        if obstacle_id not in heard:
            raise Conflict(f"no state report from {obstacle_id!r} at t_0 = {c.generation_time_s}")
        lane = setup.params.lane_width_m
        fast_lane = [
            r
            for vid, r in heard.items()
            if vid not in (cav_id, obstacle_id) and lane_index(r.y_m, lane) == FAST_LANE
        ]
        window = candidate_set(
            fast_lane, c.x_m, heard[obstacle_id].x_m, setup.sensor_rear_m, setup.sensor_front_m
        )
        stations = self.registry.vehicles.many(window) if window else {}
        road_users = [v for v in window if v in stations and stations[v].station_type != "RSU"]
        return c.generation_time_s, [cav_id, obstacle_id, *sorted(road_users)]

    def where_assessed(
        self,
        maneuver_id: str,
        cav_id: str,
        participants: list[str],
        period: PeriodRecord | None,
        driver_trips: bool,
    ) -> tuple[dict[str, str] | None, set[str]]:
        """Each measured driver's trip (with ``driver_trips``), and the drivers planned
        around, not measured: those in another maneuver under way, and those without a
        toll where this one assesses."""
        busy = self.registry.maneuvers.elsewhere(participants[2:], maneuver_id)
        free = [v for v in participants if v not in busy]
        if not driver_trips:
            return None, set(busy) | self._outside(period, free)
        drivers = drivers_among(self.registry, free)
        trips = find_trips(self.ledger, self.registry, cav_id, drivers)
        return trips, set(busy) | (set(drivers) - set(trips))

    def _outside(self, period: PeriodRecord | None, participants: list[str]) -> set[str]:
        """The human drivers in range without a toll in the maneuver's period: planned
        around, not measured (a driver the maneuver cannot charge must not be able to
        block it either; none without a period: every driver is measured)."""
        if period is None:
            return set()
        tolls = {t.vehicle_id for t in period.tolls}
        return set(drivers_among(self.registry, [v for v in participants if v not in tolls]))
