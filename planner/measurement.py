"""What the SP measures: each vehicle's state at a sampling time t_k, from the samples
(state reports) it has of that vehicle.

The state at t_k is the sample nearest t_k, carried to t_k at its speed and acceleration
(a sample at t_k itself is used as it is). A later sample (one for t_{k+1}, say) is as
good as an earlier one at the same distance; ties go to the earlier.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from planner.vehicles import VehicleState


@dataclass(frozen=True)
class Sample:
    """One state report: the state at ``time_s`` and the acceleration then."""

    time_s: float
    state: VehicleState
    accel_mps2: float = 0.0


@dataclass(frozen=True)
class Measured:
    """A vehicle's state at t_k and the sample it comes from."""

    state: VehicleState
    sample: Sample

    def offset_s(self, time_s: float) -> float:
        """How far the sample lies from t_k (positive: before t_k)."""
        return time_s - self.sample.time_s


def nearest_sample(samples: Sequence[Sample], time_s: float) -> Sample:
    if not samples:
        raise ValueError("no sample to measure from")
    return min(samples, key=lambda s: (abs(s.time_s - time_s), s.time_s))


def state_at(samples: Sequence[Sample], time_s: float) -> Measured:
    """The vehicle's state at ``time_s`` from its nearest sample."""
    sample = nearest_sample(samples, time_s)
    return Measured(sample.state.predicted(time_s - sample.time_s, sample.accel_mps2), sample)


def tick_index(start_s: float, sampling_period_s: float, time_s: float) -> int | None:
    """k with t_k = t_0 + k Delta = ``time_s`` (within Delta/100), or None off the grid."""
    k = round((time_s - start_s) / sampling_period_s)
    on_grid = abs(start_s + k * sampling_period_s - time_s) <= sampling_period_s / 100
    return k if on_grid and k >= 0 else None
