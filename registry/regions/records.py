"""A region's C(k) history and the stepped measurements as the registry keeps them."""

from __future__ import annotations

from dataclasses import dataclass, field


def instant_us(time_s: float) -> int:
    """The key of an instant t_k: microseconds (the maneuvers' t_k are t_0 + k Delta)."""
    return round(time_s * 1_000_000)


@dataclass(frozen=True)
class Mover:
    """An agent whose M_j(k) moved its region's C at an instant."""

    agent_id: str
    maneuver_id: str
    compliance: float


@dataclass(frozen=True)
class RegionCost:
    """One closed instant of a region: C(k) in force at t_k and C(k+1) after it."""

    region_id: str
    seq: int
    """1 for the region's first closed instant, counting up (``after`` pages on it)."""
    time_s: float
    cost_before: float
    cost_after: float
    movers: list[Mover]
    closed_by: str


@dataclass(frozen=True)
class Measure:
    """What one stepped tick measured at t_k in a region, waiting for t_k's close."""

    region_id: str
    time_s: float
    maneuver_id: str
    measured: dict[str, float]


@dataclass(frozen=True)
class Standing:
    """A region as an instant t_k finds it, in one read: its last closed instant before
    t_k (None: none yet), whether an instant at or after t_k is closed already (``late``:
    t_k cannot move C any more; ``at``: the row of t_k itself, when it is that one), and
    the stepped measurements of the instants after ``before`` and before t_k, not closed
    yet, in order."""

    region_id: str
    before: RegionCost | None
    late: bool
    at: RegionCost | None = None
    pending: list[Measure] = field(default_factory=list)
