"""The closed loop in one process: the SP's lane-changing process against a simulated world.

>>> from planner.scenario import load_scenario
>>> result = run_closed_loop(load_scenario())          # doctest: +SKIP
>>> result.summary()["merging_pair"]                     # doctest: +SKIP
[3, 4]
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Any

from planner.compliance import ControllerMode
from planner.maneuver import LaneChangeProcess, Phase, TickReport
from planner.merging import MergePlanner, PlannerParams, build_solvers
from planner.ocp import FixedHorizonSolver, LateralOcp, OcpKind
from planner.scenario import Scenario
from planner.snapshot import restore, snapshot
from planner.vehicles import VehicleKind, VehicleLimits
from planner.world import KinematicWorld, SimVehicle, Trace

# Hard stop for a run: T plus the longest lateral move, in sampling periods.
_MAX_EXTRA_TICKS = 200


@cache
def _planner(params: PlannerParams) -> MergePlanner:
    return MergePlanner(params)


@cache
def _lateral(limits: VehicleLimits, wheelbase_m: float, lane_width_m: float) -> LateralOcp:
    return LateralOcp(limits, wheelbase_m, lane_width_m)


@cache
def _human(params: PlannerParams) -> FixedHorizonSolver:
    """The drivers' eq. 19, solved by the same kind of solver as the SP's OCPs."""
    return build_solvers(params)[1]


@dataclass
class RunResult:
    """One closed-loop run: every tick the SP decided and everything the vehicles did."""

    scenario: Scenario
    mode: ControllerMode
    ticks: list[TickReport]
    trace: Trace
    process: LaneChangeProcess
    tick_times_s: list[float] = field(default_factory=list)
    """Wall time of every LaneChangeProcess.tick (the SP's work, not the world's)."""

    @property
    def feasible(self) -> bool:
        return self.process.phase is Phase.COMPLETED

    @property
    def numbering(self) -> dict[str, int]:
        """The paper's numbering of S(t_0): 1 = front."""
        return self.process.numbering

    @property
    def lateral_start_s(self) -> float | None:
        return self.process.lateral_start_s

    @property
    def t_lateral_s(self) -> float | None:
        start = self.process.lateral_start_s
        return None if start is None else start - self.process.start_s

    @property
    def maneuver_time_s(self) -> float:
        return self.process.maneuver_time_s if self.feasible else math.inf

    @property
    def triplet(self) -> list[str]:
        pair = self.process.pair
        ids = [self.process.cav_id]
        if pair is not None:
            ids += [i for i in (pair.front_id, pair.rear_id) if i is not None]
        return ids

    @property
    def energy(self) -> float:
        """Integral of u^2 over [t_0, t_f^l] summed over C, i* and i*+1 (inf if infeasible)."""
        if not self.feasible:
            return math.inf
        end = self.process.start_s + self.process.maneuver_time_s
        return sum(self.trace.energy(vid, end) for vid in self.triplet)

    def pair_numbering(self) -> list[int] | None:
        """The final pair in the paper's numbering of S(t_0): 1 = front, 0 and M+1 virtual."""
        pair, numbering = self.process.pair, self.process.numbering
        if pair is None:
            return None
        front = 0 if pair.front_id is None else numbering.get(pair.front_id)
        rear = len(numbering) + 1 if pair.rear_id is None else numbering.get(pair.rear_id)
        if front is None or rear is None:  # a vehicle that joined S after t_0
            return list(pair.numbering)
        return [front, rear]

    def solve_times_ms(self) -> dict[str, list[float]]:
        times: dict[str, list[float]] = {}
        for tick in self.ticks:
            if tick.plan is None:
                continue
            for kind, values in tick.plan.solve_times_s.items():
                times.setdefault(str(kind), []).extend(1000 * v for v in values)
        lateral = self.process.lateral
        if lateral is not None:
            times.setdefault(OcpKind.LATERAL.value, []).append(1000 * lateral.solve_time_s)
        return times

    def summary(self) -> dict[str, Any]:
        """The machine-readable result (keys documented in docs/planner.md)."""
        last = next((t.compliance for t in reversed(self.ticks) if t.compliance), None)
        numbering = self.process.numbering
        pair = self.process.pair
        humans = [v.id for v in self.scenario.fast_lane if v.kind == "HDV"]
        return {
            "scenario": self.scenario.meta.name,
            "mode": self.mode.value,
            "merging_pair": self.pair_numbering(),
            "merging_pair_ids": None if pair is None else [pair.front_id, pair.rear_id],
            "numbering": numbering,
            "feasible": self.feasible,
            "t_lateral_s": _finite(self.t_lateral_s),
            "maneuver_time_s": _finite(self.maneuver_time_s),
            "energy": _finite(self.energy),
            "C_final": None if last is None else last.global_cost,
            "c_final": {} if last is None else {h: last.local_cost[h] for h in humans},
            "Mbar_final": {} if last is None else dict(last.mbar),
            "P_final": {} if last is None else {h: last.probability[h] for h in humans},
            "ticks": len([t for t in self.ticks if t.compliance is not None]),
            "solve_ms_median": {
                kind: statistics.median(values)
                for kind, values in sorted(self.solve_times_ms().items())
                if values
            },
        }

    def series(self) -> dict[str, Any]:
        """Per-tick time series for figures and CSV: time, C, c_i, Mbar_i, P_i, M_i, e_i."""
        rows = []
        for tick in self.ticks:
            state = tick.compliance
            if state is None:
                continue
            rows.append(
                {
                    "t_s": tick.time_s,
                    "C": tick.costs_in_force[0],
                    "c": dict(tick.costs_in_force[1]),
                    "Mbar": dict(state.mbar),
                    "M": dict(state.measured),
                    "P": dict(state.probability),
                    "e": dict(state.errors),
                    "pair": None if tick.pair is None else list(tick.pair.numbering),
                }
            )
        positions = {
            vid: [
                [t, s.x_m, s.y_m, s.speed_mps]
                for t, s in zip(self.trace.times_s, states, strict=True)
            ]
            for vid, states in self.trace.states.items()
        }
        return {"compliance": rows, "positions": positions}


