"""The scenario's section of the learned driver responses (``[learning]``), validated like
the others; off by default (docs/learning.md). The paper learns nothing: every value here
is CHOSEN."""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

from planner.response import ResponsePrior, StubbornRule


class LearningMode(StrEnum):
    OFF = "off"  # the paper: q_i and the weights as given, nothing learned
    LEARN = "learn"  # the SP learns each driver's response after each maneuver, plans as the paper
    PLAN = "plan"  # ... and plans with it (the pair's choice, stubborn drivers planned around)


class StubbornToll(StrEnum):
    """What the SP charges a driver flagged stubborn (the operator's policy)."""

    CHARGE = "charge"  # measured and charged as anyone (the paper's one rule for all)
    EXEMPT = "exempt"  # planned around as an unmeasured vehicle: no toll is charged


class Learning(BaseModel):
    """How the SP learns each driver's response to the costs and what it does with it."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    mode: LearningMode = LearningMode.OFF
    stubborn_toll: StubbornToll = StubbornToll.CHARGE
    sd_proclivity: float = Field(default=1.5, gt=0, le=10.0)
    """The prior's spread of the proclivity (logit scale) around the operator's q_i."""
    sd_sensitivity: float = Field(default=1.5, gt=0, le=10.0)
    """The prior's spread of the sensitivities (logit per unit cost) around eq. 5's."""
    min_success: float = Field(default=0.5, ge=0, le=1)
    """The merge's chance constraint: a pair whose drivers all comply with less than this
    probability (learned) is chosen only when no feasible pair reaches it."""
    forecast_tolerance: float = Field(default=0.1, ge=0, le=1)
    """A pair whose drivers eq. 19 forecasts (with their learned P_i) to leave C short of
    eq. 20 at t_f by more than this share of the safe distance is chosen only when no
    pair that meets the chance constraint is forecast safe."""
    respond_level: float = Field(default=0.7, gt=0, lt=1)
    confidence: float = Field(default=0.9, gt=0, lt=1)
    prior_level: float = Field(default=0.9, gt=0, lt=1)
    min_maneuvers: int = Field(default=3, ge=1, le=1000)
    """The stubborn flag's rule (``planner.response.StubbornRule``)."""

    @property
    def learns(self) -> bool:
        return self.mode is not LearningMode.OFF

    @property
    def plans(self) -> bool:
        return self.mode is LearningMode.PLAN

    def rule(self) -> StubbornRule:
        return StubbornRule(
            self.respond_level, self.confidence, self.prior_level, self.min_maneuvers
        )

    def prior(self, proclivity: float, w_q: float, w_c: float, w_i: float) -> ResponsePrior:
        """The operator's prior of one driver: its registered q_i, the scenario's weights."""
        return ResponsePrior(proclivity, w_q, w_c, w_i, self.sd_proclivity, self.sd_sensitivity)
