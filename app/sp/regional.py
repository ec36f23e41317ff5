"""One C(k) per region of road in the service (``planner.regions``; docs/service.md,
"Regions of road").

A maneuver belongs to the region C was in at t_0 and keeps it to its end; every tick of it
reads that region's C(k) in force at t_k (eq. 5) instead of a C of its own, and each agent
it measures moves the C of the region its position is in at t_k (eq. 1, through
``planner.regions.step``). A region's history is the registry's ``sp_region_costs``: one
row per closed instant, appended in the unit of work of the ticks that close it.

* A wall instant (``app.sp.wall.Instant``) closes each region it measured in at t_k: every
  maneuver ticked in the batch is measured with C(k), C(k+1) is computed once from all of
  them, and each record carries C(k+1) (``close``).
* A stepped tick stores what it measured (``sp_region_measures``); the region's first tick
  at a later instant closes t_k from every measurement stored there (``opening``), before
  it reads its own C(k). A tick at an instant already closed is measured with that
  instant's C(k) and moves nothing (its notes say so).

Only a maneuver with its drivers on their own trips, or on the wall clock and not in a
period opened for its CAV, reads its region's C (``reads_region``); a maneuver in a period
opened for its CAV (the paper's setting: C is global to one cooperation request and its
drivers), or a stepped one charging nobody, keeps its own, as before.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from planner.maneuver import LaneChangeProcess
from planner.record import TickRecord
from planner.regions import DEFAULT_REGION, Region, Regions, merged, step
from planner.vehicles import VehicleState
from registry import ManeuverRecord, Measure, Mover, Part, RegionCost, Registry, Standing
from wire.clock import ClockMode
from wire.config import RegionsConfig

Measured = dict[str, dict[str, float]]
"""What one tick measured of the agents eq. 1 averages, by the region each is in."""


@dataclass(frozen=True)
class RoadRegions:
    """The regions of a configuration and the road its reports are on (none declared:
    every position in the default region)."""

    regions: Regions = field(default_factory=Regions)
    road: str = "main"

    def at(self, state: VehicleState | None) -> str:
        """The region a vehicle's state is in (the default one where it is unknown)."""
        if state is None:
            return DEFAULT_REGION
        return self.regions.locate(self.road, state.x_m)


def road_regions(config: Mapping[str, Any]) -> RoadRegions:
    """The regions of a configuration's ``regions`` section, checked (``RegionError``);
    parsed once per configuration, with its maneuver setup (``app.sp.parameters``)."""
    values = config.get("regions")
    if not values:
        return RoadRegions()
    checked = RegionsConfig.model_validate(values)
    regions = [
        Region(r.region_id, r.road, r.x_start_m, math.inf if r.x_end_m is None else r.x_end_m)
        for r in checked.regions
    ]
    return RoadRegions(Regions(regions, checked.contiguous), checked.road)


def reads_region(clock: str, driver_trips: bool, own_period: bool) -> bool:
    """Whether a maneuver reads its region's C, decided at its request: with its drivers
    on their trips, or on the wall clock and not in a period opened for its CAV; else
    (the paper's setting, a period opened for the drivers of one cooperation request, or
    a stepped maneuver charging nobody) it keeps a C of its own."""
    if driver_trips:
        return True
    return clock == ClockMode.WALL.value and not own_period


@dataclass(frozen=True)
class Opening:
    """A region as a tick at t_k finds it: C(k) in force; ``late``: t_k is closed already
    (``after``: its C(k+1), when it is t_k that was closed); ``catch_up``: the instants
    before t_k this tick closes from stored measurements (``seq``: the region's last row,
    those included)."""

    region_id: str
    time_s: float
    cost: float
    seq: int
    late: bool = False
    after: float | None = None
    catch_up: list[RegionCost] = field(default_factory=list)

    def note(self) -> str:
        return (
            f"region {self.region_id!r}: the instant t_k = {self.time_s:g} s was closed "
            "already; measured with its C(k), which this tick does not move"
        )


def measured_in(
    regions: RoadRegions,
    process: LaneChangeProcess,
    record: TickRecord,
    states: Mapping[str, VehicleState],
) -> Measured:
    """What the tick measured of the agents eq. 1 averages, by the region each agent's
    state is in at t_k (a vehicle that crossed into another region moves that one's C)."""
    if record.assessment is None:
        return {}  # ended: nothing measured at this tick
    found: Measured = {}
    for agent, m in process.compliance.averaged().items():
        found.setdefault(regions.at(states.get(agent)), {})[agent] = m
    return found


def closed(
    opening: Opening,
    seq: int,
    measured: Sequence[tuple[str, Mapping[str, float]]],
    alpha: float,
    q_star: float,
    closer: str,
) -> RegionCost:
    """The row of the instant ``opening`` is at, closed from what every maneuver measured
    there (``(maneuver id, {agent: M})``)."""
    cost, _ = step(opening.cost, [m for _, m in measured], alpha, q_star)
    movers = [Mover(a, source, m) for a, (source, m) in merged(measured).items()]
    return RegionCost(opening.region_id, seq, opening.time_s, opening.cost, cost, movers, closer)


