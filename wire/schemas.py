"""Request and response bodies. Inputs forbid unknown fields and non-finite numbers; field
names follow the spirit of ETSI ITS CAM/MCM (station id and type, generation time,
position, speed, heading, acceleration; maneuver id, role, advised trajectory), SI units
last in the names. No token amount or penalty is ever client-settable by a vehicle.

Every response is one of these models (or ``planner.record.TickRecord``, the tick record,
defined once and published as it is), so the OpenAPI document names every property.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from planner.record import LateralRecord, Phase, TickRecord, TrajectoryRecord
from wire.limits import ID_REGEX, MAX_BATCH_REPORTS, MAX_OBSERVATIONS, STATION_TYPES

ID = Field(pattern=ID_REGEX)
StationType = Literal["CAV", "HDV", "obstacle"]
assert set(STATION_TYPES) == {"CAV", "HDV", "obstacle"}
T = TypeVar("T")


class _In(BaseModel):
    """An input: unknown fields are refused, and nothing is coerced (``true``, ``"5"`` or
    ``1e3`` is no integer number of tokens; a float field takes JSON integers)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


# -- reports ------------------------------------------------------------------------------


class Position(_In):
    x_m: float = Field(ge=-1e7, le=1e7)
    y_m: float = Field(ge=-100.0, le=100.0)


class ObservedObject(_In):
    """A neighbour a CAV's sensors see (in the spirit of ETSI's Collective Perception
    Message): its station id (as the CAV associates it), position and speed, and their
    standard deviations."""

    station_id: str = ID
    position: Position
    speed_mps: float = Field(ge=0.0, le=100.0)
    position_sigma_m: float = Field(gt=0.0, le=100.0)
    speed_sigma_mps: float = Field(gt=0.0, le=50.0)


class ReportCreate(_In):
    """A vehicle's state (CAM-like). The station id comes from the credential. A CAV may
    add what its sensors observe of its neighbours (only CAVs' observations are taken)."""

    generation_time_s: float = Field(ge=0.0, le=1e9)
    position: Position
    heading_rad: float = Field(ge=-3.15, le=3.15)
    speed_mps: float = Field(ge=0.0, le=100.0)
    acceleration_mps2: float = Field(default=0.0, ge=-20.0, le=20.0)
    observations: list[ObservedObject] = Field(default_factory=list, max_length=MAX_OBSERVATIONS)


class ReportBatch(_In):
    reports: list[ReportCreate] = Field(min_length=1, max_length=MAX_BATCH_REPORTS)


class ReportAck(BaseModel):
    stored: int
    ignored: int
    """Reports not newer than the stored one (late or duplicated): ignored, not errors."""


# -- vehicles -----------------------------------------------------------------------------


class VehicleCreate(_In):
    station_id: str = ID
    station_type: StationType
    desired_speed_mps: float | None = Field(default=None, gt=0.0, le=100.0)
    proclivity: float = Field(default=1.0, ge=0.0, le=1.0)
    """The SP's prior q_i of the driver's compliance (Step 1)."""


class VehicleUpdate(_In):
    desired_speed_mps: float | None = Field(default=None, gt=0.0, le=100.0)
    proclivity: float = Field(ge=0.0, le=1.0)


class CredentialRead(BaseModel):
    station_id: str
    station_type: StationType
    credential: str
    expires_at_us: int


class VehicleRead(BaseModel):
    station_id: str
    station_type: StationType
    desired_speed_mps: float | None
    proclivity: float


# -- the ledger ---------------------------------------------------------------------------


class TopUpCreate(_In):
    transfer_id: str = ID
    amount_tokens: int = Field(ge=1, le=10**15)


StationKey = Annotated[str, StringConstraints(pattern=ID_REGEX)]
Tokens = Annotated[int, Field(ge=0, le=10**15)]


class PeriodCreate(_In):
    period_id: str = ID
    cav_id: str = ID
    """The CAV whose maneuver the period is for: no other CAV may run one in it."""
    tolls_tokens: dict[StationKey, Tokens] = Field(
        min_length=1, max_length=1000, json_schema_extra={"additionalProperties": False}
    )
    """Each participating vehicle's toll; CAVs commit nothing whatever is given."""


class WalletRead(_Out):
    """A vehicle's wallet: the four counters, and what it can still commit."""

    code: str
    vehicle_id: str | None
    is_human: bool
    debits_pending_tokens: int
    debits_posted_tokens: int
    credits_pending_tokens: int
    credits_posted_tokens: int
    available_tokens: int


class TransferRead(_Out):
    id: str
    seq: int
    kind: str
    debit_account_id: int
    credit_account_id: int
    amount_tokens: int
    pending_id: str | None
    period_id: str | None
    created_at_us: int
    hash: str


