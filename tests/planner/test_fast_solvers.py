"""The fast solvers against the IPOPT reference: the same decisions on the same problems.

Unit checks against the Hamiltonian solutions, random QPs of every kind, C's OCP with and
without U active, the paper's whole closed loop with both solvers, and 200+ random
single-tick planning problems (M = 1..10, any CAV/HDV mix, feasible and infeasible).
"""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest

from planner.fast import FastFixedHorizonOcp, FastMergingCavOcp
from planner.ipopt import FixedHorizonOcp, MergingCavOcp
from planner.merging import MergePlanner, PlannerParams
from planner.options import PlanVehicle, TickPlan
from planner.problems import (
    FixedHorizonProblem,
    MergingCavProblem,
    OcpKind,
    SolverKind,
    SolveStatus,
    analytic_merging_time,
)
from planner.qp import solve_dual_active_set
from planner.record import TickRecord
from planner.vehicles import VehicleKind
from sim.closed_loop import run_closed_loop
from sim.results import RunResult
from sim.scenario import Scenario, load_scenario, random_scenario

ALPHA_T, ALPHA_U = 0.6, 0.4
COST_RTOL = 1e-3
RANDOM_TICKS = 220


@pytest.fixture(scope="module")
def fast_cav(planner_params: PlannerParams) -> FastMergingCavOcp:
    p = planner_params
    return FastMergingCavOcp(p.limits, p.safety, p.settings)


@pytest.fixture(scope="module")
def fast_vehicle(planner_params: PlannerParams) -> FastFixedHorizonOcp:
    p = planner_params
    return FastFixedHorizonOcp(p.limits, p.safety, p.settings)


def close(a: float, b: float, rtol: float = COST_RTOL) -> bool:
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= rtol * max(1.0, abs(a), abs(b))


# -- single OCPs ---------------------------------------------------------------------


def solve_cav(ocp: object, **changes: float):  # type: ignore[no-untyped-def]
    args = dict(
        start_s=0.0,
        x0_m=0.0,
        v0_mps=23.0,
        desired_speed_mps=30.0,
        speed_tolerance_mps=0.5,
        obstacle_x_m=500.0,
        obstacle_speed_mps=30.0,
        alpha_t=ALPHA_T,
        alpha_u=ALPHA_U,
        horizon_min_s=0.1,
        horizon_max_s=10.0,
    )
    args.update(changes)
    return ocp.solve(MergingCavProblem(**args))  # type: ignore[attr-defined]


def test_fast_cav_ocp_is_the_analytic_optimum(fast_cav: FastMergingCavOcp) -> None:
    result = solve_cav(fast_cav)
    tau = analytic_merging_time(23.0, 30.0, 0.5, ALPHA_T, ALPHA_U)
    assert result.status is SolveStatus.OPTIMAL and result.message == "closed form"
    assert result.trajectory.end_s == pytest.approx(tau, rel=1e-12)
    assert np.allclose(result.trajectory.accel_mps2, 6.5 / tau)
    assert result.cost == pytest.approx(ALPHA_T * tau + 0.5 * ALPHA_U * 6.5**2 / tau, rel=1e-12)


@pytest.mark.parametrize(
    "changes",
    [
        {"obstacle_x_m": 32.0, "obstacle_speed_mps": 22.0},  # U active
        {"obstacle_x_m": 40.0, "obstacle_speed_mps": 21.0, "horizon_max_s": 4.0},
        {"obstacle_x_m": 28.0, "obstacle_speed_mps": 22.0, "horizon_max_s": 4.0},
        {"obstacle_x_m": 8.0, "obstacle_speed_mps": 16.0},  # infeasible
        {"horizon_max_s": 0.05},  # t_f > T
        {"v0_mps": 30.2, "horizon_max_s": 2.0},  # already in the speed band
        {"v0_mps": 15.5, "horizon_max_s": 3.0},  # cannot reach the band in time
        {"v0_mps": 33.0, "desired_speed_mps": 25.0},  # slowing down
    ],
)
def test_fast_cav_ocp_agrees_with_ipopt(
    cav_ocp: MergingCavOcp, fast_cav: FastMergingCavOcp, changes: dict[str, float]
) -> None:
    ref, fast = solve_cav(cav_ocp, **changes), solve_cav(fast_cav, **changes)
    assert fast.feasible == ref.feasible
    assert fast.status in (SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE)
    if ref.feasible:
        assert fast.cost == pytest.approx(ref.cost, rel=1e-6)
        assert fast.trajectory.end_s == pytest.approx(ref.trajectory.end_s, abs=1e-4)
    else:
        assert fast.trajectory is None and math.isinf(fast.cost)


