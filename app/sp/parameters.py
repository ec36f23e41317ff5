"""The parameters a maneuver runs with: the scenario's, with the operator's overrides.

A maneuver keeps the overrides in force at its start (stored with it); the parameters
derived from them are built once per distinct set of overrides and cached, so a tick does
not re-validate the scenario.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from app.sp.regional import RoadRegions, road_regions
from ledger.errors import InvalidInput
from ledger.rules import ChargeRule
from planner.compliance import ControllerMode
from planner.maneuver import ManeuverParams
from planner.merging import MergePlanner
from planner.problems import LateralSolver
from planner.regions import RegionError
from registry import Registry
from sim.closed_loop import run_closed_loop
from sim.learning_mode import Learning
from sim.scenario import Scenario, parse_scenario
from sim.solvers import lateral_ocp, merge_planner

OVERRIDABLE_SECTIONS = ("compliance", "maneuver", "weights", "learning")
CACHED_CONFIGS = 64


@dataclass(frozen=True)
class ManeuverSetup:
    """Everything a maneuver's ticks need, derived once from its overrides."""

    params: ManeuverParams
    sampling_period_s: float
    sensor_rear_m: float
    sensor_front_m: float
    planner: MergePlanner
    lateral: LateralSolver
    learning: Learning
    """What the SP learns of its drivers and how it plans with it (off: the paper)."""
    regions: RoadRegions
    """The regions of road its C(k) is read in and its agents move."""


class Parameters:
    def __init__(self, scenario: Scenario, registry: Registry) -> None:
        self.scenario = scenario
        self.registry = registry
        self._setup = lru_cache(maxsize=CACHED_CONFIGS)(self._build_setup)

    def scenario_with(self, config: dict[str, Any]) -> Scenario:
        """The base scenario with the operator's overrides, validated like a file."""
        if not any(config.get(section) for section in OVERRIDABLE_SECTIONS):
            return self.scenario
        data = self.scenario.model_dump(mode="json")
        for section in OVERRIDABLE_SECTIONS:
            data[section].update(config.get(section) or {})
        return parse_scenario(data, "configuration")

    def current(self) -> tuple[int, dict[str, Any]]:
        """(version, overrides) in force now."""
        return self.registry.config.get()

    def replace(self, config: dict[str, Any]) -> int:
        """Replace the overrides (validated first: the regions too, ``InvalidInput``
        naming what cannot be); maneuvers already running keep theirs."""
        self.scenario_with(config)
        self.charge_rule(config)
        try:
            road_regions(config)
        except RegionError as exc:
            raise InvalidInput(f"regions: {exc}") from None
        return self.registry.config.set(config)

    @staticmethod
    def charge_rule(config: dict[str, Any]) -> ChargeRule:
        return ChargeRule(**(config.get("charge_rule") or {}))

    def warm_up(self) -> None:
        """Compile and run every solver once (the paper's closed loop on the scenario's
        vehicles, in-process): the first real tick then costs what every tick costs."""
        setup = self.setup(self.current()[1])
        scenario = self.scenario.with_solver(setup.params.planner.solver)
        run_closed_loop(scenario)

    def setup(self, config: dict[str, Any]) -> ManeuverSetup:
        """The parameters and solvers of a maneuver with these overrides (cached)."""
        return self._setup(json.dumps(config, sort_keys=True, allow_nan=False))

    def _build_setup(self, config_json: str) -> ManeuverSetup:
        config = json.loads(config_json)
        scenario = self.scenario_with(config)
        mode = ControllerMode(config.get("controller_mode") or ControllerMode.BOTH.value)
        params = scenario.maneuver_params(mode)
        m = scenario.maneuver
        return ManeuverSetup(
            params,
            m.sampling_period_s,
            m.sensor_rear_m,
            m.sensor_front_m,
            merge_planner(params.planner),
            lateral_ocp(
                params.planner.limits,
                params.wheelbase_m,
                params.lane_width_m,
                params.planner.solver,
            ),
            scenario.learning,
            road_regions(config),
        )
