"""The optimal control problems of the lane change, with CasADi + IPOPT as reference solver.

Four problem kinds, each built once and solved many times with parameters:

* :class:`MergingCavOcp` -- C's free-end-time OCP (eq. 13): min alpha_t (t_f - t_0) +
  int alpha_u/2 u^2, with the safety to U (eq. 11b), |v(t_f) - v_d| <= delta_v, t_f <= T.
* :class:`FixedHorizonOcp` -- the fixed-t_f problems of the fast-lane vehicles: vehicle i
  (eq. 14, merge constraint 11c), vehicle i+1 (eq. 15, merge constraint 11d), a vehicle
  that only keeps its lane, and the human response (eq. 19). All are the convex QP

      min  w_u int u^2 + w_r int (u - u_ref)^2 + w_v (v(t_f) - v_d)^2
      s.t. double integrator, eq. 10, safety to the predecessor's planned trajectory (11a),
           optionally x(t_f) - x_C(t_f) >= d_C(v_C(t_f))      (11c, "front")
           optionally x_C(t_f) - x(t_f) >= d(v(t_f))          (11d, "rear")

* :class:`LateralOcp` -- C's lateral move (eq. 21) on the full bicycle model at constant v.

Time is discretised with N uniform intervals of piecewise-constant control (zero-order
hold); the double integrator is then integrated exactly, so the constraints hold exactly at
the N grid nodes. Every solve returns an :class:`OcpResult`; an infeasible problem is a
result with ``status = INFEASIBLE``, never an exception.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

import casadi as ca
import numpy as np

from planner.vehicles import (
    FloatArray,
    LongitudinalTrajectory,
    SafetyParams,
    VehicleLimits,
    bicycle_rhs,
)

INF = math.inf
# Constraint violation (m, m/s) above which a returned point is not feasible.
FEASIBILITY_TOL = 1e-5
# Slack below which the exact pre-checks call a QP infeasible (IPOPT's constr_viol_tol).
PRECHECK_TOL = 1e-8
MIN_LATERAL_SPEED_MPS = 0.5
"""Below this speed C does not start its lateral move (the lateral OCP reports infeasible)."""
_INFEASIBLE_STATUSES = ("Infeasible_Problem_Detected", "Restoration_Failed")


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
    FAST = "fast"  # planner.fast: closed forms and a dense active-set QP (same problems)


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
class SolverSettings:
    """Limits on every solve."""

    intervals: int = 20
    """N: control intervals per horizon."""
    max_iterations: int = 300
    max_cpu_time_s: float = 2.0
    tolerance: float = 1e-9


class MergingCavSolver(Protocol):
    """What the planner needs of a solver of C's OCP (eq. 13)."""

    def solve(
        self,
        start_s: float,
        x0_m: float,
        v0_mps: float,
        desired_speed_mps: float,
        speed_tolerance_mps: float,
        obstacle_x_m: float,
        obstacle_speed_mps: float,
        alpha_t: float,
        alpha_u: float,
        horizon_min_s: float,
        horizon_max_s: float,
    ) -> OcpResult: ...


class FixedHorizonSolver(Protocol):
    """What the planner and the world need of a solver of the fixed-horizon QPs."""

    settings: SolverSettings

    def solve(self, problem: FixedHorizonProblem, exact_feasibility: bool = True) -> OcpResult: ...


def _ipopt_options(settings: SolverSettings, quadratic: bool) -> dict[str, Any]:
    options: dict[str, Any] = {
        "print_time": False,
        "error_on_fail": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": settings.max_iterations,
        "ipopt.max_cpu_time": settings.max_cpu_time_s,
        "ipopt.tol": settings.tolerance,
        "ipopt.constr_viol_tol": 1e-8,
    }
    if quadratic:
        options.update(
            {
                "ipopt.hessian_constant": "yes",
                "ipopt.jac_c_constant": "yes",
                "ipopt.jac_d_constant": "yes",
                "ipopt.mehrotra_algorithm": "yes",
            }
        )
    return options


def _violation(g: FloatArray, lbg: FloatArray, ubg: FloatArray) -> float:
    below = np.where(np.isfinite(lbg), lbg - g, 0.0)
    above = np.where(np.isfinite(ubg), g - ubg, 0.0)
    return float(max(0.0, np.max(below, initial=0.0), np.max(above, initial=0.0)))


