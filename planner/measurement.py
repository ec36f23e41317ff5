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


class Source:
    """Where a vehicle's state at t_k comes from."""

    REPORT = "report"
    """Its own report, consistent with what it was seen doing (or not seen at all)."""
    OBSERVATION = "observation"
    """What the CAVs around it observed: its own report was not believed."""
    CONTESTED = "contested"
    """The sources disagree and no majority decides: the driver is charged only what
    every view they support agrees on (``planner.evidence``)."""
    NONE = "none"
    """Nothing credible near t_k: a human driver is then non-compliant (M_i = 0)."""


@dataclass(frozen=True)
class Seen:
    """One observation of a vehicle by a CAV's sensors: position and speed with their
    standard deviations (ETSI's Collective Perception Message carries the same)."""

    time_s: float
    x_m: float
    y_m: float
    speed_mps: float
    sigma_position_m: float
    sigma_speed_mps: float
    observer_id: str = ""


@dataclass(frozen=True)
class FusedView:
    """The fused view of a vehicle at t_k: inverse-variance weighted observations."""

    x_m: float
    y_m: float
    speed_mps: float
    sigma_position_m: float
    sigma_speed_mps: float
    observers: tuple[str, ...]

    def state(self) -> VehicleState:
        return VehicleState(self.x_m, self.y_m, 0.0, self.speed_mps)


def fuse(seen: Sequence[Seen], time_s: float, sigma_floor_m: float) -> FusedView | None:
    """Every observation carried to ``time_s`` at its speed and weighted by its inverse
    variance (each observer's nearest only); None without observations."""
    nearest: dict[str, Seen] = {}
    for s in seen:
        kept = nearest.get(s.observer_id)
        if kept is None or abs(s.time_s - time_s) < abs(kept.time_s - time_s):
            nearest[s.observer_id] = s
    if not nearest:
        return None
    weights_x, weights_v = 0.0, 0.0
    x = y = v = 0.0
    for s in nearest.values():
        sigma_x = max(s.sigma_position_m, sigma_floor_m)
        sigma_v = max(s.sigma_speed_mps, 1e-3)
        wx, wv = 1.0 / sigma_x**2, 1.0 / sigma_v**2
        x += wx * (s.x_m + s.speed_mps * (time_s - s.time_s))
        y += wx * s.y_m
        v += wv * s.speed_mps
        weights_x, weights_v = weights_x + wx, weights_v + wv
    return FusedView(
        x / weights_x,
        y / weights_x,
        v / weights_v,
        weights_x**-0.5,
        weights_v**-0.5,
        tuple(sorted(nearest)),
    )


CONSISTENCY_SIGMAS = 3.0
"""How many combined standard deviations a self-report may lie from what is observed."""


def consistent(
    state: VehicleState,
    estimate: FusedView,
    sigma_self_m: float,
    sigmas: float = CONSISTENCY_SIGMAS,
) -> bool:
    """A self-reported state agrees with the observations (position and speed, each within
    ``sigmas`` combined standard deviations; the speed's own sigma is taken as the
    position's per second)."""
    position_tol = sigmas * (estimate.sigma_position_m**2 + sigma_self_m**2) ** 0.5
    speed_tol = sigmas * (estimate.sigma_speed_mps**2 + sigma_self_m**2) ** 0.5
    dx = ((state.x_m - estimate.x_m) ** 2 + (state.y_m - estimate.y_m) ** 2) ** 0.5
    return dx <= position_tol and abs(state.speed_mps - estimate.speed_mps) <= speed_tol


def kinematically_consistent(
    earlier: Sample,
    later: Sample,
    accel_min_mps2: float,
    accel_max_mps2: float,
    tolerance_m: float,
) -> bool:
    """Two consecutive self-reports a vehicle could both have made: the distance travelled
    matches the speeds (trapezoid, within ``tolerance_m`` plus what the acceleration bounds
    allow between them), and the speed changed no faster than the bounds."""
    dt = later.time_s - earlier.time_s
    if dt <= 0:
        return True
    v0, v1 = earlier.state.speed_mps, later.state.speed_mps
    rate = (v1 - v0) / dt
    span = accel_max_mps2 - accel_min_mps2
    if not accel_min_mps2 - tolerance_m / dt <= rate <= accel_max_mps2 + tolerance_m / dt:
        return False
    travelled = later.state.x_m - earlier.state.x_m
    expected = 0.5 * (v0 + v1) * dt
    return abs(travelled - expected) <= tolerance_m + span * dt * dt / 8.0
