"""Copies of one road for the regions' tests: on each, C behind U and a human driver B
with a toll, moving at constant speeds; the SP (``SocialPlanner``) on one database, its
clock at the road's t_k (no background parts: the tests tick)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import Engine

from app.sp import SocialPlanner
from app.sp.wall import Outcome
from db.engine import make_engine
from db.schema import upgrade_to_head
from ledger.service import Ledger
from planner.record import TickRecord
from registry import RegionCost, Registry, StateReport, Station
from sim.scenario import load_scenario
from tests.app.conftest import make_settings
from tests.databases import FakeClock
from wire.clock import ITS_EPOCH_UNIX_S

DELTA = 0.1
ROAD_START_S = 700_000_000.0
"""t_0 on the road's clock (seconds since the ITS epoch), on the Delta grid."""
TOLL = 20


@dataclass(frozen=True)
class Road:
    """One copy of the road: its vehicles' place at t_0 and B's speed."""

    name: str
    x_m: float
    b_speed_mps: float = 28.0
    b_start_m: float = -50.0
    """B's place at t_0 relative to C."""


@dataclass
class World:
    engine: Engine
    clock: FakeClock
    sp: SocialPlanner
    roads: Sequence[Road]
    replicas: list[SocialPlanner] = field(default_factory=list)

    def report(self, t: float, roads: Sequence[str] | None = None) -> None:
        reports = []
        for road in self.roads:
            if roads is not None and road.name not in roads:
                continue
            x, dt = road.x_m, t - ROAD_START_S
            b = x + road.b_start_m + road.b_speed_mps * dt
            reports += [
                StateReport(f"B{road.name}", t, b, 4.0, 0.0, road.b_speed_mps),
                StateReport(f"C{road.name}", t, x + 25.0 * dt, 0.0, 0.0, 25.0),
                StateReport(f"U{road.name}", t, x + 40.0 + 25.0 * dt, 0.0, 0.0, 25.0),
            ]
        self.sp.registry.reports.record(reports)

    def at(self, k: int, roads: Sequence[str] | None = None) -> float:
        """t_k, with the clock moved there and the roads' vehicles reporting at it."""
        t = ROAD_START_S + k * DELTA
        self.clock.now = ITS_EPOCH_UNIX_S + t
        self.report(t, roads)
        return t

    def instant(
        self, k: int, ids: Sequence[str], sp: SocialPlanner | None = None
    ) -> dict[str, Outcome]:
        """The wall ticks of ``ids`` at t_k as one instant (of ``sp``, a replica)."""
        t = self.at(k)
        instant = (sp or self.sp).maneuvers.instant(t, list(ids), time.perf_counter())
        for entry in instant.planning():
            instant.plan(entry)
        return instant.close()

    def start(self, road: str, clock: str = "wall", trips: bool = False) -> None:
        """C of the road asks (a wall request ticks its t_0), its driver in its period
        or on its own trip."""
        period = None if trips else f"p{road}"
        self.sp.maneuvers.request(
            f"C{road}", f"m{road}", f"U{road}", period, clock=clock, driver_trips=trips
        )

    def records(self, maneuver_id: str) -> list[TickRecord]:
        stored = self.sp.registry.maneuvers.ticks(maneuver_id, limit=1000)
        return [TickRecord.from_dict(t.record) for t in stored]

    def rows(self, region_id: str) -> list[RegionCost]:
        return self.sp.registry.regions.page(region_id, limit=1000)

    def replica(self) -> SocialPlanner:
        """Another SP process on the same database and clock."""
        sp = _planner(self.engine, self.clock, self.sp.settings)
        self.replicas.append(sp)
        return sp


def _planner(engine: Engine, clock: FakeClock, settings: Any) -> SocialPlanner:
    ledger = Ledger(engine, clock=clock)
    ledger.setup()
    registry = Registry(engine, clock)
    scenario = load_scenario(settings.scenario_path)
    return SocialPlanner(ledger, registry, scenario, settings, clock)


def make_world(
    url: str, tmp_path: Path, roads: Sequence[Road], config: dict[str, Any] | None = None
) -> World:
    """The SP on ``url``, the roads' stations registered, funded, each B with two periods
    opened for no CAV (``p{road}`` for a maneuver to name, and a trip of its own); the
    operator's ``config`` set."""
    upgrade_to_head(url)
    engine = make_engine(url)
    clock = FakeClock(ITS_EPOCH_UNIX_S + ROAD_START_S)
    settings = make_settings(tmp_path / "unused.sqlite3").model_copy(
        update={"database_url": url, "corroborate_requests": False}
    )
    world = World(engine, clock, _planner(engine, clock, settings), roads)
    sp = world.sp
    for road in roads:
        r = road.name
        sp.credentials.register(Station(f"C{r}", "CAV", desired_speed_mps=30.0), 3600.0)
        sp.credentials.register(Station(f"U{r}", "obstacle"), 3600.0)
        sp.credentials.register(Station(f"B{r}", "HDV", desired_speed_mps=28.0), 3600.0)
        sp.accounts.top_up(f"B{r}", 10_000, transfer_id=f"t-B{r}")
        sp.accounts.open_period(f"p{r}", {f"B{r}": TOLL})  # any CAV's: a trip of B's
        sp.accounts.open_period(f"trip-B{r}", {f"B{r}": TOLL})
    if config is not None:
        sp.parameters.replace(config)
    world.report(ROAD_START_S)
    return world
