"""The merging pair: candidate set S(t) (eq. 12) and argmin J_i + J_{i+1} + J_C (eq. 16).

One call of :meth:`MergePlanner.plan` is Steps 2/4 of the lane-changing process at one
sampling time: C's free-end-time OCP gives t_f and C's terminal state; every fast-lane
vehicle gets a lane-keeping reference (eq. 14 without 11c: min energy + speed disruption,
safe to the planned predecessor, 11a); each candidate pair (i, i+1), i = 0..M, with the
virtual vehicles 0 (x = +inf) and M+1 (x = -inf), solves eq. 14 for i and eq. 15 for i+1;
the feasible pair of least J_i + J_{i+1} + J_C wins and the vehicles behind it re-plan
their lane keeping behind the new reference of i+1.

Ties go to the pair with fewer human drivers, then to the pair further ahead
(``planner.options.argmin``). When no pair is feasible the plan
has no pair: C keeps its own OCP trajectory (or, when even that is infeasible, follows U
at a safe distance) and every fast-lane vehicle keeps its lane; the process tries again at
the next sampling time, until t_0 + T.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from planner.fast import FastFixedHorizonOcp, FastMergingCavOcp
from planner.options import Chooser, PairOption, PlanVehicle, TickPlan, argmin
from planner.problems import (
    INF,
    FixedHorizonProblem,
    FixedHorizonSolver,
    MergingCavProblem,
    MergingCavSolver,
    OcpKind,
    OcpResult,
    SolverKind,
    SolverSettings,
    SolveStatus,
    hardest_braking,
    speed_change_needed,
)
from planner.record import Blocker
from planner.traffic_params import PlannerMode, TrafficParams, speed_floor_mps
from planner.vehicles import (
    FloatArray,
    LongitudinalTrajectory,
    SafetyParams,
    Trajectory,
    VehicleKind,
    VehicleLimits,
    cruise,
)

# Eq. 20 holds up to this shortfall (m). A reference planned with the merge constraint
# active ends exactly at d(v); solvers deliver it to their feasibility tolerance (IPOPT
# relaxes bounds by 1e-8), so without it the verdict on an exact tie would be rounding.
SAFE_GAP_TOL_M = 1e-6


@dataclass(frozen=True)
class PlannerParams:
    """Everything the SP's longitudinal planner needs besides the vehicles."""

    limits: VehicleLimits
    safety: SafetyParams
    alpha_t: float
    """Weight of time in eq. 13 (and eq. 21)."""
    alpha_u: float
    """Weight of energy in eqs. 13-15."""
    alpha_v: float
    """Weight of the terminal speed disruption in eqs. 14-15."""
    speed_tolerance_mps: float
    """delta_v of eq. 13b."""
    maneuver_time_max_s: float
    """T of eq. 13c: t_f - t_0 <= T."""
    horizon_min_s: float
    """Shortest horizon C's OCP may choose (keeps the QPs well posed near t_f)."""
    sensor_rear_m: float
    """L_r of eq. 12."""
    sensor_front_m: float
    """L_f of eq. 12."""
    keep_lane_horizon_s: float = 3.0
    """Horizon of lane keeping when there is no merge to plan for (C's lateral move, or C's
    OCP infeasible)."""
    settings: SolverSettings = field(default_factory=SolverSettings)
    solver: SolverKind = SolverKind.FAST
    """Which solvers take the decisions: the IPOPT reference or planner.fast (same problems)."""
    mode: PlannerMode = PlannerMode.PAPER
    traffic: TrafficParams = field(default_factory=TrafficParams)
    """The traffic mode's values (used only in ``PlannerMode.TRAFFIC``)."""


