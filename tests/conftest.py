"""Shared fixtures: the paper's parameters and solvers built once per test run."""

from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings
from sqlalchemy import Engine

from db.base import Base
from db.engine import make_engine
from planner.ipopt import FixedHorizonOcp, MergingCavOcp
from planner.lateral import LateralOcp
from planner.merging import MergePlanner, PlannerParams
from sim.scenario import Scenario, load_scenario
from tests.databases import BACKENDS, FakeClock, empty_tables, fresh_database

SLOW_MODULES = (
    "tests/ledger/test_ledger_concurrency.py",
    "tests/ledger/test_ledger_crash.py",
    "tests/ledger/test_ledger_stateful.py",
)
"""Modules of slow tests (many processes, SIGKILLs, long property runs), marked here."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    root = Path(str(config.rootpath))
    for item in items:
        if str(Path(str(item.path)).relative_to(root)) in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)


# Property tests check behaviour, not speed: a busy machine must not fail them on a deadline.
settings.register_profile("project", deadline=None)
settings.load_profile("project")


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario()


@pytest.fixture(scope="session")
def planner_params(paper: Scenario) -> PlannerParams:
    return paper.planner_params()


@pytest.fixture(scope="session")
def cav_ocp(planner_params: PlannerParams) -> MergingCavOcp:
    return MergingCavOcp(planner_params.limits, planner_params.safety, planner_params.settings)


@pytest.fixture(scope="session")
def vehicle_ocp(planner_params: PlannerParams) -> FixedHorizonOcp:
    return FixedHorizonOcp(planner_params.limits, planner_params.safety, planner_params.settings)


@pytest.fixture(scope="session")
def lateral_ocp(planner_params: PlannerParams, paper: Scenario) -> LateralOcp:
    return LateralOcp(planner_params.limits, paper.road.wheelbase_m, paper.road.lane_width_m)


@pytest.fixture(scope="session")
def merge_planner(planner_params: PlannerParams) -> MergePlanner:
    return MergePlanner(planner_params)


@pytest.fixture(scope="module", params=BACKENDS)
def database_url(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    """An empty database (module scope) with every table (ledger and registry)."""
    with fresh_database(request.param, tmp_path_factory.mktemp("ledger")) as url:
        engine = make_engine(url)
        try:
            Base.metadata.create_all(engine)
        finally:
            engine.dispose()
        yield url


@pytest.fixture(params=BACKENDS)
def empty_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A database without any table, for one test."""
    with fresh_database(request.param, tmp_path) as url:
        yield url


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def engine(database_url: str) -> Iterator[Engine]:
    engine = make_engine(database_url)
    empty_tables(engine)
    yield engine
    engine.dispose()
