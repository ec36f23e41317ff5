"""The operator's configuration: overrides of the scenario's parameters, as
``PUT /v1/config`` takes them and ``GET /v1/config`` returns them."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from wire.base import Input
from wire.limits import ID_REGEX

MAX_REGIONS = 1_000
"""Regions of road an SP declares, at most."""


class ComplianceConfig(Input):
    alpha: float | None = Field(default=None, gt=0.0, le=100.0)
    beta: float | None = Field(default=None, gt=0.0, le=100.0)
    gamma: float | None = Field(default=None, gt=0.0, lt=1.0)
    q_star: float | None = Field(default=None, ge=0.0, le=1.0)
    w_q: float | None = Field(default=None, ge=0.0, le=1.0)
    w_c: float | None = Field(default=None, ge=0.0, le=1.0)
    w_i: float | None = Field(default=None, ge=0.0, le=1.0)
    e_max: float | None = Field(default=None, gt=0.0, le=1000.0)


class ManeuverConfig(Input):
    sampling_period_s: float | None = Field(default=None, gt=0.0, le=1.0)
    maneuver_time_max_s: float | None = Field(default=None, gt=0.0, le=120.0)
    sensor_rear_m: float | None = Field(default=None, ge=0.0, le=5000.0)
    sensor_front_m: float | None = Field(default=None, ge=0.0, le=5000.0)
    planner_mode: Literal["paper", "traffic"] | None = None
    """The paper's planner, or its traffic mode (docs/planner.md)."""


class WeightsConfig(Input):
    alpha_t: float | None = Field(default=None, gt=0.0, le=1000.0)
    alpha_u: float | None = Field(default=None, gt=0.0, le=1000.0)
    alpha_v: float | None = Field(default=None, ge=0.0, le=1000.0)


class ChargeRuleConfig(Input):
    charge_fraction_per_tick: float | None = Field(default=None, ge=0.0, le=1.0)
    deviation_exponent: float | None = Field(default=None, gt=0.0, le=10.0)
    cost_weight: float | None = Field(default=None, ge=0.0, le=100.0)


class LearningConfig(Input):
    mode: Literal["off", "learn", "plan"] | None = None
    """Learn each driver's response to the costs (learn), and plan with it (plan)."""
    stubborn_toll: Literal["charge", "exempt"] | None = None
    """Charge a driver flagged stubborn as anyone, or plan around it unmeasured."""
    min_success: float | None = Field(default=None, ge=0.0, le=1.0)
    """The merge's chance constraint on its drivers' learned compliance."""
    forecast_tolerance: float | None = Field(default=None, ge=0.0, le=1.0)
    """How far short of eq. 20 (a share of the safe distance) eq. 19's forecast of a pair's
    drivers may leave C at t_f for the pair to count as forecast safe."""


class RegionConfig(Input):
    """A region of road: a stretch ``[x_start_m, x_end_m)`` of one road."""

    region_id: str = Field(pattern=ID_REGEX, max_length=64)
    road: str = Field(default="main", pattern=ID_REGEX, max_length=64)
    x_start_m: float
    x_end_m: float | None = None
    """Exclusive; None: open at its far end."""


class RegionsConfig(Input):
    """The operator's regions of road, each with one C(k) (docs/service.md, "Regions of
    road"); every position no region holds is in the region ``default``. The SP checks
    them (``planner.regions.Regions``: no overlap, no gap on a contiguous road)."""

    regions: list[RegionConfig] = Field(default_factory=list, max_length=MAX_REGIONS)
    contiguous: list[str] = Field(default_factory=list, max_length=MAX_REGIONS)
    """Roads on which no gap is allowed between the first region's start and the last's
    end."""
    road: str = Field(default="main", pattern=ID_REGEX, max_length=64)
    """The road this SP's vehicles report on (a report carries no road of its own)."""


class ConfigUpdate(Input):
    """Overrides of the scenario's parameters (unset fields keep the scenario's value)."""

    controller_mode: Literal["both", "local", "global", "none"] | None = None
    """Which cost controllers act (none: the baseline without compliance control)."""
    compliance: ComplianceConfig | None = None
    maneuver: ManeuverConfig | None = None
    weights: WeightsConfig | None = None
    charge_rule: ChargeRuleConfig | None = None
    learning: LearningConfig | None = None
    regions: RegionsConfig | None = None
    """Regions of road, each with one C(k) (none: one region, ``default``)."""


class ConfigRead(BaseModel):
    version: int
    """0 before the first change."""
    values: ConfigUpdate