def _classify(stats: dict[str, Any], violation: float) -> SolveStatus:
    """IPOPT's verdict: INFEASIBLE only when IPOPT says so; a limit hit is FAILED."""
    status = str(stats.get("return_status", ""))
    if violation <= FEASIBILITY_TOL and (
        stats.get("success") or status == "Solved_To_Acceptable_Level"
    ):
        return SolveStatus.OPTIMAL
    if status in _INFEASIBLE_STATUSES:
        return SolveStatus.INFEASIBLE
    return SolveStatus.FAILED


def _condensed_matrices(n: int) -> tuple[FloatArray, FloatArray]:
    """A, B with v_j = v0 + h (A u)_j and x_j = x0 + v0 h j + h^2 (B u)_j, j = 0..N."""
    a = np.zeros((n + 1, n))
    b = np.zeros((n + 1, n))
    for j in range(n + 1):
        for m in range(min(j, n)):
            a[j, m] = 1.0
            b[j, m] = j - m - 0.5
    return a, b


@dataclass
class _Built:
    solver: Any
    n_params: int
    extra: dict[str, Any] = field(default_factory=dict)


class MergingCavOcp:
    """C's OCP, eq. 13: free end time, terminal-speed tolerance, safety to U, t_f <= T.

    U is the slow vehicle ahead in C's lane; the SP predicts it at constant speed.
    The optimal t_f is searched in [t_k + horizon_min_s, t_0 + T].
    """

    kind = OcpKind.MERGING_CAV

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        n = settings.intervals
        u = ca.MX.sym("u", n)
        horizon = ca.MX.sym("H")
        p = ca.MX.sym("p", 8)
        x0, v0, vd, tol, xu0, vu, alpha_t, alpha_u = (p[i] for i in range(8))
        a_mat, b_mat = _condensed_matrices(n)
        h = horizon / n
        j = ca.DM(np.arange(n + 1))
        v = v0 + h * ca.mtimes(ca.DM(a_mat), u)
        x = x0 + v0 * h * j + h * h * ca.mtimes(ca.DM(b_mat), u)
        x_u = xu0 + vu * h * j
        gap = x_u - x - (safety.reaction_time_s * v + safety.standstill_gap_m)
        g = ca.vertcat(v[1:], gap[1:], v[n] - vd)
        cost = alpha_t * horizon + 0.5 * alpha_u * h * ca.sumsqr(u)
        nlp = {"x": ca.vertcat(u, horizon), "p": p, "f": cost, "g": g}
        self._solver = ca.nlpsol("merging_cav", "ipopt", nlp, _ipopt_options(settings, False))
        self._n = n
        del tol  # the tolerance enters through the bounds on the last constraint

    def solve(
        self,
        start_s: float,
        x0_m: float,
        v0_mps: float,
        desired_speed_mps: float,
        speed_tolerance_mps: float,
        obstacle_x_m: float,
        obstacle_speed_mps: float,
        alpha_t: float,
        alpha_u: float,
        horizon_min_s: float,
        horizon_max_s: float,
    ) -> OcpResult:
        n, lim = self._n, self.limits
        if horizon_max_s < horizon_min_s:
            return OcpResult(self.kind, SolveStatus.INFEASIBLE, INF, None, 0.0, "t_f > T")
        params = [
            x0_m,
            v0_mps,
            desired_speed_mps,
            speed_tolerance_mps,
            obstacle_x_m,
            obstacle_speed_mps,
            alpha_t,
            alpha_u,
        ]
        guess_h, guess_u = self._initial_guess(
            v0_mps, desired_speed_mps, speed_tolerance_mps, alpha_t, alpha_u
        )
        guess_h = min(max(guess_h, horizon_min_s), horizon_max_s)
        guess_u = float(np.clip(guess_u, lim.accel_min_mps2, lim.accel_max_mps2))
        lbx = [lim.accel_min_mps2] * n + [horizon_min_s]
        ubx = [lim.accel_max_mps2] * n + [horizon_max_s]
        lbg = np.concatenate(([lim.speed_min_mps] * n, [0.0] * n, [-speed_tolerance_mps])).astype(
            float
        )
        ubg = np.concatenate(([lim.speed_max_mps] * n, [INF] * n, [speed_tolerance_mps])).astype(
            float
        )
        started = time.perf_counter()
        sol = self._solver(
            x0=[guess_u] * n + [guess_h], p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg
        )
        elapsed = time.perf_counter() - started
        stats = self._solver.stats()
        z = np.asarray(sol["x"]).ravel()
        status = _classify(stats, _violation(np.asarray(sol["g"]).ravel(), lbg, ubg))
        if status is not SolveStatus.OPTIMAL:
            return OcpResult(
                self.kind,
                status,
                INF,
                None,
                elapsed,
                str(stats.get("return_status", "")),
                int(stats.get("iter_count", 0)),
            )
        horizon = float(z[n])
        traj = LongitudinalTrajectory(start_s, horizon / n, x0_m, v0_mps, z[:n].copy())
        return OcpResult(
            self.kind,
            status,
            float(sol["f"]),
            traj,
            elapsed,
            str(stats.get("return_status", "")),
            int(stats.get("iter_count", 0)),
        )

    @staticmethod
    def _initial_guess(
        v0: float, vd: float, tol: float, alpha_t: float, alpha_u: float
    ) -> tuple[float, float]:
        """The analytic optimum without active state constraints (see analytic_merging_time)."""
        horizon = analytic_merging_time(v0, vd, tol, alpha_t, alpha_u)
        if horizon <= 0:
            return 1.0, 0.0
        delta_v = _speed_change_needed(v0, vd, tol)
        return horizon, delta_v / horizon