def test_fast_cav_ocp_agrees_with_ipopt_on_random_draws(
    cav_ocp: MergingCavOcp, fast_cav: FastMergingCavOcp
) -> None:
    rng = np.random.default_rng(11)
    verdicts = set()
    for _ in range(40):
        changes = {
            "v0_mps": float(rng.uniform(16.0, 32.0)),
            "obstacle_x_m": float(rng.uniform(10.0, 70.0)),
            "obstacle_speed_mps": float(rng.uniform(16.0, 30.0)),
            "horizon_max_s": float(rng.uniform(0.2, 6.0)),
        }
        ref, fast = solve_cav(cav_ocp, **changes), solve_cav(fast_cav, **changes)
        assert fast.feasible == ref.feasible, changes
        verdicts.add(fast.feasible)
        if ref.feasible:
            assert fast.cost == pytest.approx(ref.cost, rel=1e-6), changes
    assert verdicts == {True, False}


def random_problem(rng: np.random.Generator, kind: OcpKind, n: int) -> FixedHorizonProblem:
    horizon = float(rng.uniform(0.3, 5.0))
    t = np.linspace(0.0, horizon, n + 1)
    predecessor = None
    if rng.random() < 0.8:
        lead_v = float(rng.uniform(15.0, 32.0))
        lead_u = float(rng.uniform(-4.0, 2.0))
        predecessor = float(rng.uniform(5.0, 40.0)) + lead_v * t + 0.5 * lead_u * t * t
    weights: dict[str, object] = {"weight_accel": 0.5 * ALPHA_U, "weight_speed": 1.0}
    if kind is OcpKind.HUMAN_RESPONSE:
        p = float(rng.uniform(0.0, 1.0))
        weights = {
            "weight_accel": 1.0 - p,
            "weight_tracking": p,
            "weight_speed": (1.0 - p) * horizon,
            "reference_accel_mps2": rng.uniform(-4.0, 2.5, n),
        }
    return FixedHorizonProblem(
        kind=kind,
        start_s=0.0,
        horizon_s=horizon,
        x0_m=0.0,
        v0_mps=float(rng.uniform(15.0, 35.0)),
        desired_speed_mps=float(rng.uniform(20.0, 32.0)),
        merge_x_m=float(rng.uniform(-30.0, 150.0)),
        merge_gap_m=float(rng.uniform(10.0, 20.0)),
        predecessor_x_m=predecessor,
        **weights,  # type: ignore[arg-type]
    )


def test_fast_qps_agree_with_ipopt_on_random_problems(
    vehicle_ocp: FixedHorizonOcp, fast_vehicle: FastFixedHorizonOcp
) -> None:
    """Every kind, with and without predecessor; verdicts equal, costs to 1e-6."""
    rng = np.random.default_rng(3)
    kinds = [OcpKind.FRONT, OcpKind.REAR, OcpKind.KEEP_LANE, OcpKind.HUMAN_RESPONSE]
    seen: set[tuple[OcpKind, bool, str]] = set()
    for i in range(240):
        problem = random_problem(rng, kinds[i % 4], vehicle_ocp.settings.intervals)
        ref, fast = vehicle_ocp.solve(problem), fast_vehicle.solve(problem)
        assert fast.feasible == ref.feasible, (i, ref.message, fast.message)
        seen.add((problem.kind, fast.feasible, fast.message))
        if ref.feasible:
            assert fast.cost == pytest.approx(ref.cost, rel=1e-6, abs=1e-9), i
            _, x_ref, _ = ref.trajectory.nodes()
            _, x_fast, _ = fast.trajectory.nodes()
            assert np.allclose(x_fast, x_ref, atol=1e-4), i
    for kind in kinds:  # the draws exercise every branch of every kind
        assert (kind, True, "closed form") in seen and (kind, True, "active set") in seen
        assert any(k is kind and not feasible for k, feasible, _ in seen)