class TollRead(_Out):
    vehicle_id: str
    is_human: bool
    toll_tokens: int
    charged_tokens: int
    pending_transfer_id: str | None


class PeriodRead(_Out):
    id: str
    status: Literal["open", "closed", "expired"]
    opened_at_us: int
    expires_at_us: int
    resolved_at_us: int | None
    last_k: int | None
    redistribute: bool
    tolls: list[TollRead]


class SettlementRead(_Out):
    period_id: str
    status: Literal["open", "closed", "expired"]
    charged_tokens: dict[str, int]
    refunded_tokens: dict[str, int]
    redistributed_tokens: dict[str, int]


class AssessmentRead(_Out):
    """One driver's assessment at tick k (C and c_i after the tick's update)."""

    seq: int
    period_id: str
    vehicle_id: str
    k: int
    global_cost: float
    individual_cost: float
    compliance: float
    compliance_avg: float
    compliance_probability: float
    error: float
    charge_tokens: int
    hash: str


class ControllerTickRead(_Out):
    k: int
    global_cost: float


class VerifyRead(_Out):
    clean: bool
    journal_rows: int
    transfers: int
    assessments: int
    head_hash: str
    first_mismatch: str | None
    mismatches: list[str]


class Page(_Out, Generic[T]):
    """One page; pass ``next_after`` back as ``after`` (``after_k``) for the next one."""

    items: list[T]
    next_after: int | None


# -- maneuvers ----------------------------------------------------------------------------


class ManeuverCreate(_In):
    maneuver_id: str = ID
    obstacle_id: str = ID
    period_id: str | None = Field(default=None, pattern=ID_REGEX)
    continue_from_period: str | None = Field(default=None, pattern=ID_REGEX)
    """Seed C and each driver's c_i and M̄_i with how that period ended."""


class ManeuverRead(_Out):
    maneuver_id: str
    cav_id: str
    obstacle_id: str
    period_id: str | None
    participants: list[str]
    phase: Phase
    next_k: int
    ended_reason: str | None = None
    """Why it ended early (abandoned, aborted by the operator)."""


class ResetRead(BaseModel):
    station_id: str
    removed: int
    """Stored reports and observations forgotten."""


class TickCreate(_In):
    time_s: float = Field(ge=0.0, le=1e9)


class TickRead(BaseModel):
    maneuver_id: str
    k: int
    time_s: float
    phase: Phase
    lateral_go: bool
    record: TickRecord

    @classmethod
    def of(cls, maneuver_id: str, record: TickRecord) -> TickRead:
        return cls(
            maneuver_id=maneuver_id,
            k=record.k,
            time_s=record.time_s,
            phase=record.phase,
            lateral_go=record.lateral_go,
            record=record,
        )


class Role(StrEnum):
    MERGING = "merging"
    OBSTACLE = "obstacle"
    FRONT = "front"
    REAR = "rear"
    LANE_KEEPING = "lane_keeping"


class AdviceRead(_Out):
    """The caller's reference, the costs in force, its compliance, and C's lateral_go."""

    maneuver_id: str
    station_id: str
    k: int
    time_s: float
    phase: Phase
    role: Role
    advised_trajectory: TrajectoryRecord | None
    global_cost: float
    """C(k) in force."""
    individual_cost: float
    """The caller's c_i(k) in force."""
    compliance_avg: float | None
    """The caller's M̄_i after the tick (None once the maneuver has ended)."""
    lateral_go: bool | None
    """C's go; None for every other vehicle."""
    lateral: LateralRecord | None
    references: dict[str, TrajectoryRecord]


# -- configuration ------------------------------------------------------------------------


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


class ConfigRead(BaseModel):
    version: int
    """0 before the first change."""
    values: ConfigUpdate


# -- the stream ---------------------------------------------------------------------------


class WsReport(_In):
    type: Literal["report"]
    report: ReportCreate


class WsTick(_In):
    type: Literal["tick"]
    maneuver_id: str = ID
    time_s: float = Field(ge=0.0, le=1e9)


class WsAdvice(_In):
    type: Literal["advice"]
    maneuver_id: str = ID


class WsSlowDown(BaseModel):
    """The answer to a report the service cannot store in time (it is overloaded): the
    report was dropped, not stored; send the next one no sooner than ``retry_after_s``
    from now (the REST twin is a 503 with ``Retry-After``)."""

    type: Literal["slow_down"] = "slow_down"
    retry_after_s: float
    detail: str


class HealthRead(BaseModel):
    status: Literal["ok"]


class ReadyRead(BaseModel):
    status: str
    """ready; or starting, database unreachable, migrations behind (with a 503)."""
    revision: str | None = None
    head: str | None = None


class ErrorRead(BaseModel):
    detail: str
    request_id: str | None = None
    """Quote it when reporting a server error: the log line carries it too."""
