"""Play a scenario's vehicles against a Social Planner service.

Each simulated vehicle integrates its own dynamics (planner.world): CAVs follow their
references, human drivers answer with the paper's HDV model (eq. 19) using their own
compliance probability, computed from the costs the SP publishes. Every vehicle reports
with its own credential; C drives the ticks. The result offers the same views as an
in-process run (summary, series, trace), plus the ledger's verdict and each driver's tokens.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np

from planner.compliance import ControllerMode
from planner.maneuver import Phase, TickReport
from planner.merging import PlannerParams, build_solvers
from planner.ocp import FixedHorizonSolver, LateralTrajectory
from planner.scenario import Scenario
from planner.snapshot import trajectory_from_dict
from planner.vehicles import VehicleKind
from planner.world import KinematicWorld, SimVehicle, Trace
from sim_client.client import ServiceError, SPClient

MAX_TICKS = 1000


def report_from_record(record: dict[str, Any]) -> TickReport:
    """The part of a tick the vehicles act on, rebuilt from the service's JSON."""
    lateral = record["lateral"]
    return TickReport(
        k=record["k"],
        time_s=record["time_s"],
        phase=Phase(record["phase"]),
        pair=None,
        numbering={},
        compliance=None,
        costs_in_force=(
            record["costs_in_force"]["global_cost"],
            dict(record["costs_in_force"]["local_cost"]),
        ),
        references={v: trajectory_from_dict(t) for v, t in record["references"].items()},
        lateral=None
        if lateral is None
        else LateralTrajectory(
            lateral["start_s"],
            lateral["step_s"],
            lateral["speed_mps"],
            np.asarray(lateral["states"], dtype=float),
            np.asarray(lateral["steer_rad"], dtype=float),
        ),
        fresh_references=record["fresh_references"],
    )


def make_world(
    scenario: Scenario, human_ocp: FixedHorizonSolver, start_s: float = 0.0
) -> KinematicWorld:
    c = scenario.compliance
    vehicles = [
        SimVehicle(
            v.id,
            VehicleKind(v.kind),
            v.state(),
            v.desired,
            v.driver_model(c),
        )
        for v in scenario.vehicles
    ]
    return KinematicWorld(
        vehicles, human_ocp, scenario.merging.id, scenario.road.lane_width_m, start_s
    )


