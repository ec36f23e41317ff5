"""A vehicle's state report as the registry keeps it, and what the registry accepts."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

REPORT_HISTORY_S = 10.0
"""How long each vehicle's reports are kept for the ticks (pruned about once a second)."""
MAX_BATCH_REPORTS = 2000
"""The most reports one request carries, and the most one write stores."""
MAX_OBSERVATIONS = 32
"""The most neighbours one report may say it observes."""


@dataclass(frozen=True)
class Observation:
    """What a CAV's sensors see of a neighbour (in the spirit of ETSI's Collective
    Perception Message): the observed vehicle's position and speed with their standard
    deviations, on the observer's clock."""

    observed_id: str
    x_m: float
    y_m: float
    speed_mps: float
    sigma_position_m: float
    sigma_speed_mps: float


@dataclass(frozen=True)
class StateReport:
    vehicle_id: str
    generation_time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float = 0.0
    observations: tuple[Observation, ...] = field(default=())


@dataclass(frozen=True)
class ObservationRecord:
    """A stored observation: who saw whom, when, and what."""

    observer_id: str
    generation_time_s: float
    observation: Observation


class Outcome(StrEnum):
    """What became of one report."""

    STORED = "stored"
    STALE = "stale"
    """Not newer than the stored one (late or duplicated): ignored, never an error."""
    IMPLAUSIBLE = "implausible"
    """Too far ahead of the vehicle's own clock (``ClockBounds``): refused."""


@dataclass(frozen=True)
class ClockBounds:
    """How far ahead a report's generation time may lie, so that one report from the far
    future cannot make every later real report stale.

    After a vehicle's report at t (received at server time r), the next may be at most
    ``jump_max_s`` or ``rate_max`` times the server time elapsed since r ahead of t,
    whichever is more (a simulation may run faster than real time; a real vehicle's clock
    runs at the server's). A vehicle's first report (none stored) may be at most
    ``first_window_s`` ahead of the road's clock: the newest report received from any
    vehicle within that window, carried to now at ``rate_max``.
    """

    rate_max: float
    jump_max_s: float
    first_window_s: float

    def allows_next(
        self, previous_s: float, previous_received_s: float, now_s: float, time_s: float
    ) -> bool:
        elapsed_s = max(now_s - previous_received_s, 0.0)
        return time_s <= previous_s + max(self.jump_max_s, self.rate_max * elapsed_s)

    def allows_first(self, road_s: float | None, time_s: float) -> bool:
        return road_s is None or time_s <= road_s + self.first_window_s
