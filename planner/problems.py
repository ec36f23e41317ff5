"""The optimal control problems of the lane change as data, and what every solver returns.

No solver lives here (and no CasADi): :mod:`planner.ipopt` solves these problems with
CasADi + IPOPT (the reference), :mod:`planner.fast` with closed forms and a dense QP (the
same decisions); C's lateral move (eq. 21) has its reference in :mod:`planner.lateral`
and its fast solver in :mod:`planner.lateral_fast`. Every solve returns an
:class:`OcpResult` (a :class:`LateralResult` for eq. 21); an infeasible problem is a result
with ``status = INFEASIBLE``, never an exception.

* :class:`MergingCavProblem` -- C's free-end-time OCP (eq. 13): min alpha_t (t_f - t_0) +
  int alpha_u/2 u^2, with the safety to U (eq. 11b), |v(t_f) - v_d| <= delta_v, t_f <= T.
* :class:`FixedHorizonProblem` -- the fixed-t_f problems of the fast-lane vehicles: vehicle
  i (eq. 14, merge constraint 11c), vehicle i+1 (eq. 15, merge constraint 11d), a vehicle
  that only keeps its lane, and the human response (eq. 19). All are the convex QP

      min  w_u int u^2 + w_r int (u - u_ref)^2 + w_v (v(t_f) - v_d)^2
      s.t. double integrator, eq. 10, safety to the predecessor's planned trajectory (11a),
           optionally x(t_f) - x_C(t_f) >= d_C(v_C(t_f))      (11c, "front")
           optionally x_C(t_f) - x(t_f) >= d(v(t_f))          (11d, "rear")

Time is discretised with N uniform intervals of piecewise-constant control (zero-order
hold); the double integrator is then integrated exactly, so the constraints hold exactly at
the N grid nodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Protocol

import numpy as np

from planner.vehicles import (
    FloatArray,
    LateralTrajectory,
    LongitudinalTrajectory,
    SafetyParams,
    VehicleLimits,
)

INF = math.inf
FEASIBILITY_TOL = 1e-5
"""Constraint violation (m, m/s) above which a returned point is not feasible."""
PRECHECK_TOL = 1e-8
"""Slack below which the exact pre-checks call a QP infeasible (IPOPT's constr_viol_tol)."""
MIN_LATERAL_SPEED_MPS = 0.5
"""Below this speed C does not start its lateral move (the lateral OCP reports infeasible)."""
LATERAL_HORIZON_MIN_S = 0.05
"""The shortest lateral move t_f^l - t^l the lateral OCP (eq. 21) may plan."""


class SolveStatus(StrEnum):
    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    FAILED = "failed"


class OcpKind(StrEnum):
    MERGING_CAV = "merging_cav"  # eq. 13
    FRONT = "front"  # eq. 14, vehicle i
    REAR = "rear"  # eq. 15, vehicle i+1
    KEEP_LANE = "keep_lane"  # a fast-lane vehicle outside the pair
    HUMAN_RESPONSE = "human_response"  # eq. 19
    LATERAL = "lateral"  # eq. 21


class SolverKind(StrEnum):
    """Which solvers take the planner's decisions."""

    IPOPT = "ipopt"  # the reference: CasADi + IPOPT on every OCP
    FAST = (
        "fast"  # planner.fast, planner.lateral_fast: the same problems, solved on their structure
    )


@dataclass(frozen=True)
class SolverSettings:
    """Limits on every solve."""

    intervals: int = 20
    """N: control intervals per horizon."""
    max_iterations: int = 300
    max_cpu_time_s: float = 2.0
    tolerance: float = 1e-9


@dataclass(frozen=True)
class OcpResult:
    """The outcome of one solve."""

    kind: OcpKind
    status: SolveStatus
    cost: float
    """The objective value; +inf unless optimal."""
    trajectory: LongitudinalTrajectory | None
    solve_time_s: float
    message: str = ""
    iterations: int = 0

    @property
    def feasible(self) -> bool:
        return self.status is SolveStatus.OPTIMAL


@dataclass(frozen=True)
class MergingCavProblem:
    """The data of C's OCP, eq. 13, at one sampling time.

    U is the slow vehicle ahead in C's lane; the SP predicts it at constant speed. The
    optimal horizon t_f - t_k is searched in [horizon_min_s, horizon_max_s].
    """

    start_s: float
    """t_k, where the trajectory starts."""
    x0_m: float
    v0_mps: float
    desired_speed_mps: float
    """v_d,C of eq. 13b."""
    speed_tolerance_mps: float
    """delta_v of eq. 13b."""
    obstacle_x_m: float
    obstacle_speed_mps: float
    alpha_t: float
    """Weight of the maneuver time."""
    alpha_u: float
    """Weight of the energy."""
    horizon_min_s: float
    horizon_max_s: float
    """t_0 + T - t_k (eq. 13c)."""


@dataclass(frozen=True)
class FixedHorizonProblem:
    """The data of one fixed-horizon QP (eqs. 14, 15, 19 and lane keeping)."""

    kind: OcpKind
    start_s: float
    horizon_s: float
    x0_m: float
    v0_mps: float
    desired_speed_mps: float
    weight_accel: float
    """w_u on int u^2."""
    weight_tracking: float = 0.0
    """w_r on int (u - u_ref)^2."""
    weight_speed: float = 0.0
    """w_v on (v(t_f) - v_d)^2."""
    reference_accel_mps2: FloatArray | None = None
    predecessor_x_m: FloatArray | None = None
    """The predecessor's planned positions at the N + 1 grid nodes (None: no predecessor)."""
    merge_x_m: float = 0.0
    """x_C(t_f) for the merge constraints."""
    merge_gap_m: float = 0.0
    """d_C(v_C(t_f)) for the front constraint 11c."""
    speed_max_mps: float | None = None
    """This vehicle's own top speed when below eq. 10's v_max (None: v_max)."""
    speed_min_mps: float | None = None
    """This vehicle's own floor when below eq. 10's v_min (None: v_min): the traffic mode's
    for a vehicle that starts slower than v_min (``traffic_params.speed_floor_mps``)."""

    def limits_for(self, limits: VehicleLimits) -> VehicleLimits:
        """Eq. 10's bounds for this vehicle: v_min lowered to its own floor, v_max to its
        own top speed."""
        if self.speed_min_mps is not None and self.speed_min_mps < limits.speed_min_mps:
            limits = replace(limits, speed_min_mps=self.speed_min_mps)
        if self.speed_max_mps is None or self.speed_max_mps >= limits.speed_max_mps:
            return limits
        return replace(limits, speed_max_mps=max(self.speed_max_mps, limits.speed_min_mps))


@dataclass(frozen=True)
class LateralResult:
    """The outcome of C's lateral OCP (eq. 21)."""

    status: SolveStatus
    cost: float
    trajectory: LateralTrajectory | None
    solve_time_s: float
    message: str = ""

    @property
    def feasible(self) -> bool:
        return self.status is SolveStatus.OPTIMAL

    @property
    def move_time_s(self) -> float:
        """t_f^l - t^l: how long C's lateral move takes (simulated time)."""
        if self.trajectory is None:
            return INF
        return self.trajectory.end_s - self.trajectory.start_s


class MergingCavSolver(Protocol):
    """What the planner needs of a solver of C's OCP (eq. 13)."""

    def solve(self, problem: MergingCavProblem) -> OcpResult: ...


class FixedHorizonSolver(Protocol):
    """What the planner and the simulated drivers need of a solver of the fixed-horizon QPs."""

    settings: SolverSettings

    def solve(self, problem: FixedHorizonProblem, exact_feasibility: bool = True) -> OcpResult: ...


class LateralSolver(Protocol):
    """What the lane-changing process needs of a solver of C's lateral move (eq. 21)."""

    def solve(
        self,
        start_s: float,
        x0_m: float,
        speed_mps: float,
        alpha_phi: float,
        alpha_t: float,
        horizon_max_s: float = 10.0,
        lateral_accel_max_mps2: float | None = None,
    ) -> LateralResult: ...


def lateral_steer_bound(
    limits: VehicleLimits,
    wheelbase_m: float,
    speed_mps: float,
    lateral_accel_max_mps2: float | None,
) -> float:
    """phi_bar of eq. 21: eq. 10's |phi| <= phi_max, tightened by the bound on the lateral
    acceleration v theta' = v^2 phi / L_w when there is one (eq. 10's bound alone lets the
    kinematic model change lanes in half a second at tens of m/s^2)."""
    phi = limits.steer_max_rad
    if lateral_accel_max_mps2 is not None:
        phi = min(phi, lateral_accel_max_mps2 * wheelbase_m / speed_mps**2)
    return phi


def speed_change_needed(v0: float, vd: float, tol: float) -> float:
    """The speed change from v0 to the nearest edge of the band [vd - tol, vd + tol]."""
    if v0 < vd - tol:
        return vd - tol - v0
    if v0 > vd + tol:
        return vd + tol - v0
    return 0.0


def analytic_merging_time(
    v0_mps: float, desired_speed_mps: float, tolerance_mps: float, alpha_t: float, alpha_u: float
) -> float:
    """Optimal t_f - t_0 of eq. 13 when neither U nor the bounds are active.

    With only the terminal-speed tolerance, the optimal control is constant,
    u = dv / tau with dv the speed change to the nearest edge of the tolerance band, and
    J(tau) = alpha_t tau + alpha_u dv^2 / (2 tau), so tau* = |dv| sqrt(alpha_u / (2 alpha_t)).
    """
    delta_v = speed_change_needed(v0_mps, desired_speed_mps, tolerance_mps)
    return abs(delta_v) * math.sqrt(alpha_u / (2.0 * alpha_t))


def decided_infeasible(
    problem: FixedHorizonProblem,
    predecessor_x_m: FloatArray | None,
    limits: VehicleLimits,
    safety: SafetyParams,
    intervals: int,
) -> bool:
    """Exact infeasibility tests, before any solver runs (shared by every solver).

    Every constraint but FRONT's merge constraint (11c) has the form x_j + phi v_j <= b_j
    or v_j >= v_min (and v_j <= v_max, which braking from v0 <= v_max keeps). The hardest
    braking allowed, u_j = max(u_min, (v_min - v_j) / h), minimises every v_j and x_j
    at once, so for KEEP_LANE, REAR and HUMAN_RESPONSE the QP is feasible exactly when
    that profile satisfies the constraints. For FRONT both this test and its mirror
    (full throttle, u_j = min(u_max, (v_max - v_j) / h), maximises x_N: if even it
    cannot reach x_C(t_f) + d_C, nothing can) are necessary conditions; the rest is
    left to the solver.
    """
    lim, n = problem.limits_for(limits), intervals
    brake = extreme_profile(
        problem.start_s, problem.horizon_s, n, problem.x0_m, problem.v0_mps, lim, brake=True
    )
    _, x, v = brake.nodes()
    d = safety.distance_m(v)
    if predecessor_x_m is not None and np.any((predecessor_x_m - x - d)[1:] < -PRECHECK_TOL):
        return True
    if problem.kind is OcpKind.REAR and problem.merge_x_m - x[-1] - d[-1] < -PRECHECK_TOL:
        return True
    if problem.kind is OcpKind.FRONT:
        throttle = extreme_profile(
            problem.start_s, problem.horizon_s, n, problem.x0_m, problem.v0_mps, lim, brake=False
        )
        _, x_max, _ = throttle.nodes()
        if x_max[-1] - problem.merge_x_m - problem.merge_gap_m < -PRECHECK_TOL:
            return True
    return False


def extreme_profile(
    start_s: float,
    horizon_s: float,
    intervals: int,
    x0_m: float,
    v0_mps: float,
    limits: VehicleLimits,
    brake: bool,
) -> LongitudinalTrajectory:
    """Hardest braking to v_min (``brake``) or full throttle to v_max: pointwise the slowest
    or the fastest trajectory the bounds of eq. 10 allow on this grid."""
    step = horizon_s / intervals
    u = np.zeros(intervals)
    v = v0_mps
    for j in range(intervals):
        if brake:
            u[j] = min(0.0, max(limits.accel_min_mps2, (limits.speed_min_mps - v) / step))
        else:
            u[j] = max(0.0, min(limits.accel_max_mps2, (limits.speed_max_mps - v) / step))
        v += u[j] * step
    return LongitudinalTrajectory(start_s, step, x0_m, v0_mps, u)


def hardest_braking(
    start_s: float,
    horizon_s: float,
    intervals: int,
    x0_m: float,
    v0_mps: float,
    limits: VehicleLimits,
) -> LongitudinalTrajectory:
    """Brake at u_min until v_min, then hold v_min."""
    return extreme_profile(start_s, horizon_s, intervals, x0_m, v0_mps, limits, brake=True)
