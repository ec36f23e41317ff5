"""Play a scenario's vehicles against a Social Planner service, with the client SDK.

The vehicles are the in-process run's (``sim.closed_loop.build_world``): CAVs follow
their references, human drivers answer with the paper's HDV model (eq. 19) using their
own compliance probability, computed from the costs the SP publishes. Every vehicle
reports with its own credential (``VehicleClient``); C drives the ticks. The result is the
in-process run's type (``sim.results.RunResult``) with the ledger's verdict and each
driver's tokens. A run that stops early (Ctrl-C, an error) closes its period, so no toll
stays committed: what was charged so far is posted, the rest refunded.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import httpx

from planner.compliance import ControllerMode
from planner.record import TickRecord
from sim.closed_loop import build_world, max_ticks, run_closed_loop
from sim.results import RunResult
from sim.scenario import Scenario
from sim.world import KinematicWorld
from sim_client.sdk import (
    AuditorClient,
    Conflict,
    OperatorClient,
    ServiceUnreachable,
    SlowDown,
    SPError,
    VehicleClient,
)
from sim_client.sdk.core import LIMITS
from sim_client.sdk.stream import VehicleStream
from sim_client.sdk.vehicle import state_report
from wire.clock import ClockMode, road_time_s
from wire.schemas import PushedAdvice, PushedEnded, PushedTick


@dataclass
class Service:
    """A service to play against: the operator's and the auditor's clients, and one
    ``httpx.Client`` (one connection pool) that every vehicle's client shares."""

    base_url: str
    operator: OperatorClient
    auditor: AuditorClient
    http: httpx.Client
    owns_http: bool = True
    operator_token: str = field(default="", repr=False)
    """For a relay of many vehicles' reports (``sim_client.sdk.relay``)."""

    @classmethod
    def connect(
        cls,
        base_url: str,
        operator_token: str,
        auditor_token: str,
        http: httpx.Client | None = None,
        timeout_s: float = 30.0,
    ) -> Service:
        """``http`` may be an in-process client (``fastapi.testclient.TestClient``)."""
        shared = http or httpx.Client(base_url=base_url, timeout=timeout_s, limits=LIMITS)
        return cls(
            base_url,
            OperatorClient(base_url, operator_token, http=shared),
            AuditorClient(base_url, auditor_token, http=shared),
            shared,
            owns_http=http is None,
            operator_token=operator_token,
        )

    def vehicle(self, station_id: str, credential: str) -> VehicleClient:
        return VehicleClient(self.base_url, station_id, credential, http=self.http)

    def close(self) -> None:
        if self.owns_http:
            self.http.close()

    def __enter__(self) -> Service:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


@dataclass
class Fleet:
    """The vehicles of a scenario on one service (their clients, with credentials), kept
    across runs, and the simulated clock (each run starts after the last one ended, since
    the service ignores reports older than what it has)."""

    vehicles: dict[str, VehicleClient] = field(default_factory=dict)
    priors: dict[str, tuple[float, float]] = field(default_factory=dict)
    """What the SP was told of each vehicle: (q_i, desired speed)."""
    clock_s: float = 0.0
    runs: int = 0


