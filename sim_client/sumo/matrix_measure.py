"""A traffic-matrix run's figures inside its window (docs/sumo.md, "The traffic matrix"):
from the run's trajectories (``measures``), SUMO's trips (``emissions``) and, in an SP
mode, its maneuvers and tolls."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sim_client.sumo import measures
from sim_client.sumo.emissions import per_vehicle_km, read_trips
from sim_client.sumo.run import ModeRun
from sim_client.sumo.scenario import CoScenario


def measure(co: CoScenario, run: ModeRun, folder: Path, window: measures.Window) -> dict[str, Any]:
    """A run's figures inside ``window`` (docs/sumo.md, "The traffic matrix")."""
    t = co.types
    sizes = {
        "CAV": (t.car.length_m, t.car.width_m, t.car.decel_mps2),
        "HDV": (t.car.length_m, t.car.width_m, t.car.decel_mps2),
        "obstacle": (t.truck.length_m, t.truck.width_m, t.truck.decel_mps2),
    }
    table = measures.Table.of(run.log.trajectories, sizes, co.sumo.step_s)
    pairs = measures.table_pairs(table)
    trips = [
        trip
        for trip in read_trips(folder / "tripinfo.xml")
        if window.holds(np.array(trip.arrival_s))
    ]
    times = [trip.travel_time_s for trip in trips]
    fuel, co2 = per_vehicle_km(trips)
    ended = measures.trips_ending_in(table, window)
    summary = run.summary
    tokens = summary["tokens"].values()
    committed, forfeited = sum(v["committed"] for v in tokens), sum(v["forfeited"] for v in tokens)
    return {
        "throughput_veh_per_h": measures.per_hour(run.log.crossings, window),
        "travel_time_mean_s": _mean(times),
        "travel_time_p95_s": _percentile(times, 95),
        "delay_mean_s": _mean([trip.delay_s for trip in trips]),
        "trips": len(trips),
        "stops_per_vehicle": _mean(measures.stops(table)[ended].tolist()),
        **lane_changes(co, run, table, pairs, window),
        "emergency_braking": measures.emergency_braking(table, window),
        "conflicts": measures.conflicts(table, pairs, window),
        "min_time_headway_s": measures.min_time_headway_s(table, pairs, window),
        "fuel_g_per_veh_km": fuel,
        "co2_g_per_veh_km": co2,
        "maneuver_energy": _mean(maneuver_energies(run, table, window)),
        "tokens_forfeited": forfeited if committed else None,
        "tokens_forfeited_share": forfeited / committed if committed else None,
        "collisions": summary["collisions"],
        "teleports": summary["teleports"],
        "emergency_braking_sumo": summary["emergency_braking"],
        "vehicles_waiting_to_enter": summary["vehicles_waiting_to_enter"],
        "sim_s_per_wall_s": summary["sim_s_per_wall_s"],
    }


def lane_changes(
    co: CoScenario,
    run: ModeRun,
    table: measures.Table,
    pairs: measures.Pairs,
    window: measures.Window,
) -> dict[str, Any]:
    """The lane changes out of the closing lane decided inside the window (left it, or
    ended without having left it): of the CAVs, the share that left it (in an SP mode,
    through a maneuver the SP completed: a CAV handed to LC2013 at the lane end counts as
    not completed); of every vehicle, the share that left it by any model; and each CAV's
    time from its request condition to the fast lane."""
    exits = measures.closing_lane_exits(table)
    decided = window.holds(exits.decided_s) & ~exits.undecided
    kind = np.zeros(len(table.names), dtype=np.int8)
    kind[table.vehicle] = table.kind
    is_cav = kind[exits.vehicle] == measures.KINDS.index("CAV")
    left = ~np.isnan(exits.left_s)
    by_sp = left.copy()
    if run.mode.controller_mode is not None:
        done = {m.cav for m in run.log.maneuvers if m.outcome == "completed"}
        by_sp = np.array([table.names[v] in done for v in exits.vehicle], dtype=bool) & left
    rule = request_rule(co)
    asked = measures.request_times(table, pairs, rule)[exits.vehicle]
    waited = exits.left_s - asked
    timed = decided & is_cav & left & np.isfinite(asked) & (waited >= 0)
    cavs = decided & is_cav
    return {
        "completed_share": _share(by_sp[cavs]),
        "completed_share_all": _share(left[decided]),
        "lane_changes_needed": int(np.count_nonzero(cavs)),
        "request_to_change_p50_s": _percentile(waited[timed].tolist(), 50),
        "request_to_change_p95_s": _percentile(waited[timed].tolist(), 95),
        "maneuvers_completed": sum(m.outcome == "completed" for m in run.log.maneuvers),
        "maneuvers_failed": sum(m.outcome == "failed" for m in run.log.maneuvers),
    }


def request_rule(co: CoScenario) -> measures.RequestRule:
    road, bridge = co.road, co.bridge
    merge_from = 0.0 if road.onramp is None else road.onramp.join_m - road.origin_m
    end = None
    if bridge.lane_end_obstacle and road.lane_drop_m is not None:
        end = road.lane_drop_m - road.origin_m
    return measures.RequestRule(merge_from, bridge.request_gap_m, end, bridge.lane_end_request_m)


def maneuver_energies(run: ModeRun, table: measures.Table, window: measures.Window) -> list[float]:
    """The paper's energy (the triplet's integral of u^2 over [t_0, t_f^l]) of every
    maneuver the SP completed that started inside the window."""
    index = {name: i for i, name in enumerate(table.names)}
    out = []
    for m in run.log.maneuvers:
        last = m.records[-1] if m.records else None
        if m.outcome != "completed" or last is None or last.maneuver_time_s is None:
            continue
        if not window.holds(np.array(m.start_s)):
            continue
        pair = [] if last.pair is None else [last.pair.front_id, last.pair.rear_id]
        sumo_ids = [m.cav, *(m.sp_ids.get(p, p.split(".", 1)[-1]) for p in pair if p)]
        triplet = [index[v] for v in sumo_ids if v in index]
        out.append(
            measures.maneuver_energy(table, triplet, m.start_s, m.start_s + last.maneuver_time_s)
        )
    return out


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _share(flags: np.ndarray) -> float | None:
    return float(np.mean(flags)) if len(flags) else None
