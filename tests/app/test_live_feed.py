"""The live stream's feed: every tick of every replica reaches each viewer in order; a
viewer that stalls is dropped, and the ticks stay on time while it does. Three replicas'
wall clocks in simulated time (``tests.app.test_replica_time``): nothing sleeps."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from app.errors import Overloaded
from app.live import VIEWER_FRAMES, LiveFeed, Viewer, buckets_of, p99_ms
from app.metrics import Metrics
from db.engine import make_engine
from registry import Registry
from tests.app.test_replica_time import DELTA, Cluster, Database, true
from wire.live import RoadFrame

ROAD = RoadFrame(lane_width_m=4.0, lanes=2, x_from_m=0.0, x_to_m=500.0)


async def inline(function: Callable[..., Any], *args: Any) -> Any:
    """The registry read on the loop itself: the simulated time stays deterministic."""
    return function(*args)


def _feed(tmp_path: Path, database: Database) -> LiveFeed:
    registry = Registry(make_engine(f"sqlite:///{tmp_path / 'sp.sqlite3'}"))
    registry.create_schema()

    async def sleep(seconds: float) -> None:  # the feed's pace, on the simulated clock
        until = database.now + seconds
        while database.now < until:
            await asyncio.sleep(0)

    return LiveFeed(
        registry, Metrics(), ROAD, DELTA, clock=lambda: database.now, sleep=sleep, offload=inline
    )


async def _watch(cluster: Cluster, feed: LiveFeed, seconds: float) -> list[dict[str, Any]]:
    """Run the cluster with a stalled viewer and a reading one; what the reader got."""
    feed.start()
    stalled, reader = feed.join(), feed.join()
    got: list[dict[str, Any]] = []

    async def read(viewer: Viewer) -> None:
        while True:
            got.append(json.loads(await viewer.next()))

    reading = asyncio.get_running_loop().create_task(read(reader))
    await cluster.run(seconds, watcher=feed)
    for _ in range(10):  # the last ticks handed over, shown
        await asyncio.sleep(0)
    assert stalled.dropped.is_set() and stalled not in feed.viewers
    assert len(stalled) == VIEWER_FRAMES  # it read nothing, and was given no more
    reading.cancel()
    await feed.stop()
    return got


def test_a_stalled_viewer_is_dropped_while_the_ticks_stay_on_time(tmp_path: Path) -> None:
    unwatched = Cluster([true, true, true])
    asyncio.run(unwatched.run(6.0))
    cluster = Cluster([true, true, true])
    feed = _feed(tmp_path, cluster.database)
    got = asyncio.run(_watch(cluster, feed, 6.0))
    assert cluster.early_ticks() == [] and cluster.ticks_missing() == 0 and cluster.lost() == 0
    # every tick started when it starts with nobody watching, to the simulated instant
    assert [s[1:] for s in cluster.database.starts] == [s[1:] for s in unwatched.database.starts]
    assert feed.dropped_viewers == 1 and len(feed.viewers) == 1
    shown = [(f["maneuver_id"], f["record"]["k"]) for f in got if f["type"] == "tick"]
    stored = [(m, k) for _, m, k, _ in cluster.database.starts]
    assert sorted(shown) == sorted(stored) and len(stored) > 4 * 50  # every tick, once
    for maneuver_id in {m for m, _ in stored}:
        ks = [k for m, k in shown if m == maneuver_id]
        assert ks == sorted(ks)  # in order
    assert got[0]["type"] == "road"
    assert any(f["type"] == "vehicles" for f in got) and any(f["type"] == "health" for f in got)
    health = [f for f in got if f["type"] == "health"][-1]
    assert health["viewers"] == 1 and health["viewers_dropped"] == 1
    assert health["ticks_per_s"] > 0


def test_a_full_house_is_refused_and_nobody_watching_costs_nothing(tmp_path: Path) -> None:
    feed = _feed(tmp_path, Database())
    cluster = Cluster([true])
    feed.ticked(*_tick(cluster))  # nobody watches: not even queued
    assert not feed._inbox  # noqa: SLF001 - what a tick costs with nobody watching

    async def fill() -> None:  # a viewer belongs to its stream's event loop
        for _ in range(32):
            feed.join()
        with pytest.raises(Overloaded, match="viewers"):
            feed.join()

    asyncio.run(fill())


def _tick(cluster: Cluster) -> tuple[Any, Any, None]:
    from tests.app.test_replica_time import maneuver, record

    return maneuver("m0", 1), record(0, 0.0), None


def test_p99_is_the_bucket_bound_that_holds_it_over_the_window() -> None:
    metrics = Metrics()
    assert p99_ms(buckets_of(metrics.tick_lateness)) is None
    for _ in range(98):
        metrics.tick_lateness.observe(0.0004)
    metrics.tick_lateness.observe(0.02)
    metrics.tick_lateness.observe(0.02)
    before = buckets_of(metrics.tick_lateness)
    assert p99_ms(before) == 25.0  # the 99th of 100 is in (10, 25] ms
    for _ in range(10):
        metrics.tick_lateness.observe(0.0002)
    assert p99_ms(buckets_of(metrics.tick_lateness), before) == 0.25  # only the last 10
    assert p99_ms(before, before) is None  # nothing since


def test_the_vehicles_frame_shows_who_is_on_the_road(tmp_path: Path) -> None:
    """Every vehicle's latest report with its kind and prior; not a roadside unit, not a
    vehicle silent long before the newest report (it left the road)."""
    from registry import StateReport
    from registry.vehicles.service import Station
    from wire.live import VehiclesFrame

    feed = _feed(tmp_path, Database())
    registry = feed.registry
    for vid, kind in (("C", "CAV"), ("h1", "HDV"), ("gone", "HDV")):
        registry.vehicles.register(Station(vid, kind, proclivity=0.25), vid * 8, 2**62)
    unit = Station("rsu-1", "RSU", position_x_m=500.0, position_y_m=-6.0, sensor_range_m=1e3)
    registry.vehicles.register(unit, "rsu" * 8, 2**62)
    registry.reports.record(
        [
            StateReport("gone", 100.0, 5.0, 4.0, 0.0, 20.0),
            StateReport("C", 130.0, 30.0, 0.0, 0.0, 23.0),
            StateReport("h1", 130.0, 20.0, 4.0, 0.0, 26.0),
            StateReport("rsu-1", 130.0, 500.0, -6.0, 0.0, 0.0),
        ]
    )
    frame = VehiclesFrame.model_validate_json(feed.vehicles())
    assert frame.time_s == 130.0
    assert [(v.station_id, v.station_type, v.proclivity) for v in frame.vehicles] == [
        ("C", "CAV", 0.25),
        ("h1", "HDV", 0.25),
    ]
    assert (frame.vehicles[1].x_m, frame.vehicles[1].y_m) == (20.0, 4.0)


def test_a_wall_ticks_health_is_its_lateness_duration_and_overrun(tmp_path: Path) -> None:
    from dataclasses import replace

    from tests.app.test_replica_time import maneuver, record
    from wire.clock import ITS_EPOCH_UNIX_S

    feed = _feed(tmp_path, Database())
    feed.grace_s = 0.02
    wall = replace(maneuver("m0", 5), clock="wall")
    tick = record(4, 1000.0)
    unix = 1000.0 + ITS_EPOCH_UNIX_S  # t_k on the wall clock
    on_time = feed.tick_health(wall, tick, (unix + 0.025, unix + 0.045))
    assert on_time == {"lateness_ms": 5.0, "duration_ms": 20.0, "overran": False}
    late = feed.tick_health(wall, tick, (unix + 0.1, unix + 0.15))
    assert late is not None and late["overran"] and late["lateness_ms"] == 80.0
    assert feed.tick_health(wall, tick, None) is None  # relayed: its replica knows
    assert feed.tick_health(maneuver("m0", 5), tick, (unix, unix)) is None  # stepped
