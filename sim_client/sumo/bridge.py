"""One co-simulation run: SUMO stepped at Delta, its vehicles played against the SP.

Every step: SUMO moves the traffic; vehicles that left are forgotten (a human driver's
trip settled); vehicles that entered are registered (a human driver's wallet topped up
and its trip opened with its toll) and open their streams; every vehicle reports its
state; each maneuver under way is ticked by its CAV (stepped clock: the bridge asks for
t_k, so SUMO may run faster or slower than real time); a CAV in the slow lane with a
slow vehicle close ahead asks for a lane change, each human driver assessed in its own
trip; the references are answered (CAVs follow them, human drivers answer with eq. 19
and their own compliance probability) and driven through TraCI; C changes lanes on
``lateral_go``. Vehicles that are not under a reference keep SUMO's own models (Krauss,
LC2013). At the end every trip still open is closed and the ledger verified.

Without a service (mode ``lc2013``) the same traffic runs on SUMO's models alone.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from planner.compliance import ControllerMode
from planner.merging import PlannerMode
from planner.record import TickRecord
from planner.vehicles import (
    LateralTrajectory,
    LongitudinalTrajectory,
    Trajectory,
    VehicleState,
    cruise,
)
from sim.drivers import (
    DriverModel,
    DriverPolicy,
    FollowReference,
    FollowReferenceSafely,
    HumanResponse,
)
from sim.scenario import Scenario
from sim.solvers import human_solver
from sim_client.runner import Service
from sim_client.sdk import (
    AsyncRelayClient,
    Conflict,
    RateLimited,
    SPError,
    Unavailable,
    signed,
)
from sim_client.sdk.stream import AsyncVehicleStream
from sim_client.sdk.vehicle import state_report
from sim_client.sumo.drivers import Population
from sim_client.sumo.maneuvers import Maneuver, Maneuvers, Outcome
from sim_client.sumo.metrics import RunLog
from sim_client.sumo.network import LANE_END_ID, SLOW_LANE, VehicleSpec
from sim_client.sumo.roadside import Roadside, Sighting, Unit
from sim_client.sumo.scenario import CoScenario, SpeedMode
from sim_client.sumo.traffic import (
    LANE_CHANGE_MODE_DEFAULT,
    LANE_CHANGE_MODE_TRACI_ONLY,
    SPEED_MODE_NO_CHECKS,
    Observed,
    Traffic,
)
from wire.schemas import ReportCreate

LEADER_LOOKAHEAD_M = 200.0
"""How far ahead a vehicle under a reference looks for the vehicle it keeps d(v) to
(``keep_distance``): beyond a 6-s horizon at the speed limit."""
LEADER_ACCEL_HOLD_S = 3.0
"""How long that vehicle is taken to keep its acceleration (``keep_distance``)."""


@dataclass
class Tracked:
    """A vehicle on the road, as the bridge plays it."""

    spec: VehicleSpec
    sp_id: str
    policy: DriverPolicy | None
    length_m: float = 5.0
    credential: str = ""
    report_key: str = ""
    """The key of the MAC on its reports when a relay carries them (``wire.signing``)."""
    stream: AsyncVehicleStream | None = None
    seen: Observed | None = None
    maneuver: str | None = None
    """The maneuver it takes part in (at most one at a time)."""
    retry_at_s: float = 0.0
    """A CAV asks again no sooner than this."""
    released: bool = False
    """A CAV handed to LC2013 at the lane end."""
    waiting: str = ""
    """Why a CAV in the slow lane did not ask at its last step (``anatomy.Waiting``)."""
    virtual: bool = False
    """Not in SUMO: the end of the slow lane as a standing obstacle (``lane_end``)."""


@dataclass
class Clock:
    """Where the run's time goes (seconds of wall time), for the bench."""

    sumo_s: float = 0.0
    traci_s: float = 0.0
    reports_s: float = 0.0
    ticks_s: float = 0.0
    requests_s: float = 0.0
    drivers_s: float = 0.0
    tick_ms: list[float] = field(default_factory=list)


