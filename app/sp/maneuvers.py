"""A CAV's lane change through the service, tick by tick (Steps 1-5), and each tick's
assessment of the human drivers in the ledger.

Every tick restores the lane-changing process from its stored snapshot and stores the new
one, so any SP process, or one restarted mid-maneuver, continues the same maneuver. A tick
and its assessment are one unit of work (``registry``'s save carries the ledger's part):
they commit together or not at all, so a tick stored is assessed, and a replay of t_k
returns what is stored.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from app.agreed_clock import AgreedClock, wall_start
from app.errors import Conflict, Forbidden
from app.limits import PerVehicle
from app.settings import Settings
from app.sp.admission import Admission
from app.sp.documents import json_text
from app.sp.learning import Learning
from app.sp.measure import Measurement, Measurer
from app.sp.observers import VerdictBook
from app.sp.parameters import ManeuverSetup, Parameters
from app.sp.reform import Change, infos_of, reform
from app.sp.regional import Measured, Opening, RegionalCosts, measured_in, reads_region
from app.sp.trips import Carried, by_period, periods_of
from app.sp.wall import MAX_TICK_ATTEMPTS, Instant, Lost, Scheduled, WallTicks
from ledger.errors import (
    AlreadyExists,
    ConflictingUpdate,
    InvalidInput,
    NotFound,
)
from ledger.schemas import AssessmentRow
from ledger.service import Ledger
from planner.maneuver import LaneChangeProcess
from planner.measurement import tick_index
from planner.record import Phase, TickRecord
from planner.snapshot import restore, snapshot, vehicles_of
from planner.traffic_params import PlannerMode
from planner.vehicles import VehicleKind
from registry import Around, ManeuverRecord, Near, Part, Registry, StoredTick, TickSave, Verdicts
from wire.clock import ClockMode

log = logging.getLogger("app")

MAX_HELD = 100_000
"""Wall maneuvers a process holds as it stored them last, at most."""


@dataclass(frozen=True)
class Planned:
    """A tick decided and not yet saved: the maneuver as read, the process ticked, its
    record, t_k, how S(t) changed, the observers' verdicts."""

    maneuver: ManeuverRecord
    process: LaneChangeProcess
    record: TickRecord
    time_s: float
    change: Change
    verdicts: dict[str, Verdicts]
    measured: Measured = field(default_factory=dict)
    """What the tick measured of the agents eq. 1 averages, by region (``app.sp.regional``)."""
    region: Opening | None = None
    """The maneuver's region as the tick found it (None: it keeps a C of its own)."""


class Listener(Protocol):
    """Told of every stored tick and every maneuver that ends early (the push)."""

    def ticked(self, maneuver: ManeuverRecord, record: TickRecord, started: float) -> None: ...

    def ended(self, maneuver: ManeuverRecord, reason: str) -> None: ...


@dataclass(frozen=True)
class Runtime:
    """What the maneuvers' flows take from the service's runtime (the defaults: one
    process on its own clock that has heard nobody and tells nobody)."""

    heard: Mapping[str, float] = field(default_factory=dict)
    """The latest report time of each vehicle as received (``app.reports``), stored or
    refused for overload: a vehicle heard is not lost, only predicted."""
    listened: Callable[[], float] = lambda: math.inf
    """The road time up to which this process has been reading its streams: a silence
    while its event loop stalled is the SP's, not the vehicles'."""
    agreed: AgreedClock | None = None
    """The clock the replicas agree on (``app.agreed_clock``): t_0 is on it (default: this
    process's own)."""
    listeners: Sequence[Listener] = ()
    """Told of every stored tick and every maneuver that ends early (the push, the relay)."""


