"""What the operator's live view reads: the vehicles with their latest state, the
maneuvers with where they stand, the money of the trips, and the frames of the live
stream (``/v1/live/stream``), which a finished run's replay file holds too, one a line.

Frames (``type``): ``road`` (the road's lanes and features, once when a stream opens),
``vehicles`` (every vehicle's latest state, about once a sampling period), ``tick`` (one
tick of one maneuver, with its participants' states at that tick), ``ended`` (a maneuver
ended early) and ``health`` (the service's ticks a second, lateness, overruns, lost
vehicles, replicas; about once a second).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

from pydantic import BaseModel, Field

from planner.record import Phase, TickRecord
from wire.base import Output
from wire.schemas import StationType


class ManeuverState(StrEnum):
    """The maneuvers' filter: under way (longitudinal or lateral) or ended."""

    UNDER_WAY = "under_way"
    ENDED = "ended"


class VehicleStateRead(BaseModel):
    """A vehicle's state as the SP knows it: its latest report (or its state at a tick)."""

    time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float


class LiveVehicleRead(Output):
    station_id: str
    station_type: StationType
    proclivity: float
    """The SP's prior q_i of the driver's compliance."""
    state: VehicleStateRead | None
    """Its latest report; None before the first."""


class LiveVehiclePage(Output):
    """One page of vehicles by station id; pass ``next_after`` back as ``after``."""

    items: list[LiveVehicleRead]
    next_after: str | None


class PairIds(BaseModel):
    """The merging pair (i*, i*+1) by station id; None is a virtual vehicle (0 or M+1)."""

    front_id: str | None
    rear_id: str | None


class LiveManeuverRead(Output):
    maneuver_id: str
    cav_id: str
    """C."""
    obstacle_id: str
    """U."""
    period_id: str | None
    phase: Phase
    participants: list[str]
    pair: PairIds | None
    k: int | None
    """The latest tick's k (None before the first)."""
    time_s: float | None
    """The latest tick's t_k."""
    global_cost: float | None
    """C(k) in force at the latest tick."""
    lateral_go: bool
    ended_reason: str | None = None


class LiveManeuverPage(Output):
    """One page of maneuvers by id; pass ``next_after`` back as ``after``."""

    items: list[LiveManeuverRead]
    next_after: str | None


class TripMoney(Output):
    """A trip's (driving period's) tokens: committed as tolls, forfeited to the pool,
    refunded (the rest of each toll, once it is settled)."""

    period_id: str
    status: str
    committed_tokens: int
    forfeited_tokens: int
    refunded_tokens: int


class MoneyRead(Output):
    trips: list[TripMoney]
    """The trips of the page's maneuvers."""
    committed_tokens: int
    """In all: every human driver's toll the ledger holds (so the three below)."""
    forfeited_tokens: int
    refunded_tokens: int


class RoadFeature(BaseModel):
    kind: Literal["lane_drop", "on_ramp", "obstacle"]
    lane: int
    """0 is the slow (right) lane."""
    x_from_m: float
    x_to_m: float


class RoadFrame(BaseModel):
    type: Literal["road"] = "road"
    lane_width_m: float
    lanes: int
    x_from_m: float
    x_to_m: float
    features: list[RoadFeature] = Field(default_factory=list)

    @classmethod
    def two_lanes(cls, lane_width_m: float, xs_m: list[float]) -> RoadFrame:
        """The paper's road (two lanes, C and U in the slow one) around the vehicles
        placed at ``xs_m``, with room ahead for the maneuver."""
        lo, hi = (min(xs_m), max(xs_m)) if xs_m else (0.0, 0.0)
        return cls(lane_width_m=lane_width_m, lanes=2, x_from_m=lo - 50.0, x_to_m=hi + 400.0)


class VehicleOnRoad(VehicleStateRead):
    station_id: str
    station_type: StationType
    proclivity: float = 1.0


class VehiclesFrame(BaseModel):
    type: Literal["vehicles"] = "vehicles"
    time_s: float
    vehicles: list[VehicleOnRoad]


class TickHealth(BaseModel):
    """How a wall tick went on the replica that made it."""

    lateness_ms: float
    """From t_k plus the report grace to the tick's start."""
    duration_ms: float
    overran: bool
    """It ended after its sampling period (the next tick followed at once)."""


class TickFrame(BaseModel):
    """One tick of one maneuver, on whichever replica ticked it."""

    type: Literal["tick"] = "tick"
    maneuver_id: str
    cav_id: str
    obstacle_id: str
    participants: list[str]
    record: TickRecord
    states: dict[str, VehicleStateRead]
    """The participants' states at the tick (their newest reports by its t_k)."""
    health: TickHealth | None = None
    """A wall tick's, when the viewer's replica made it (None: a stepped tick, or one
    relayed from another replica: the health frames count those)."""


class EndedFrame(BaseModel):
    type: Literal["ended"] = "ended"
    maneuver_id: str
    phase: Phase
    reason: str


class HealthFrame(BaseModel):
    type: Literal["health"] = "health"
    time_s: float
    ticks_per_s: float
    """Ticks shown in the last window (every replica's), per second."""
    lateness_p99_ms: float | None
    """This replica's wall ticks' lateness over the last 10 s, p99 (the upper bound of a
    histogram bucket); None when it made no wall tick then."""
    overruns: int
    lost_vehicles: int
    replicas: int
    viewers: int
    viewers_dropped: int


LiveFrame = Annotated[
    RoadFrame | VehiclesFrame | TickFrame | EndedFrame | HealthFrame,
    Field(discriminator="type"),
]
"""Any frame of the live stream (or of a replay file)."""