def build_solvers(params: PlannerParams) -> tuple[MergingCavSolver, FixedHorizonSolver]:
    """C's OCP and the fixed-horizon QP solver for ``params.solver`` (CasADi is imported
    only for the IPOPT reference)."""
    if params.solver is SolverKind.FAST:
        return (
            FastMergingCavOcp(params.limits, params.safety, params.settings),
            FastFixedHorizonOcp(params.limits, params.safety, params.settings),
        )
    from planner.ipopt import FixedHorizonOcp, MergingCavOcp

    return (
        MergingCavOcp(params.limits, params.safety, params.settings),
        FixedHorizonOcp(params.limits, params.safety, params.settings),
    )


class Positioned(Protocol):
    """Anything with an id and a longitudinal position (a planned vehicle, a report)."""

    @property
    def vehicle_id(self) -> str: ...

    @property
    def x_m(self) -> float: ...


def candidate_set(
    vehicles: Sequence[Positioned],
    cav_x_m: float,
    obstacle_x_m: float,
    rear_m: float,
    front_m: float,
) -> list[str]:
    """Eq. 12: S(t) = {i | x_C - L_r <= x_i <= x_U + L_f}, ordered front to back (the
    vehicles given are the fast lane's)."""
    inside = [v for v in vehicles if cav_x_m - rear_m <= v.x_m <= obstacle_x_m + front_m]
    inside.sort(key=lambda v: (-v.x_m, v.vehicle_id))
    return [v.vehicle_id for v in inside]


def positions_on_grid(
    trajectory: Trajectory, start_s: float, step_s: float, intervals: int
) -> FloatArray:
    """x of a trajectory at the N + 1 nodes of another grid."""
    times: FloatArray = start_s + np.arange(intervals + 1, dtype=float) * step_s
    if isinstance(trajectory, LongitudinalTrajectory):
        return trajectory.positions(times)
    return np.array([trajectory.at(float(t))[0] for t in times], dtype=float)


