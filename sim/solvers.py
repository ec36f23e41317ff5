"""Solvers built once per parameter set and shared by every run in the process."""

from __future__ import annotations

from functools import cache

from planner.merging import MergePlanner, PlannerParams, build_solvers
from planner.problems import FixedHorizonSolver, LateralSolver
from planner.vehicles import VehicleLimits


@cache
def merge_planner(params: PlannerParams) -> MergePlanner:
    return MergePlanner(params)


@cache
def lateral_ocp(limits: VehicleLimits, wheelbase_m: float, lane_width_m: float) -> LateralSolver:
    from planner.lateral import LateralOcp

    return LateralOcp(limits, wheelbase_m, lane_width_m)


@cache
def human_solver(params: PlannerParams) -> FixedHorizonSolver:
    """The drivers' eq. 19, solved by the same kind of solver as the SP's OCPs."""
    return build_solvers(params)[1]
