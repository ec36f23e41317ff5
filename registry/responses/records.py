"""What the registry tells of a driver's learned model and its evidence (plain values:
the SP turns them into ``planner.response`` types)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

MAX_PAGE_SIZE = 1_000


@dataclass(frozen=True)
class DriverModelRecord:
    vehicle_id: str
    model: dict[str, Any]
    """``planner.response.ResponseModel.as_dict()``."""
    stubborn: bool
    maneuvers: int
    updated_at_us: int
    version: int


@dataclass(frozen=True)
class EvidenceRecord:
    vehicle_id: str
    maneuver_id: str
    seq: int
    evidence: dict[str, Any]
    stubborn_after: bool
    recorded_at_us: int


@dataclass(frozen=True)
class Learned:
    """What one maneuver's evidence makes of a driver's model (computed by the SP)."""

    model: dict[str, Any]
    stubborn: bool
    maneuvers: int