def _speed_change_needed(v0: float, vd: float, tol: float) -> float:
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
    delta_v = _speed_change_needed(v0_mps, desired_speed_mps, tolerance_mps)
    return abs(delta_v) * math.sqrt(alpha_u / (2.0 * alpha_t))


@dataclass(frozen=True)
class FixedHorizonProblem:
    """The data of one fixed-horizon QP (see :class:`FixedHorizonOcp`)."""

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


class FixedHorizonOcp:
    """Eqs. 14, 15 and 19 (and lane keeping) as one parametrised convex QP."""

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        n = settings.intervals
        u = ca.MX.sym("u", n)
        p = ca.MX.sym("p", 9 + 2 * n + 1)
        x0, v0, h, vd, w_u, w_r, w_v, merge_x, merge_gap = (p[i] for i in range(9))
        x_pred = p[9 : 9 + n + 1]
        u_ref = p[9 + n + 1 : 9 + 2 * n + 1]
        a_mat, b_mat = _condensed_matrices(n)
        j = ca.DM(np.arange(n + 1))
        v = v0 + h * ca.mtimes(ca.DM(a_mat), u)
        x = x0 + v0 * h * j + h * h * ca.mtimes(ca.DM(b_mat), u)
        d = safety.reaction_time_s * v + safety.standstill_gap_m
        g = ca.vertcat(
            v[1:],
            (x_pred - x - d)[1:],
            x[n] - merge_x - merge_gap,
            merge_x - x[n] - d[n],
        )
        cost = w_u * h * ca.sumsqr(u) + w_r * h * ca.sumsqr(u - u_ref) + w_v * (v[n] - vd) ** 2
        nlp = {"x": u, "p": p, "f": cost, "g": g}
        self._solver = ca.nlpsol("fixed_horizon", "ipopt", nlp, _ipopt_options(settings, True))
        self._n = n

    def solve(self, problem: FixedHorizonProblem, exact_feasibility: bool = True) -> OcpResult:
        """Solve one QP. ``exact_feasibility`` runs the extreme-profile tests first: exact
        for every kind but FRONT, and far cheaper than IPOPT's verdict."""
        n, lim = self._n, self.limits
        if problem.horizon_s <= 0:
            raise ValueError("a fixed-horizon OCP needs a positive horizon")
        h = problem.horizon_s / n
        has_pred = problem.predecessor_x_m is not None
        x_pred = np.asarray(problem.predecessor_x_m, dtype=float) if has_pred else np.zeros(n + 1)
        u_ref = (
            np.asarray(problem.reference_accel_mps2, dtype=float)
            if problem.reference_accel_mps2 is not None
            else np.zeros(n)
        )
        if x_pred.shape != (n + 1,) or u_ref.shape != (n,):
            raise ValueError("predecessor positions need N+1 nodes, reference controls N values")
        params = np.concatenate(
            (
                [
                    problem.x0_m,
                    problem.v0_mps,
                    h,
                    problem.desired_speed_mps,
                    problem.weight_accel,
                    problem.weight_tracking,
                    problem.weight_speed,
                    problem.merge_x_m,
                    problem.merge_gap_m,
                ],
                x_pred,
                u_ref,
            )
        )
        lbg = np.concatenate(
            (
                [lim.speed_min_mps] * n,
                [0.0 if has_pred else -INF] * n,
                [0.0 if problem.kind is OcpKind.FRONT else -INF],
                [0.0 if problem.kind is OcpKind.REAR else -INF],
            )
        ).astype(float)
        ubg = np.concatenate(([lim.speed_max_mps] * n, [INF] * (n + 2))).astype(float)
        started = time.perf_counter()
        if (
            exact_feasibility
            and lim.speed_min_mps <= problem.v0_mps <= lim.speed_max_mps
            and self._decided_infeasible(problem, x_pred, has_pred)
        ):
            return OcpResult(
                problem.kind,
                SolveStatus.INFEASIBLE,
                INF,
                None,
                time.perf_counter() - started,
                "infeasible by the extreme-profile test",
            )
        guess = np.clip(u_ref, lim.accel_min_mps2, lim.accel_max_mps2)
        sol = self._solver(
            x0=guess,
            p=params,
            lbx=[lim.accel_min_mps2] * n,
            ubx=[lim.accel_max_mps2] * n,
            lbg=lbg,
            ubg=ubg,
        )
        elapsed = time.perf_counter() - started
        stats = self._solver.stats()
        status = _classify(stats, _violation(np.asarray(sol["g"]).ravel(), lbg, ubg))
        iterations = int(stats.get("iter_count", 0))
        message = str(stats.get("return_status", ""))
        if status is not SolveStatus.OPTIMAL:
            return OcpResult(problem.kind, status, INF, None, elapsed, message, iterations)
        traj = LongitudinalTrajectory(
            problem.start_s, h, problem.x0_m, problem.v0_mps, np.asarray(sol["x"]).ravel()
        )
        return OcpResult(problem.kind, status, float(sol["f"]), traj, elapsed, message, iterations)

    def _decided_infeasible(
        self, problem: FixedHorizonProblem, x_pred: FloatArray, has_pred: bool
    ) -> bool:
        return decided_infeasible(
            problem, x_pred if has_pred else None, self.limits, self.safety, self._n
        )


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
    lim, n = limits, intervals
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
            problem.start_s,
            problem.horizon_s,
            n,
            problem.x0_m,
            problem.v0_mps,
            lim,
            brake=False,
        )
        _, x_max, _ = throttle.nodes()
        gap = x_max[-1] - problem.merge_x_m - problem.merge_gap_m
        if gap < -PRECHECK_TOL:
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