def play(
    service: Service,
    scenario: Scenario,
    mode: ControllerMode,
    run_id: str,
    fleet: Fleet | None = None,
    toll_tokens: int = 20,
    top_up_tokens: int = 100,
    continue_from_period: str | None = None,
    progress: Callable[[int], None] | None = None,
    config: dict[str, Any] | None = None,
) -> RunResult:
    """One lane change through the service, in a period of its own (``run_id``)."""
    fleet = fleet if fleet is not None else Fleet()
    operator = service.operator
    _register(service, scenario, fleet)
    humans = [v.id for v in scenario.fast_lane if v.kind == "HDV"]
    for h in humans:
        if top_up_tokens > 0:
            operator.top_up(h, top_up_tokens, f"{run_id}-topup-{h}")
    operator.set_config({**(config or {}), "controller_mode": mode.value})
    committed = {h: service.auditor.wallet(h).available_tokens for h in humans}
    start_s = fleet.clock_s
    world = build_world(scenario, start_s)
    period = run_id if humans else None
    if period is not None:
        operator.open_period(period, {h: toll_tokens for h in humans}, scenario.merging.id)
    members: list[list[str]] = []
    try:
        records = _maneuver(
            fleet,
            world,
            scenario,
            run_id,
            period,
            continue_from_period,
            progress,
            lambda: members.append(service.auditor.maneuver(run_id).participants),
        )
    except BaseException:
        if period is not None:
            _close_after_interruption(service, period)
        raise
    tokens: dict[str, dict[str, int]] = {}
    if period is not None:
        operator.close_period(period)
        for h in humans:
            forfeited = committed[h] - service.auditor.wallet(h).available_tokens
            tokens[h] = {
                "committed": toll_tokens,
                "forfeited": forfeited,
                "refunded": toll_tokens - forfeited,
            }
    verified = service.auditor.verify().clean
    fleet.clock_s = world.time_s + 5.0
    fleet.runs += 1
    trace = world.trace.shifted(-start_s)
    return RunResult(
        scenario,
        mode,
        records,
        trace,
        ledger_verified=verified,
        tokens=tokens,
        participants=members,
    )


def _close_after_interruption(service: Service, period_id: str) -> None:
    """Settle the period of a run that stopped early: the charges of the ticks played are
    posted, the rest of every toll goes back. Should the service be gone too, the period
    expires by the ledger's timeout and every toll goes back in full."""
    try:
        service.operator.close_period(period_id)
    except SPError:
        pass


def _maneuver(
    fleet: Fleet,
    world: KinematicWorld,
    scenario: Scenario,
    run_id: str,
    period_id: str | None,
    continue_from_period: str | None,
    progress: Callable[[int], None] | None,
    ticked: Callable[[], None],
) -> list[TickRecord]:
    """Report at t_0, ask for the lane change, drive the ticks (``ticked`` after each)."""
    _report_all(fleet, world)
    fleet.vehicles[scenario.merging.id].request_lane_change(
        run_id, scenario.obstacle.id, period_id, continue_from_period
    )
    return _drive(fleet, world, scenario, run_id, progress, ticked)


def _register(service: Service, scenario: Scenario, fleet: Fleet) -> None:
    """Every vehicle of the scenario known to the service with its client in the fleet,
    and the SP told of each driver's q_i and desired speed."""
    operator = service.operator
    for v in scenario.vehicles:
        if v.id not in fleet.vehicles:
            try:
                issued = operator.register(v.id, v.kind, v.proclivity, v.desired)
                fleet.priors[v.id] = (v.proclivity, v.desired)
            except Conflict:
                issued = operator.rotate_credential(v.id)  # registered by an earlier run
            fleet.vehicles[v.id] = service.vehicle(v.id, issued.credential)
        if fleet.priors.get(v.id) != (v.proclivity, v.desired):
            operator.update_vehicle(v.id, v.proclivity, v.desired)
            fleet.priors[v.id] = (v.proclivity, v.desired)


def _drive(
    fleet: Fleet,
    world: KinematicWorld,
    scenario: Scenario,
    run_id: str,
    progress: Callable[[int], None] | None,
    ticked: Callable[[], None],
) -> list[TickRecord]:
    """C asks for each t_k, the world answers the records, until the maneuver ends."""
    cav, delta = fleet.vehicles[scenario.merging.id], scenario.maneuver.sampling_period_s
    records: list[TickRecord] = []
    for k in range(max_ticks(scenario)):
        record = cav.tick(run_id, world.time_s).record
        records.append(record)
        ticked()
        if progress is not None:
            progress(k)
        if record.phase.ended:
            break
        world.advance(record, delta)
        _report_all(fleet, world)
    return records


REPORTERS = 16
"""Vehicles reporting at once: as on a road, their reports reach the service together,
and it writes them in one batch (a sequential loop would cost a commit each)."""