def test_fast_human_response_limits(fast_vehicle: FastFixedHorizonOcp) -> None:
    """P = 1 returns the reference (to rounding); P = 0 is u = H dv / (1 + H^2)."""
    n = fast_vehicle.settings.intervals
    reference = np.linspace(-1.0, 1.0, n)
    base = dict(kind=OcpKind.HUMAN_RESPONSE, start_s=0.0, x0_m=0.0, v0_mps=26.0)
    compliant = fast_vehicle.solve(
        FixedHorizonProblem(
            **base,  # type: ignore[arg-type]
            horizon_s=3.0,
            desired_speed_mps=30.0,
            weight_accel=0.0,
            weight_tracking=1.0,
            reference_accel_mps2=reference,
        )
    )
    assert np.allclose(compliant.trajectory.accel_mps2, reference, rtol=0.0, atol=1e-12)
    selfish = fast_vehicle.solve(
        FixedHorizonProblem(
            **base,  # type: ignore[arg-type]
            horizon_s=2.0,
            desired_speed_mps=28.0,
            weight_accel=1.0,
            weight_speed=2.0,
            reference_accel_mps2=np.full(n, -3.0),
        )
    )
    assert np.allclose(selfish.trajectory.accel_mps2, 2.0 * 2.0 / 5.0, atol=1e-12)


def test_dual_active_set_proves_infeasibility() -> None:
    """u >= 1 and u <= 0 in one variable: a certificate, not an exception."""
    rows = np.array([[1.0], [-1.0]])
    result = solve_dual_active_set(1.0, 0.0, np.zeros(1), rows, np.array([1.0, 0.0]))
    assert result.status is SolveStatus.INFEASIBLE and result.u is None
    feasible = solve_dual_active_set(1.0, 0.0, np.zeros(1), rows, np.array([1.0, -2.0]))
    assert feasible.status is SolveStatus.OPTIMAL and feasible.u is not None
    assert feasible.u[0] == pytest.approx(1.0) and feasible.active == (0,)


# -- whole SP ticks --------------------------------------------------------------------


def assert_same_decisions(ref: TickPlan, fast: TickPlan, label: object) -> None:
    """Same merging pair, same verdict for C and every pair option, costs to 1e-3."""
    assert fast.cav.feasible == ref.cav.feasible, label
    assert close(fast.cav.cost, ref.cav.cost), label
    assert fast.candidates == ref.candidates, label
    assert len(fast.options) == len(ref.options), label
    for a, b in zip(ref.options, fast.options, strict=True):
        assert (a.front_id, a.rear_id) == (b.front_id, b.rear_id), label
        assert a.feasible == b.feasible, (label, a.numbering)
        assert close(a.cost, b.cost), (label, a.numbering, a.cost, b.cost)
    pair = None if ref.chosen is None else (ref.chosen.front_id, ref.chosen.rear_id)
    fast_pair = None if fast.chosen is None else (fast.chosen.front_id, fast.chosen.rear_id)
    assert fast_pair == pair, label
    assert set(fast.references) == set(ref.references), label


def plan_inputs(
    scenario: Scenario, rng: np.random.Generator
) -> tuple[float, PlanVehicle, PlanVehicle, list[PlanVehicle]]:
    """A random scenario's vehicles, perturbed, at a random sampling time before T."""
    lim = scenario.limits

    def perturbed(v: object, jitter: bool) -> PlanVehicle:
        vehicle = scenario.vehicle(v.id)  # type: ignore[attr-defined]
        speed = vehicle.speed_mps
        x = vehicle.x_m
        if jitter:
            speed = float(np.clip(speed + rng.normal(0.0, 1.5), lim.speed_min_mps, 34.0))
            x += float(rng.normal(0.0, 3.0))
        return PlanVehicle(vehicle.id, VehicleKind(vehicle.kind), x, speed, vehicle.desired)

    cav = perturbed(scenario.merging, rng.random() < 0.5)
    obstacle = perturbed(scenario.obstacle, False)
    lane = [perturbed(v, rng.random() < 0.5) for v in scenario.fast_lane]
    steps = int(scenario.maneuver.maneuver_time_max_s / scenario.maneuver.sampling_period_s)
    time_s = scenario.maneuver.sampling_period_s * int(rng.integers(0, steps))
    return time_s, cav, obstacle, lane


@cache
def random_tick_results() -> list[tuple[int, TickPlan, TickPlan]]:
    paper = load_scenario()
    # every fast-lane vehicle is a candidate (random_scenario widens L_r, L_f the same way)
    params = dataclasses.replace(paper.planner_params(), sensor_rear_m=1e4, sensor_front_m=1e4)
    ipopt = MergePlanner(dataclasses.replace(params, solver=SolverKind.IPOPT))
    fast = MergePlanner(dataclasses.replace(params, solver=SolverKind.FAST))
    rng = np.random.default_rng(2024)
    results = []
    for draw in range(RANDOM_TICKS):
        m = 1 + draw % 10
        scenario = random_scenario(1000 + draw, m, float(rng.uniform(0.0, 1.0)), paper)
        time_s, cav, obstacle, lane = plan_inputs(scenario, rng)
        ref = ipopt.plan(time_s, 0.0, cav, obstacle, lane)
        mine = fast.plan(time_s, 0.0, cav, obstacle, lane)
        results.append((draw, ref, mine))
    return results


