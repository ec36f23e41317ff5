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

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import httpx

from planner.compliance import ControllerMode
from planner.record import TickRecord
from sim.closed_loop import build_world, max_ticks
from sim.results import RunResult
from sim.scenario import Scenario
from sim.world import KinematicWorld
from sim_client.sdk import AuditorClient, Conflict, OperatorClient, SPError, VehicleClient
from sim_client.sdk.vehicle import state_report


@dataclass
class Service:
    """A service to play against: the operator's and the auditor's clients, and one
    ``httpx.Client`` (one connection pool) that every vehicle's client shares."""

    base_url: str
    operator: OperatorClient
    auditor: AuditorClient
    http: httpx.Client
    owns_http: bool = True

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
        shared = http or httpx.Client(base_url=base_url, timeout=timeout_s)
        return cls(
            base_url,
            OperatorClient(base_url, operator_token, http=shared),
            AuditorClient(base_url, auditor_token, http=shared),
            shared,
            owns_http=http is None,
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
    try:
        records = _maneuver(fleet, world, scenario, run_id, period, continue_from_period, progress)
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
    return RunResult(scenario, mode, records, trace, ledger_verified=verified, tokens=tokens)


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
) -> list[TickRecord]:
    """Report at t_0, ask for the lane change, drive the ticks."""
    _report_all(fleet, world)
    fleet.vehicles[scenario.merging.id].request_lane_change(
        run_id, scenario.obstacle.id, period_id, continue_from_period
    )
    return _drive(fleet, world, scenario, run_id, progress)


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
) -> list[TickRecord]:
    """C asks for each t_k, the world answers the records, until the maneuver ends."""
    cav, delta = fleet.vehicles[scenario.merging.id], scenario.maneuver.sampling_period_s
    records: list[TickRecord] = []
    for k in range(max_ticks(scenario)):
        record = cav.tick(run_id, world.time_s).record
        records.append(record)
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