@dataclass(frozen=True)
class LateralTrajectory:
    """C's lateral move on the bicycle model: node times and states [x, y, theta]."""

    start_s: float
    step_s: float
    speed_mps: float
    states: FloatArray  # (N + 1, 3)
    steer_rad: FloatArray  # (N,)

    @property
    def end_s(self) -> float:
        return self.start_s + self.step_s * self.steer_rad.shape[0]

    def at(self, time_s: float) -> tuple[float, float, float]:
        """(x, y, theta), linearly interpolated between nodes; held after the end."""
        if time_s >= self.end_s:
            last = self.states[-1]
            return (
                float(last[0] + self.speed_mps * (time_s - self.end_s)),
                float(last[1]),
                float(last[2]),
            )
        offset = max(time_s - self.start_s, 0.0) / self.step_s
        j = min(int(offset), self.steer_rad.shape[0] - 1)
        w = offset - j
        s = (1 - w) * self.states[j] + w * self.states[j + 1]
        return float(s[0]), float(s[1]), float(s[2])


@dataclass(frozen=True)
class LateralResult:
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


class LateralOcp:
    """Eq. 21: min int alpha_phi/2 phi^2 + alpha_t (t_f^l - t^l) on eq. 9 at constant v.

    From [x, 0, 0] to y = l with the heading back at 0 (C has "completely switched to the
    target lane"), -l/2 <= y <= 3l/2, |phi| <= phi_max. Multiple shooting with RK4.
    """

    def __init__(
        self,
        limits: VehicleLimits,
        wheelbase_m: float,
        lane_width_m: float,
        intervals: int = 20,
        settings: SolverSettings | None = None,
    ) -> None:
        settings = settings or SolverSettings()
        self.limits, self.lane_width_m, self._n = limits, lane_width_m, intervals
        self.wheelbase_m = wheelbase_m
        n = intervals
        states = ca.MX.sym("s", 3, n + 1)
        steer = ca.MX.sym("phi", n)
        horizon = ca.MX.sym("H")
        p = ca.MX.sym("p", 5)
        v, y0, y_target, alpha_phi, alpha_t = (p[i] for i in range(5))
        h = horizon / n

        def rhs(s: Any, phi: Any) -> Any:
            full = ca.vertcat(s[0], s[1], s[2], v)
            return ca.vertcat(*bicycle_rhs(full, [0.0, phi], wheelbase_m, ca.cos, ca.sin)[:3])

        g = [states[:, 0] - ca.vertcat(0.0, y0, 0.0)]
        for k in range(n):
            s = states[:, k]
            k1 = rhs(s, steer[k])
            k2 = rhs(s + 0.5 * h * k1, steer[k])
            k3 = rhs(s + 0.5 * h * k2, steer[k])
            k4 = rhs(s + h * k3, steer[k])
            g.append(states[:, k + 1] - (s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)))
        g.append(states[1, n] - y_target)
        g.append(states[2, n])
        cost = 0.5 * alpha_phi * h * ca.sumsqr(steer) + alpha_t * horizon
        z = ca.vertcat(ca.vec(states), steer, horizon)
        nlp = {"x": z, "p": p, "f": cost, "g": ca.vertcat(*g)}
        self._solver = ca.nlpsol("lateral", "ipopt", nlp, _ipopt_options(settings, False))
        self._n_g = 3 * (n + 1) + 2

    def solve(
        self,
        start_s: float,
        x0_m: float,
        speed_mps: float,
        alpha_phi: float,
        alpha_t: float,
        horizon_max_s: float = 10.0,
        lateral_accel_max_mps2: float | None = None,
    ) -> LateralResult:
        """C's lateral move from [x0, 0, 0] at constant ``speed_mps``.

        ``lateral_accel_max_mps2`` bounds the lateral acceleration v * theta' = v^2 phi / L_w
        by tightening |phi| (eq. 10's steering bound alone lets the kinematic model change
        lanes in half a second at tens of m/s^2).
        """
        if not speed_mps > MIN_LATERAL_SPEED_MPS:
            # the kinematic bicycle moves sideways only while it rolls forwards
            return LateralResult(
                SolveStatus.INFEASIBLE,
                INF,
                None,
                0.0,
                f"no lane change at {speed_mps:g} m/s (needs > {MIN_LATERAL_SPEED_MPS} m/s)",
            )
        n, lane = self._n, self.lane_width_m
        y0, y_target = 0.0, lane
        guess_h = min(1.5, horizon_max_s)
        guess_states = np.zeros((3, n + 1))
        guess_states[0] = speed_mps * np.linspace(0, guess_h, n + 1)
        guess_states[1] = np.linspace(y0, y_target, n + 1)
        z0 = np.concatenate((guess_states.ravel(order="F"), np.zeros(n), [guess_h]))
        big = 1e6
        lb_states = np.tile([-big, -lane / 2, -math.pi / 2], n + 1)
        ub_states = np.tile([big, 1.5 * lane, math.pi / 2], n + 1)
        phi = self.limits.steer_max_rad
        if lateral_accel_max_mps2 is not None:
            phi = min(phi, lateral_accel_max_mps2 * self.wheelbase_m / speed_mps**2)
        lbx = np.concatenate((lb_states, [-phi] * n, [0.05]))
        ubx = np.concatenate((ub_states, [phi] * n, [horizon_max_s]))
        zeros = np.zeros(self._n_g)
        started = time.perf_counter()
        sol = self._solver(
            x0=z0,
            p=[speed_mps, y0, y_target, alpha_phi, alpha_t],
            lbx=lbx,
            ubx=ubx,
            lbg=zeros,
            ubg=zeros,
        )
        elapsed = time.perf_counter() - started
        stats = self._solver.stats()
        status = _classify(stats, _violation(np.asarray(sol["g"]).ravel(), zeros, zeros))
        message = str(stats.get("return_status", ""))
        if status is not SolveStatus.OPTIMAL:
            return LateralResult(status, INF, None, elapsed, message)
        z = np.asarray(sol["x"]).ravel()
        states = z[: 3 * (n + 1)].reshape((n + 1, 3))
        states[:, 0] += x0_m
        horizon = float(z[-1])
        traj = LateralTrajectory(start_s, horizon / n, speed_mps, states, z[3 * (n + 1) : -1])
        return LateralResult(status, float(sol["f"]), traj, elapsed, message)
