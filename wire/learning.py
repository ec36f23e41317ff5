"""The drivers' learned responses as the operator, the auditors and each driver read them
(docs/learning.md). Nothing here is client-settable: the SP learns it from the ticks."""

from __future__ import annotations

from pydantic import BaseModel, Field

from wire.base import Output


class Estimate(BaseModel):
    """A posterior mean and its standard deviation."""

    mean: float
    sd: float


class ResponsePriorRead(BaseModel):
    """The operator's prior the model started from: eq. 5's values and their spread."""

    proclivity: float = Field(description="q_i as registered when the driver was first learned")
    w_q: float
    w_c: float
    w_i: float
    sd_proclivity: float
    sd_sensitivity: float


class DriverModelRead(BaseModel):
    """One driver's learned response: P_i = sigma(theta_0 + theta_c C + theta_i c_i),
    averaged with eq. 5 as given by their evidence."""

    vehicle_id: str
    maneuvers: int = Field(description="maneuvers whose evidence the model holds")
    ticks: int
    stubborn: bool = Field(description="the posterior says it does not respond to the costs")
    version: int
    updated_at_us: int
    prior: ResponsePriorRead
    proclivity: Estimate = Field(description="theta_0, logit scale")
    sensitivity_global: Estimate = Field(description="theta_c, logit per unit of C")
    sensitivity_individual: Estimate = Field(description="theta_i, logit per unit of c_i")
    covariance: list[list[float]]
    compliance_at_zero_costs: float = Field(description="the predicted P_i at C = c_i = 0")
    prior_weight: float = Field(description="the evidence's weight on eq. 5 as given")
    observed_compliance_rate: float | None
    highest_costs: tuple[float, float] = Field(
        description="(C, c_i) of the tick that pressed the driver hardest"
    )
    converged: bool


class DriverModelPage(BaseModel):
    """One page in driver id order; pass ``next_after`` back as ``after``."""

    items: list[DriverModelRead]
    next_after: str | None


class DriverEvidenceRead(Output):
    """One maneuver's evidence on the driver: per tick, the costs published and the
    compliance measured after them."""

    vehicle_id: str
    maneuver_id: str
    seq: int = Field(description="the model's version after this evidence")
    ticks: int
    global_cost: list[float]
    individual_cost: list[float]
    compliance: list[float]
    stubborn_after: bool
    recorded_at_us: int


class DriverEvidencePage(BaseModel):
    """One page, oldest first; pass ``next_after`` back as ``after``."""

    items: list[DriverEvidenceRead]
    next_after: int | None
