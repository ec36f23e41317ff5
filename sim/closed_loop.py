"""The closed loop in one process: the SP's lane-changing process against a simulated world.

>>> from sim.scenario import load_scenario
>>> result = run_closed_loop(load_scenario())          # doctest: +SKIP
>>> result.summary()["merging_pair"]                     # doctest: +SKIP
[3, 4]
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence

from planner.compliance import ControllerMode
from planner.maneuver import LaneChangeProcess
from planner.record import TickRecord
from planner.snapshot import restore, snapshot
from planner.vehicles import VehicleKind
from sim.drivers import DriverPolicy, FollowReference, HumanResponse
from sim.results import RunResult
from sim.scenario import Scenario
from sim.solvers import human_solver, lateral_ocp, merge_planner
from sim.world import KinematicWorld, SimVehicle

MAX_EXTRA_TICKS = 200
"""Hard stop for a run: T plus the longest lateral move, in sampling periods."""


def max_ticks(scenario: Scenario) -> int:
    """The most sampling times a run of the scenario can take."""
    m = scenario.maneuver
    return int(math.ceil(m.maneuver_time_max_s / m.sampling_period_s)) + MAX_EXTRA_TICKS


def build_world(scenario: Scenario, start_s: float = 0.0) -> KinematicWorld:
    """The scenario's vehicles with their driver policies: the obstacle keeps its speed,
    CAVs follow their references, human drivers answer with eq. 19."""
    solver = human_solver(scenario.planner_params())
    vehicles = []
    for v in scenario.vehicles:
        model = v.driver_model(scenario.compliance)
        policy: DriverPolicy | None
        if v.kind == "obstacle":
            policy = None
        elif model is None:
            policy = FollowReference()
        else:
            policy = HumanResponse(model, solver)
        vehicles.append(SimVehicle(v.id, VehicleKind(v.kind), v.state(), v.desired, policy))
    return KinematicWorld(vehicles, scenario.merging.id, scenario.road.lane_width_m, start_s)


def build_process(
    scenario: Scenario, mode: ControllerMode = ControllerMode.BOTH, start_s: float = 0.0
) -> LaneChangeProcess:
    """The SP's lane-changing process of one scenario, unstarted (solvers are shared
    between runs with the same parameters)."""
    params = scenario.maneuver_params(mode)
    return LaneChangeProcess(
        params,
        scenario.merging.id,
        scenario.obstacle.id,
        scenario.vehicle_infos(),
        start_s,
        merge_planner(params.planner),
        lateral_ocp(
            params.planner.limits, params.wheelbase_m, params.lane_width_m, params.planner.solver
        ),
    )


def run_closed_loop(
    scenario: Scenario,
    mode: ControllerMode = ControllerMode.BOTH,
    start_s: float = 0.0,
    restart_at: Sequence[int] = (),
    on_tick: Callable[[LaneChangeProcess, TickRecord], None] | None = None,
) -> RunResult:
    """Play the scenario: SP ticks every Delta, the world answers, until done or failed.

    ``restart_at`` lists ticks before which the SP's process is written to JSON and rebuilt
    from it, as a restarted service would be (the world, the simulator, runs on).
    ``on_tick(process, record)`` is called after every tick (to look at the process, e.g.
    its full plan ``process.last_plan``).
    """
    process = build_process(scenario, mode, start_s)
    world = build_world(scenario, start_s)
    delta = scenario.maneuver.sampling_period_s
    records: list[TickRecord] = []
    tick_times: list[float] = []
    for k in range(max_ticks(scenario)):
        if k in restart_at:
            data = json.loads(json.dumps(snapshot(process)))
            process = restore(
                data,
                process.params,
                scenario.vehicle_infos(),
                process.planner,
                process.lateral_ocp,
            )
        process.last_plan = None
        started = time.perf_counter()
        record = process.tick(start_s + k * delta, world.states())
        tick_times.append(time.perf_counter() - started)
        records.append(record)
        if on_tick is not None:
            on_tick(process, record)
        if record.phase.ended:
            break
        world.advance(record, delta)
    return RunResult(scenario, mode, records, world.trace.shifted(-start_s), tick_times)
