"""What a finished run's replay needs, in its results folder: ``live.jsonl``, the frames
the live stream would have sent (``wire.live``: the road, every vehicle at each sampling
time, each tick with its participants' states), one a line in time order, and
``money.json``, the tokens committed, forfeited and refunded (``wire.live.MoneyRead``).
``ccc view`` plays them on the live page."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from planner.record import TickRecord
from sim.results import RunResult
from sim_client.view import FRAMES, MONEY
from wire.live import (
    MoneyRead,
    RoadFeature,
    RoadFrame,
    TickFrame,
    TripMoney,
    VehicleOnRoad,
    VehiclesFrame,
    VehicleStateRead,
)

KINDS = {"CAV", "HDV", "obstacle"}


def write_replay(folder: Path, frames: Iterable[BaseModel], money: MoneyRead) -> None:
    with (folder / FRAMES).open("w", encoding="utf-8") as out:
        for frame in frames:
            out.write(frame.model_dump_json() + "\n")
    (folder / MONEY).write_text(money.model_dump_json(indent=2) + "\n", encoding="utf-8")


def write_run_replay(result: RunResult, folder: Path) -> None:
    """A closed-loop run's replay (``ccc run``, ``ccc sim run``)."""
    write_replay(folder, run_frames(result), run_money(result))


def run_frames(result: RunResult) -> list[BaseModel]:
    scenario = result.scenario
    kinds = {v.id: v.kind for v in scenario.vehicles}
    priors = {v.id: v.proclivity for v in scenario.vehicles}
    road = RoadFrame.two_lanes(scenario.road.lane_width_m, [v.x_m for v in scenario.vehicles])
    t0 = result.records[0].time_s if result.records else 0.0
    trace = result.trace
    steps = []
    for i, t in enumerate(trace.times_s):
        vehicles = [
            VehicleOnRoad(
                station_id=vid,
                station_type=kinds.get(vid, "HDV"),
                proclivity=priors.get(vid, 1.0),
                time_s=t0 + t,
                x_m=s.x_m,
                y_m=s.y_m,
                heading_rad=s.heading_rad,
                speed_mps=s.speed_mps,
            )
            for vid, states in trace.states.items()
            if i < len(states)
            for s in [states[i]]
        ]
        steps.append(VehiclesFrame(time_s=t0 + t, vehicles=vehicles))
    cav = scenario.merging.id
    obstacle = next((v.id for v in scenario.vehicles if v.kind == "obstacle"), "")
    everyone = [v.id for v in scenario.vehicles]
    ticks = []
    for n, record in enumerate(result.records):
        participants = result.participants[n] if n < len(result.participants) else everyone
        at = _states_at(steps, record.time_s, participants)
        ticks.append(_tick("m1", cav, obstacle, participants, record, at))
    return [road, *_merged(steps, ticks)]


def run_money(result: RunResult) -> MoneyRead:
    """Each human driver's trip of a run through the service (none in-process)."""
    trips = [
        TripMoney(
            period_id=f"trip of {driver}",
            status="closed",
            committed_tokens=tokens.get("committed", 0),
            forfeited_tokens=tokens.get("forfeited", 0),
            refunded_tokens=tokens.get("refunded", 0),
        )
        for driver, tokens in sorted(result.tokens.items())
    ]
    return money_of(trips)


def money_of(trips: list[TripMoney]) -> MoneyRead:
    return MoneyRead(
        trips=trips,
        committed_tokens=sum(t.committed_tokens for t in trips),
        forfeited_tokens=sum(t.forfeited_tokens for t in trips),
        refunded_tokens=sum(t.refunded_tokens for t in trips),
    )


def _tick(
    maneuver_id: str,
    cav: str,
    obstacle: str,
    participants: list[str],
    record: TickRecord,
    states: dict[str, VehicleStateRead],
) -> TickFrame:
    return TickFrame(
        maneuver_id=maneuver_id,
        cav_id=cav,
        obstacle_id=obstacle,
        participants=list(participants),
        record=record,
        states=states,
    )


def _states_at(
    steps: list[VehiclesFrame], time_s: float, participants: list[str]
) -> dict[str, VehicleStateRead]:
    """The participants' states in the last vehicles frame at or before ``time_s``."""
    step = next((s for s in reversed(steps) if s.time_s <= time_s + 1e-9), None)
    if step is None:
        return {}
    wanted = set(participants)
    return {
        v.station_id: VehicleStateRead.model_validate(v.model_dump(include=_STATE_FIELDS))
        for v in step.vehicles
        if v.station_id in wanted
    }


_STATE_FIELDS = {"time_s", "x_m", "y_m", "heading_rad", "speed_mps"}


