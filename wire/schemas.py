"""Request and response bodies. Inputs forbid unknown fields and non-finite numbers; field
names follow the spirit of ETSI ITS CAM/MCM (station id and type, generation time,
position, speed, heading, acceleration; maneuver id, role, advised trajectory), SI units
last in the names. No token amount or penalty is ever client-settable by a vehicle.

Every response is one of these models (or ``planner.record.TickRecord``, the tick record,
defined once and published as it is), so the OpenAPI document names every property.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Generic, Literal, Self, TypeVar, get_args

from pydantic import BaseModel, Field, StringConstraints, model_validator

from planner.record import LateralRecord, Phase, TickRecord, TrajectoryRecord
from wire.base import Input, JsonInt, Output
from wire.clock import ClockMode
from wire.limits import (
    ACCOUNT_REGEX,
    ID_REGEX,
    MAX_BATCH_REPORTS,
    MAX_BATCH_TRANSFERS,
    MAX_OBSERVATIONS,
    MAX_VERIFY_CHECKPOINTS,
    STATION_TYPES,
)

ID = Field(pattern=ID_REGEX)
StationType = Literal["CAV", "HDV", "obstacle", "RSU"]
"""``planner.stations.StationType`` as the contract's JSON spells it (a client passes the
strings)."""
assert set(STATION_TYPES) == set(get_args(StationType))
T = TypeVar("T")


# -- reports ------------------------------------------------------------------------------


class Position(Input):
    x_m: float = Field(ge=-1e7, le=1e7)
    y_m: float = Field(ge=-100.0, le=100.0)


class ObservedObject(Input):
    """A neighbour a CAV's sensors see (in the spirit of ETSI's Collective Perception
    Message): its station id (as the CAV associates it), position and speed, and their
    standard deviations."""

    station_id: str = ID
    position: Position
    speed_mps: float = Field(ge=0.0, le=100.0)
    position_sigma_m: float = Field(gt=0.0, le=100.0)
    speed_sigma_mps: float = Field(gt=0.0, le=50.0)


class ReportCreate(Input):
    """A vehicle's state (CAM-like). The station id comes from the credential. A CAV may
    add what its sensors observe of its neighbours, and so may a roadside unit."""

    generation_time_s: float = Field(ge=0.0, le=1e9)
    position: Position
    heading_rad: float = Field(ge=-3.15, le=3.15)
    speed_mps: float = Field(ge=0.0, le=100.0)
    acceleration_mps2: float = Field(default=0.0, ge=-20.0, le=20.0)
    observations: list[ObservedObject] = Field(default_factory=list, max_length=MAX_OBSERVATIONS)


class ReportBatch(Input):
    reports: list[ReportCreate] = Field(min_length=1, max_length=MAX_BATCH_REPORTS)


class ReportAck(BaseModel):
    stored: int
    ignored: int
    """Reports not newer than the stored one (late or duplicated): ignored, not errors."""


# -- vehicles -----------------------------------------------------------------------------


class VehicleCreate(Input):
    """A station: a vehicle (CAV, HDV, obstacle) or a roadside unit (RSU: it relays the
    reports of the vehicles in its range and reports what its sensors see of them)."""

    station_id: str = ID
    station_type: StationType
    desired_speed_mps: float | None = Field(default=None, gt=0.0, le=100.0)
    proclivity: float = Field(default=1.0, ge=0.0, le=1.0)
    """The SP's prior q_i of the driver's compliance (Step 1)."""
    fleet: str | None = Field(default=None, pattern=ID_REGEX)
    """The fleet a CAV or a roadside unit belongs to (a trip may admit only some
    fleets' maneuvers)."""
    position: Position | None = None
    """A roadside unit's place (required for an RSU, refused for a vehicle)."""
    sensor_range_m: float | None = Field(default=None, gt=0.0, le=5000.0)
    """A roadside unit's sensor range (required for an RSU, refused for a vehicle)."""

    @model_validator(mode="after")
    def _a_place_for_a_roadside_unit_only(self) -> VehicleCreate:
        placed = self.position is not None, self.sensor_range_m is not None
        if self.station_type == "RSU" and not all(placed):
            raise ValueError("a roadside unit (RSU) is registered with position and range")
        if self.station_type != "RSU" and any(placed):
            raise ValueError("only a roadside unit (RSU) has a position and a sensor range")
        if self.fleet is not None and self.station_type not in ("CAV", "RSU"):
            raise ValueError("only a CAV or a roadside unit belongs to a fleet")
        return self


class VehicleUpdate(Input):
    desired_speed_mps: float | None = Field(default=None, gt=0.0, le=100.0)
    proclivity: float = Field(ge=0.0, le=1.0)


class CredentialRead(BaseModel):
    station_id: str
    station_type: StationType
    credential: str
    expires_at_us: int
    report_key: str
    """The key of the MAC on the station's reports a relay carries (64 hex digits,
    ``wire.signing.report_key`` of the credential): the vehicle's to keep, never the
    relay's."""


class VehicleRead(BaseModel):
    station_id: str
    station_type: StationType
    desired_speed_mps: float | None
    proclivity: float
    fleet: str | None = None
    position: Position | None = None
    sensor_range_m: float | None = None


# -- the ledger ---------------------------------------------------------------------------


class TopUpCreate(Input):
    transfer_id: str = ID
    amount_tokens: JsonInt = Field(ge=1, le=10**15)


StationKey = Annotated[str, StringConstraints(pattern=ID_REGEX)]
Tokens = Annotated[JsonInt, Field(ge=0, le=10**15)]


class PeriodCreate(Input):
    period_id: str = ID
    cav_id: str | None = Field(default=None, pattern=ID_REGEX)
    """The CAV whose maneuvers the period is for (no other CAV may run one in it); none:
    a trip of its drivers, in which any CAV's maneuvers may assess them."""
    tolls_tokens: dict[StationKey, Tokens] = Field(
        min_length=1, max_length=1000, json_schema_extra={"additionalProperties": False}
    )
    """Each participating vehicle's toll; CAVs commit nothing whatever is given."""
    fleets: list[Annotated[str, StringConstraints(pattern=ID_REGEX)]] | None = Field(
        default=None, min_length=1, max_length=100
    )
    """A trip opened for no CAV: the fleets whose CAVs' maneuvers may assess it (none
    given: any fleet's, the operator's choice)."""

    @model_validator(mode="after")
    def _fleets_for_a_trip(self) -> PeriodCreate:
        if self.fleets is not None and self.cav_id is not None:
            raise ValueError("a period opened for a CAV admits that CAV only: give no fleets")
        return self


class WalletRead(Output):
    """A vehicle's wallet: the four counters, and what it can still commit."""

    code: str
    vehicle_id: str | None
    is_human: bool
    debits_pending_tokens: int
    debits_posted_tokens: int
    credits_pending_tokens: int
    credits_posted_tokens: int
    available_tokens: int


class TransferRead(Output):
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
    expires_at_us: int | None = None
    """A pending transfer's deadline (None: it never expires)."""
    debit_balance_after_tokens: int
    """The debit account's posted balance right after this transfer."""
    debit_available_after_tokens: int
    credit_balance_after_tokens: int
    credit_available_after_tokens: int


class AccountEntryRead(Output):
    """One entry of an account's history, with the running balance right after it."""

    seq: int
    transfer_id: str
    kind: str
    side: Literal["debit", "credit"]
    amount_tokens: int
    counterparty_account_id: int
    pending_id: str | None
    period_id: str | None
    created_at_us: int
    balance_after_tokens: int
    """Posted balance (credits posted - debits posted) after the entry."""
    available_after_tokens: int
    """What the account could still spend or commit after the entry."""


TransferKind = Literal["single", "pending", "post", "void"]
AccountCode = Annotated[str, StringConstraints(pattern=ACCOUNT_REGEX)]


class TransferCreate(Input):
    """One transfer of a linked batch (TigerBeetle's two-phase transfers).

    ``single`` and ``pending`` name both accounts and the amount (a pending transfer may
    have a deadline, ``timeout_s``); ``post`` names a pending transfer of the batch or an
    earlier one, and an amount for a partial post (the rest goes back); ``void`` names the
    pending transfer only. The id is the idempotency key: the same id with the same body
    is a replay."""

    id: str = ID
    kind: TransferKind
    debit_account: AccountCode | None = None
    """``issuance``, ``pool`` or ``wallet:<station id>``."""
    credit_account: AccountCode | None = Field(
        default=None, description="another account than debit_account"
    )
    amount_tokens: JsonInt | None = Field(default=None, ge=1, le=10**15)
    pending_id: str | None = Field(default=None, pattern=ID_REGEX)
    timeout_s: float | None = Field(default=None, gt=0.0, le=1e8)

    @model_validator(mode="after")
    def _fields_fit_the_kind(self) -> TransferCreate:
        if self.kind in ("single", "pending"):
            if self.debit_account is None or self.credit_account is None:
                raise ValueError(f"a {self.kind} transfer names debit_account and credit_account")
            if self.debit_account == self.credit_account:
                raise ValueError("debit_account and credit_account must differ")
            if self.amount_tokens is None:
                raise ValueError(f"a {self.kind} transfer needs amount_tokens")
            if self.pending_id is not None:
                raise ValueError(f"a {self.kind} transfer names no pending_id")
        else:
            if self.pending_id is None:
                raise ValueError(f"a {self.kind} names the pending transfer (pending_id)")
            if self.debit_account is not None or self.credit_account is not None:
                raise ValueError(f"a {self.kind} takes its accounts from the pending transfer")
            if self.kind == "void" and self.amount_tokens is not None:
                raise ValueError("a void releases the whole pending amount: give no amount")
        if self.timeout_s is not None and self.kind != "pending":
            raise ValueError("only a pending transfer takes timeout_s")
        return self


class TransferBatchCreate(Input):
    """Transfers applied in order, all or nothing (a linked chain)."""

    transfers: list[TransferCreate] = Field(min_length=1, max_length=MAX_BATCH_TRANSFERS)

    @model_validator(mode="after")
    def _ids_are_unique(self) -> TransferBatchCreate:
        first: dict[str, int] = {}
        for index, transfer in enumerate(self.transfers):
            if transfer.id in first:
                raise ValueError(
                    f"transfer {index} repeats the id {transfer.id!r} of transfer "
                    f"{first[transfer.id]}"
                )
            first[transfer.id] = index
        return self


class TransferBatchRead(Output):
    transfers: list[TransferRead]
    """In the batch's order; a replayed transfer is the stored one."""


class TollRead(Output):
    vehicle_id: str
    is_human: bool
    toll_tokens: int
    charged_tokens: int
    pending_transfer_id: str | None


class PeriodRead(Output):
    id: str
    status: Literal["open", "closed", "expired"]
    opened_at_us: int
    expires_at_us: int
    resolved_at_us: int | None
    last_k: int | None
    redistribute: bool
    tolls: list[TollRead]


class SettlementRead(Output):
    period_id: str
    status: Literal["open", "closed", "expired"]
    charged_tokens: dict[str, int]
    refunded_tokens: dict[str, int]
    redistributed_tokens: dict[str, int]


class AssessmentRead(Output):
    """One driver's assessment at tick k of a maneuver (C and c_i after the tick's update).
    A period is a trip: its maneuvers number their ticks each from 0."""

    seq: int
    period_id: str
    vehicle_id: str
    maneuver_id: str = Field(description='the maneuver of tick k ("" for none)')
    k: int
    global_cost: float
    individual_cost: float
    compliance: float
    compliance_avg: float
    compliance_probability: float
    error: float
    charge_tokens: int
    hash: str


class ControllerTickRead(Output):
    k: int
    global_cost: float
    maneuver_id: str = Field("", description='the maneuver of tick k ("" for none)')


class VerifyRead(Output):
    clean: bool
    journal_rows: int
    transfers: int
    assessments: int
    head_hash: str
    first_mismatch: str | None
    mismatches: list[str]
    blocks: int = 0
    sealed_rows: int = 0
    unsealed_rows: int = 0
    """Rows written after the last seal (tamper-evident once sealed and checkpointed)."""
    checkpoints_checked: int = 0


HEX64 = r"^[0-9a-f]{64}$"


class CheckpointRead(Output):
    """A signed statement: the ledger's journal had this head block (Ed25519 over
    ``ccc-ledger-checkpoint|version|block|block_hash|last_seq|sealed_at_us|signed_at_us``).
    Keep it outside the service's database."""

    block: int
    block_hash: str
    last_seq: int
    sealed_at_us: int
    signed_at_us: int
    public_key: str
    """The signer's Ed25519 public key, 64 hex digits."""
    signature: str
    """128 hex digits."""
    version: int


class CheckpointItem(Input):
    """A checkpoint given back for verification, as ``CheckpointRead`` gave it."""

    block: JsonInt = Field(ge=1, le=2**62)
    block_hash: str = Field(pattern=HEX64)
    last_seq: JsonInt = Field(ge=0, le=2**62)
    sealed_at_us: JsonInt = Field(ge=0, le=2**62)
    signed_at_us: JsonInt = Field(ge=0, le=2**62)
    public_key: str = Field(pattern=HEX64)
    signature: str = Field(pattern=r"^[0-9a-f]{128}$")
    version: JsonInt = Field(ge=1, le=1000)


class VerifyCreate(Input):
    """Verify the ledger against checkpoints kept outside it."""

    checkpoints: list[CheckpointItem] = Field(min_length=1, max_length=MAX_VERIFY_CHECKPOINTS)
    trusted_keys: list[Annotated[str, StringConstraints(pattern=HEX64)]] = Field(
        min_length=1, max_length=16
    )
    """Public keys a checkpoint must be signed by, kept apart from the checkpoints (a
    checkpoint's own key proves nothing: whoever rewrote the journal can sign one)."""


class PublicKeyRead(BaseModel):
    algorithm: Literal["Ed25519"]
    public_key: str
    """64 hex digits: what ``trusted_keys`` takes."""


class Page(Output, Generic[T]):
    """One page; pass ``next_after`` back as ``after`` (``after_k``) for the next one."""

    items: list[T]
    next_after: int | None


# -- maneuvers ----------------------------------------------------------------------------


class ManeuverCreate(Input):
    maneuver_id: str = ID
    obstacle_id: str = ID
    period_id: str | None = Field(default=None, pattern=ID_REGEX)
    continue_from_period: str | None = Field(default=None, pattern=ID_REGEX)
    """Seed C and each driver's c_i and M̄_i with how that period ended."""
    clock: Literal["stepped", "wall"] | None = None
    """``stepped`` (the CAV asks for each t_k) or ``wall`` (the SP ticks on the road's
    clock by itself and pushes the advice); the operator's default when left out."""
    driver_trips: bool = False
    """Assess each human driver in its own trip (its open period) instead of in
    ``period_id``: a period is a trip of its driver, opened as it enters the road."""

    @model_validator(mode="after")
    def _one_place(self) -> ManeuverCreate:
        if self.driver_trips and self.period_id is not None:
            raise ValueError("give period_id or driver_trips, not both")
        return self


class ManeuverRead(Output):
    maneuver_id: str
    cav_id: str
    obstacle_id: str
    period_id: str | None
    participants: list[str]
    phase: Phase
    next_k: int
    ended_reason: str | None = None
    """Why it ended early (abandoned, aborted by the operator, a vehicle lost)."""
    clock: ClockMode = ClockMode.STEPPED
    trips: dict[str, str] | None = None
    """With ``driver_trips``: the trip (period) each measured human driver is assessed in
    (a vehicle is shown its own only; the operator and auditors, every one)."""

    def seen_by(self, station_id: str) -> ManeuverRead:
        """As a vehicle reads it: its own trip only."""
        if self.trips is None:
            return self
        own = {v: p for v, p in self.trips.items() if v == station_id}
        return self.model_copy(update={"trips": own})


class ResetRead(BaseModel):
    station_id: str
    removed: int
    """Stored reports and observations forgotten."""


class TickCreate(Input):
    time_s: float = Field(ge=0.0, le=1e9)


class TickRead(BaseModel):
    maneuver_id: str
    k: int
    time_s: float
    phase: Phase
    lateral_go: bool
    record: TickRecord

    @classmethod
    def of(cls, maneuver_id: str, record: TickRecord) -> Self:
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


class AdviceRead(Output):
    """The caller's reference, the costs in force, its compliance, and C's lateral_go."""

    maneuver_id: str
    station_id: str
    k: int
    time_s: float
    phase: Phase
    role: Role
    advised_trajectory: TrajectoryRecord | None
    global_cost: float
    """C(k) in force: its region's, where ``region_id`` is set."""
    region_id: str | None = None
    """The region of road whose C(k) the maneuver reads (None: it keeps a C of its own)."""
    individual_cost: float
    """The caller's c_i(k) in force."""
    compliance_avg: float | None
    """The caller's M̄_i after the tick (None once the maneuver has ended)."""
    lateral_go: bool | None
    """C's go; None for every other vehicle."""
    lateral: LateralRecord | None
    references: dict[str, TrajectoryRecord]


# -- the stream ---------------------------------------------------------------------------


class WsReport(Input):
    type: Literal["report"]
    report: ReportCreate


class WsTick(Input):
    type: Literal["tick"]
    maneuver_id: str = ID
    time_s: float = Field(ge=0.0, le=1e9)


class WsAdvice(Input):
    type: Literal["advice"]
    maneuver_id: str = ID


class PushedAdvice(AdviceRead):
    """Pushed on the vehicle's stream after every tick of a maneuver it takes part in
    (``{"type": "advice", "pushed": true, ...}``), and sent at once when a stream opens
    while a maneuver is under way; the same record a long poll or an SSE event carries."""

    type: Literal["advice"] = "advice"
    pushed: Literal[True] = True


class PushedTick(TickRead):
    """Pushed to the maneuver's CAV after every tick (``{"type": "tick", "pushed": true,
    ...}``): the whole tick record, as a stepped CAV gets it in the tick's answer."""

    type: Literal["tick"] = "tick"
    pushed: Literal[True] = True


class PushedEnded(Output):
    """Pushed to every participant when a maneuver ends early (a vehicle lost, aborted,
    abandoned): C keeps its lane."""

    type: Literal["ended"] = "ended"
    pushed: Literal[True] = True
    maneuver_id: str
    phase: Phase
    reason: str


class WsSlowDown(BaseModel):
    """The answer to a report the service cannot store in time (it is overloaded): the
    report was dropped, not stored; send the next one no sooner than ``retry_after_s``
    from now (the REST twin is a 503 with ``Retry-After``)."""

    type: Literal["slow_down"] = "slow_down"
    retry_after_s: float
    detail: str