def _finite(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else value


def build_closed_loop(
    scenario: Scenario, mode: ControllerMode = ControllerMode.BOTH, start_s: float = 0.0
) -> tuple[LaneChangeProcess, KinematicWorld]:
    """The SP's lane-changing process and the simulated world of one scenario, unstarted
    (solvers are shared between runs with the same parameters)."""
    params = scenario.maneuver_params(mode)
    planner = _planner(params.planner)
    lateral = _lateral(params.planner.limits, params.wheelbase_m, params.lane_width_m)
    merging, obstacle = scenario.merging, scenario.obstacle
    process = LaneChangeProcess(
        params, merging.id, obstacle.id, scenario.vehicle_infos(), start_s, planner, lateral
    )
    c = scenario.compliance
    vehicles = []
    for v in scenario.vehicles:
        driver = v.driver_model(c)
        vehicles.append(SimVehicle(v.id, VehicleKind(v.kind), v.state(), v.desired, driver))
    world = KinematicWorld(
        vehicles, _human(params.planner), merging.id, scenario.road.lane_width_m, start_s
    )
    return process, world


def run_closed_loop(
    scenario: Scenario,
    mode: ControllerMode = ControllerMode.BOTH,
    start_s: float = 0.0,
    restart_at: Sequence[int] = (),
) -> RunResult:
    """Play the scenario: SP ticks every Delta, the world answers, until done or failed.

    ``restart_at`` lists ticks before which the SP's process is written to JSON and rebuilt
    from it, as a restarted service would be (the world, the simulator, runs on).
    """
    process, world = build_closed_loop(scenario, mode, start_s)
    params = process.params
    delta = params.sampling_period_s
    limit = int(math.ceil(params.planner.maneuver_time_max_s / delta)) + _MAX_EXTRA_TICKS
    ticks: list[TickReport] = []
    tick_times: list[float] = []
    for k in range(limit):
        time_s = start_s + k * delta
        if k in restart_at:
            data = json.loads(json.dumps(snapshot(process)))
            process = restore(
                data, params, scenario.vehicle_infos(), process.planner, process.lateral_ocp
            )
        states = world.states()
        started = time.perf_counter()
        report = process.tick(time_s, states)
        tick_times.append(time.perf_counter() - started)
        ticks.append(report)
        if report.phase in (Phase.COMPLETED, Phase.FAILED):
            break
        world.advance(report, delta)
    return RunResult(scenario, mode, ticks, world.trace, process, tick_times)
