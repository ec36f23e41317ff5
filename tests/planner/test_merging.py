"""Candidate set (eq. 12) and the merging pair (eq. 16), virtual vehicles included."""

import math

import pytest

from planner.merging import MergePlanner, candidate_set
from planner.options import PairOption, PlanVehicle, argmin
from planner.problems import SolveStatus
from planner.vehicles import VehicleKind
from sim.scenario import Scenario

CAV, HDV = VehicleKind.CAV, VehicleKind.HDV


def vehicles_of(scenario: Scenario) -> tuple[PlanVehicle, PlanVehicle, list[PlanVehicle]]:
    def pv(vid: str) -> PlanVehicle:
        v = scenario.vehicle(vid)
        kind = VehicleKind(v.kind)
        return PlanVehicle(v.id, kind, v.x_m, v.speed_mps, v.desired)

    return pv(scenario.merging.id), pv(scenario.obstacle.id), [pv(v.id) for v in scenario.fast_lane]


def test_candidate_set_is_eq12_front_to_back() -> None:
    lane = [PlanVehicle(str(i), CAV, x, 25.0, 30.0) for i, x in enumerate([-50, 0, 60, 90, 200])]
    assert candidate_set(lane, cav_x_m=30.0, obstacle_x_m=80.0, rear_m=40.0, front_m=15.0) == [
        "3",
        "2",
        "1",
    ]
    assert candidate_set(lane, 30.0, 80.0, 0.0, 0.0) == ["2"]  # x_C <= x <= x_U only


def test_paper_tick_zero_picks_cav3_and_hdv4(merge_planner: MergePlanner, paper: Scenario) -> None:
    cav, obstacle, lane = vehicles_of(paper)
    plan = merge_planner.plan(0.0, 0.0, cav, obstacle, lane)
    assert plan.candidates == ["1", "2", "3", "4", "5"]
    assert [o.index for o in plan.options] == [0, 1, 2, 3, 4, 5]
    assert plan.options[0].front_id is None and plan.options[0].rear_id == "1"
    assert plan.options[-1].front_id == "5" and plan.options[-1].rear_id is None
    assert plan.chosen is not None
    assert (plan.chosen.front_id, plan.chosen.rear_id) == ("3", "4")
    assert plan.chosen.numbering == (3, 4)
    # eq. 16: J_i + J_{i+1} + J_C, and the chosen one is the least of the feasible
    chosen = plan.chosen
    assert chosen.front is not None and chosen.rear is not None
    assert chosen.cost == pytest.approx(chosen.front.cost + chosen.rear.cost + plan.cav.cost)
    assert all(o.cost >= chosen.cost for o in plan.options)
    # C cannot slot in behind 4 or ahead of 2 in time
    assert not plan.options[4].feasible and not plan.options[0].feasible
    # every vehicle gets a reference: C and the pair on C's grid, lane keeping looking
    # at least keep_lane_horizon_s ahead
    assert set(plan.references) == {"1", "2", "3", "4", "5", "C"}
    assert {plan.references[v].step_s for v in ("C", "3", "4")} == {plan.grid[1]}
    for vid in ("1", "2", "5"):
        ref = plan.references[vid]
        assert ref.end_s - ref.start_s >= merge_planner.params.keep_lane_horizon_s - 1e-9


def option(index: int, cost: float, humans: int) -> PairOption:
    status = SolveStatus.OPTIMAL if math.isfinite(cost) else SolveStatus.INFEASIBLE
    return PairOption(index, str(index), str(index + 1), status, cost, humans)


def test_ties_prefer_fewer_humans_then_the_front() -> None:
    options = [option(0, 5.0, 1), option(1, 5.0, 0), option(2, 5.0, 0), option(3, 6.0, 0)]
    chosen = argmin(options)
    assert chosen is not None and chosen.index == 1
    assert argmin([option(0, 5.0, 1), option(1, 5.0 + 1e-3, 0)]).index == 0  # type: ignore[union-attr]


def test_all_infeasible_is_explicit(merge_planner: MergePlanner) -> None:
    assert argmin([option(0, math.inf, 0), option(1, math.inf, 1)]) is None
    # a dense fast-lane platoon right beside C: no gap can be opened
    cav = PlanVehicle("C", CAV, 50.0, 25.0, 30.0)
    obstacle = PlanVehicle("U", VehicleKind.OBSTACLE, 100.0, 22.0, 22.0)
    lane = [PlanVehicle(str(i + 1), HDV, 200.0 - 17.0 * i, 26.0, 26.0) for i in range(12)]
    plan = merge_planner.plan(0.0, 0.0, cav, obstacle, lane)
    assert plan.cav.feasible
    assert plan.chosen is None and not plan.feasible
    assert "no feasible merging pair" in plan.notes
    assert set(plan.references) == {v.vehicle_id for v in lane} | {"C"}


def test_infeasible_cav_ocp_falls_back_to_following_u(merge_planner: MergePlanner) -> None:
    cav = PlanVehicle("C", CAV, 50.0, 30.0, 30.0)
    obstacle = PlanVehicle("U", VehicleKind.OBSTACLE, 60.0, 16.0, 16.0)
    lane = [PlanVehicle("1", CAV, 40.0, 27.0, 30.0)]
    plan = merge_planner.plan(0.0, 0.0, cav, obstacle, lane)
    assert plan.cav.status is SolveStatus.INFEASIBLE
    assert plan.chosen is None and plan.options == []
    _, v_end, _ = plan.references["C"].at(plan.references["C"].end_s)
    assert v_end < 30.0  # C brakes behind U


def test_single_vehicle_fast_lane(merge_planner: MergePlanner) -> None:
    cav = PlanVehicle("C", CAV, 30.0, 23.0, 30.0)
    obstacle = PlanVehicle("U", VehicleKind.OBSTACLE, 80.0, 22.0, 22.0)
    plan = merge_planner.plan(0.0, 0.0, cav, obstacle, [PlanVehicle("1", HDV, 10.0, 26.0, 26.0)])
    assert [o.numbering for o in plan.options] == [(0, 1), (1, 2)]
    assert plan.chosen is not None and plan.chosen.numbering == (0, 1)  # ahead of the HDV
