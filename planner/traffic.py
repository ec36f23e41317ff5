"""The traffic mode of the merging pair: C lines up with a gap of S(t), on a receding horizon.

The paper's planner (:meth:`planner.merging.MergePlanner.plan`) first drives C to its
desired speed in its own lane (eq. 13, within t_0 + T) and then asks a pair of the fast
lane to make room around C's terminal state (eqs. 14-16). In traffic that fails where it
matters: behind a slow U, C cannot reach v_d within T and keep U's safe distance, so C's
OCP is infeasible and no pair is ever tried; and a fast lane at capacity has no gap of
2 d(v) that a pair could open within T without hard braking.

Here, at every t_k and for every candidate pair (i, i+1) of S(t_k) (virtual vehicles
included), over the horizons H = H_max / K, 2 H_max / K, ..., H_max from t_k:

1. **Line up** (no cooperation): the fast lane's lane-keeping plans predict where i and
   i+1 will be at t_k + H; C solves one fixed-horizon QP that ends behind i and ahead of
   i+1 with the safe distances of eq. 11 (11c, 11d seen from C) and a margin inside them
   (a plan that ends exactly on eq. 20's bounds is re-planned at every tick and reached
   only in the limit), keeps U's safe distance on the way (11b), and ends near the gap's
   speed (the speed of i at t_k + H):

       min  alpha_u/2 int u_C^2 + alpha_v (v_C(t_k + H) - v_gap)^2

   The pair keeps its lane-keeping plans: the merge costs the fast lane nothing.
2. **Open the gap** (only when 1 is infeasible): the window is widened by
   0.5 a_coop H^2 at each end; C solves the same QP to the wider window, then i solves
   eq. 14 (11c to C's new terminal state) behind its predecessor's plan and i+1 eq. 15
   (11d) behind i's new plan, as in the paper. The pair's cost is what the merge adds to
   its lane keeping on the same grid (J_i - J_i^keep + J_{i+1} - J_{i+1}^keep).

A pair's cost is alpha_t H + J_C + the pair's added cost, at its best horizon; the pair of
least cost wins (ties as in the paper), and eq. 20 decides at t_k, as in the paper, whether
C starts its lateral move. Every QP is a :class:`~planner.problems.FixedHorizonProblem`
(C's is a ``FRONT`` problem whose predecessor is U, capped at t_k + H by the position of
i), so the fast solvers and the IPOPT reference solve it alike.

An obstacle of the fast lane (a truck that merged) is in S(t) but in no plan: no
reference, no pair, no measure. C's go needs eq. 20 over its whole lateral move
(:func:`eq20_over_move`), not at t_k only, against what it moves in between: the nearer
of i and a truck ahead (the truck predicted at its speed from its rear,
``PlanVehicle.rear_x_m``), and a truck behind it nearer than i+1.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

from planner.merging import (
    SAFE_GAP_TOL_M,
    MergePlanner,
    candidate_set,
    positions_on_grid,
    predecessor_plan,
)
from planner.options import Chooser, PairOption, PlanVehicle, TickPlan, argmin
from planner.problems import (
    INF,
    FixedHorizonProblem,
    OcpKind,
    OcpResult,
    SolveStatus,
)
from planner.record import Blocker
from planner.traffic_params import speed_floor_mps
from planner.vehicles import (
    LongitudinalTrajectory,
    Trajectory,
    VehicleKind,
    cruise,
)

Grid = tuple[float, float, int]


@dataclass(frozen=True)
class Alignment:
    """One pair at one horizon: C's plan, and the pair's when it had to open the gap."""

    horizon_s: float
    cost: float
    cav: OcpResult
    front: OcpResult | None = None
    rear: OcpResult | None = None

    @property
    def cooperative(self) -> bool:
        return self.front is not None or self.rear is not None


def plan_for_traffic(
    planner: MergePlanner,
    time_s: float,
    cav: PlanVehicle,
    obstacle: PlanVehicle,
    fast_lane: Sequence[PlanVehicle],
    choose: Chooser = argmin,
) -> TickPlan:
    """The traffic mode's plan at t_k (see the module's docstring); ``choose`` picks the
    pair (eq. 16's argmin, or a learned chance constraint)."""
    p = planner.params
    times: dict[str, list[float]] = defaultdict(list)
    ordered = sorted(fast_lane, key=lambda v: (-v.x_m, v.vehicle_id))
    candidates = candidate_set(fast_lane, cav.x_m, obstacle.x_m, p.sensor_rear_m, p.sensor_front_m)
    by_id = {v.vehicle_id: v for v in fast_lane}
    n = p.settings.intervals
    long_horizon = max(p.traffic.horizon_max_s, p.keep_lane_horizon_s)
    keep = planner.keep_lane_chain(ordered, (time_s, long_horizon / n, n), times)
    members = [by_id[i] for i in candidates]
    aligner = _Aligner(planner, time_s, cav, obstacle, ordered, keep, times)
    options = [
        aligner.option(
            index,
            members[index - 1] if index >= 1 else None,
            members[index] if index < len(members) else None,
        )
        for index in range(len(members) + 1)
    ]
    chosen = choose(options)
    references: dict[str, LongitudinalTrajectory] = dict(keep)
    notes: list[str] = []
    blocker = None
    if chosen is None or chosen.cav is None:
        cav_result = aligner.keep_behind_u()
        notes.append("no gap of S(t) can be reached: C keeps its lane behind U")
        blocker = _blocker(p.safety.distance_m(cav.speed_mps), cav, obstacle)
    else:
        cav_result = chosen.cav
        if chosen.front is not None or chosen.rear is not None:
            assert cav_result.trajectory is not None
            traj = cav_result.trajectory
            planner.apply_pair(
                chosen, ordered, references, (time_s, traj.step_s, traj.intervals), times
            )
    assert cav_result.trajectory is not None
    references[cav.vehicle_id] = cav_result.trajectory
    return TickPlan(
        time_s,
        candidates,
        cav_result,
        options,
        chosen,
        references,
        dict(times),
        notes,
        blocker,
    )


def _blocker(distance_m: float, cav: PlanVehicle, obstacle: PlanVehicle) -> Blocker:
    if obstacle.x_m - cav.x_m < distance_m - SAFE_GAP_TOL_M:
        return Blocker.U_TOO_CLOSE
    return Blocker.NO_GAP_REACHABLE


class _Aligner:
    """The QPs of one tick: every pair at every horizon."""

    def __init__(
        self,
        planner: MergePlanner,
        time_s: float,
        cav: PlanVehicle,
        obstacle: PlanVehicle,
        ordered: Sequence[PlanVehicle],
        keep: Mapping[str, LongitudinalTrajectory],
        times: dict[str, list[float]],
    ) -> None:
        self.planner, self.params = planner, planner.params
        self.time_s, self.cav, self.obstacle = time_s, cav, obstacle
        self.ordered, self.keep, self.times = ordered, keep, times
        self.u_plan = cruise(time_s, obstacle.x_m, obstacle.speed_mps)
        t = self.params.traffic
        self.horizons = [t.horizon_max_s * (j + 1) / t.horizons for j in range(t.horizons)]

    def option(self, index: int, front: PlanVehicle | None, rear: PlanVehicle | None) -> PairOption:
        """The pair (i, i+1) = (front, rear) at its best horizon."""
        best: Alignment | None = None
        for horizon in self.horizons:
            found = self.align(horizon, front, rear)
            if found is not None and (best is None or found.cost < best.cost):
                best = found
        humans = sum(1 for v in (front, rear) if v is not None and v.kind is VehicleKind.HDV)
        front_id = None if front is None else front.vehicle_id
        rear_id = None if rear is None else rear.vehicle_id
        if best is None:
            return PairOption(index, front_id, rear_id, SolveStatus.INFEASIBLE, INF, humans)
        return PairOption(
            index,
            front_id,
            rear_id,
            SolveStatus.OPTIMAL,
            best.cost,
            humans,
            best.front,
            best.rear,
            cav=best.cav,
            horizon_s=best.horizon_s,
        )

    def align(
        self, horizon: float, front: PlanVehicle | None, rear: PlanVehicle | None
    ) -> Alignment | None:
        """C lined up with the gap at t_k + H: first as the fast lane goes, else with the
        pair opening it (None: neither is feasible)."""
        p = self.params
        grid: Grid = (self.time_s, horizon / p.settings.intervals, p.settings.intervals)
        cav_result = self._cav(grid, front, rear, 0.0)
        if cav_result.trajectory is not None:
            return Alignment(horizon, p.alpha_t * horizon + cav_result.cost, cav_result)
        margin = 0.5 * p.traffic.cooperation_accel_mps2 * horizon * horizon
        if margin <= 0 or (front is None and rear is None):
            return None
        cav_result = self._cav(grid, front, rear, margin)
        if cav_result.trajectory is None:
            return None
        return self._open_gap(grid, front, rear, cav_result)

    def _cav(
        self, grid: Grid, front: PlanVehicle | None, rear: PlanVehicle | None, margin: float
    ) -> OcpResult:
        """C's QP: behind U on the way, in the gap at the end (widened by ``margin``)."""
        p = self.params
        start, step, n = grid
        end = start + step * n
        predecessor = positions_on_grid(self.u_plan, start, step, n)
        target = self.cav.desired_speed_mps
        kind, merge_x, merge_gap = OcpKind.KEEP_LANE, 0.0, 0.0
        inside = p.traffic.gap_margin_m  # aim inside eq. 20's distances, to reach them
        predecessor[-1] -= inside
        if rear is not None:
            x_rear, v_rear, _ = self.keep[rear.vehicle_id].at(end)
            kind, merge_x = OcpKind.FRONT, x_rear - margin
            merge_gap = float(p.safety.distance_m(v_rear)) + inside
            target = v_rear
        if front is not None:
            x_front, v_front, _ = self.keep[front.vehicle_id].at(end)
            predecessor[-1] = min(predecessor[-1], x_front + margin - inside)
            target = v_front
        problem = FixedHorizonProblem(
            kind=kind,
            start_s=start,
            horizon_s=step * n,
            x0_m=self.cav.x_m,
            v0_mps=self.cav.speed_mps,
            desired_speed_mps=min(max(target, p.limits.speed_min_mps), p.limits.speed_max_mps),
            weight_accel=0.5 * p.alpha_u,
            weight_speed=p.alpha_v,
            predecessor_x_m=predecessor,
            merge_x_m=merge_x,
            merge_gap_m=merge_gap,
            speed_max_mps=_top_speed(self.cav),
            speed_min_mps=speed_floor_mps(p.limits.speed_min_mps, self.cav.speed_mps),
        )
        result = self.planner.vehicle_ocp.solve(problem)
        self.times[OcpKind.MERGING_CAV].append(result.solve_time_s)
        return _as_cav(result)

    def _open_gap(
        self,
        grid: Grid,
        front: PlanVehicle | None,
        rear: PlanVehicle | None,
        cav_result: OcpResult,
    ) -> Alignment | None:
        """Eqs. 14-15 for the pair around C's terminal state, and what they add to the
        pair's lane keeping on the same grid."""
        p = self.params
        assert cav_result.trajectory is not None
        _, x_c, v_c = cav_result.trajectory.nodes()
        merge_x, merge_gap = float(x_c[-1]), float(p.safety.distance_m(v_c[-1]))
        cost = p.alpha_t * grid[1] * grid[2] + cav_result.cost
        front_result = rear_result = None
        rear_predecessor: Trajectory | None = None
        if front is not None:
            ahead = predecessor_plan(self.ordered, front, self.keep)
            front_result = self._solve(OcpKind.FRONT, front, grid, ahead, merge_x, merge_gap)
            if front_result.trajectory is None:
                return None
            cost += front_result.cost - self._keep_cost(front, grid, ahead)
            rear_predecessor = front_result.trajectory
        if rear is not None:
            if rear_predecessor is None:
                rear_predecessor = predecessor_plan(self.ordered, rear, self.keep)
            rear_result = self._solve(OcpKind.REAR, rear, grid, rear_predecessor, merge_x)
            if rear_result.trajectory is None:
                return None
            behind = predecessor_plan(self.ordered, rear, self.keep)
            cost += rear_result.cost - self._keep_cost(rear, grid, behind)
        horizon = grid[1] * grid[2]
        return Alignment(horizon, cost, cav_result, front_result, rear_result)

    def _solve(
        self,
        kind: OcpKind,
        vehicle: PlanVehicle,
        grid: Grid,
        predecessor: Trajectory | None,
        merge_x: float = 0.0,
        merge_gap: float = 0.0,
    ) -> OcpResult:
        problem = self.planner.problem(kind, vehicle, grid, predecessor, merge_x, merge_gap)
        problem = replace(problem, speed_max_mps=_top_speed(vehicle))
        result = self.planner.vehicle_ocp.solve(problem)
        self.times[kind].append(result.solve_time_s)
        return result

    def _keep_cost(self, vehicle: PlanVehicle, grid: Grid, predecessor: Trajectory | None) -> float:
        """The vehicle's lane keeping on the grid (0 when even that is infeasible: then
        the merge's plan is all it has)."""
        cost = self._solve(OcpKind.KEEP_LANE, vehicle, grid, predecessor).cost
        return cost if math.isfinite(cost) else 0.0

    def keep_behind_u(self) -> OcpResult:
        """No gap can be reached: C keeps its lane at its desired speed behind U (the
        hardest braking when even that is infeasible)."""
        p = self.params
        n = p.settings.intervals
        grid: Grid = (self.time_s, max(p.traffic.horizon_max_s, p.keep_lane_horizon_s) / n, n)
        result = self._solve(OcpKind.KEEP_LANE, self.cav, grid, self.u_plan)
        if result.trajectory is None:
            result = self.planner.braking(self.cav, grid)
        return _as_cav(result)


def _top_speed(vehicle: PlanVehicle) -> float:
    """A vehicle is planned no faster than it wants to go (SUMO's drivers, and a cruise
    control, go no faster), or than it goes now."""
    return max(vehicle.desired_speed_mps, vehicle.speed_mps)


def _as_cav(result: OcpResult) -> OcpResult:
    """A QP's result as C's plan (kind merging_cav)."""
    return OcpResult(
        OcpKind.MERGING_CAV,
        result.status,
        result.cost,
        result.trajectory,
        result.solve_time_s,
        result.message,
        result.iterations,
    )