def _report_all(fleet: Fleet, world: KinematicWorld) -> None:
    reports = {
        vid: state_report(
            world.time_s, s.x_m, s.y_m, s.heading_rad, s.speed_mps, world.acceleration_mps2(vid)
        )
        for vid, s in world.states().items()
    }
    with ThreadPoolExecutor(max_workers=min(REPORTERS, len(reports))) as pool:
        acks = pool.map(lambda vid: fleet.vehicles[vid].report(reports[vid]), reports)
        for _ in acks:  # every report acknowledged (or its error raised) before the tick
            pass


@dataclass
class WallStats:
    """What a wall-clock run saw of the SP's pushes."""

    pushes: dict[str, int] = field(default_factory=dict)
    """Pushed advice received, per vehicle."""
    late_ticks: int = 0
    """Periods at whose end C had not yet been pushed that period's tick (the vehicles
    kept following their last references)."""
    ended_reason: str | None = None
    arrival_ms: list[float] = field(default_factory=list)
    """For each tick C received: from t_k to its arrival, in ms."""
    dropped_reports: int = 0
    """Reports the service answered ``slow_down`` (dropped; the SP predicted those
    vehicles at that tick)."""


def play_wall(
    service: Service,
    scenario: Scenario,
    mode: ControllerMode,
    run_id: str,
    fleet: Fleet | None = None,
    toll_tokens: int = 20,
    top_up_tokens: int = 100,
    progress: Callable[[int], None] | None = None,
    config: dict[str, Any] | None = None,
    stats: WallStats | None = None,
) -> RunResult:
    """One lane change on the SP's own clock: the vehicles are paced in real time on the
    road's clock (``wire.clock``), report over their streams at every t_k, and act on
    the references the SP pushes (C's stream carries each tick's whole record); nobody
    asks for a tick."""
    fleet = fleet if fleet is not None else Fleet()
    stats = stats if stats is not None else WallStats()
    operator = service.operator
    _register(service, scenario, fleet)
    humans = [v.id for v in scenario.fast_lane if v.kind == "HDV"]
    for h in humans:
        if top_up_tokens > 0:
            operator.top_up(h, top_up_tokens, f"{run_id}-topup-{h}")
    operator.set_config({**(config or {}), "controller_mode": mode.value})
    committed = {h: service.auditor.wallet(h).available_tokens for h in humans}
    _warm_up(scenario)
    delta = scenario.maneuver.sampling_period_s
    start_s = (math.floor(road_time_s() / delta) + 2) * delta  # a grid instant ahead
    world = build_world(scenario, start_s)
    period = run_id if humans else None
    if period is not None:
        operator.open_period(period, {h: toll_tokens for h in humans}, scenario.merging.id)
    streams = {
        vid: VehicleStream(service.base_url, vid, client.credential).open()
        for vid, client in fleet.vehicles.items()
        if vid in {v.id for v in scenario.vehicles}
    }
    try:
        records = _wall_maneuver(streams, fleet, world, scenario, run_id, period, progress, stats)
    except BaseException:
        if period is not None:
            _close_after_interruption(service, period)
        raise
    finally:
        for vid, stream in streams.items():
            stats.pushes[vid] = stats.pushes.get(vid, 0) + sum(
                1 for p in stream.pushes if isinstance(p, PushedAdvice)
            )
            stream.close()
    tokens: dict[str, dict[str, int]] = {}
    if period is not None:
        operator.close_period(period)
        for h in humans:
            forfeited = committed[h] - service.auditor.wallet(h).available_tokens
            tokens[h] = {
                "committed": toll_tokens,
                "forfeited": forfeited,
                "refunded": toll_tokens - forfeited,
            }
    verified = service.auditor.verify().clean
    fleet.runs += 1
    trace = world.trace.shifted(-start_s)
    return RunResult(scenario, mode, records, trace, ledger_verified=verified, tokens=tokens)


_warm: set[str] = set()


def _warm_up(scenario: Scenario) -> None:
    """Compile the world's solvers (the human drivers answer by eq. 19) before the vehicles
    are paced in real time: a first call that compiles would make them late."""
    if scenario.maneuver.solver.value in _warm:
        return
    run_closed_loop(scenario)
    _warm.add(scenario.maneuver.solver.value)