@dataclass
class SimResult:
    """A run through the service."""

    scenario: Scenario
    mode: ControllerMode
    records: list[dict[str, Any]]
    trace: Trace
    ledger_verified: bool
    tokens: dict[str, dict[str, int]] = field(default_factory=dict)
    start_s: float = 0.0
    """t_0 on the simulation's clock; the trace and the series count from t_0."""

    @property
    def last(self) -> dict[str, Any]:
        return self.records[-1]

    @property
    def feasible(self) -> bool:
        return self.last["phase"] == Phase.COMPLETED.value

    @property
    def numbering(self) -> dict[str, int]:
        """The paper's numbering: the fast lane front to back at t_0."""
        ordered = sorted(self.scenario.fast_lane, key=lambda v: (-v.x_m, v.id))
        return {v.id: i + 1 for i, v in enumerate(ordered)}

    @property
    def t_lateral_s(self) -> float | None:
        value: float | None = self.last["t_lateral_s"]
        return value

    @property
    def lateral_start_s(self) -> float | None:
        return self.t_lateral_s  # the trace and the series count from t_0

    @property
    def maneuver_time_s(self) -> float:
        value = self.last["maneuver_time_s"]
        return math.inf if value is None or not self.feasible else float(value)

    @property
    def triplet(self) -> list[str]:
        pair = self.last["pair"]
        ids = [self.scenario.merging.id]
        if pair:
            ids += [i for i in (pair["front_id"], pair["rear_id"]) if i is not None]
        return ids

    @property
    def energy(self) -> float:
        if not self.feasible:
            return math.inf
        return sum(self.trace.energy(v, self.maneuver_time_s) for v in self.triplet)

    def compliance_records(self) -> list[dict[str, Any]]:
        return [r for r in self.records if r["compliance"]]

    def summary(self) -> dict[str, Any]:
        last = self.compliance_records()[-1]["compliance"]
        humans = [v.id for v in self.scenario.fast_lane if v.kind == "HDV"]
        pair = self.last["pair"]
        solve: dict[str, list[float]] = {}
        for r in self.records:
            for kind, values in r.get("solve_ms", {}).items():
                solve.setdefault(kind, []).extend(values)
        return {
            "scenario": self.scenario.meta.name,
            "mode": self.mode.value,
            "merging_pair": None if not pair else pair["numbering"],
            "merging_pair_ids": None if not pair else [pair["front_id"], pair["rear_id"]],
            "feasible": self.feasible,
            "t_lateral_s": self.t_lateral_s,
            "maneuver_time_s": None
            if not math.isfinite(self.maneuver_time_s)
            else self.maneuver_time_s,
            "energy": None if not math.isfinite(self.energy) else self.energy,
            "C_final": last["global_cost"],
            "c_final": {h: last["local_cost"][h] for h in humans if h in last["local_cost"]},
            "Mbar_final": dict(last["mbar"]),
            "P_final": {h: last["probability"][h] for h in humans if h in last["probability"]},
            "ticks": len(self.compliance_records()),
            "solve_ms_median": {k: statistics.median(v) for k, v in sorted(solve.items()) if v},
            "ledger_verified": self.ledger_verified,
            "tokens": self.tokens,
        }

    def series(self) -> dict[str, Any]:
        rows = [
            {
                "t_s": r["time_s"] - self.start_s,
                "C": r["costs_in_force"]["global_cost"],
                "c": dict(r["costs_in_force"]["local_cost"]),
                "Mbar": dict(r["compliance"]["mbar"]),
                "M": dict(r["compliance"]["measured"]),
                "P": dict(r["compliance"]["probability"]),
                "e": dict(r["compliance"]["errors"]),
                "pair": None if not r["pair"] else r["pair"]["numbering"],
            }
            for r in self.compliance_records()
        ]
        positions = {
            vid: [
                [t, s.x_m, s.y_m, s.speed_mps]
                for t, s in zip(self.trace.times_s, states, strict=True)
            ]
            for vid, states in self.trace.states.items()
        }
        return {"compliance": rows, "positions": positions}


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
) -> SimResult:
    """One lane change through the service, in a period of its own (``run_id``)."""
    fleet = fleet if fleet is not None else Fleet()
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
    for v in scenario.fast_lane:
        if v.kind == "HDV" and top_up_tokens > 0:
            client.top_up(v.id, top_up_tokens, f"{run_id}-topup-{v.id}")
    humans = [v.id for v in scenario.fast_lane if v.kind == "HDV"]
    client.set_config({**(config or {}), "controller_mode": mode.value})
    committed = {h: client.wallet(h)["available_tokens"] for h in humans}
    if humans:
        client.open_period(run_id, {h: toll_tokens for h in humans})
    start_s = fleet.clock_s
    world = make_world(scenario, _human_ocp(scenario), start_s)
    delta = scenario.maneuver.sampling_period_s
    _report_all(client, fleet, world)
    cav = scenario.merging.id
    client.request_lane_change(
        fleet.tokens[cav],
        run_id,
        scenario.obstacle.id,
        run_id if humans else None,
        continue_from_period,
    )
    records: list[dict[str, Any]] = []
    for k in range(MAX_TICKS):
        record = client.tick(fleet.tokens[cav], run_id, world.time_s)["record"]
        records.append(record)
        if progress is not None:
            progress(k)
        if record["phase"] in (Phase.COMPLETED.value, Phase.FAILED.value):
            break
        world.advance(report_from_record(record), delta)
        _report_all(client, fleet, world)
    tokens: dict[str, dict[str, int]] = {}
    if humans:
        client.close_period(run_id)
        for h in humans:
            after = client.wallet(h)["available_tokens"]
            forfeited = committed[h] - after
            tokens[h] = {
                "committed": toll_tokens,
                "forfeited": forfeited,
                "refunded": toll_tokens - forfeited,
            }
    verified = bool(client.verify()["clean"])
    fleet.clock_s = world.time_s + 10.0
    fleet.runs += 1
    trace = _shifted(world.trace, -start_s)
    return SimResult(scenario, mode, records, trace, verified, tokens, start_s)


def _shifted(trace: Trace, offset_s: float) -> Trace:
    """The same trace on a clock that starts at t_0 = 0."""
    return Trace(
        times_s=[t + offset_s for t in trace.times_s],
        states=trace.states,
        accel_pieces={
            v: [(t + offset_s, d, u) for t, d, u in pieces]
            for v, pieces in trace.accel_pieces.items()
        },
        probability=trace.probability,
    )


def _report_all(client: SPClient, fleet: Fleet, world: KinematicWorld) -> None:
    for vid, s in world.states().items():
        client.report(
            vid, fleet.tokens[vid], world.time_s, s.x_m, s.y_m, s.heading_rad, s.speed_mps
        )


@cache
def _solver(params: PlannerParams) -> FixedHorizonSolver:
    return build_solvers(params)[1]


def _human_ocp(scenario: Scenario) -> FixedHorizonSolver:
    """The drivers' eq. 19, on the scenario's solver kind."""
    return _solver(scenario.planner_params())