class Bridge:
    """Plays one run; ``service`` None is SUMO alone (LC2013, no SP)."""

    def __init__(
        self,
        co: CoScenario,
        ccc: Scenario,
        traffic: Traffic,
        specs: list[VehicleSpec],
        service: Service | None,
        controller_mode: ControllerMode = ControllerMode.BOTH,
        planner_mode: PlannerMode = PlannerMode.PAPER,
        tag: str = "r",
        offset_s: float = 0.0,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        self.co, self.ccc, self.traffic, self.service = co, ccc, traffic, service
        self.specs = {s.id: s for s in specs}
        self.controller_mode, self.planner_mode = controller_mode, planner_mode
        self.tag, self.offset_s, self.progress = tag, offset_s, progress
        self.vehicles: dict[str, Tracked] = {}
        self.loop = _event_loop()
        self.clock = Clock()
        self.log = RunLog()
        self.solver = human_solver(ccc.planner_params())
        self.maneuvers = Maneuvers(self) if service is not None else None
        self._relay_client: AsyncRelayClient | None = None
        self.roadside: Roadside | None = None
        self._roadside_streams: dict[str, AsyncVehicleStream] = {}
        self.now_s = 0.0
        demand = co.demand
        self.population = Population(demand) if demand and demand.drivers else None
        """The people who drive the human vehicles, when they come back (None: each human
        vehicle its own driver)."""
        self._driver_ids: dict[str, str] = {}
        """Each human vehicle's driver on the SP, by SUMO id (kept after it left)."""
        self._driven: dict[str, str] = {}
        """The vehicle each driver drives (or drove last), by the driver's SP id."""

    # -- the run -----------------------------------------------------------------------

    def run(self, command: list[str]) -> RunLog:
        self.traffic.start(command)
        started = time.perf_counter()
        try:
            if self.service is not None:
                config: dict[str, object] = {"controller_mode": self.controller_mode.value}
                if self.planner_mode is not PlannerMode.PAPER:
                    config["maneuver"] = {"planner_mode": self.planner_mode.value}
                self.service.operator.set_config(config)
                if self.co.bridge.lane_end_obstacle:
                    self._add_lane_end()
            steps = round(self.co.sumo.duration_s / self.co.sumo.step_s)
            for _ in range(steps):
                self._step()
        finally:
            try:
                if self.maneuvers is not None:
                    self.maneuvers.close_all()
            finally:
                self.traffic.close()
                self._close_streams()
                self.loop.close()
        self.log.wall_s = time.perf_counter() - started
        self.log.sim_s = self.now_s
        if self.service is not None:
            self.log.ledger_verified = self.service.auditor.verify().clean
        return self.log

    def _step(self) -> None:
        t = time.perf_counter()
        self.now_s = round(self.traffic.step(), 6)
        self.clock.sumo_s += time.perf_counter() - t
        t = time.perf_counter()
        left = self.traffic.arrived() + self.traffic.teleported()
        self._forget(left)
        if self.maneuvers is not None:
            self.maneuvers.left(left, self.now_s)
        self._entered(self.traffic.departed())
        for collider, victim in self.traffic.collisions():
            self.log.collision(self.now_s, collider, victim)
        for vid, tracked in self.vehicles.items():
            if not tracked.virtual:
                tracked.seen = self.traffic.observe(vid)
        self.clock.traci_s += time.perf_counter() - t
        if self.maneuvers is not None:
            self._report_all()
            self.maneuvers.tick_all(self.sp_time(self.now_s))
            self.maneuvers.start_requests(self.now_s)
        t = time.perf_counter()
        self._drive()
        self.clock.traci_s += time.perf_counter() - t
        self.log.sample(self.now_s, self.vehicles, self.co.road)  # (not the virtual lane end)
        if self.progress is not None:
            self.progress(self.now_s)

    def sp_time(self, road_s: float) -> float:
        """The time the SP is told: the run's clock moved past any earlier run's."""
        return round(road_s + self.offset_s, 6)

    def sp_id(self, vehicle_id: str) -> str:
        """The vehicle's id on the SP: its driver's, when the drivers come back."""
        return self._driver_ids.get(vehicle_id) or f"{self.tag}.{vehicle_id}"

    def sumo_id(self, sp_id: str) -> str:
        """The SUMO vehicle an SP id names (a driver's: the vehicle it drives, or drove
        last, in this run)."""
        return self._driven.get(sp_id) or sp_id[len(self.tag) + 1 :]

    # -- vehicles entering and leaving ---------------------------------------------------

    def _entered(self, departed: list[str]) -> None:
        fresh: list[Tracked] = []
        for vid in departed:
            spec = self.specs[vid]
            if self.population is not None and spec.kind == "HDV":
                driver = self.population.take(vid)
                spec = self.specs[vid] = driver.drives(spec)
                self._driver_ids[vid], self._driven[driver.id] = driver.id, vid
            kind = self.co.types.truck if spec.kind == "obstacle" else self.co.types.car
            tracked = Tracked(spec, self.sp_id(vid), self._policy(spec), kind.length_m)
            self.vehicles[vid] = tracked
            self._hand_to_sumo_or_bridge(tracked)
            if self.maneuvers is not None:
                fresh.append(tracked)
        if fresh:
            self._register(fresh)

    def _register(self, fresh: list[Tracked]) -> None:
        t = time.perf_counter()
        assert self.maneuvers is not None
        credentials = self.maneuvers.register(fresh)
        self.loop.run_until_complete(self._open_streams(fresh, credentials))
        self.clock.requests_s += time.perf_counter() - t

    def _add_lane_end(self) -> None:
        """The end of the slow lane as a standing obstacle: registered, reporting at the
        lane drop at speed 0 every step; SUMO has no vehicle there (its lane simply ends)."""
        drop = self.co.road.lane_drop_m
        assert drop is not None
        spec = VehicleSpec(LANE_END_ID, "obstacle", 0.0, SLOW_LANE, drop, 0.0, 0.0, placed=True)
        x = drop - self.co.road.origin_m
        tracked = Tracked(spec, self.sp_id(LANE_END_ID), None, 0.0, virtual=True)
        tracked.seen = Observed(x, 0.0, 0.0, 0.0, 0.0, SLOW_LANE, False, False)
        self.specs[LANE_END_ID] = spec
        self.vehicles[LANE_END_ID] = tracked
        self._register([tracked])

    def lane_end(self, cav: Tracked, within_m: float | None = None) -> Tracked | None:
        """The lane end as U for ``cav``, when it is within ``within_m`` (default
        ``lane_end_request_m``) and nothing lies between them (``None`` otherwise)."""
        end, s = self.vehicles.get(LANE_END_ID), cav.seen
        if end is None or end.seen is None or s is None:
            return None
        ahead = end.seen.x_m - s.x_m
        if not 0 < ahead <= (within_m or self.co.bridge.lane_end_request_m):
            return None
        if not self.co.bridge.lane_end_behind_leader and self.traffic.leader(cav.spec.id, ahead):
            return None
        return end

    def _policy(self, spec: VehicleSpec) -> DriverPolicy | None:
        if spec.kind == "CAV":
            if self.co.bridge.keep_distance:
                return FollowReferenceSafely(self.solver)
            return FollowReference()
        if spec.kind == "HDV":
            c = self.ccc.compliance
            w_c, w_i = spec.response_weights or (c.w_c, c.w_i)
            return HumanResponse(DriverModel(spec.proclivity, c.w_q, w_c, w_i), self.solver)
        return None

    def _hand_to_sumo_or_bridge(self, tracked: Tracked) -> None:
        """CAVs change lanes only when the SP says so (with an SP); an obstacle of a
        hand-placed scenario keeps its speed, as the bundled simulator's U does."""
        vid, spec = tracked.spec.id, tracked.spec
        if spec.kind == "CAV" and self.service is not None:
            self.traffic.lane_change_mode(vid, LANE_CHANGE_MODE_TRACI_ONLY)
        if spec.kind == "obstacle" and spec.placed:
            self.traffic.lane_change_mode(vid, 0)
            if self.co.bridge.speed_mode is SpeedMode.EXACT:
                self.traffic.speed_mode(vid, SPEED_MODE_NO_CHECKS)
            self.traffic.set_speed(vid, spec.depart_speed_mps)

    async def _open_streams(self, fresh: list[Tracked], credentials: dict[str, str]) -> None:
        assert self.service is not None
        base = self.service.base_url
        if self.co.bridge.transport == "relay":  # the CAVs' streams carry their ticks
            fresh = [t for t in fresh if t.spec.kind == "CAV"]
        streams = [AsyncVehicleStream(base, t.sp_id, credentials[t.sp_id]) for t in fresh]
        await asyncio.gather(*(s.open() for s in streams))
        for tracked, stream in zip(fresh, streams, strict=True):
            tracked.stream = stream

    def open_stream(self, tracked: Tracked) -> None:
        """A stream of its own for a vehicle that reports through the relay and now ticks a
        maneuver (a human driver asking as C)."""
        assert self.service is not None
        stream = AsyncVehicleStream(self.service.base_url, tracked.sp_id, tracked.credential)
        self.loop.run_until_complete(stream.open())
        tracked.stream = stream

    def _forget(self, left: list[str]) -> None:
        gone = [self.vehicles.pop(vid) for vid in left if vid in self.vehicles]
        if self.population is not None:
            for vid in left:
                self.population.leave(vid)
        self.log.left(self.now_s, [t.spec for t in gone])
        streams = [t.stream for t in gone if t.stream is not None]
        if streams:
            self.loop.run_until_complete(_close(streams))

    def _close_streams(self) -> None:
        streams = [t.stream for t in self.vehicles.values() if t.stream is not None]
        streams += list(self._roadside_streams.values())
        if streams and not self.loop.is_closed():
            self.loop.run_until_complete(_close(streams))
        if self._relay_client is not None and not self.loop.is_closed():
            self.loop.run_until_complete(self._relay_client.aclose())

    # -- reports -------------------------------------------------------------------------

    def _report_all(self) -> None:
        t = time.perf_counter()
        self.loop.run_until_complete(self._reports(self.sp_time(self.now_s)))
        self.clock.reports_s += time.perf_counter() - t

    def _reporting(self, time_s: float) -> list[tuple[Tracked, ReportCreate]]:
        """Who reports this step (registered and seen), and what."""
        out = []
        near = self._near_cavs() if self.co.bridge.reports == "near_cavs" else None
        for tracked in self.vehicles.values():
            s = tracked.seen
            if not tracked.credential or s is None:
                continue
            far = near is not None and not near(s.x_m)
            if far and tracked.maneuver is None and not tracked.virtual:  # lane end: always
                continue
            report = state_report(time_s, s.x_m, s.y_m, s.heading_rad, s.speed_mps, s.accel_mps2)
            out.append((tracked, report))
        return out

    async def _roadside_reports(self, time_s: float) -> list[tuple[Unit, ReportCreate]]:
        """What the roadside units see of the vehicles that may ask for a lane change (in
        the slow lane, in no maneuver: the CAVs, and the human drivers the SP advises): the
        SP corroborates a requesting C's position by it."""
        if self.roadside is None:
            assert self.service is not None
            self.roadside = Roadside(self.service, self.co.road, self.tag)
            if self.co.bridge.transport != "relay":
                streams = self.roadside.streams()
                await asyncio.gather(*(s.open() for s in streams))
                self._roadside_streams = {s.station_id: s for s in streams}
        cavs = [
            Sighting(t.sp_id, t.seen.x_m, t.seen.y_m, t.seen.speed_mps)
            for t in self.vehicles.values()
            if t.seen is not None
            and t.seen.lane == SLOW_LANE
            and t.maneuver is None
            and t.credential
            and (t.spec.kind == "CAV" or self._advised(t))
        ]
        return self.roadside.reports(time_s, cavs)

    def _advised(self, tracked: Tracked) -> bool:
        """A human driver that may ask for its lane change (``advise_humans``): within
        ``human_request_m`` of the lane end."""
        rules = self.co.bridge
        return (
            tracked.spec.kind == "HDV"
            and rules.advise_humans
            and self.lane_end(tracked, rules.human_request_m) is not None
        )

    async def _reports(self, time_s: float) -> None:
        reporting = self._reporting(time_s)
        roadside = await self._roadside_reports(time_s)
        if self.co.bridge.transport == "relay":
            await self._relay(reporting, roadside)
            return
        sends = [t.stream.report(r) for t, r in reporting if t.stream is not None]
        sends += [self._roadside_streams[u.station_id].report(r) for u, r in roadside]
        for answer in await asyncio.gather(*sends, return_exceptions=True):
            if isinstance(answer, SPError):
                self.log.reports_refused += 1  # slow_down, 429: dropped, counted
            elif isinstance(answer, BaseException):
                raise answer
            else:
                self.log.reports += 1

    async def _relay(
        self,
        reporting: list[tuple[Tracked, ReportCreate]],
        roadside: list[tuple[Unit, ReportCreate]],
    ) -> None:
        """Every report of the step in one request (a roadside unit's batch, its own
        reports with them): refused ones (and all, when the service is overloaded) are
        dropped and counted."""
        if not reporting and not roadside:
            return
        if self._relay_client is None:
            assert self.roadside is not None
            self._relay_client = self.roadside.relay()
        items = [signed(t.sp_id, t.report_key, r) for t, r in reporting]
        items += [signed(u.station_id, u.report_key, r) for u, r in roadside]
        try:
            ack = await self._relay_client.report(items)
        except (Unavailable, RateLimited):  # slow_down's twins (503, 429): the batch dropped
            self.log.reports_refused += len(items)
            return
        self.log.reports += ack.stored + ack.ignored
        self.log.reports_refused += len(ack.refused)

    def _near_cavs(self) -> Callable[[float], bool]:
        """Whether a position lies within reach of a CAV that may ask for a lane change."""
        b, m = self.co.bridge, self.ccc.maneuver
        behind, ahead = m.sensor_rear_m + b.period_margin_m, b.request_gap_m + m.sensor_front_m
        xs = np.array(
            [
                t.seen.x_m
                for t in self.vehicles.values()
                if t.spec.kind == "CAV" and t.seen is not None and t.seen.lane == SLOW_LANE
            ]
        )
        low, high = xs - behind, xs + ahead + b.period_margin_m
        return lambda x: bool(np.any((low <= x) & (x <= high)))

    # -- driving -------------------------------------------------------------------------

    def respond(
        self, maneuver: Maneuver, record: TickRecord, seen: dict[str, tuple[float, int, float]]
    ) -> None:
        """Every participant's answer to fresh references at t_k (the plan it drives
        until the next ones)."""
        t = time.perf_counter()
        references = {sp: r.trajectory() for sp, r in record.references.items()}
        lateral = None if record.lateral is None else record.lateral.trajectory()
        for vid in maneuver.participants:
            tracked = self.vehicles.get(vid)
            if (
                tracked is None
                or tracked.policy is None
                or tracked.seen is None
                or tracked.maneuver != maneuver.id  # it follows another maneuver
            ):
                continue
            reference = references.get(tracked.sp_id)
            if reference is None:
                continue
            s = tracked.seen
            state = VehicleState(s.x_m, s.y_m, s.heading_rad, s.speed_mps)
            predecessor = maneuver.predecessor(vid, references, lateral, seen, record.time_s)
            if self.co.bridge.keep_distance:
                predecessor = self._nearer_leader(vid, predecessor, record.time_s)
            response = tracked.policy.respond(
                tracked.sp_id,
                state,
                tracked.spec.desired_speed_mps,
                reference,
                record.costs_in_force,
                predecessor,
            )
            maneuver.plans[vid] = response.plan
            if response.probability is not None:
                self.log.probability(tracked.spec, response.probability)
        self.clock.drivers_s += time.perf_counter() - t

    def _nearer_leader(
        self, vehicle_id: str, predecessor: Trajectory | None, time_s: float
    ) -> Trajectory | None:
        """The vehicle SUMO has ahead of ``vehicle_id`` in its lane, as it goes (its
        acceleration held for at most ``LEADER_ACCEL_HOLD_S``, within [0, its desired
        speed], then its speed), when it is nearer than ``predecessor`` (C's lateral move
        stays the predecessor). The SP's d(v) is between the front bumpers of cars: a
        longer leader stands back by the difference."""
        if isinstance(predecessor, LateralTrajectory):
            return predecessor
        found = self.traffic.leader(vehicle_id, LEADER_LOOKAHEAD_M)
        leader = None if found is None else self.vehicles.get(found[0])
        if leader is None or leader.seen is None:
            return predecessor
        x = leader.seen.x_m - (leader.length_m - self.co.types.car.length_m)
        if predecessor is not None and predecessor.at(time_s)[0] <= x:
            return predecessor
        top = leader.spec.desired_speed_mps or self.co.road.speed_limit_mps
        return _going_on(time_s, x, leader.seen.speed_mps, leader.seen.accel_mps2, top)

    def take(self, vehicle_id: str) -> None:
        """A vehicle under a reference: its speed is the bridge's."""
        if self.co.bridge.speed_mode is SpeedMode.EXACT:
            self.traffic.speed_mode(vehicle_id, SPEED_MODE_NO_CHECKS)

    def release(self, vehicle_id: str, maneuver_id: str) -> None:
        """Back to SUMO's car-following, when it follows that maneuver (a placed obstacle
        keeps its own speed)."""
        tracked = self.vehicles.get(vehicle_id)
        if tracked is None or tracked.maneuver != maneuver_id:
            return
        tracked.maneuver = None
        if tracked.spec.kind != "obstacle":
            self.traffic.release_speed(vehicle_id)

    def change_lane(self, vehicle_id: str) -> None:
        self.traffic.change_to_fast_lane(vehicle_id, self.co.sumo.duration_s)

    def _drive(self) -> None:
        """Speeds over [t, t + Delta): the plans of the maneuvers under way; a CAV left
        in the slow lane near its end is handed to LC2013, and a human driver there gives
        up the advice (LC2013 takes it in)."""
        step = self.co.sumo.step_s
        if self.maneuvers is not None:
            for maneuver in self.maneuvers.active.values():
                for vid, speed in maneuver.speeds(self.sp_time(self.now_s + step)).items():
                    if vid in self.vehicles:
                        self.traffic.set_speed(vid, speed)
        drop = self.co.road.lane_drop_m
        if drop is None or self.service is None:
            return
        near_end = drop - self.co.road.origin_m - self.co.bridge.lane_end_release_m
        for vid, tracked in list(self.vehicles.items()):
            s = tracked.seen
            if s is None or tracked.released or s.lane != SLOW_LANE or s.x_m <= near_end:
                continue
            if tracked.spec.kind == "CAV" and tracked.maneuver is None:
                tracked.released = True
                self.traffic.lane_change_mode(vid, LANE_CHANGE_MODE_DEFAULT)
                self.log.outcome(Outcome.RELEASED_AT_LANE_END, vid, self.now_s)
                self.log.anatomy.released(vid, self.now_s, tracked.waiting)
            elif tracked.spec.kind == "HDV" and self.maneuvers is not None:
                tracked.released = True  # the advised driver gives up and forces its way in
                self.maneuvers.give_up(vid)


def _going_on(time_s: float, x_m: float, v_mps: float, a_mps2: float, top_mps: float) -> Trajectory:
    """A vehicle keeping its acceleration until it stands, reaches ``top_mps`` or
    ``LEADER_ACCEL_HOLD_S`` has passed, then its speed."""
    if a_mps2 > 0:
        hold = (top_mps - v_mps) / a_mps2
    elif a_mps2 < 0:
        hold = v_mps / -a_mps2
    else:
        hold = 0.0
    hold = min(hold, LEADER_ACCEL_HOLD_S)
    if hold <= 1e-6:
        return cruise(time_s, x_m, v_mps)
    return LongitudinalTrajectory(time_s, hold, x_m, v_mps, np.array([a_mps2]))


def _event_loop() -> asyncio.AbstractEventLoop:
    """uvloop where it is installed (a runtime dependency off Windows): the streams' many
    small messages cost less of the loop."""
    try:
        import uvloop
    except ImportError:
        return asyncio.new_event_loop()
    return uvloop.new_event_loop()


async def _close(streams: list[AsyncVehicleStream]) -> None:
    await asyncio.gather(*(s.aclose() for s in streams), return_exceptions=True)


__all__ = ["Bridge", "Clock", "Conflict", "Tracked"]
