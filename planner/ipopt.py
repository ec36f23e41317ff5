"""The reference solvers: CasADi + IPOPT on C's OCP (eq. 13) and the fixed-horizon QPs
(eqs. 14, 15, 19 and lane keeping), built once and solved many times with parameters.

The problems are :mod:`planner.problems`'s; the fast solvers of :mod:`planner.fast` take
the same decisions on the same grids. Parameters are named slots
(:class:`~planner.casadi_params.ParameterVector`), constraints are switched off by their
bounds.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import casadi as ca
import numpy as np

from planner.casadi_params import ParameterVector
from planner.problems import (
    FEASIBILITY_TOL,
    INF,
    FixedHorizonProblem,
    MergingCavProblem,
    OcpKind,
    OcpResult,
    SolverSettings,
    SolveStatus,
    analytic_merging_time,
    decided_infeasible,
    speed_change_needed,
)
from planner.vehicles import FloatArray, LongitudinalTrajectory, SafetyParams, VehicleLimits

_INFEASIBLE_STATUSES = ("Infeasible_Problem_Detected", "Restoration_Failed")

IPOPT_LOCK = threading.Lock()
"""Held around every IPOPT solve and the reading of its stats: MUMPS, IPOPT's linear
solver here, keeps global state (two solves at once in one process can crash it), and a
solver's ``stats()`` describe its last call, whoever made it. Threads of one process
solve one at a time; processes solve in parallel."""


def ipopt_options(settings: SolverSettings, quadratic: bool) -> dict[str, Any]:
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


def violation(g: FloatArray, lbg: FloatArray, ubg: FloatArray) -> float:
    below = np.where(np.isfinite(lbg), lbg - g, 0.0)
    above = np.where(np.isfinite(ubg), g - ubg, 0.0)
    return float(max(0.0, np.max(below, initial=0.0), np.max(above, initial=0.0)))


def classify(stats: dict[str, Any], worst_violation: float) -> SolveStatus:
    """IPOPT's verdict: INFEASIBLE only when IPOPT says so; a limit hit is FAILED."""
    status = str(stats.get("return_status", ""))
    if worst_violation <= FEASIBILITY_TOL and (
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


class MergingCavOcp:
    """C's OCP, eq. 13: free end time, terminal-speed tolerance, safety to U, t_f <= T."""

    kind = OcpKind.MERGING_CAV

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        n = settings.intervals
        u = ca.MX.sym("u", n)
        horizon = ca.MX.sym("H")
        p = ParameterVector(x0=1, v0=1, vd=1, xu0=1, vu=1, alpha_t=1, alpha_u=1)
        a_mat, b_mat = _condensed_matrices(n)
        h = horizon / n
        j = ca.DM(np.arange(n + 1))
        v = p["v0"] + h * ca.mtimes(ca.DM(a_mat), u)
        x = p["x0"] + p["v0"] * h * j + h * h * ca.mtimes(ca.DM(b_mat), u)
        x_u = p["xu0"] + p["vu"] * h * j
        gap = x_u - x - (safety.reaction_time_s * v + safety.standstill_gap_m)
        # the speed tolerance delta_v enters through the bounds on the last constraint
        g = ca.vertcat(v[1:], gap[1:], v[n] - p["vd"])
        cost = p["alpha_t"] * horizon + 0.5 * p["alpha_u"] * h * ca.sumsqr(u)
        nlp = {"x": ca.vertcat(u, horizon), "p": p.symbol, "f": cost, "g": g}
        self._solver = ca.nlpsol("merging_cav", "ipopt", nlp, ipopt_options(settings, False))
        self._params = p
        self._n = n

    def solve(self, problem: MergingCavProblem) -> OcpResult:
        n, lim, q = self._n, self.limits, problem
        if q.horizon_max_s < q.horizon_min_s:
            return OcpResult(self.kind, SolveStatus.INFEASIBLE, INF, None, 0.0, "t_f > T")
        params = self._params.pack(
            x0=q.x0_m,
            v0=q.v0_mps,
            vd=q.desired_speed_mps,
            xu0=q.obstacle_x_m,
            vu=q.obstacle_speed_mps,
            alpha_t=q.alpha_t,
            alpha_u=q.alpha_u,
        )
        guess_h, guess_u = _initial_guess(q)
        guess_h = min(max(guess_h, q.horizon_min_s), q.horizon_max_s)
        guess_u = float(np.clip(guess_u, lim.accel_min_mps2, lim.accel_max_mps2))
        tol = q.speed_tolerance_mps
        lbx = [lim.accel_min_mps2] * n + [q.horizon_min_s]
        ubx = [lim.accel_max_mps2] * n + [q.horizon_max_s]
        lbg = np.concatenate(([lim.speed_min_mps] * n, [0.0] * n, [-tol])).astype(float)
        ubg = np.concatenate(([lim.speed_max_mps] * n, [INF] * n, [tol])).astype(float)
        with IPOPT_LOCK:
            started = time.perf_counter()
            sol = self._solver(
                x0=[guess_u] * n + [guess_h], p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg
            )
            elapsed = time.perf_counter() - started
            stats = self._solver.stats()
        z = np.asarray(sol["x"]).ravel()
        status = classify(stats, violation(np.asarray(sol["g"]).ravel(), lbg, ubg))
        message, iterations = str(stats.get("return_status", "")), int(stats.get("iter_count", 0))
        if status is not SolveStatus.OPTIMAL:
            return OcpResult(self.kind, status, INF, None, elapsed, message, iterations)
        horizon = float(z[n])
        traj = LongitudinalTrajectory(q.start_s, horizon / n, q.x0_m, q.v0_mps, z[:n].copy())
        return OcpResult(self.kind, status, float(sol["f"]), traj, elapsed, message, iterations)


def _initial_guess(problem: MergingCavProblem) -> tuple[float, float]:
    """The analytic optimum without active state constraints (see analytic_merging_time)."""
    q = problem
    horizon = analytic_merging_time(
        q.v0_mps, q.desired_speed_mps, q.speed_tolerance_mps, q.alpha_t, q.alpha_u
    )
    if horizon <= 0:
        return 1.0, 0.0
    delta_v = speed_change_needed(q.v0_mps, q.desired_speed_mps, q.speed_tolerance_mps)
    return horizon, delta_v / horizon


class FixedHorizonOcp:
    """Eqs. 14, 15 and 19 (and lane keeping) as one parametrised convex QP."""

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        n = settings.intervals
        u = ca.MX.sym("u", n)
        p = ParameterVector(
            x0=1,
            v0=1,
            h=1,
            vd=1,
            w_u=1,
            w_r=1,
            w_v=1,
            merge_x=1,
            merge_gap=1,
            x_pred=n + 1,
            u_ref=n,
        )
        a_mat, b_mat = _condensed_matrices(n)
        j = ca.DM(np.arange(n + 1))
        h = p["h"]
        v = p["v0"] + h * ca.mtimes(ca.DM(a_mat), u)
        x = p["x0"] + p["v0"] * h * j + h * h * ca.mtimes(ca.DM(b_mat), u)
        d = safety.reaction_time_s * v + safety.standstill_gap_m
        g = ca.vertcat(
            v[1:],
            (p["x_pred"] - x - d)[1:],
            x[n] - p["merge_x"] - p["merge_gap"],
            p["merge_x"] - x[n] - d[n],
        )
        cost = (
            p["w_u"] * h * ca.sumsqr(u)
            + p["w_r"] * h * ca.sumsqr(u - p["u_ref"])
            + p["w_v"] * (v[n] - p["vd"]) ** 2
        )
        nlp = {"x": u, "p": p.symbol, "f": cost, "g": g}
        self._solver = ca.nlpsol("fixed_horizon", "ipopt", nlp, ipopt_options(settings, True))
        self._params = p
        self._n = n

    def _inputs(self, problem: FixedHorizonProblem) -> tuple[FloatArray, FloatArray]:
        """The predecessor's positions at the N + 1 nodes (zeros when there is none) and
        the reference's N controls (zeros when there is none)."""
        n = self._n
        x_pred = (
            np.asarray(problem.predecessor_x_m, dtype=float)
            if problem.predecessor_x_m is not None
            else np.zeros(n + 1)
        )
        u_ref = (
            np.asarray(problem.reference_accel_mps2, dtype=float)
            if problem.reference_accel_mps2 is not None
            else np.zeros(n)
        )
        if x_pred.shape != (n + 1,) or u_ref.shape != (n,):
            raise ValueError("predecessor positions need N+1 nodes, reference controls N values")
        return x_pred, u_ref

    def _pack(
        self, problem: FixedHorizonProblem, h: float, x_pred: FloatArray, u_ref: FloatArray
    ) -> Any:
        return self._params.pack(
            x0=problem.x0_m,
            v0=problem.v0_mps,
            h=h,
            vd=problem.desired_speed_mps,
            w_u=problem.weight_accel,
            w_r=problem.weight_tracking,
            w_v=problem.weight_speed,
            merge_x=problem.merge_x_m,
            merge_gap=problem.merge_gap_m,
            x_pred=x_pred,
            u_ref=u_ref,
        )

    def _bounds(
        self, problem: FixedHorizonProblem, lim: VehicleLimits, has_pred: bool
    ) -> tuple[FloatArray, FloatArray]:
        """The constraints' bounds: eq. 10's speeds, eq. 11a's safe distance to the
        predecessor, and the merge's 11c (FRONT) or 11b (REAR)."""
        n = self._n
        lbg = np.concatenate(
            (
                [lim.speed_min_mps] * n,
                [0.0 if has_pred else -INF] * n,
                [0.0 if problem.kind is OcpKind.FRONT else -INF],
                [0.0 if problem.kind is OcpKind.REAR else -INF],
            )
        ).astype(float)
        ubg = np.concatenate(([lim.speed_max_mps] * n, [INF] * (n + 2))).astype(float)
        return lbg, ubg

    def solve(self, problem: FixedHorizonProblem, exact_feasibility: bool = True) -> OcpResult:
        """Solve one QP. ``exact_feasibility`` runs the extreme-profile tests first: exact
        for every kind but FRONT, and far cheaper than IPOPT's verdict."""
        n, lim = self._n, problem.limits_for(self.limits)
        if problem.horizon_s <= 0:
            raise ValueError("a fixed-horizon OCP needs a positive horizon")
        has_pred = problem.predecessor_x_m is not None
        x_pred, u_ref = self._inputs(problem)
        h = problem.horizon_s / n
        params = self._pack(problem, h, x_pred, u_ref)
        lbg, ubg = self._bounds(problem, lim, has_pred)
        started = time.perf_counter()
        if (
            exact_feasibility
            and lim.speed_min_mps <= problem.v0_mps <= lim.speed_max_mps
            and decided_infeasible(
                problem, x_pred if has_pred else None, self.limits, self.safety, n
            )
        ):
            elapsed = time.perf_counter() - started
            message = "infeasible by the extreme-profile test"
            return OcpResult(problem.kind, SolveStatus.INFEASIBLE, INF, None, elapsed, message)
        guess = np.clip(u_ref, lim.accel_min_mps2, lim.accel_max_mps2)
        with IPOPT_LOCK:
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
        status = classify(stats, violation(np.asarray(sol["g"]).ravel(), lbg, ubg))
        iterations = int(stats.get("iter_count", 0))
        message = str(stats.get("return_status", ""))
        if status is not SolveStatus.OPTIMAL:
            return OcpResult(problem.kind, status, INF, None, elapsed, message, iterations)
        traj = LongitudinalTrajectory(
            problem.start_s, h, problem.x0_m, problem.v0_mps, np.asarray(sol["x"]).ravel()
        )
        return OcpResult(problem.kind, status, float(sol["f"]), traj, elapsed, message, iterations)