def _merged(steps: list[VehiclesFrame], ticks: list[TickFrame]) -> list[BaseModel]:
    """Vehicles frames and ticks in time order (a tick after the vehicles of its t_k)."""
    keyed: list[tuple[float, int, BaseModel]] = [(s.time_s, 0, s) for s in steps]
    keyed += [(t.record.time_s, 1, t) for t in ticks]
    keyed.sort(key=lambda item: (item[0], item[1]))
    return [frame for _, _, frame in keyed]


# -- SUMO runs ------------------------------------------------------------------------------


def sumo_frames(co: Any, run: Any) -> list[BaseModel]:
    """A SUMO run's replay (one mode of ``ccc sim sumo``): its road with the lane drop or
    the on-ramp, every vehicle at each step, each maneuver's ticks (the SP's ids shown as
    SUMO's, the SP's clock moved back to the road's)."""
    road = co.road
    features = []
    if road.onramp is not None:
        start = road.onramp.join_m - road.origin_m
        features.append(
            RoadFeature(
                kind="on_ramp", lane=0, x_from_m=start, x_to_m=road.lane_drop_m - road.origin_m
            )
        )
    elif road.lane_drop_m is not None:
        drop = road.lane_drop_m - road.origin_m
        features.append(
            RoadFeature(
                kind="lane_drop", lane=0, x_from_m=drop, x_to_m=road.length_m - road.origin_m
            )
        )
    lanes = max((row[5] for row in run.log.trajectories), default=1) + 1
    frame = RoadFrame(
        lane_width_m=road.lane_width_m,
        lanes=max(2, int(lanes)),  # an on-ramp's acceleration lane beside the two
        x_from_m=-road.origin_m,
        x_to_m=road.length_m - road.origin_m,
        features=features,
    )
    steps, kinds = _sumo_steps(run.log.trajectories)
    ticks = []
    for m in run.log.maneuvers:
        if not m.records:
            continue
        offset = m.records[0].time_s - m.start_s
        obstacle = next((v for v in m.participants if kinds.get(v) == "obstacle"), "")
        for record in m.records:
            moved = _renamed(record, offset)
            at = _states_at(steps, moved.time_s, m.participants)
            ticks.append(_tick(m.id, m.cav, obstacle, m.participants, moved, at))
    return [frame, *_merged(steps, ticks)]


def _sumo_steps(rows: list[tuple[Any, ...]]) -> tuple[list[VehiclesFrame], dict[str, str]]:
    by_time: dict[float, list[VehicleOnRoad]] = {}
    kinds: dict[str, str] = {}
    for t, vid, kind, x, y, _lane, v, _a in rows:
        kinds[vid] = kind
        shown = kind if kind in KINDS else "HDV"
        by_time.setdefault(round(t, 6), []).append(
            VehicleOnRoad(
                station_id=vid,
                station_type=shown,  # type: ignore[arg-type]
                time_s=round(t, 6),
                x_m=x,
                y_m=y,
                heading_rad=0.0,
                speed_mps=v,
            )
        )
    steps = [VehiclesFrame(time_s=t, vehicles=vs) for t, vs in sorted(by_time.items())]
    return steps, kinds


def _renamed(record: TickRecord, offset_s: float) -> TickRecord:
    """The record with every vehicle id the SUMO id (``tag.id`` -> ``id``) and its times
    on the road's clock."""
    document = _rename_keys(record.to_dict(), _sumo_id)
    document["time_s"] = record.time_s - offset_s
    for ref in document["references"].values():
        ref["start_s"] -= offset_s
    if document["lateral"] is not None:
        document["lateral"]["start_s"] -= offset_s
    return TickRecord.from_dict(json.loads(json.dumps(document)))


def _sumo_id(sp_id: str) -> str:
    return sp_id.split(".", 1)[1] if "." in sp_id else sp_id


def _rename_keys(document: dict[str, Any], rename: Callable[[str], str]) -> dict[str, Any]:
    out = dict(document)
    for key in ("references", "numbering"):
        out[key] = {rename(k): v for k, v in document[key].items()}
    costs = dict(document["costs_in_force"])
    costs["individual_cost"] = {rename(k): v for k, v in costs["individual_cost"].items()}
    out["costs_in_force"] = costs
    if document["assessment"] is not None:
        assessment = dict(document["assessment"])
        assessment["agents"] = {rename(k): v for k, v in assessment["agents"].items()}
        out["assessment"] = assessment
    if document["pair"] is not None:
        pair = dict(document["pair"])
        for key in ("front_id", "rear_id"):
            pair[key] = None if pair[key] is None else rename(pair[key])
        out["pair"] = pair
    return out