class MergePlanner:
    """Builds the OCPs once; :meth:`plan` solves one sampling time."""

    def __init__(self, params: PlannerParams) -> None:
        self.params = params
        self.cav_ocp, self.vehicle_ocp = build_solvers(params)

    def plan(
        self,
        time_s: float,
        start_s: float,
        cav: PlanVehicle,
        obstacle: PlanVehicle,
        fast_lane: Sequence[PlanVehicle],
        only_pair: tuple[str | None, str | None] | None = None,
        choose: Chooser | None = None,
    ) -> TickPlan:
        """Plan at t_k = ``time_s`` for a maneuver that started at ``start_s`` (t_0).

        ``only_pair`` = (front id, rear id) restricts the choice to that pair (None = virtual).
        ``choose`` picks among the options (eq. 16's argmin; a learned chance constraint).
        """
        p = self.params
        times: dict[str, list[float]] = defaultdict(list)
        cav_result = self.cav_ocp.solve(self._cav_problem(time_s, start_s, cav, obstacle))
        times[OcpKind.MERGING_CAV].append(cav_result.solve_time_s)
        candidates = candidate_set(
            fast_lane, cav.x_m, obstacle.x_m, p.sensor_rear_m, p.sensor_front_m
        )
        by_id = {v.vehicle_id: v for v in fast_lane}
        ordered = sorted(fast_lane, key=lambda v: (-v.x_m, v.vehicle_id))
        if cav_result.trajectory is None:
            return self._fallback(
                time_s, start_s, cav, obstacle, ordered, cav_result, candidates, times
            )

        grid = (time_s, cav_result.trajectory.step_s, cav_result.trajectory.intervals)
        keep = self.keep_lane_chain(ordered, self._keep_grid(grid), times)
        members = [by_id[i] for i in candidates]
        options = self._options(members, ordered, keep, grid, cav_result, times)
        allowed = [o for o in options if only_pair is None or (o.front_id, o.rear_id) == only_pair]
        chosen = (choose or argmin)(allowed)
        references = {v.vehicle_id: keep[v.vehicle_id] for v in ordered}
        references[cav.vehicle_id] = cav_result.trajectory
        notes: list[str] = []
        blocker = None
        if chosen is None:
            notes.append("no feasible merging pair")
            blocker = gap_blocker(allowed, by_id, cav.x_m)
        else:
            self.apply_pair(chosen, ordered, references, grid, times)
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

    # -- pieces -------------------------------------------------------------------------

    def _options(
        self,
        members: Sequence[PlanVehicle],
        ordered: Sequence[PlanVehicle],
        keep: Mapping[str, LongitudinalTrajectory],
        grid: tuple[float, float, int],
        cav_result: OcpResult,
        times: dict[str, list[float]],
    ) -> list[PairOption]:
        """Every candidate pair (i, i+1) of S(t), virtual vehicles 0 and M+1 included."""
        assert cav_result.trajectory is not None
        _, x_c, v_c = cav_result.trajectory.nodes()
        merge_x, merge_gap = float(x_c[-1]), float(self.params.safety.distance_m(v_c[-1]))
        return [
            self._pair(
                index,
                members[index - 1] if index >= 1 else None,
                members[index] if index < len(members) else None,
                ordered,
                keep,
                grid,
                merge_x,
                merge_gap,
                cav_result,
                times,
            )
            for index in range(len(members) + 1)
        ]

    def _cav_problem(
        self, time_s: float, start_s: float, cav: PlanVehicle, obstacle: PlanVehicle
    ) -> MergingCavProblem:
        """C's OCP (eq. 13) at t_k."""
        p = self.params
        return MergingCavProblem(
            start_s=time_s,
            x0_m=cav.x_m,
            v0_mps=cav.speed_mps,
            desired_speed_mps=cav.desired_speed_mps,
            speed_tolerance_mps=p.speed_tolerance_mps,
            obstacle_x_m=obstacle.x_m,
            obstacle_speed_mps=obstacle.speed_mps,
            alpha_t=p.alpha_t,
            alpha_u=p.alpha_u,
            horizon_min_s=p.horizon_min_s,
            # t_f <= t_0 + T (eq. 13c); in the last sampling periods before T the plan may
            # overrun T by less than horizon_min_s rather than vanish
            horizon_max_s=max(start_s + p.maneuver_time_max_s - time_s, p.horizon_min_s),
        )

    def problem(
        self,
        kind: OcpKind,
        vehicle: PlanVehicle,
        grid: tuple[float, float, int],
        predecessor: Trajectory | None,
        merge_x: float = 0.0,
        merge_gap: float = 0.0,
    ) -> FixedHorizonProblem:
        start, step, n = grid
        p = self.params
        return FixedHorizonProblem(
            kind=kind,
            start_s=start,
            horizon_s=step * n,
            x0_m=vehicle.x_m,
            v0_mps=vehicle.speed_mps,
            desired_speed_mps=vehicle.desired_speed_mps,
            weight_accel=0.5 * p.alpha_u,
            weight_speed=p.alpha_v,
            predecessor_x_m=None
            if predecessor is None
            else positions_on_grid(predecessor, start, step, n),
            merge_x_m=merge_x,
            merge_gap_m=merge_gap,
            speed_min_mps=speed_floor_mps(p.limits.speed_min_mps, vehicle.speed_mps)
            if p.mode is PlannerMode.TRAFFIC
            else None,
        )

    def keep_lane_chain(
        self,
        ordered: Sequence[PlanVehicle],
        grid: tuple[float, float, int],
        times: dict[str, list[float]],
        first_predecessor: Trajectory | None = None,
        inserted: Mapping[str, Trajectory] | None = None,
    ) -> dict[str, LongitudinalTrajectory]:
        """Lane-keeping references front to back, each behind its predecessor's plan.

        ``inserted`` = {vehicle id: trajectory} puts another vehicle (C, entering the lane)
        directly ahead of that vehicle.
        """
        references: dict[str, LongitudinalTrajectory] = {}
        predecessor: Trajectory | None = first_predecessor
        for vehicle in ordered:
            if inserted and vehicle.vehicle_id in inserted:
                predecessor = inserted[vehicle.vehicle_id]
            result = self.vehicle_ocp.solve(
                self.problem(OcpKind.KEEP_LANE, vehicle, grid, predecessor)
            )
            times[OcpKind.KEEP_LANE].append(result.solve_time_s)
            if result.trajectory is None:
                # Already closer than d(v) to the predecessor and unable to recover on this
                # horizon: brake as hard as allowed (the safest reference there is).
                result = self.braking(vehicle, grid)
            assert result.trajectory is not None
            references[vehicle.vehicle_id] = result.trajectory
            predecessor = result.trajectory
        return references

    def _keep_grid(self, grid: tuple[float, float, int]) -> tuple[float, float, int]:
        """Lane keeping looks at least keep_lane_horizon_s ahead, even when C's t_f is near:
        a horizon that shrinks to nothing lets the terminal-speed term drive a follower
        right up to its predecessor."""
        start, step, n = grid
        horizon = max(step * n, self.params.keep_lane_horizon_s)
        return start, horizon / n, n

    def plan_lane_keeping(
        self,
        time_s: float,
        fast_lane: Sequence[PlanVehicle],
        inserted: Mapping[str, Trajectory] | None = None,
    ) -> tuple[dict[str, LongitudinalTrajectory], dict[str, list[float]]]:
        """Lane keeping for the whole fast lane (used while C moves laterally)."""
        p = self.params
        n = p.settings.intervals
        grid = (time_s, p.keep_lane_horizon_s / n, n)
        times: dict[str, list[float]] = defaultdict(list)
        ordered = sorted(fast_lane, key=lambda v: (-v.x_m, v.vehicle_id))
        references = self.keep_lane_chain(ordered, grid, times, inserted=inserted)
        return references, dict(times)

    def braking(self, vehicle: PlanVehicle, grid: tuple[float, float, int]) -> OcpResult:
        start, step, n = grid
        traj = hardest_braking(
            start, step * n, n, vehicle.x_m, vehicle.speed_mps, self.params.limits
        )
        return OcpResult(OcpKind.KEEP_LANE, SolveStatus.OPTIMAL, INF, traj, 0.0, "braking")

    def _pair(
        self,
        index: int,
        front: PlanVehicle | None,
        rear: PlanVehicle | None,
        ordered: Sequence[PlanVehicle],
        keep: Mapping[str, LongitudinalTrajectory],
        grid: tuple[float, float, int],
        merge_x: float,
        merge_gap: float,
        cav: OcpResult,
        times: dict[str, list[float]],
    ) -> PairOption:
        humans = sum(1 for v in (front, rear) if v is not None and v.kind is VehicleKind.HDV)
        cost = cav.cost
        front_result = rear_result = None
        rear_predecessor = predecessor_plan(ordered, rear, keep) if rear is not None else None
        if front is not None:
            front_result = self.vehicle_ocp.solve(
                self.problem(
                    OcpKind.FRONT,
                    front,
                    grid,
                    predecessor_plan(ordered, front, keep),
                    merge_x,
                    merge_gap,
                )
            )
            times[OcpKind.FRONT].append(front_result.solve_time_s)
            cost += front_result.cost
            rear_predecessor = front_result.trajectory
        if rear is not None and math.isfinite(cost):
            rear_result = self.vehicle_ocp.solve(
                self.problem(OcpKind.REAR, rear, grid, rear_predecessor, merge_x)
            )
            times[OcpKind.REAR].append(rear_result.solve_time_s)
            cost += rear_result.cost
        status = SolveStatus.OPTIMAL if math.isfinite(cost) else SolveStatus.INFEASIBLE
        front_id = front.vehicle_id if front else None
        rear_id = rear.vehicle_id if rear else None
        return PairOption(
            index, front_id, rear_id, status, cost, humans, front_result, rear_result, cav
        )

    def apply_pair(
        self,
        chosen: PairOption,
        ordered: Sequence[PlanVehicle],
        references: dict[str, LongitudinalTrajectory],
        grid: tuple[float, float, int],
        times: dict[str, list[float]],
    ) -> None:
        last: LongitudinalTrajectory | None = None
        last_id: str | None = None
        for result, vid in ((chosen.front, chosen.front_id), (chosen.rear, chosen.rear_id)):
            if result is not None and result.trajectory is not None and vid is not None:
                references[vid] = result.trajectory
                last, last_id = result.trajectory, vid
        if last_id is None:
            return
        ids = [v.vehicle_id for v in ordered]
        followers = ordered[ids.index(last_id) + 1 :]
        references.update(
            self.keep_lane_chain(followers, self._keep_grid(grid), times, first_predecessor=last)
        )

    def _fallback(
        self,
        time_s: float,
        start_s: float,
        cav: PlanVehicle,
        obstacle: PlanVehicle,
        ordered: Sequence[PlanVehicle],
        cav_result: OcpResult,
        candidates: list[str],
        times: dict[str, list[float]],
    ) -> TickPlan:
        """C's OCP is infeasible: C follows U at a safe distance, everyone keeps its lane."""
        p = self.params
        grid = (time_s, p.keep_lane_horizon_s / p.settings.intervals, p.settings.intervals)
        follow = PlanVehicle(cav.vehicle_id, cav.kind, cav.x_m, cav.speed_mps, obstacle.speed_mps)
        references = self.keep_lane_chain(
            [follow], grid, times, cruise(time_s, obstacle.x_m, obstacle.speed_mps)
        )
        references.update(self.keep_lane_chain(ordered, grid, times))
        return TickPlan(
            time_s,
            candidates,
            cav_result,
            [],
            None,
            references,
            dict(times),
            ["C's OCP is infeasible: following U"],
            cav_blocker(self._cav_problem(time_s, start_s, cav, obstacle), p),
        )


