"""A vehicle's state report as the registry keeps it."""

from __future__ import annotations

from dataclasses import dataclass

REPORT_HISTORY_S = 10.0
"""How long each vehicle's reports are kept for the ticks (pruned about once a second)."""
MAX_BATCH_REPORTS = 2000
"""The most reports one request carries, and the most one write stores."""


@dataclass(frozen=True)
class StateReport:
    vehicle_id: str
    generation_time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float = 0.0
