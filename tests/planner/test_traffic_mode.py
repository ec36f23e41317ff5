"""The planner's traffic mode (planner/traffic.py) beside the paper's: the paper's mode is
the default and the traffic section does not touch it; in the traffic mode C lines up by
itself with a gap of the fast lane, where the paper's C finds no plan behind U."""

from collections import defaultdict
from dataclasses import replace

import pytest

from planner.maneuver import LaneChangeProcess
from planner.merging import MergePlanner, PlannerMode
from planner.options import PlanVehicle
from planner.problems import OcpKind
from planner.record import Blocker
from planner.traffic import plan_for_traffic
from planner.vehicles import VehicleKind, cruise
from sim.scenario import Scenario

CAV, OBSTACLE = VehicleKind.CAV, VehicleKind.OBSTACLE
SPEED = 22.0


def test_the_paper_mode_is_the_default_and_ignores_the_traffic_section(paper: Scenario) -> None:
    assert paper.planner_params().mode is PlannerMode.PAPER
    tuned = paper.with_values({"traffic.gap_margin_m": 5.0, "traffic.horizons": 2})
    assert tuned.planner_params().limits == paper.planner_params().limits  # v_min the paper's
    cav, obstacle = _pv(paper, paper.merging.id), _pv(paper, paper.obstacle.id)
    lane = [_pv(paper, v.id) for v in paper.fast_lane]
    first, second = (
        MergePlanner(s.planner_params()).plan(0.0, 0.0, cav, obstacle, lane) for s in (paper, tuned)
    )
    assert first.chosen is not None and second.chosen is not None
    assert (first.chosen.front_id, first.chosen.rear_id) == ("3", "4")
    assert [o.cost for o in first.options] == [o.cost for o in second.options]


def _pv(scenario: Scenario, vid: str) -> PlanVehicle:
    v = scenario.vehicle(vid)
    return PlanVehicle(v.id, VehicleKind(v.kind), v.x_m, v.speed_mps, v.desired)


def _tight_gap(
    traffic: Scenario, spare_m: float
) -> tuple[PlanVehicle, PlanVehicle, list[PlanVehicle]]:
    """C 30 m behind U, beside a gap of the fast lane (all at 22 m/s) eq. 20's two safe
    distances plus ``spare_m`` wide, 10 m behind the gap's front: C cannot pass i (U is in
    the way); behind i+1 the next gap is too narrow, and the one after far behind."""
    d = traffic.planner_params().safety.distance_m(SPEED)
    cav = PlanVehicle("C", CAV, 100.0, SPEED, 30.0)
    obstacle = PlanVehicle("U", OBSTACLE, 130.0, SPEED, SPEED)
    front = PlanVehicle("i", CAV, 110.0, SPEED, SPEED)
    rear = PlanVehicle("i+1", CAV, 110.0 - 2 * d - spare_m, SPEED, SPEED)
    behind = PlanVehicle("i+2", CAV, rear.x_m - 25.0, SPEED, SPEED)
    return cav, obstacle, [front, rear, behind]


@pytest.fixture(scope="module")
def traffic(paper: Scenario) -> Scenario:
    return paper.with_values({"maneuver.planner_mode": "traffic"})


def test_c_lines_up_by_itself_with_a_gap_wide_enough(traffic: Scenario) -> None:
    """A gap 6 m wider than eq. 20's two distances, 10 m behind its front: C drops back
    into it without the pair's help (the pair keeps its lane keeping), ends near the gap's
    speed, and eq. 20 holds at t_f on the fast lane's plans."""
    params = traffic.planner_params()
    cav, obstacle, lane = _tight_gap(traffic, spare_m=6.0)
    plan = plan_for_traffic(MergePlanner(params), 0.0, cav, obstacle, lane)
    assert plan.chosen is not None and plan.blocker is None
    assert (plan.chosen.front_id, plan.chosen.rear_id) == ("i", "i+1")
    assert plan.chosen.front is None and plan.chosen.rear is None  # no one asked to brake
    assert plan.chosen.cav is not None and plan.chosen.cav.trajectory is not None
    assert plan.chosen.horizon_s is not None
    _, x_c, v_c = plan.chosen.cav.trajectory.nodes()
    d = params.safety.distance_m
    x_front, _, _ = plan.references["i"].at(plan.chosen.horizon_s)
    x_rear, v_rear, _ = plan.references["i+1"].at(plan.chosen.horizon_s)
    assert x_front - x_c[-1] >= d(v_c[-1]) and x_c[-1] - x_rear >= d(v_rear)  # eq. 20 at t_f
    assert v_c[-1] == pytest.approx(SPEED, abs=0.5)
    assert plan.references["C"] is plan.chosen.cav.trajectory


def test_the_paper_mode_finds_no_plan_behind_u_where_the_traffic_mode_does(
    paper: Scenario, traffic: Scenario
) -> None:
    """The same road: C at d(v) behind U, both at 22 m/s. The paper's C cannot reach
    v_d = 30 m/s within T behind U (eq. 13 infeasible: C follows U)."""
    d = paper.planner_params().safety.distance_m(SPEED)
    cav, obstacle, lane = _tight_gap(traffic, spare_m=6.0)
    cav = PlanVehicle("C", CAV, obstacle.x_m - d, SPEED, 30.0)
    paper_plan = MergePlanner(paper.planner_params()).plan(0.0, 0.0, cav, obstacle, lane)
    assert paper_plan.chosen is None and paper_plan.blocker is Blocker.U_BLOCKS_SPEED
    plan = plan_for_traffic(MergePlanner(traffic.planner_params()), 0.0, cav, obstacle, lane)
    assert plan.chosen is not None and plan.chosen.cav is not None


def test_a_vehicle_standing_still_gets_going_in_the_traffic_mode(
    paper: Scenario, traffic: Scenario
) -> None:
    """A car at a standstill with free road ahead (a driver that has just squeezed into
    the fast lane at the lane drop): the traffic mode's lane keeping starts it off; with
    eq. 10's v_min as the floor from the first node every plan was infeasible and the
    hardest braking held it at 0 (a SUMO run's single lane stood still for 40 s). The
    paper's problems keep the paper's v_min."""
    standing = PlanVehicle("h", VehicleKind.HDV, 100.0, 0.0, 30.0)
    ahead = cruise(0.0, 160.0, 5.0)
    grid = (0.0, 0.3, 20)
    refs = MergePlanner(traffic.planner_params()).keep_lane_chain(
        [standing], grid, defaultdict(list), ahead
    )
    _, _, v = refs["h"].nodes()
    assert v[0] == 0.0 and v[-1] > 10.0
    problem = MergePlanner(paper.planner_params()).problem(OcpKind.KEEP_LANE, standing, grid, ahead)
    assert problem.speed_min_mps is None


def test_the_traffic_modes_process_starts_off_a_driver_standing_in_the_fast_lane(
    traffic: Scenario,
) -> None:
    """The paper's road in the traffic mode, its front vehicle of the fast lane (HDV 1,
    nothing ahead of it) standing still: the reference the process publishes for it at
    t_0 drives off instead of holding it at 0 m/s (it did before the floor, tick after
    tick, since the driver's own eq. 19 is infeasible from 0 m/s too and it takes the
    reference)."""
    process = LaneChangeProcess(traffic.maneuver_params(), "C", "U", traffic.vehicle_infos())
    states = {v.id: v.state() for v in traffic.vehicles}
    states["1"] = replace(states["1"], speed_mps=0.0)
    record = process.tick(0.0, states)
    reference = record.references["1"].trajectory()
    _, _, v = reference.nodes()
    assert v[0] == 0.0 and v[-1] > 5.0
