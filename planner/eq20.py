"""Eq. 20, C's longitudinal safety: at one instant against U and the pair (the paper's
check at t_k), and, in the traffic mode, over C's whole lateral move against what it
moves in between (the pair's i, or a truck nearer; a truck behind it nearer than i+1).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

from planner.merging import SAFE_GAP_TOL_M
from planner.options import PairOption, PlanVehicle
from planner.record import Blocker
from planner.vehicles import LateralTrajectory, Trajectory, VehicleState, cruise


def eq20_blocker(
    states: Mapping[str, VehicleState],
    cav_id: str,
    obstacle_id: str,
    pair: PairOption,
    safety_distance: Callable[[float], float],
) -> Blocker | None:
    """The term of eq. 20 that does not hold at this instant (None: C is longitudinally
    safe); the virtual vehicles 0 and M+1 are always far enough."""
    d = safety_distance
    c, u = states[cav_id], states[obstacle_id]
    d_c = d(c.speed_mps) - SAFE_GAP_TOL_M
    if u.x_m - c.x_m < d_c:
        return Blocker.EQ20_U
    if pair.front_id is not None and states[pair.front_id].x_m - c.x_m < d_c:
        return Blocker.EQ20_FRONT
    if pair.rear_id is not None:
        rear = states[pair.rear_id]
        if c.x_m - rear.x_m < d(rear.speed_mps) - SAFE_GAP_TOL_M:
            return Blocker.EQ20_REAR
    return None


def longitudinally_safe(
    states: Mapping[str, VehicleState],
    cav_id: str,
    obstacle_id: str,
    pair: PairOption,
    safety_distance: Callable[[float], float],
) -> bool:
    """Eq. 20 at one instant."""
    return eq20_blocker(states, cav_id, obstacle_id, pair, safety_distance) is None


def nearest_beside(
    c_x_m: float, i: PlanVehicle | None, rear: PlanVehicle | None, trucks: Sequence[PlanVehicle]
) -> tuple[PlanVehicle | None, PlanVehicle | None]:
    """What C moves in between: the nearer (by its rear) of the pair's i and the trucks
    ahead of C, and the nearer of i+1 and the trucks behind it."""
    ahead = [v for v in (i, *trucks) if v is not None and v.x_m >= c_x_m]
    behind = [v for v in (rear, *trucks) if v is not None and v.x_m < c_x_m]
    front = min(ahead, key=lambda v: v.rear_x_m, default=None)
    return front, max(behind, key=lambda v: v.x_m, default=None)


def eq20_over_move(
    lateral: LateralTrajectory,
    front: PlanVehicle | None,
    front_plan: Trajectory | None,
    rear: PlanVehicle | None,
    safety_distance: Callable[[float], float],
) -> Blocker | None:
    """Eq. 20 over C's lateral move, at its nodes (the traffic mode's go; the paper checks
    t_k only): C, at the move's constant speed, keeps d(v_C) behind i on ``front_plan``
    (its reference this tick; an obstacle, which has none, predicted at its speed from
    its rear), and an obstacle as i+1 (which does not re-plan for C; a planned i+1 does)
    keeps its own d(v) behind C, predicted at its speed. None: it holds throughout."""
    start = lateral.start_s
    ahead: Trajectory | None = None
    if front is not None:
        ahead = front_plan if front.planned else None
        ahead = ahead or cruise(start, front.rear_x_m, front.speed_mps)
    behind = None if rear is None or rear.planned else cruise(start, rear.x_m, rear.speed_mps)
    d_c = safety_distance(lateral.speed_mps) - SAFE_GAP_TOL_M
    for j in range(lateral.steer_rad.shape[0] + 1):
        t, x_c = start + j * lateral.step_s, float(lateral.states[j][0])
        if ahead is not None and ahead.at(t)[0] - x_c < d_c:
            return Blocker.EQ20_FRONT
        if behind is not None:
            x_rear, v_rear, _ = behind.at(t)
            if x_c - x_rear < safety_distance(v_rear) - SAFE_GAP_TOL_M:
                return Blocker.EQ20_REAR
    return None
