"""One C(k) per region with stepped clients (``app.sp.regional``): each tick stores what it
measured; the region's first tick at a later instant closes t_k from every measurement
stored there; a tick at an instant closed already is measured with that instant's C(k)
and moves nothing; a client that stops asking blocks nobody."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from planner.record import TickRecord
from planner.regions import DEFAULT_REGION, step
from tests.app.regions_world import ROAD_START_S, Road, World, make_world
from tests.databases import BACKENDS, fresh_database

SIDE_BY_SIDE = (Road("1", 0.0), Road("2", 5000.0, b_speed_mps=26.0, b_start_m=-40.0))


@pytest.fixture(params=BACKENDS)
def world(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[World]:
    """Two stepped maneuvers side by side in the default region, each driver on its trip,
    t_0 asked by neither yet."""
    with fresh_database(request.param, tmp_path) as url:
        found = make_world(url, tmp_path, SIDE_BY_SIDE)
        try:
            for road in ("1", "2"):
                found.start(road, clock="stepped", trips=True)
            yield found
        finally:
            found.engine.dispose()


def _tick(world: World, road: str, k: int) -> TickRecord:
    t = ROAD_START_S + k * 0.1
    return world.sp.maneuvers.tick(f"C{road}", f"m{road}", t)


def _measured(record: TickRecord) -> dict[str, float]:
    assert record.assessment is not None
    return {a: v.compliance for a, v in record.assessment.agents.items()}


def _eq1(world: World) -> tuple[float, float]:
    compliance = world.sp.parameters.setup({}).params.compliance
    return compliance.alpha, compliance.q_star


def test_two_stepped_maneuvers_in_one_region_see_one_c_moved_by_both(world: World) -> None:
    records: dict[str, list[TickRecord]] = {"1": [], "2": []}
    for k in range(6):
        world.at(k)
        for road in ("1", "2"):
            records[road].append(_tick(world, road, k))
    rows = world.rows(DEFAULT_REGION)
    assert [r.time_s for r in rows] == [ROAD_START_S + k * 0.1 for k in range(5)]  # t_5 waits
    alpha, q_star = _eq1(world)
    for k, row in enumerate(rows):
        measured = [_measured(records["1"][k]), _measured(records["2"][k])]
        expected, movers = step(row.cost_before, measured, alpha, q_star)
        assert row.cost_after == expected
        assert movers == ["B1", "B2", "C1", "C2"]
        assert row.closed_by == "m1"  # the first tick at t_{k+1} closed t_k
        for road in ("1", "2"):  # both read the one C at the next instant
            assert records[road][k + 1].costs_in_force.global_cost == row.cost_after
            assert records[road][k + 1].region_id == DEFAULT_REGION


def test_a_tick_at_a_closed_instant_moves_nothing_and_a_silent_client_blocks_nobody(
    world: World,
) -> None:
    for k in range(2):
        world.at(k)
        for road in ("1", "2"):
            _tick(world, road, k)
    for k in range(2, 5):  # m1's client stops asking; m2's goes on
        world.at(k)
        _tick(world, "2", k)
    rows = world.rows(DEFAULT_REGION)
    assert [r.seq for r in rows] == [1, 2, 3, 4]  # t_0 .. t_3 closed, m1 waited for by none
    assert {m.agent_id for m in rows[1].movers} == {"B1", "B2", "C1", "C2"}
    assert all({m.agent_id for m in r.movers} == {"B2", "C2"} for r in rows[2:])
    late = _tick(world, "1", 2)  # m1 asks for t_2 again, after t_2 was closed
    assert late.costs_in_force.global_cost == rows[2].cost_before
    assert any("closed already" in note for note in late.notes)
    world.at(5)
    _tick(world, "2", 5)  # closes t_4: m1's late measurement of t_2 is in no row
    after = world.rows(DEFAULT_REGION)
    assert after[:4] == rows and len(after) == 5
    assert {m.agent_id for m in after[4].movers} == {"B2", "C2"}
    assert world.sp.registry.maneuvers.tick("m1", 2) is not None  # stored and assessed
    assert world.sp.ledger.verify().clean


def test_a_stepped_maneuver_in_one_period_keeps_its_own_c(tmp_path: Path) -> None:
    """The paper's setting: C is global to one cooperation request and its period."""
    with fresh_database("sqlite", tmp_path) as url:
        world = make_world(url, tmp_path, SIDE_BY_SIDE[:1])
        try:
            world.start("1", clock="stepped")
            for k in range(4):
                world.at(k)
                record = _tick(world, "1", k)
                assert record.region_id is None
            assert world.sp.registry.maneuvers.get("m1").region_id == DEFAULT_REGION
            assert world.rows(DEFAULT_REGION) == []
            assert (
                world.sp.registry.regions.standings([DEFAULT_REGION], 1e9)[DEFAULT_REGION].pending
                == []
            )
        finally:
            world.engine.dispose()