FIRST_TICK_WAIT_S = 1.0
"""How long C waits for the first pushed tick after its request was answered."""
REPORT_SLACK_S = 0.03
"""How long after t_(k+1) the vehicles wait for tick k before they report t_(k+1) on
their last references: less than the SP's report grace (50 ms by default), so that a
tick pushed a little late still shapes the next reports."""


def _sleep_until(road_s: float) -> None:
    left = road_s - road_time_s()
    if left > 0:
        time.sleep(left)


def _wall_maneuver(
    streams: dict[str, VehicleStream],
    fleet: Fleet,
    world: KinematicWorld,
    scenario: Scenario,
    run_id: str,
    period_id: str | None,
    progress: Callable[[int], None] | None,
    stats: WallStats,
) -> list[TickRecord]:
    delta = scenario.maneuver.sampling_period_s
    cav = scenario.merging.id
    _sleep_until(world.time_s)
    _report_over(streams, world, stats)
    fleet.vehicles[cav].request_lane_change(
        run_id, scenario.obstacle.id, period_id, clock=ClockMode.WALL
    )
    records: list[TickRecord] = []
    last: TickRecord | None = None
    for k in range(max_ticks(scenario)):
        # tick 0 is pushed as the request is answered; tick k at t_k plus the SP's grace
        until = world.time_s + delta + REPORT_SLACK_S
        if k == 0:
            until = max(until, road_time_s() + FIRST_TICK_WAIT_S)
        record = _pushed_tick(streams[cav], run_id, k, until, stats)
        if isinstance(record, str):
            stats.ended_reason = record
            break
        if record is None or record.k < k:
            stats.late_ticks += 1  # the vehicles follow the newest references they have
            if record is None or (last is not None and record.k <= last.k):
                if last is None:
                    raise ServiceUnreachable(f"{run_id}: the SP pushed no tick at t_0")
                record = last
        if last is None or record.k > last.k:
            records.append(record)
            if progress is not None:
                progress(record.k)
            if record.phase.ended:
                break
        last = record
        world.advance(record, delta)
        _sleep_until(world.time_s)
        _report_over(streams, world, stats)
    return records


def _pushed_tick(
    stream: VehicleStream, maneuver_id: str, k: int, until_s: float, stats: WallStats
) -> TickRecord | str | None:
    """Tick k of the maneuver as pushed to C, waiting until ``until_s`` on the road's clock;
    when it has not come by then, the newest earlier tick that came meanwhile (or None);
    the reason when the maneuver ended early."""
    newest: TickRecord | None = None
    while True:
        left = until_s - road_time_s()
        pushed = stream.pushed(timeout_s=max(0.0, left)) if left > 0 else None
        if pushed is None:
            return newest
        if isinstance(pushed, PushedAdvice):
            stats.pushes[stream.station_id] = stats.pushes.get(stream.station_id, 0) + 1
        if isinstance(pushed, PushedEnded) and pushed.maneuver_id == maneuver_id:
            return pushed.reason
        if isinstance(pushed, PushedTick) and pushed.maneuver_id == maneuver_id:
            if pushed.k >= k:
                stats.arrival_ms.append(1000 * (road_time_s() - pushed.time_s))
                return pushed.record
            if newest is None or pushed.k > newest.k:
                newest = pushed.record


def _report_over(
    streams: dict[str, VehicleStream], world: KinematicWorld, stats: WallStats
) -> None:
    """Every vehicle reports its state at the world's time over its own stream; a report
    the overloaded service drops (``slow_down``) is counted, and the vehicle goes on (a
    vehicle on a road does not wait for its next report)."""
    reports = {
        vid: state_report(
            world.time_s, s.x_m, s.y_m, s.heading_rad, s.speed_mps, world.acceleration_mps2(vid)
        )
        for vid, s in world.states().items()
    }

    def send(vid: str) -> bool:
        try:
            streams[vid].report(reports[vid])
        except SlowDown:
            streams[vid].not_before = 0.0  # the next report is due at the next t_k anyway
            return False
        return True

    with ThreadPoolExecutor(max_workers=min(REPORTERS, len(reports))) as pool:
        stats.dropped_reports += sum(1 for stored in pool.map(send, reports) if not stored)
