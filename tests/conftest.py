"""Shared fixtures: the paper's parameters and solvers built once per test run."""

import pytest
from hypothesis import settings

from planner.merging import MergePlanner, PlannerParams
from planner.ocp import FixedHorizonOcp, LateralOcp, MergingCavOcp
from planner.scenario import Scenario, load_scenario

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
