"""What one sampling time's planning produces: the vehicles as planned, the candidate
pairs (i, i+1) with their OCPs' results, the tick's plan, and eq. 16's argmin.

Ties (costs within ``TIE_RTOL``) go to the pair with fewer human drivers, whose
cooperation is certain, then to the pair further ahead.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from planner.problems import OcpResult, SolveStatus
from planner.record import Blocker
from planner.vehicles import LongitudinalTrajectory, VehicleKind

TIE_RTOL = 1e-9


@dataclass(frozen=True)
class PlanVehicle:
    """What the planner knows of one vehicle at t_k."""

    vehicle_id: str
    kind: VehicleKind
    x_m: float
    speed_mps: float
    desired_speed_mps: float
    extra_length_m: float = 0.0
    """How much longer than a car it is (an obstacle planned around in the traffic mode):
    a vehicle behind it keeps d(v) to ``x_m`` less this."""

    @property
    def planned(self) -> bool:
        """Whether the SP plans it (gives it a reference): not an obstacle, which the
        traffic mode only predicts, at its speed."""
        return self.kind is not VehicleKind.OBSTACLE

    @property
    def rear_x_m(self) -> float:
        """Where a vehicle behind it keeps d(v) to."""
        return self.x_m - self.extra_length_m


@dataclass(frozen=True)
class PairOption:
    """One candidate pair (i, i+1) in the paper's numbering of S(t): 1 = front."""

    index: int
    front_id: str | None
    rear_id: str | None
    status: SolveStatus
    cost: float
    """J_i + J_{i+1} + J_C, +inf when infeasible."""
    human_count: int
    front: OcpResult | None = None
    rear: OcpResult | None = None
    cav: OcpResult | None = None
    """C's plan the pair lines up with (the paper's C plans once a tick, the same plan for
    every pair; the traffic mode's C plans for each pair)."""
    horizon_s: float | None = None
    """The horizon at which C lines up with this pair (the traffic mode's)."""

    @property
    def feasible(self) -> bool:
        return self.status is SolveStatus.OPTIMAL

    @property
    def numbering(self) -> tuple[int, int]:
        return self.index, self.index + 1


@dataclass
class TickPlan:
    """The SP's plan at one sampling time."""

    time_s: float
    candidates: list[str]
    """S(t_k), front to back."""
    cav: OcpResult
    options: list[PairOption]
    chosen: PairOption | None
    references: dict[str, LongitudinalTrajectory]
    solve_times_s: dict[str, list[float]]
    notes: list[str] = field(default_factory=list)
    blocker: Blocker | None = None
    """Why no pair was chosen (None when one was)."""

    @property
    def feasible(self) -> bool:
        return self.chosen is not None

    @property
    def grid(self) -> tuple[float, float, int]:
        """(start, step, N) of C's OCP: the grid of C's and the pair's references (lane
        keeping runs on a grid of at least ``keep_lane_horizon_s``)."""
        traj = self.cav.trajectory
        if traj is None:
            raise ValueError("no grid: C's OCP is infeasible at this tick")
        return traj.start_s, traj.step_s, traj.intervals


Chooser = Callable[[Sequence[PairOption]], PairOption | None]
"""Picks the merging pair among the options of a tick (None: none is feasible)."""


def argmin(options: Sequence[PairOption]) -> PairOption | None:
    feasible = [o for o in options if o.feasible]
    if not feasible:
        return None
    best = min(o.cost for o in feasible)
    tied = [o for o in feasible if o.cost <= best + TIE_RTOL * max(1.0, abs(best))]
    return min(tied, key=lambda o: (o.human_count, o.index))