@pytest.mark.slow
def test_random_ticks_take_the_same_decisions() -> None:
    results = random_tick_results()
    assert len(results) >= 200
    for draw, ref, fast in results:
        assert_same_decisions(ref, fast, draw)
    # the draws cover what they must: every M, feasible and infeasible pairs and ticks
    sizes = {len(ref.candidates) for _, ref, _ in results}
    assert {1, 5, 10} <= sizes
    assert any(ref.chosen is None for _, ref, _ in results)
    assert any(ref.chosen is not None for _, ref, _ in results)
    assert any(not ref.cav.feasible for _, ref, _ in results)
    options = [o for _, ref, _ in results for o in ref.options]
    assert any(o.feasible for o in options) and any(not o.feasible for o in options)


@cache
def closed_loop(solver: str) -> RunResult:
    return run_closed_loop(load_scenario().with_solver(solver))


def plans_of(scenario: Scenario) -> list[tuple[TickRecord, TickPlan | None]]:
    """A closed loop's tick records, each with the full plan (every pair option) of its
    tick (None for a tick that planned no merge)."""
    ticks: list[tuple[TickRecord, TickPlan | None]] = []
    run_closed_loop(scenario, on_tick=lambda process, r: ticks.append((r, process.last_plan)))
    return ticks


@pytest.mark.slow
def test_paper_closed_loop_takes_the_same_decisions() -> None:
    ref, fast = closed_loop("ipopt"), closed_loop("fast")
    assert fast.summary()["merging_pair"] == ref.summary()["merging_pair"] == [3, 4]
    assert fast.t_lateral_s == ref.t_lateral_s  # the same sampling time t^l
    assert fast.feasible == ref.feasible
    paper = load_scenario()
    ref_ticks, fast_ticks = (
        plans_of(paper.with_solver("ipopt")),
        plans_of(paper.with_solver("fast")),
    )
    assert len(fast_ticks) == len(ref_ticks) == len(ref.records)
    for (a, plan_a), (b, plan_b) in zip(ref_ticks, fast_ticks, strict=True):
        assert a.phase == b.phase and a.lateral_go == b.lateral_go, a.k
        assert a.pair == b.pair, a.k
        if plan_a is not None:
            assert plan_b is not None
            assert_same_decisions(plan_a, plan_b, a.k)
    # t_f^l - t^l to the lateral solvers' tolerance (tests/planner/test_lateral_fast.py):
    # IPOPT's move is 0.8 us shorter, bought by its steering bound relaxed by 1e-8 rad
    assert fast.maneuver_time_s == pytest.approx(ref.maneuver_time_s, abs=1e-5)
    assert fast.energy == pytest.approx(ref.energy, rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "count", "cav_share"), [(2, 4, 0.5), (7, 6, 0.2)])
def test_random_closed_loops_take_the_same_decisions(
    paper: Scenario, seed: int, count: int, cav_share: float
) -> None:
    scenario = random_scenario(seed, count, cav_share, paper)
    ref = run_closed_loop(scenario.with_solver("ipopt"))
    fast = run_closed_loop(scenario.with_solver("fast"))
    assert fast.summary()["merging_pair"] == ref.summary()["merging_pair"]
    assert fast.t_lateral_s == ref.t_lateral_s and fast.feasible == ref.feasible
    ref_ticks = plans_of(scenario.with_solver("ipopt"))
    fast_ticks = plans_of(scenario.with_solver("fast"))
    for (a, plan_a), (_, plan_b) in zip(ref_ticks, fast_ticks, strict=True):
        if plan_a is not None and plan_b is not None:
            assert_same_decisions(plan_a, plan_b, (seed, a.k))


def test_the_solver_is_a_validated_scenario_setting(paper: Scenario) -> None:
    from sim.scenario import ScenarioError, parse_scenario

    data = paper.model_dump(mode="json")
    data["maneuver"]["solver"] = "fast"
    assert parse_scenario(data).planner_params().solver is SolverKind.FAST
    data["maneuver"]["solver"] = "magic"
    with pytest.raises(ScenarioError, match="solver"):
        parse_scenario(data)
    fast = MergePlanner(paper.with_solver("fast").planner_params())
    assert isinstance(fast.cav_ocp, FastMergingCavOcp)
    assert isinstance(fast.vehicle_ocp, FastFixedHorizonOcp)
