"""S(t) at every tick (Step 4): who joins the maneuver, who leaves it, and on what terms a
human driver takes part (measured, or planned around)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from app.sp.parameters import ManeuverSetup
from app.sp.trips import find_trips
from ledger.service import Ledger
from planner.maneuver import VehicleInfo
from planner.merging import PlannerMode, candidate_set
from planner.snapshot import vehicles_of
from planner.vehicles import FAST_LANE, VehicleKind, lane_index
from registry import ManeuverRecord, Registry, StateReport


@dataclass
class Change:
    """How S(t) changes at a tick (Step 4)."""

    participants: list[str]
    joined: list[VehicleInfo] = field(default_factory=list)
    left: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    trips: dict[str, str] = field(default_factory=dict)
    """The period each measured human driver who joined is assessed in (its own trip, or
    the maneuver's period)."""


ROAD_USERS = ("CAV", "HDV")
"""Who may join S(t) in the paper's mode: neither an obstacle (U) nor a roadside unit."""
TRAFFIC_ROAD_USERS = (*ROAD_USERS, "obstacle")
"""In the traffic mode an obstacle in the fast lane (a truck that merged) joins too: the
planner plans around it (predicted, given no reference, never measured)."""


def infos_of(
    registry: Registry, participants: list[str], speeds: dict[str, float]
) -> list[VehicleInfo]:
    """Each participant as the maneuver keeps it to its end: its desired speed (the
    registered one, else its speed at t_0) and q_i."""
    vehicles = registry.vehicles.many(participants)
    infos = []
    for vid in participants:
        record = vehicles[vid]
        desired = record.desired_speed_mps or speeds[vid]
        infos.append(VehicleInfo(vid, VehicleKind(record.station_type), desired, record.proclivity))
    return infos


def unmeasured_at_t0(registry: Registry, maneuver: ManeuverRecord) -> list[str]:
    """The notes of t_0 on the human drivers planned around from the start: each in
    another maneuver under way (a driver is measured in one at a time), or without a toll
    where the maneuver assesses (on no open trip, or not in its period)."""
    stored = vehicles_of(maneuver.snapshot) or []
    unmeasured = [i.vehicle_id for i in stored if i.kind is VehicleKind.HDV and not i.measured]
    if not unmeasured:
        return []
    busy = registry.maneuvers.elsewhere(unmeasured, maneuver.maneuver_id)
    where = _where_assessed(maneuver)
    return [
        f"{v} takes part in another maneuver under way: planned around, measured there only"
        if v in busy
        else f"{v} is in S(t) {where}: planned around, not measured"
        for v in unmeasured
    ]


def _where_assessed(maneuver: ManeuverRecord) -> str:
    """Why a driver without a toll is not measured, as a note says it."""
    if maneuver.trips is not None:
        return "on no open trip"
    return f"without a toll in period {maneuver.period_id!r}"


def reform(
    registry: Registry,
    ledger: Ledger,
    maneuver: ManeuverRecord,
    time_s: float,
    setup: ManeuverSetup,
    reports: dict[str, StateReport],
) -> Change:
    """Step 4: S(t_k) from every vehicle in range. A fast-lane vehicle heard within
    Delta/2 of t_k inside [x_C - L_r, x_U + L_f] that takes no part yet joins (a human
    driver without a toll in the maneuver's period, or in another maneuver's S(t), is
    planned around, not measured; in the traffic mode an obstacle too, predicted); a
    participant heard there outside the window, or out of the fast lane, leaves. C and U
    take part to the end; S(t_0) is the request's."""
    current = list(maneuver.participants)
    if maneuver.next_k == 0:
        return Change(current, notes=unmeasured_at_t0(registry, maneuver))
    c, u = reports.get(maneuver.cav_id), reports.get(maneuver.obstacle_id)
    if c is None or u is None:
        return Change(current)
    ends = (maneuver.cav_id, maneuver.obstacle_id)
    half = setup.sampling_period_s / 2
    fresh = {
        vid: r
        for vid, r in reports.items()
        if vid not in ends and abs(r.generation_time_s - time_s) <= half + 1e-9
    }
    lane = setup.params.lane_width_m
    fast = [r for r in fresh.values() if lane_index(r.y_m, lane) == FAST_LANE]
    window = set(candidate_set(fast, c.x_m, u.x_m, setup.sensor_rear_m, setup.sensor_front_m))
    left = [v for v in current if v in fresh and v not in window and v not in ends]
    entering = sorted(window - set(current))
    records = registry.vehicles.many(entering) if entering else {}
    users = TRAFFIC_ROAD_USERS if setup.params.planner.mode is PlannerMode.TRAFFIC else ROAD_USERS
    entering = [v for v in entering if v in records and records[v].station_type in users]
    drivers = [v for v in entering if records[v].station_type == "HDV"]
    busy = registry.maneuvers.elsewhere(drivers, maneuver.maneuver_id)
    covered = _covered(ledger, registry, maneuver, [v for v in drivers if v not in busy])
    joined, notes = [], [f"{v} left S(t): no longer planned for" for v in left]
    for info in infos_of(registry, entering, {v: fresh[v].speed_mps for v in entering}):
        if info.vehicle_id in busy:
            info = replace(info, measured=False)
            notes.append(
                f"{info.vehicle_id} came into S(t) while in maneuver "
                f"{busy[info.vehicle_id]!r}: planned around, measured there only"
            )
        elif (
            info.kind is VehicleKind.HDV and covered is not None and info.vehicle_id not in covered
        ):
            info = replace(info, measured=False)
            where = _where_assessed(maneuver)
            notes.append(f"{info.vehicle_id} came into S(t) {where}: planned around, not measured")
        elif info.kind is VehicleKind.OBSTACLE:
            notes.append(f"{info.vehicle_id} came into S(t): planned around, predicted")
        else:
            notes.append(f"{info.vehicle_id} came into S(t): planned for from this tick")
        joined.append(info)
    participants = [v for v in current if v not in left] + [i.vehicle_id for i in joined]
    trips = {
        i.vehicle_id: covered[i.vehicle_id]
        for i in joined
        if i.measured and covered is not None and i.vehicle_id in covered
    }
    return Change(participants, joined, left, notes, trips)


def _covered(
    ledger: Ledger, registry: Registry, maneuver: ManeuverRecord, drivers: list[str]
) -> dict[str, str] | None:
    """The period each joining driver would be assessed in: its own trip, or the
    maneuver's period when it holds a toll of the driver (None: the maneuver assesses in
    no period, and every driver is measured)."""
    if maneuver.trips is not None:
        return find_trips(ledger, registry, maneuver.cav_id, drivers) if drivers else {}
    if maneuver.period_id is None:
        return None
    if not drivers:
        return {}
    tolls = {t.vehicle_id for t in ledger.get_period(maneuver.period_id).tolls}
    return {v: maneuver.period_id for v in drivers if v in tolls}
