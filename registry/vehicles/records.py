"""What the registry tells of a vehicle."""

from __future__ import annotations

from dataclasses import dataclass

STATION_TYPES = ("CAV", "HDV", "obstacle")


@dataclass(frozen=True)
class VehicleRecord:
    vehicle_id: str
    station_type: str
    """CAV, HDV or obstacle (the slow vehicle U)."""
    desired_speed_mps: float | None
    """None: the speed at a maneuver's t_0."""
    proclivity: float
    """The SP's prior q_i of the driver's compliance."""
    credential_expires_at_us: int