@dataclass(frozen=True)
class Closing:
    """A wall instant's close: C(k+1) of each region closed (or found closed: ``late``),
    the rows appended and the part the instant's save carries them in."""

    after: dict[str, float]
    late: list[str]
    rows: list[RegionCost]
    part: Part[None]


class RegionalCosts:
    """The regions' C(k) as the maneuvers' ticks read and move it."""

    def __init__(self, registry: Registry, initial_cost: Any) -> None:
        self.registry = registry
        self._initial = initial_cost
        """(config) -> (C(0), alpha, Q*) of a maneuver's parameters."""
        self.held: dict[str, RegionCost] = {}
        """Each region's last row as this process appended it in a wall instant: the next
        instant starts from it without a read (a row appended by anyone else in between
        takes its key, so the save is refused and the ticks decided again from a read)."""

    def open(
        self,
        region_ids: Sequence[str],
        time_s: float,
        config: Mapping[str, Any],
        closer: str,
        held: bool = False,
    ) -> dict[str, Opening]:
        """Each listed region at t_k, in one read, with the stepped instants before t_k
        not closed yet closed on the way (``Opening.catch_up``); ``held``: a region this
        process closed last is taken as it left it."""
        found: dict[str, Opening] = {}
        for region_id in dict.fromkeys(region_ids) if held else ():
            row = self.held.get(region_id)
            if row is not None and row.time_s < time_s:
                found[region_id] = Opening(region_id, time_s, row.cost_after, row.seq)
        unread = [r for r in region_ids if r not in found]
        standings = self.registry.regions.standings(unread, time_s)
        for r, standing in standings.items():
            found[r] = self._opening(standing, time_s, config, closer)
        return found

    def saved(self, closing: Closing, stored: bool) -> None:
        """After a wall instant's save: its rows held (``stored``), or the regions read
        afresh next time."""
        for row in closing.rows:
            if stored:
                self.held[row.region_id] = row
            else:
                self.held.pop(row.region_id, None)

    def _opening(
        self, standing: Standing, time_s: float, config: Mapping[str, Any], closer: str
    ) -> Opening:
        initial, alpha, q_star = self._initial(config)
        before = standing.before
        cost = initial if before is None else before.cost_after
        seq = 0 if before is None else before.seq
        if standing.late:
            after = None if standing.at is None else standing.at.cost_after
            return Opening(standing.region_id, time_s, cost, seq, late=True, after=after)
        instants: dict[float, list[Measure]] = {}
        for measure in standing.pending:
            instants.setdefault(measure.time_s, []).append(measure)
        catch_up = []
        for instant_s, measures in instants.items():
            at = Opening(standing.region_id, instant_s, cost, seq)
            seq += 1
            row = closed(
                at, seq, [(m.maneuver_id, m.measured) for m in measures], alpha, q_star, closer
            )
            catch_up.append(row)
            cost = row.cost_after
        return Opening(standing.region_id, time_s, cost, seq, catch_up=catch_up)

    def stepped(
        self, maneuver_id: str, opening: Opening, measured: Measured, time_s: float
    ) -> Part[None]:
        """A stepped tick's part: the instants it closed on the way and what it measured
        (nothing when its instant is closed already)."""
        if opening.late:
            return self.registry.regions.appending([], [])
        measures = [Measure(r, time_s, maneuver_id, m) for r, m in measured.items() if m]
        return self.registry.regions.appending(opening.catch_up, measures)

    def close(
        self,
        ticks: Sequence[tuple[ManeuverRecord, Measured]],
        openings: dict[str, Opening],
        time_s: float,
    ) -> Closing:
        """A wall instant's close: each region measured in at t_k moved once by every
        maneuver of the batch (``openings``: the regions read at the instant's open; one
        only reached by a vehicle that crossed into it is read now)."""
        touched = list(dict.fromkeys(r for _, measured in ticks for r in measured))
        unread = [r for r in touched if r not in openings]
        if unread and ticks:
            config, closer = ticks[0][0].config, ticks[0][0].maneuver_id
            openings = {**openings, **self.open(unread, time_s, config, closer)}
        after: dict[str, float] = {}
        late: list[str] = []
        rows: list[RegionCost] = []
        for region_id, opening in openings.items():
            if opening.late:
                late.append(region_id)
                if opening.after is not None:
                    after[region_id] = opening.after
                continue
            first = next(
                (m for m, measured in ticks if region_id in measured or m.region_id == region_id),
                None,
            )
            if first is None:
                continue
            _, alpha, q_star = self._initial(first.config)
            here = [(m.maneuver_id, measured.get(region_id, {})) for m, measured in ticks]
            row = closed(opening, opening.seq + 1, here, alpha, q_star, first.maneuver_id)
            rows += [*opening.catch_up, row]
            after[region_id] = row.cost_after
        return Closing(after, late, rows, self.registry.regions.appending(rows, []))


def with_region_cost(record: TickRecord, cost: float | None, notes: Sequence[str]) -> TickRecord:
    """The record with its region's C(k+1) as the cost after its tick (eq. 1 over the
    region) and the notes added."""
    if cost is not None and record.assessment is not None:
        record = replace(record, assessment=replace(record.assessment, global_cost=cost))
    if notes:
        record = replace(record, notes=[*record.notes, *notes])
    return record