def cav_blocker(problem: MergingCavProblem, params: PlannerParams) -> Blocker:
    """Which constraint makes C's OCP (eq. 13) infeasible: U's safe distance already broken
    at t_k; the band of v_d out of reach within T by the bounds alone (eq. 10); or else
    U's safe distance on the way to the band (within what is left of T)."""
    q, lim = problem, params.limits
    if q.obstacle_x_m - q.x0_m < params.safety.distance_m(q.v0_mps) - SAFE_GAP_TOL_M:
        return Blocker.U_TOO_CLOSE
    change = speed_change_needed(q.v0_mps, q.desired_speed_mps, q.speed_tolerance_mps)
    accel = lim.accel_max_mps2 if change > 0 else -lim.accel_min_mps2
    reach = accel * max(q.horizon_max_s, params.maneuver_time_max_s)
    low, high = (
        q.desired_speed_mps - q.speed_tolerance_mps,
        q.desired_speed_mps + q.speed_tolerance_mps,
    )
    if abs(change) > reach or high < lim.speed_min_mps or low > lim.speed_max_mps:
        return Blocker.SPEED_OUT_OF_REACH
    return Blocker.U_BLOCKS_SPEED


def gap_blocker(
    options: Sequence[PairOption], by_id: Mapping[str, PlanVehicle], cav_x_m: float
) -> Blocker:
    """Which side of the gap beside C (the pair with i ahead of C and i+1 behind it) has no
    feasible plan: vehicle i (eq. 14) or vehicle i+1 (eq. 15)."""
    for o in options:
        ahead = o.front_id is None or by_id[o.front_id].x_m >= cav_x_m
        behind = o.rear_id is None or by_id[o.rear_id].x_m < cav_x_m
        if ahead and behind:
            front_failed = o.front is not None and not o.front.feasible
            return Blocker.NO_GAP_FRONT if front_failed else Blocker.NO_GAP_REAR
    return Blocker.NO_GAP_REAR


def predecessor_plan(
    ordered: Sequence[PlanVehicle],
    vehicle: PlanVehicle,
    keep: Mapping[str, LongitudinalTrajectory],
) -> LongitudinalTrajectory | None:
    ids = [v.vehicle_id for v in ordered]
    position = ids.index(vehicle.vehicle_id)
    return None if position == 0 else keep[ids[position - 1]]
