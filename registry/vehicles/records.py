"""What the registry tells of a station: a vehicle, or a roadside unit."""

from __future__ import annotations

from dataclasses import dataclass

from planner.stations import StationType

STATION_TYPES = tuple(t.value for t in StationType)


@dataclass(frozen=True)
class VehicleRecord:
    vehicle_id: str
    station_type: StationType
    desired_speed_mps: float | None
    """None: the speed at a maneuver's t_0."""
    proclivity: float
    """The SP's prior q_i of the driver's compliance."""
    credential_expires_at_us: int
    fleet: str | None = None
    """The fleet a CAV (or a roadside unit) belongs to, as the operator registered it: a
    trip may admit only some fleets' maneuvers."""
    position_x_m: float | None = None
    """A roadside unit's place (fixed; None for a vehicle)."""
    position_y_m: float | None = None
    sensor_range_m: float | None = None
    """A roadside unit's sensor range (a CAV's is the service's ``sensor_range_m``)."""