class Maneuvers:
    def __init__(
        self,
        ledger: Ledger,
        registry: Registry,
        parameters: Parameters,
        settings: Settings,
        clock: Callable[[], float] = time.time,
        runtime: Runtime | None = None,
    ) -> None:
        runtime = runtime or Runtime()
        self.ledger, self.registry, self.parameters = ledger, registry, parameters
        self.settings, self.clock = settings, clock
        self.measurer = Measurer(registry, settings)
        self.verdicts = VerdictBook(registry)
        self.admission = Admission(ledger, registry, parameters, settings, self.measurer, clock)
        self.learning = Learning(registry, parameters)
        self.regional = RegionalCosts(registry, self._region_parameters)
        self.requests = PerVehicle(
            settings.vehicle_requests_per_s,
            2 * settings.vehicle_requests_per_s,
            "lane-change and tick requests",
        )
        self.listeners: list[Listener] = list(runtime.listeners)
        self.wall = WallTicks(self)
        self.heard, self.listened = runtime.heard, runtime.listened
        self.agreed = runtime.agreed or AgreedClock(clock)
        self.held: dict[str, ManeuverRecord] = {}
        """Each wall maneuver as this process stored it last: its next tick starts from it
        (a write by anyone else in between changed its version, so the save is refused and
        the tick decided again from a fresh read)."""

    # -- Step 1 --------------------------------------------------------------------------

    def request(
        self,
        cav_id: str,
        maneuver_id: str,
        obstacle_id: str,
        period_id: str | None,
        continue_from_period: str | None = None,
        clock: str | None = None,
        driver_trips: bool = False,
    ) -> ManeuverRecord:
        """C asks; S(t_0) is taken from the latest reports. A ``wall`` maneuver starts on
        the road's Delta grid (every wall maneuver ticks at the same instants) and only
        when C's clock is the road's. Its drivers are assessed in ``period_id``, or each in
        its own trip (``driver_trips``; ``app.sp.trips``)."""
        if driver_trips and period_id is not None:
            raise InvalidInput("drivers are assessed in one period or each in its own trip")
        self._check_request(cav_id, maneuver_id, obstacle_id)
        period = None if period_id is None else self.admission.open_period(period_id, cav_id)
        _, config = self.parameters.current()
        setup = self.parameters.setup(config)
        mode = ClockMode(clock or self.settings.default_clock)
        start_s, participants = self.admission.participants(cav_id, obstacle_id, config)
        own_period = self.admission.bound(period_id, cav_id)
        if driver_trips or (period is not None and not own_period):
            self.admission.corroborate(cav_id, start_s, setup)
        if mode is ClockMode.WALL:
            start_s = self._wall_start(start_s, setup.sampling_period_s)
        trips, unmeasured = self.admission.where_assessed(
            maneuver_id, cav_id, participants, period, driver_trips
        )
        if cav_id in unmeasured:  # a human C is measured and tolled like any driver
            raise Conflict(f"{cav_id!r} has no toll where this maneuver assesses it")
        exempt = self.learning.exempt(config, participants)  # stubborn, tolls waived
        unmeasured = set(unmeasured) | exempt
        trips = None if trips is None else {v: p for v, p in trips.items() if v not in exempt}
        at_t0 = self._measure(participants, start_s, setup)
        speeds = {v: m.speed_mps for v, m in at_t0.states.items()}
        infos = [
            replace(info, measured=False)
            if info.vehicle_id in unmeasured and info.kind is VehicleKind.HDV
            else info
            for info in infos_of(self.registry, participants, speeds)
        ]  # a driver is measured in one maneuver at a time, and only where it has a toll
        process = LaneChangeProcess(
            setup.params, cav_id, obstacle_id, infos, start_s, setup.planner, setup.lateral
        )
        self._carry_over(process, period_id, continue_from_period, trips)
        region_cost = reads_region(mode.value, driver_trips, own_period)
        region_id = self._region(process, setup, config, at_t0, maneuver_id, region_cost)
        created = self.registry.maneuvers.create(
            maneuver_id,
            cav_id,
            obstacle_id,
            period_id,
            participants,
            snapshot(process),
            config,
            mode.value,
            trips,
            region_id,
            region_cost,
        )
        if mode is ClockMode.WALL:  # Step 2 at t_0: the references go out with the answer
            try:
                self.tick_on_clock(maneuver_id, start_s, time.perf_counter())
            except Exception as exc:
                self._fail_request(created, exc)
                raise
            return self.registry.maneuvers.get(maneuver_id)
        return created

    def _region(
        self,
        process: LaneChangeProcess,
        setup: ManeuverSetup,
        config: dict[str, Any],
        at_t0: Measurement,
        maneuver_id: str,
        region_cost: bool,
    ) -> str:
        """The region C is in at t_0; with ``region_cost``, C at t_0 is that region's."""
        region_id = setup.regions.at(at_t0.states.get(process.cav_id))
        if region_cost:
            opened = self.regional.open([region_id], process.start_s, config, maneuver_id)
            process.compliance.impose_global_cost(opened[region_id].cost)
        return region_id

    def _check_request(self, cav_id: str, maneuver_id: str, obstacle_id: str) -> None:
        """That C asks for itself (a CAV; in the traffic mode a human driver too, through
        its own app), within its rate and its number of maneuvers under way, behind a slow
        vehicle, for a maneuver id not taken."""
        self.requests.check(cav_id)
        cav = self.registry.vehicles.get(cav_id)
        if cav.station_type == "HDV":
            self._check_human_c(cav_id, maneuver_id)
        elif cav.station_type != "CAV":
            raise Forbidden(
                f"a station of type {cav.station_type} cannot request a cooperative lane "
                "change (a CAV may, and in the traffic mode a human driver for itself)"
            )
        active = self.registry.maneuvers.active_count(cav_id)
        if active >= self.settings.max_active_maneuvers_per_cav:
            raise Conflict(
                f"{cav_id!r} has {active} maneuver(s) under way "
                f"(at most {self.settings.max_active_maneuvers_per_cav})"
            )
        obstacle = self.registry.vehicles.get(obstacle_id)
        if obstacle.station_type != "obstacle":
            raise Conflict(f"{obstacle_id!r} is not a slow vehicle (station type obstacle)")
        if self.registry.maneuvers.find(maneuver_id) is not None:
            raise AlreadyExists(f"maneuver {maneuver_id!r} exists already")

    def _check_human_c(self, driver_id: str, maneuver_id: str) -> None:
        """A human driver is C only in the traffic mode (the paper's C is a CAV), and only
        while no other maneuver measures it (it is measured in one at a time)."""
        _, config = self.parameters.current()
        if self.parameters.setup(config).params.planner.mode is not PlannerMode.TRAFFIC:
            raise Forbidden(
                "a human driver can request a cooperative lane change only in the "
                "planner's traffic mode (in the paper's, C is a CAV)"
            )
        busy = self.registry.maneuvers.elsewhere([driver_id], maneuver_id)
        if busy:
            raise Conflict(f"{driver_id!r} takes part in maneuver {busy[driver_id]!r}")

    def _fail_request(self, created: ManeuverRecord, exc: Exception) -> None:
        """A wall maneuver whose t_0 tick failed in its request ends at once: its CAV is
        told the request failed, and nobody may be advised or charged by it later."""
        try:
            current = self.registry.maneuvers.get(created.maneuver_id)
            if current.next_k == 0:  # (ticked meanwhile by a clock: it runs)
                self.end(current, f"the request failed at t_0: {type(exc).__name__}")
        except Exception:  # noqa: BLE001 - the request's own error is the one to report
            log.warning(
                "ending maneuver %s after its failed request failed too",
                created.maneuver_id,
                exc_info=True,
            )

    def _carry_over(
        self,
        process: LaneChangeProcess,
        period_id: str | None,
        continue_from: str | None,
        trips: dict[str, str] | None = None,
    ) -> None:
        """A period is a trip: a maneuver in a period that assessed others before starts
        from the feedback loop's state there (C of the period's latest tick, each driver's
        latest c_i and M-bar_i, whatever maneuver they were in); with its drivers each in
        its own trip, each driver's c_i and M-bar_i from its trip (C is the region's:
        ``request``); ``continue_from`` names another period to start from instead."""
        if continue_from is None and trips is not None:
            carried = Carried(self.ledger, trips)
            state = process.compliance.state
            process.compliance.seed(
                state.global_cost, carried.individual_cost, carried.compliance_avg
            )
            return
        source = continue_from if continue_from is not None else period_id
        if source is None:
            return
        try:
            previous = self.ledger.controller_state(source)
        except NotFound:
            if continue_from is not None:
                raise
            return  # the period's first maneuver starts from the scenario's C and c_i
        process.compliance.seed(
            previous.global_cost, previous.individual_cost, previous.compliance_avg
        )

    def _wall_start(self, reported_s: float, delta_s: float) -> float:
        """t_0 of a wall maneuver (``app.agreed_clock.wall_start``)."""
        return wall_start(self.agreed, reported_s, delta_s, self.settings.wall_clock_skew_max_s)

    # -- Steps 3-5 -----------------------------------------------------------------------

    def tick(self, cav_id: str, maneuver_id: str, time_s: float) -> TickRecord:
        """Steps 3-5 at t_k, on the participants' reports nearest t_k. Idempotent per t_k.
        A stepped maneuver's CAV asks; a wall maneuver is ticked by the SP only."""
        self.requests.check(cav_id)
        started = time.perf_counter()
        for _ in range(MAX_TICK_ATTEMPTS):
            maneuver = self.registry.maneuvers.get(maneuver_id)
            if maneuver.cav_id != cav_id:
                raise Forbidden("only the maneuver's CAV drives its ticks")
            if maneuver.clock == ClockMode.WALL.value:
                raise Conflict(
                    "the SP ticks this maneuver on its own clock (wall): read the pushed "
                    "advice, or long-poll it"
                )
            done = self.replayed(maneuver, time_s)
            if done is not None:
                return done
            try:
                return self._advance(maneuver, time_s, started)
            except ConflictingUpdate:
                continue  # another process ticked meanwhile: replay what it stored
        raise Conflict(f"maneuver {maneuver_id!r} is being ticked elsewhere: try again")

    def tick_on_clock(self, maneuver_id: str, time_s: float, started: float) -> TickRecord | Lost:
        """The SP's own tick of a wall maneuver at t_k: the instant's batch of one
        (``app.sp.wall``)."""
        return self.wall.tick(maneuver_id, time_s, started)

    def instant(self, time_s: float, maneuver_ids: Sequence[str], started: float) -> Instant:
        """The wall ticks due at t_k, read (``app.sp.wall.Instant``: plan each, then close)."""
        return self.wall.open(time_s, maneuver_ids, started)

    def scheduled(self) -> list[Scheduled]:
        """The wall maneuvers under way, with t_0, Delta and the k of their next tick."""
        return self.wall.scheduled()

    def near(self, maneuver: ManeuverRecord, time_s: float) -> Near:
        """What the tick at t_k reads, in one read: the latest reports of the participants
        and of every vehicle in range of C and U, their history and the observations."""
        setup = self.parameters.setup(maneuver.config)
        window = self.measurer.window_s(setup.sampling_period_s)
        return Near(
            maneuver.cav_id,
            maneuver.obstacle_id,
            setup.sensor_rear_m,
            setup.sensor_front_m,
            maneuver.participants,
            time_s - window,
            time_s + window,
        )

    def replayed(self, maneuver: ManeuverRecord, time_s: float) -> TickRecord | None:
        """The stored tick at ``time_s`` when it exists (assessed with it); None when
        ``time_s`` is the next tick to decide."""
        setup = self.parameters.setup(maneuver.config)
        start = float(maneuver.snapshot["start_s"])
        k = tick_index(start, setup.sampling_period_s, time_s)
        if k is None:
            raise InvalidInput(f"t_k must be t_0 + k Delta = {start} + k {setup.sampling_period_s}")
        if k < maneuver.next_k:
            stored = self.registry.maneuvers.tick(maneuver.maneuver_id, k)
            if stored is None:
                raise Conflict(f"tick {k} is not recorded")
            return TickRecord.from_dict(stored.record)
        if k > maneuver.next_k:
            raise Conflict(f"the next tick is k = {maneuver.next_k}, not {k}")
        if maneuver.phase in (Phase.COMPLETED, Phase.FAILED):
            raise Conflict(f"the maneuver has ended ({maneuver.phase})")
        return None

    def _advance(self, maneuver: ManeuverRecord, time_s: float, started: float) -> TickRecord:
        """A stepped tick: planned (with its region's C(k), the instants before closed on
        the way), saved with its assessment and what it measured there, told."""
        region, closing = None, None
        if maneuver.region_cost:
            region = self.regional.open(
                [maneuver.region_id], time_s, maneuver.config, maneuver.maneuver_id
            )[maneuver.region_id]
        planned = self.plan_tick(maneuver, time_s, region=region)
        if region is not None:
            closing = self.regional.stepped(maneuver.maneuver_id, region, planned.measured, time_s)
        saved = self.registry.maneuvers.save_ticks([self.tick_save(planned)], closing)[0]
        if isinstance(saved, Exception):
            raise saved
        return self.after_save(planned, saved, started)

    def plan_tick(
        self,
        maneuver: ManeuverRecord,
        time_s: float,
        wait: bool = True,
        read: Around | None = None,
        region: Opening | None = None,
    ) -> Planned:
        """Steps 3-5 at t_k decided from the maneuver as read and the tick's reads
        (``read``; a stepped tick reads them here): S(t) re-formed, the states measured,
        the process ticked with its region's C(k) (``region``; None: its own C). Nothing
        is written."""
        setup = self.parameters.setup(maneuver.config)
        read = read or self.registry.reports.around_many([self.near(maneuver, time_s)])[0]
        change = reform(self.registry, self.ledger, maneuver, time_s, setup, read.latest)
        change = self.learning.exempt_joined(maneuver.config, change)
        humans = [v for v in self.humans(maneuver) if v in change.participants] + [
            i.vehicle_id for i in change.joined if i.kind is VehicleKind.HDV and i.measured
        ]
        measured = self.measurer.measure(
            change.participants,
            humans,
            time_s,
            setup.sampling_period_s,
            setup.params.planner.limits,
            wait=wait,
            read=read,
            heard=self.heard,
        )
        states = measured.states
        infos = None
        if vehicles_of(maneuver.snapshot) is None:  # a maneuver stored before they were kept
            infos = infos_of(
                self.registry, maneuver.participants, {v: s.speed_mps for v, s in states.items()}
            )
        process = restore(maneuver.snapshot, setup.params, infos, setup.planner, setup.lateral)
        process.learned = self.learning.for_planning(maneuver.config, change.participants)
        for vid in change.left:
            process.release(vid)
        carried = Carried(self.ledger, change.trips) if change.trips else None
        for info in change.joined:
            process.admit(info, carried.of(info.vehicle_id) if carried else None)
        if region is not None:
            process.compliance.impose_global_cost(region.cost)
        record = process.tick(
            time_s, states, measured.sources, measured.allowances, measured.alternatives
        )
        notes = [
            *change.notes,
            *measured.notes,
            *([region.note()] if region and region.late else []),
        ]
        if notes or region is not None:
            record = replace(
                record,
                notes=[*record.notes, *notes],
                region_id=None if region is None else region.region_id,
            )
        by_region = measured_in(setup.regions, process, record, states)
        return Planned(
            maneuver, process, record, time_s, change, measured.verdicts, by_region, region
        )

    def after_save(self, planned: Planned, saved: ManeuverRecord, started: float) -> TickRecord:
        """What follows a tick's save: the maneuver kept as saved (a wall one's next tick
        starts from it), the observers' verdicts, the listeners told (the push), and at
        the end the drivers' responses learned."""
        record = planned.record
        if saved.clock == ClockMode.WALL.value and not record.phase.ended:
            if len(self.held) >= MAX_HELD:
                self.held.clear()  # only a shortcut: the next tick reads the maneuver
            self.held[saved.maneuver_id] = saved
        self.verdicts.add(planned.verdicts)
        for listener in self.listeners:
            listener.ticked(saved, record, started)
        if record.phase.ended:
            self.learning.learn_safely(saved)
        return record

    def tick_save(self, planned: Planned) -> TickSave:
        """The tick's save with the process's new snapshot, and its assessment as the part
        it carries (``_assessment``): one unit of work."""
        maneuver, record, change = planned.maneuver, planned.record, planned.change
        stored = StoredTick(
            maneuver.maneuver_id,
            record.k,
            planned.time_s,
            record.phase.value,
            record.lateral_go,
            json_text(record),
        )
        state = snapshot(planned.process)
        return TickSave(
            maneuver,
            state,
            stored,
            change.participants,
            change.trips if maneuver.trips is not None else None,
            snapshot_json=json_text(state),
            carrying=lambda as_saved: self._assessment(as_saved, record),
        )

    def _region_parameters(self, config: dict[str, Any]) -> tuple[float, float, float]:
        """C(0), alpha and Q* of eq. 1 with these overrides (a region's first C, its step)."""
        compliance = self.parameters.setup(config).params.compliance
        return compliance.global_cost_initial, compliance.alpha, compliance.q_star

    def _measure(
        self, participants: Sequence[str], time_s: float, setup: ManeuverSetup
    ) -> Measurement:
        """The participants' states at t_0 (their speeds fix the desired speeds not
        registered)."""
        return self.measurer.measure(
            participants,
            [],
            time_s,
            setup.sampling_period_s,
            setup.params.planner.limits,
            wait=False,
        )

    # -- ending early ----------------------------------------------------------------------

    def end_idle(self, timeout_s: float) -> list[str]:
        """End the maneuvers nobody ticked for ``timeout_s`` of server time (abandoned);
        their periods are free again when nothing was assessed in them."""
        before_us = int((self.clock() - timeout_s) * 1_000_000)
        ended = []
        for maneuver in self.registry.maneuvers.idle(before_us):
            try:
                self.end(maneuver, f"abandoned: not ticked for {timeout_s:g} s")
            except ConflictingUpdate:
                continue  # ticked meanwhile: not idle after all
            ended.append(maneuver.maneuver_id)
        return ended

    def abort(self, maneuver_id: str) -> ManeuverRecord:
        """The operator ends a maneuver (C keeps its lane)."""
        maneuver = self.registry.maneuvers.get(maneuver_id)
        if maneuver.phase in (Phase.COMPLETED, Phase.FAILED):
            raise Conflict(f"the maneuver has ended ({maneuver.phase})")
        return self.end(maneuver, "aborted by the operator")

    def end(self, maneuver: ManeuverRecord, reason: str) -> ManeuverRecord:
        """End the maneuver early (its period goes on: the trip's other maneuvers use
        it)."""
        ended = self.registry.maneuvers.end(maneuver, reason)
        for listener in self.listeners:
            listener.ended(ended, reason)
        self.learning.learn_safely(ended)
        return ended

    # -- the ledger ----------------------------------------------------------------------

    def humans(self, maneuver: ManeuverRecord) -> list[str]:
        """The maneuver's human drivers."""
        stored = vehicles_of(maneuver.snapshot)
        if stored is not None:  # a human driver planned around without a toll is not one
            kinds = {info.vehicle_id: info.kind.value for info in stored if info.measured}
        else:
            vehicles = self.registry.vehicles.many(maneuver.participants)
            kinds = {v: r.station_type for v, r in vehicles.items()}
        return [v for v in maneuver.participants if kinds.get(v) == VehicleKind.HDV.value]

    def _assessment(self, maneuver: ManeuverRecord, record: TickRecord) -> Part[Any] | None:
        """The tick's assessment of every human driver in the period it is assessed in, as
        the part of the ledger the tick's save carries (None: nothing to assess); the
        record is the one saved, so the two commit together (a period settled meanwhile
        takes none)."""
        if record.assessment is None:
            return None
        humans = self.humans(maneuver)
        periods = periods_of(maneuver, humans)
        agents = record.assessment.agents
        rows = [
            AssessmentRow(
                v,
                agents[v].individual_cost,
                agents[v].compliance,
                agents[v].compliance_avg,
                agents[v].compliance_probability,
                agents[v].error,
            )
            for v in humans
            if v in agents  # the human drivers measured at this tick (S(t_k))
        ]
        groups = by_period(rows, periods)
        if not groups:
            return None
        return self.ledger.assessing(
            record.k,
            record.assessment.global_cost,
            dict(sorted(groups.items())),
            maneuver_id=maneuver.maneuver_id,
        )
