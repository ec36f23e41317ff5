"""Request and response bodies. Inputs forbid unknown fields and non-finite numbers; field
names follow the spirit of ETSI ITS CAM/MCM (station id and type, generation time,
position, speed, heading, acceleration; maneuver id, role, advised trajectory), SI units
last in the names. No token amount or penalty is ever client-settable by a vehicle."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
ID = Field(pattern=ID_PATTERN)


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Position(_In):
    x_m: float = Field(ge=-1e7, le=1e7)
    y_m: float = Field(ge=-100.0, le=100.0)


class ReportCreate(_In):
    """A vehicle's state (CAM-like). The station id comes from the credential."""

    generation_time_s: float = Field(ge=0.0, le=1e9)
    position: Position
    heading_rad: float = Field(ge=-3.15, le=3.15)
    speed_mps: float = Field(ge=0.0, le=100.0)
    acceleration_mps2: float = Field(default=0.0, ge=-20.0, le=20.0)


MAX_BATCH_REPORTS = 2000


class ReportBatch(_In):
    reports: list[ReportCreate] = Field(min_length=1, max_length=MAX_BATCH_REPORTS)


class ReportAck(BaseModel):
    stored: int
    ignored: int
    """Reports not newer than the stored one (late or duplicated): ignored, not errors."""


class VehicleCreate(_In):
    station_id: str = ID
    station_type: Literal["CAV", "HDV", "obstacle"]
    desired_speed_mps: float | None = Field(default=None, gt=0.0, le=100.0)
    proclivity: float = Field(default=1.0, ge=0.0, le=1.0)
    """The SP's prior q_i of the driver's compliance (Step 1)."""


class VehicleUpdate(_In):
    desired_speed_mps: float | None = Field(default=None, gt=0.0, le=100.0)
    proclivity: float = Field(ge=0.0, le=1.0)


class CredentialRead(BaseModel):
    station_id: str
    station_type: str
    credential: str
    expires_at_us: int


class VehicleRead(BaseModel):
    station_id: str
    station_type: str
    desired_speed_mps: float | None
    proclivity: float


class TopUpCreate(_In):
    transfer_id: str = ID
    amount_tokens: int = Field(ge=1, le=10**15)


StationKey = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
Tokens = Annotated[int, Field(ge=0, le=10**15)]


class PeriodCreate(_In):
    period_id: str = ID
    tolls_tokens: dict[StationKey, Tokens] = Field(
        min_length=1, max_length=1000, json_schema_extra={"additionalProperties": False}
    )
    """Each participating vehicle's toll; CAVs commit nothing whatever is given."""


class ManeuverCreate(_In):
    maneuver_id: str = ID
    obstacle_id: str = ID
    period_id: str | None = Field(default=None, pattern=ID_PATTERN)
    continue_from_period: str | None = Field(default=None, pattern=ID_PATTERN)
    """Seed C and each driver's c_i and M̄_i with how that period ended."""


class ManeuverRead(BaseModel):
    maneuver_id: str
    cav_id: str
    obstacle_id: str
    period_id: str | None
    participants: list[str]
    phase: str
    next_k: int


class TickCreate(_In):
    time_s: float = Field(ge=0.0, le=1e9)


class TickRead(BaseModel):
    maneuver_id: str
    k: int
    time_s: float
    phase: str
    lateral_go: bool
    record: dict[str, Any]


class AdviceRead(BaseModel):
    maneuver_id: str
    station_id: str
    k: int
    time_s: float
    phase: str
    role: str
    advised_trajectory: dict[str, Any] | None
    global_cost: float
    individual_cost: float
    compliance_avg: float | None
    lateral_go: bool | None
    lateral: dict[str, Any] | None
    references: dict[str, Any]


class ComplianceConfig(_In):
    alpha: float | None = Field(default=None, gt=0.0, le=100.0)
    beta: float | None = Field(default=None, gt=0.0, le=100.0)
    gamma: float | None = Field(default=None, gt=0.0, lt=1.0)
    q_star: float | None = Field(default=None, ge=0.0, le=1.0)
    w_q: float | None = Field(default=None, ge=0.0, le=1.0)
    w_c: float | None = Field(default=None, ge=0.0, le=1.0)
    w_i: float | None = Field(default=None, ge=0.0, le=1.0)
    e_max: float | None = Field(default=None, gt=0.0, le=1000.0)


class ManeuverConfig(_In):
    sampling_period_s: float | None = Field(default=None, gt=0.0, le=1.0)
    maneuver_time_max_s: float | None = Field(default=None, gt=0.0, le=120.0)
    sensor_rear_m: float | None = Field(default=None, ge=0.0, le=5000.0)
    sensor_front_m: float | None = Field(default=None, ge=0.0, le=5000.0)


class WeightsConfig(_In):
    alpha_t: float | None = Field(default=None, gt=0.0, le=1000.0)
    alpha_u: float | None = Field(default=None, gt=0.0, le=1000.0)
    alpha_v: float | None = Field(default=None, ge=0.0, le=1000.0)


class ChargeRuleConfig(_In):
    charge_fraction_per_tick: float | None = Field(default=None, ge=0.0, le=1.0)
    deviation_exponent: float | None = Field(default=None, gt=0.0, le=10.0)
    cost_weight: float | None = Field(default=None, ge=0.0, le=100.0)


class ConfigUpdate(_In):
    """Overrides of the scenario's parameters (unset fields keep the scenario's value)."""

    controller_mode: Literal["both", "local", "global", "none"] | None = None
    """Which cost controllers act (none: the baseline without compliance control)."""
    compliance: ComplianceConfig | None = None
    maneuver: ManeuverConfig | None = None
    weights: WeightsConfig | None = None
    charge_rule: ChargeRuleConfig | None = None


class WsTick(_In):
    type: Literal["tick"]
    maneuver_id: str = ID
    time_s: float = Field(ge=0.0, le=1e9)


class WsAdvice(_In):
    type: Literal["advice"]
    maneuver_id: str = ID


class ErrorRead(BaseModel):
    detail: str
