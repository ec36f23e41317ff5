"""The traffic mode keeps C's move clear of the fast lane's obstacles (trucks): in S(t)
but in no plan (no reference, no pair, no measure), predicted at their speed from their
rear, C's lateral go holds eq. 20 against a truck in the gap over C's whole move. The
paper's mode leaves them out, as before."""

from dataclasses import replace

import pytest

from planner.maneuver import LaneChangeProcess, VehicleInfo
from planner.record import Blocker, TickRecord
from planner.vehicles import VehicleKind, VehicleState
from sim.scenario import Scenario

CAV, HDV, OBSTACLE = VehicleKind.CAV, VehicleKind.HDV, VehicleKind.OBSTACLE
SPEED = 22.0
LANE = 4.0


@pytest.fixture(scope="module")
def traffic(paper: Scenario) -> Scenario:
    return paper.with_values({"maneuver.planner_mode": "traffic"})


def _road(truck_x_m: float | None, truck_speed_mps: float = SPEED) -> dict[str, VehicleState]:
    """C at 100 m beside a wide gap of the fast lane (i 90 m ahead of it, i+1 70 m
    behind), U 60 m ahead in its lane, all at 22 m/s; a truck in the gap at ``truck_x_m``
    (None: no truck)."""
    road = {
        "C": VehicleState(100.0, 0.0, 0.0, SPEED),
        "U": VehicleState(160.0, 0.0, 0.0, SPEED),
        "i": VehicleState(190.0, LANE, 0.0, SPEED),
        "i+1": VehicleState(30.0, LANE, 0.0, SPEED),
    }
    if truck_x_m is not None:
        road["T"] = VehicleState(truck_x_m, LANE, 0.0, truck_speed_mps)
    return road


def _first_tick(scenario: Scenario, road: dict[str, VehicleState]) -> TickRecord:
    infos = [
        VehicleInfo("C", CAV, 30.0),
        VehicleInfo("U", OBSTACLE, SPEED),
        VehicleInfo("i", CAV, SPEED),
        VehicleInfo("i+1", HDV, SPEED, proclivity=0.5),
    ]
    if "T" in road:
        infos.append(VehicleInfo("T", OBSTACLE, SPEED))
    process = LaneChangeProcess(scenario.maneuver_params(), "C", "U", infos)
    return process.tick(0.0, road)


def test_c_gets_its_go_beside_an_empty_gap(traffic: Scenario) -> None:
    record = _first_tick(traffic, _road(None))
    assert record.lateral_go and record.blocker is None


def test_c_is_not_given_its_go_with_a_truck_in_the_gap(traffic: Scenario) -> None:
    """A truck 15 m ahead of C in the gap (its rear 3 m ahead of C's front): eq. 20
    holds against the pair (i, i+1), but C's move would not be clear of the truck between
    them: C waits, the truck is given no reference and measured in no assessment."""
    record = _first_tick(traffic, _road(115.0))
    assert not record.lateral_go
    assert record.blocker is Blocker.EQ20_FRONT
    assert record.pair is not None and record.pair.front_id == "i"
    assert any("over C's lateral move" in n for n in record.notes)
    assert "T" not in record.references and "i" in record.references
    assert record.assessment is not None and "T" not in record.assessment.agents


def test_c_is_not_given_its_go_towards_a_slower_truck_it_would_drive_into(
    traffic: Scenario,
) -> None:
    """A truck at 8 m/s whose rear is d(v_C) + 4 m ahead of C (U beside it, as fast): eq.
    20 holds at t_k, but C at its move's constant 22 m/s would close 14 m/s on it; the go
    waits. At C's speed the same truck (and U) lets C go."""
    d = traffic.planner_params().safety.distance_m(SPEED)
    extra = traffic.planner_params().traffic.obstacle_extra_length_m
    x_truck = 100.0 + d + extra + 4.0
    slow, level = (_road(x_truck, v) for v in (8.0, SPEED))
    for road in (slow, level):  # U beside the truck, as slow: C cannot get ahead of it
        road["U"] = replace(road["T"], x_m=x_truck + 5.0, y_m=0.0)
    waits = _first_tick(traffic, slow)
    assert not waits.lateral_go and waits.blocker is Blocker.EQ20_FRONT
    assert any("over C's lateral move" in n for n in waits.notes)
    assert _first_tick(traffic, level).lateral_go


def test_the_paper_mode_leaves_the_truck_out_as_before(paper: Scenario) -> None:
    """The paper's planner plans no obstacle of the fast lane: the same road with and
    without the truck gets the same pair and references."""
    with_truck, without = (_first_tick(paper, _road(x)) for x in (115.0, None))
    assert with_truck.pair == without.pair and with_truck.lateral_go == without.lateral_go
    assert with_truck.references == without.references and "T" not in with_truck.references
