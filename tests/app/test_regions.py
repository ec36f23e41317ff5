"""One C(k) per region of road on the wall clock (``app.sp.regional``): the maneuvers of a
region meet at each t_k (measured with C(k), C moved once by all, each record given
C(k+1)); two regions move independently; a vehicle that crosses moves the new region's C
from its next tick on while its maneuver keeps its region; a replica's take-over continues
a region's C(k) without a jump, and one that held a region's row stale is refused by its
key and decides again."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from planner.record import TickRecord
from planner.regions import DEFAULT_REGION, step
from tests.app.regions_world import Road, World, make_world
from tests.databases import BACKENDS, fresh_database

ALPHA_QSTAR = ("alpha", "q_star")
SIDE_BY_SIDE = (Road("1", 0.0), Road("2", 5000.0, b_speed_mps=26.0, b_start_m=-40.0))
"""Two copies of the road 5 km apart (out of each other's sensor range): two maneuvers
side by side; B2 drives otherwise than B1, so that the two measure differently."""
TWO_REGIONS = {
    "regions": [
        {"region_id": "west", "x_start_m": -2500.0, "x_end_m": 2500.0},
        {"region_id": "east", "x_start_m": 2500.0},
    ],
    "contiguous": ["main"],
}


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def url(backend: str, tmp_path: Path) -> Iterator[str]:
    with fresh_database(backend, tmp_path) as found:
        yield found


def _eq1(world: World) -> tuple[float, float]:
    config = world.sp.parameters.current()[1]
    compliance = world.sp.parameters.setup(config).params.compliance
    return compliance.alpha, compliance.q_star


def _measured(record: TickRecord) -> dict[str, float]:
    """What a tick measured of every agent (eq. 1 averages all: ``average_over`` all)."""
    assert record.assessment is not None
    return {a: v.compliance for a, v in record.assessment.agents.items()}


def _run(world: World, ids: list[str], ks: range) -> None:
    for k in ks:
        outcomes = world.instant(k, ids)
        assert all(isinstance(o, TickRecord) and o.k == k for o in outcomes.values()), outcomes


def test_two_maneuvers_side_by_side_see_one_c_moved_by_both(url: str, tmp_path: Path) -> None:
    world = make_world(url, tmp_path, SIDE_BY_SIDE)
    try:
        for road in ("1", "2"):
            world.start(road)
        _run(world, ["m1", "m2"], range(1, 6))
        one, two = world.records("m1"), world.records("m2")
        rows = world.rows(DEFAULT_REGION)
        alpha, q_star = _eq1(world)
        # t_0 is each request's own instant of one: the first closes it, the second finds
        # it closed (measured with C(0), its notes say so); from t_1 on they meet
        assert [r.time_s for r in rows] == [one[k].time_s for k in range(6)]
        assert any("closed already" in note for note in two[0].notes)
        assert {m.maneuver_id for m in rows[0].movers} == {"m1"}
        for k in range(1, 6):
            row = rows[k]
            assert row.seq == k + 1 and row.cost_before == rows[k - 1].cost_after
            expected, movers = step(
                row.cost_before, [_measured(one[k]), _measured(two[k])], alpha, q_star
            )
            assert row.cost_after == expected
            assert sorted(m.agent_id for m in row.movers) == movers == ["B1", "B2", "C1", "C2"]
            alone, _ = step(row.cost_before, [_measured(one[k])], alpha, q_star)
            assert alone != row.cost_after  # B2 moved it too
            for record in (one[k], two[k]):  # one C: read by both, moved once by both
                assert record.region_id == DEFAULT_REGION
                assert record.costs_in_force.global_cost == row.cost_before
                assert record.assessment is not None
                assert record.assessment.global_cost == row.cost_after
        for maneuver_id in ("m1", "m2"):  # the process goes on from the region's C
            snapshot = world.sp.registry.maneuvers.get(maneuver_id).snapshot
            assert snapshot["compliance"]["global_cost"] == rows[-1].cost_after
        assert world.sp.ledger.verify().clean
    finally:
        world.engine.dispose()


def test_two_regions_move_independently(url: str, tmp_path: Path) -> None:
    world = make_world(url, tmp_path, SIDE_BY_SIDE, {"regions": TWO_REGIONS})
    try:
        for road in ("1", "2"):
            world.start(road)
        _run(world, ["m1", "m2"], range(1, 6))
        for maneuver_id, region, agents in (
            ("m1", "west", {"B1", "C1"}),
            ("m2", "east", {"B2", "C2"}),
        ):
            records, rows = world.records(maneuver_id), world.rows(region)
            assert world.sp.registry.maneuvers.get(maneuver_id).region_id == region
            assert [r.seq for r in rows] == list(range(1, 7))
            assert all({m.agent_id for m in row.movers} == agents for row in rows)
            # each region's C is its own maneuver's eq. 1, bit for bit
            assert [r.cost_after for r in rows] == [
                record.assessment.global_cost for record in records if record.assessment
            ]
            assert [r.region_id for r in records] == [region] * 6
        west, east = world.rows("west"), world.rows("east")
        assert [r.cost_after for r in west] != [r.cost_after for r in east]
        assert world.rows(DEFAULT_REGION) == []
    finally:
        world.engine.dispose()


def test_a_vehicle_crossing_moves_the_new_region_s_c_its_maneuver_keeps_its_region(
    url: str, tmp_path: Path
) -> None:
    """B1 starts 50 m behind C1 at 28 m/s against C's 25: it passes x = -35 m, into C's
    region, between t_5 and t_6; until then it moves the region behind."""
    regions = {
        "regions": [
            {"region_id": "behind", "x_start_m": -1000.0, "x_end_m": -35.0},
            {"region_id": "ahead", "x_start_m": -35.0, "x_end_m": 1000.0},
        ]
    }
    world = make_world(url, tmp_path, [Road("1", 0.0)], {"regions": regions})
    try:
        world.start("1")
        _run(world, ["m1"], range(1, 11))
        assert world.sp.registry.maneuvers.get("m1").region_id == "ahead"
        records = world.records("m1")
        behind, ahead = world.rows("behind"), world.rows("ahead")
        crossed = min(k for k in range(11) if -50.0 + 28.0 * k * 0.1 >= -35.0)
        assert crossed == 6
        assert [r.time_s for r in behind] == [records[k].time_s for k in range(crossed)]
        assert all({m.agent_id for m in row.movers} == {"B1"} for row in behind)
        for k, row in enumerate(ahead):
            assert {m.agent_id for m in row.movers} == ({"C1"} if k < crossed else {"B1", "C1"})
        for k in range(1, 11):  # m1 reads the region it started in, to its end
            assert records[k].region_id == "ahead"
            assert records[k].costs_in_force.global_cost == ahead[k - 1].cost_after
    finally:
        world.engine.dispose()


def test_a_replica_s_take_over_continues_the_region_s_c_without_a_jump(
    backend: str, url: str, tmp_path: Path
) -> None:
    with fresh_database(backend, tmp_path) as other:
        alone = make_world(other, tmp_path, SIDE_BY_SIDE)
        world = make_world(url, tmp_path, SIDE_BY_SIDE)
        try:
            for w in (alone, world):
                for road in ("1", "2"):
                    w.start(road)
            _run(alone, ["m1", "m2"], range(1, 10))
            replica = world.replica()
            _run(world, ["m1", "m2"], range(1, 4))  # this process, then it dies
            for k in range(4, 7):  # the replica takes both maneuvers over
                outcomes = world.instant(k, ["m1", "m2"], replica)
                assert all(isinstance(o, TickRecord) for o in outcomes.values()), outcomes
            # the first process comes back holding the row of t_3 it appended: its save
            # is refused by the region's key, and the ticks are decided again from a read
            stale = world.sp.maneuvers.regional.held[DEFAULT_REGION]
            assert stale.seq == 4 and world.rows(DEFAULT_REGION)[-1].seq == 7
            _run(world, ["m1", "m2"], range(7, 10))
            rows, expected = world.rows(DEFAULT_REGION), alone.rows(DEFAULT_REGION)
            assert [r.seq for r in rows] == list(range(1, 11))
            for before, after in zip(rows, rows[1:], strict=False):
                assert after.cost_before == before.cost_after  # no jump
            assert [(r.time_s, r.cost_after) for r in rows] == [
                (r.time_s, r.cost_after) for r in expected
            ]
            assert {r.closed_by for r in rows[4:7]} <= {"m1", "m2"}
            for maneuver_id in ("m1", "m2"):
                ours = [r.to_dict() | {"solve_ms": {}} for r in world.records(maneuver_id)]
                theirs = [r.to_dict() | {"solve_ms": {}} for r in alone.records(maneuver_id)]
                assert ours == theirs
        finally:
            alone.engine.dispose()
            world.engine.dispose()


def test_a_wall_maneuver_in_a_period_opened_for_its_cav_keeps_its_own_c(
    url: str, tmp_path: Path
) -> None:
    """The paper's setting: a period opened for the drivers of one cooperation request."""
    world = make_world(url, tmp_path, SIDE_BY_SIDE[:1])
    try:
        world.sp.accounts.open_period("own", {"B1": 20}, cav_id="C1")
        world.sp.maneuvers.request("C1", "m1", "U1", "own", clock="wall")
        _run(world, ["m1"], range(1, 4))
        assert world.sp.registry.maneuvers.get("m1").region_cost is False
        assert all(r.region_id is None for r in world.records("m1"))
        assert world.rows(DEFAULT_REGION) == []
    finally:
        world.engine.dispose()
