"""Play a scenario's vehicles against a Social Planner service.

The vehicles are the in-process run's (``sim.closed_loop.build_world``): CAVs follow
their references, human drivers answer with the paper's HDV model (eq. 19) using their
own compliance probability, computed from the costs the SP publishes. Every vehicle
reports with its own credential; C drives the ticks. The result is the in-process run's
type (``sim.results.RunResult``) with the ledger's verdict and each driver's tokens.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from planner.compliance import ControllerMode
from planner.record import TickRecord
from sim.closed_loop import build_world, max_ticks
from sim.results import RunResult
from sim.scenario import Scenario
from sim.world import KinematicWorld
from sim_client.client import ServiceError, SPClient


@dataclass
class Fleet:
    """The credentials of a scenario's vehicles on one service, kept across runs, and the
    simulated clock (each run starts after the last one ended, since the service ignores
    reports older than what it has)."""

    tokens: dict[str, str] = field(default_factory=dict)
    priors: dict[str, tuple[float, float]] = field(default_factory=dict)
    """What the SP was told of each vehicle: (q_i, desired speed)."""
    clock_s: float = 0.0
    runs: int = 0


def play(
    client: SPClient,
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
    _register(client, scenario, fleet)
    for v in scenario.fast_lane:
        if v.kind == "HDV" and top_up_tokens > 0:
            client.top_up(v.id, top_up_tokens, f"{run_id}-topup-{v.id}")
    humans = [v.id for v in scenario.fast_lane if v.kind == "HDV"]
    client.set_config({**(config or {}), "controller_mode": mode.value})
    committed = {h: client.wallet(h)["available_tokens"] for h in humans}
    if humans:
        client.open_period(run_id, {h: toll_tokens for h in humans}, scenario.merging.id)
    start_s = fleet.clock_s
    world = build_world(scenario, start_s)
    _report_all(client, fleet, world)
    cav = scenario.merging.id
    client.request_lane_change(
        fleet.tokens[cav],
        run_id,
        scenario.obstacle.id,
        run_id if humans else None,
        continue_from_period,
    )
    records = _drive(client, fleet, world, scenario, run_id, progress)
    tokens: dict[str, dict[str, int]] = {}
    if humans:
        client.close_period(run_id)
        for h in humans:
            forfeited = committed[h] - client.wallet(h)["available_tokens"]
            tokens[h] = {
                "committed": toll_tokens,
                "forfeited": forfeited,
                "refunded": toll_tokens - forfeited,
            }
    verified = bool(client.verify()["clean"])
    fleet.clock_s = world.time_s + 5.0
    fleet.runs += 1
    trace = world.trace.shifted(-start_s)
    return RunResult(scenario, mode, records, trace, ledger_verified=verified, tokens=tokens)


def _register(client: SPClient, scenario: Scenario, fleet: Fleet) -> None:
    """Every vehicle of the scenario known to the service with its credential in the fleet,
    and the SP told of each driver's q_i and desired speed."""
    for v in scenario.vehicles:
        if v.id not in fleet.tokens:
            try:
                fleet.tokens[v.id] = client.register(v.id, v.kind, v.proclivity, v.desired)
                fleet.priors[v.id] = (v.proclivity, v.desired)
            except ServiceError as exc:
                if exc.status != 409:
                    raise
                fleet.tokens[v.id] = client.rotate(v.id)  # registered by an earlier run
        if fleet.priors.get(v.id) != (v.proclivity, v.desired):
            client.update_vehicle(v.id, v.proclivity, v.desired)
            fleet.priors[v.id] = (v.proclivity, v.desired)


def _drive(
    client: SPClient,
    fleet: Fleet,
    world: KinematicWorld,
    scenario: Scenario,
    run_id: str,
    progress: Callable[[int], None] | None,
) -> list[TickRecord]:
    """C asks for each t_k, the world answers the records, until the maneuver ends."""
    cav, delta = scenario.merging.id, scenario.maneuver.sampling_period_s
    records: list[TickRecord] = []
    for k in range(max_ticks(scenario)):
        answer = client.tick(fleet.tokens[cav], run_id, world.time_s)
        record = TickRecord.from_dict(answer["record"])
        records.append(record)
        if progress is not None:
            progress(k)
        if record.phase.ended:
            break
        world.advance(record, delta)
        _report_all(client, fleet, world)
    return records


def _report_all(client: SPClient, fleet: Fleet, world: KinematicWorld) -> None:
    for vid, s in world.states().items():
        client.report(
            vid, fleet.tokens[vid], world.time_s, s.x_m, s.y_m, s.heading_rad, s.speed_mps
        )
