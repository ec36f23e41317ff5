"""The paper's scenario (one maneuver, one region) read through its region's C(k): the
numbers are the reproduction's (``sim.closed_loop``), on the wall clock and stepped with
the drivers on their trips, and the region's C series is the maneuver's C series, bit for
bit."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from planner.compliance import global_cost_update
from planner.record import TickRecord
from planner.regions import DEFAULT_REGION
from registry import RegionCost, StateReport, Station
from sim.closed_loop import build_world, run_closed_loop
from sim.scenario import Scenario, load_scenario
from tests.app.paper_api import AUDITOR, drive, report_all, settings, setup_paper, world_of
from tests.app.regions_world import make_world
from tests.databases import BACKENDS, fresh_database
from wire.clock import ITS_EPOCH_UNIX_S


def _same_series(records: list[TickRecord], rows: list[RegionCost], paper: Scenario) -> None:
    """The region's rows are the maneuver's eq. 1, instant by instant, exactly: C(k) in
    force at each tick is the row before's C(k+1), and each row is eq. 1 over that tick's
    agents (every agent measured: the scenario averages all)."""
    compliance = paper.maneuver_params().compliance
    measured = [r for r in records if r.assessment is not None]
    assert [row.seq for row in rows] == list(range(1, len(rows) + 1))
    for row, record in zip(rows, measured, strict=False):
        assert record.assessment is not None
        assert row.time_s == record.time_s
        assert row.cost_before == record.costs_in_force.global_cost
        agents = record.assessment.agents
        own = global_cost_update(
            row.cost_before,
            [agents[a].compliance for a in agents],
            compliance.alpha,
            compliance.q_star,
        )
        assert row.cost_after == own
        assert {m.agent_id for m in row.movers} == set(agents)
    for before, after in zip(measured, measured[1:], strict=False):
        assert before.assessment is not None
        assert after.costs_in_force.global_cost == before.assessment.global_cost


def _close_to(records: list[TickRecord], expected: list[TickRecord], rel: float) -> None:
    assert len(records) == len(expected)
    for ours, theirs in zip(records, expected, strict=True):
        assert ours.phase == theirs.phase and ours.pair == theirs.pair
        assert ours.costs_in_force.global_cost == pytest.approx(
            theirs.costs_in_force.global_cost, rel=rel, abs=1e-12
        )


def test_the_paper_on_the_wall_clock_is_the_reproduction_in_its_region(tmp_path: Path) -> None:
    """The road's clock at t_0 = 0 (the ITS epoch), as the reproduction's, so that the
    two compare to rounding: at t_0 = 7e8 s a sum of 0.1 s steps is 1e-7 s off t_k."""
    paper = load_scenario()
    expected = run_closed_loop(paper).records
    delta = paper.maneuver.sampling_period_s
    with fresh_database("sqlite", tmp_path) as url:
        world = make_world(url, tmp_path, [])
        world.clock.now = ITS_EPOCH_UNIX_S
        sp = world.sp
        try:
            for v in paper.vehicles:
                station = Station(
                    v.id, v.kind, desired_speed_mps=v.desired, proclivity=v.proclivity
                )
                sp.credentials.register(station, 3600.0)
            humans = [v.id for v in paper.fast_lane if v.kind == "HDV"]
            for h in humans:
                sp.accounts.top_up(h, 100, transfer_id=f"top-{h}")
            # opened for no CAV: a period of C's own keeps its own C (the paper's setting)
            sp.accounts.open_period("p1", dict.fromkeys(humans, 20))
            road = build_world(paper)

            def report() -> None:
                sp.registry.reports.record(
                    [
                        StateReport(vid, road.time_s, s.x_m, s.y_m, s.heading_rad, s.speed_mps)
                        for vid, s in road.states().items()
                    ]
                )

            report()
            sp.maneuvers.request("C", "m1", "U", "p1", clock="wall")
            record = world.records("m1")[0]
            k = 0
            while not record.phase.ended:
                road.advance(record, delta)
                k += 1
                t = k * delta
                world.clock.now = ITS_EPOCH_UNIX_S + t
                report()
                found = sp.maneuvers.tick_on_clock("m1", t, time.perf_counter())
                assert isinstance(found, TickRecord), found
                record = found
            records = world.records("m1")
            assert all(r.region_id == DEFAULT_REGION for r in records)
            _same_series(records, world.rows(DEFAULT_REGION), paper)
            _close_to(records, expected, rel=1e-9)
        finally:
            world.engine.dispose()


@pytest.fixture(params=BACKENDS)
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """An empty database: an SQLite file, or a fresh PostgreSQL schema."""
    with fresh_database(request.param, tmp_path) as url:
        yield url


def test_the_paper_stepped_on_the_drivers_trips_is_the_reproduction_in_its_region(
    database_url: str,
) -> None:
    """Stepped, each driver on its trip (the period opened for C holds their tolls): its
    C is the region's, closed instant by instant by its next tick."""
    paper = load_scenario()
    expected = run_closed_loop(paper).records
    world = world_of(paper)
    delta = paper.maneuver.sampling_period_s
    changed = settings(database_url).model_copy(update={"corroborate_requests": False})
    with TestClient(create_app(changed)) as client:
        tokens = setup_paper(client, paper)
        report_all(client, tokens, world)
        r = client.post(
            "/v1/maneuvers",
            json={"maneuver_id": "m1", "obstacle_id": "U", "driver_trips": True},
            headers=tokens["C"],
        )
        assert r.status_code == 201, r.text
        last = drive(client, tokens, world, delta)
        assert last is not None and last["phase"] == "completed"
        ticks = client.get("/v1/maneuvers/m1/ticks?limit=500", headers=AUDITOR).json()["items"]
        records = [TickRecord.from_dict(t["record"]) for t in ticks]
        rows = client.get(f"/v1/regions/{DEFAULT_REGION}/costs?limit=1000", headers=AUDITOR)
        assert rows.status_code == 200, rows.text
        found = [
            RegionCost(
                DEFAULT_REGION, r["seq"], r["time_s"], r["cost_before"], r["cost_after"], [], ""
            )
            for r in rows.json()["items"]
        ]
        # every instant is closed by the next tick (the last by the one that ends it)
        assert len(found) == sum(1 for r in records if r.assessment is not None)
        _same_series_costs(records, found)
        _close_to(records, expected, rel=1e-9)
        advice = client.get("/v1/vehicles/4/advice/m1?k=3", headers=tokens["4"]).json()
        assert advice["region_id"] == DEFAULT_REGION  # the region's C, as every advice
        assert advice["global_cost"] == found[2].cost_after == records[3].costs_in_force.global_cost
        planner = client.app.state.planner  # type: ignore[attr-defined]
        movers = planner.registry.regions.page(DEFAULT_REGION, limit=1000)
        _same_series(records, movers, paper)


def _same_series_costs(records: list[TickRecord], rows: list[RegionCost]) -> None:
    measured = [r for r in records if r.assessment is not None]
    for row, record in zip(rows, measured, strict=False):
        assert record.assessment is not None
        assert (row.time_s, row.cost_before, row.cost_after) == (
            record.time_s,
            record.costs_in_force.global_cost,
            record.assessment.global_cost,
        )
