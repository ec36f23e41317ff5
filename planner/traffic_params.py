"""Which planner decides the merges, and the values of its traffic mode (the paper gives
none): data only, shared by the planner, the scenario files and the bridge."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class PlannerMode(StrEnum):
    """Which planner decides the merges (``docs/planner.md``)."""

    PAPER = "paper"
    """The paper's: C's OCP (eq. 13) to v_d within t_0 + T, then the pairs (eqs. 14-16)."""
    TRAFFIC = "traffic"
    """For a road in traffic: C lines up with a gap of S(t) (slowing down for one behind
    it if need be), the pair opens it only when it is too small, on a receding horizon."""


@dataclass(frozen=True)
class TrafficParams:
    """The traffic mode's values (``PlannerMode.TRAFFIC``); the paper gives none."""

    horizon_max_s: float = 6.0
    """The longest horizon from t_k over which C lines up with a gap."""
    horizons: int = 6
    """Horizons tried per pair: horizon_max_s / horizons, 2 horizon_max_s / horizons, ..."""
    deadline_s: float = 60.0
    """A maneuver fails when C has not started its lateral move this long after t_0 (T of
    eq. 13c bounds each horizon's plan instead)."""
    cooperation_accel_mps2: float = 1.0
    """How much a gap may be widened by the pair: each of i and i+1 by 0.5 a H^2 over H."""
    gap_margin_m: float = 2.0
    """C lines up this far inside eq. 20's safe distances (to U, i and i+1)."""
    obstacle_extra_length_m: float = 7.0
    """How much longer than a car a fast-lane obstacle (a truck) is: d(v) is between the
    front bumpers of cars, so a vehicle behind one keeps d(v) to its front less this."""

    def __post_init__(self) -> None:
        if not (self.horizon_max_s > 0 and self.horizons >= 1 and self.deadline_s > 0):
            raise ValueError("the traffic mode needs positive horizons and deadline")
        if min(self.cooperation_accel_mps2, self.gap_margin_m, self.obstacle_extra_length_m) < 0:
            raise ValueError(
                "cooperation_accel_mps2, gap_margin_m and obstacle_extra_length_m must not "
                "be negative"
            )


SPEED_FLOOR_MIN_MPS = 0.01
"""The least floor (eq. 10 keeps v_min > 0): a vehicle at a standstill must creep."""


def speed_floor_mps(speed_min_mps: float, speed_mps: float) -> float:
    """Eq. 10's v_min as a vehicle can keep it from its speed now: a vehicle slower than
    v_min (standing in a queue) may stay as slow while it gets going. With v_min itself
    every plan of a vehicle at a standstill is infeasible (it cannot reach v_min by the
    first node), and lane keeping's fallback, the hardest braking, holds it at 0 for
    good."""
    return max(min(speed_min_mps, speed_mps), SPEED_FLOOR_MIN_MPS)
