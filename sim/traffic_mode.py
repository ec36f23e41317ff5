"""The scenario's section of the planner's traffic mode (``[traffic]``), validated like the
others; ``maneuver.planner_mode = "traffic"`` turns it on (docs/planner.md)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from planner.traffic_params import TrafficParams


class Traffic(BaseModel):
    """Every value of the traffic mode; the paper gives none (all CHOSEN)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    horizon_max_s: float = Field(default=6.0, gt=0, le=60.0)
    """The longest horizon from t_k over which C lines up with a gap."""
    horizons: int = Field(default=6, ge=1, le=30)
    """Horizons tried per pair, evenly up to ``horizon_max_s``."""
    deadline_s: float = Field(default=60.0, gt=0, le=600.0)
    """A maneuver fails when C has not started its lateral move this long after t_0."""
    cooperation_accel_mps2: float = Field(default=1.0, ge=0, le=7.0)
    """How much the pair may widen a gap: each end by 0.5 a H^2 over a horizon H."""
    gap_margin_m: float = Field(default=2.0, ge=0, le=20.0)
    """C lines up this far inside eq. 20's safe distances (to U, i and i+1)."""
    obstacle_extra_length_m: float = Field(default=7.0, ge=0, le=30.0)
    """How much longer than a car a fast-lane obstacle is (SUMO's truck 12 m, its car 5 m):
    a vehicle behind it keeps d(v) to its front less this."""
    speed_min_mps: float = Field(default=1.0, gt=0)
    """v_min of eq. 10 in the traffic mode: a queue moves slower than the paper's 15 m/s."""

    def params(self) -> TrafficParams:
        return TrafficParams(
            self.horizon_max_s,
            self.horizons,
            self.deadline_s,
            self.cooperation_accel_mps2,
            self.gap_margin_m,
            self.obstacle_extra_length_m,
        )
