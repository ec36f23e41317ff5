"""Fast solvers of the longitudinal OCPs: the same discretised problems as :mod:`planner.ocp`.

Same interfaces (:class:`~planner.ocp.MergingCavSolver`, :class:`~planner.ocp.FixedHorizonSolver`),
same grids, same condensed double integrator, same exact pre-checks, same
:class:`~planner.ocp.OcpResult`; only the numerical method differs:

* **Fixed-horizon QPs** (eqs. 14, 15, lane keeping, eq. 19): the Hessian is
  2h(w_u + w_r) I + 2 w_v h^2 1 1', so the unconstrained optimum (the Hamiltonian
  solution: constant u plus the tracked reference) is closed form in O(N). When it satisfies
  every constraint it is the optimum; otherwise the dual active-set method of
  :mod:`planner.qp` starts from it and adds the violated constraints.
* **C's free-end-time OCP** (eq. 13): the analytic optimum t_f* (constant u, only the speed
  band active) when it satisfies the bounds and the safety to U; otherwise a 1-D search
  over the horizon H (a grid, then Brent's method) with the fixed-H QP inside, whose value
  is continuous and piecewise smooth in H.

>>> from planner.scenario import load_scenario
>>> p = load_scenario().planner_params()
>>> ocp = FastMergingCavOcp(p.limits, p.safety, p.settings)
>>> round(ocp.solve(0, 30, 23, 30, 0.5, 80, 22, 0.6, 0.4, 0.1, 4.0).trajectory.end_s, 2)
3.75
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from planner.ocp import (
    INF,
    PRECHECK_TOL,
    FixedHorizonProblem,
    OcpKind,
    OcpResult,
    SolverSettings,
    SolveStatus,
    _condensed_matrices,
    _speed_change_needed,
    analytic_merging_time,
)
from planner.qp import (
    hessian_root,
    solve_dual_active_set,
    unconstrained_minimiser,
)
from planner.vehicles import FloatArray, LongitudinalTrajectory, SafetyParams, VehicleLimits

# Violation (m, m/s, m/s^2) a closed-form candidate may show and still be accepted: below
# IPOPT's constr_viol_tol, so both paths call the same points feasible.
ACCEPT_TOL = 1e-9
# Grid points of C's horizon search before Brent's method refines the best bracket.
HORIZON_GRID = 9
HORIZON_XTOL_S = 1e-8
HORIZON_MAX_EVALUATIONS = 60


class _Grid:
    """The condensed double integrator on N intervals, with the rows every QP shares."""

    def __init__(self, n: int) -> None:
        a, b = _condensed_matrices(n)
        self.n = n
        self.a1, self.b1 = a[1:], b[1:]  # nodes 1..N
        self.b_end = b[n]
        self.nodes = np.arange(1, n + 1, dtype=float)
        self.eye = np.eye(n)

    def box_and_speed(
        self, h: float, v0: float, lim: VehicleLimits
    ) -> tuple[list[FloatArray], list[FloatArray]]:
        ha = h * self.a1
        rows = [self.eye, -self.eye, ha, -ha]
        n = self.n
        bounds = [
            np.full(n, lim.accel_min_mps2),
            np.full(n, -lim.accel_max_mps2),
            np.full(n, lim.speed_min_mps - v0),
            np.full(n, v0 - lim.speed_max_mps),
        ]
        return rows, bounds

    def gap_rows(
        self, h: float, x0: float, v0: float, ahead_x: FloatArray, safety: SafetyParams
    ) -> tuple[FloatArray, FloatArray]:
        """ahead_x_j - x_j - d(v_j) >= 0 at nodes 1..N as rows u >= bounds."""
        phi, delta = safety.reaction_time_s, safety.standstill_gap_m
        row = -(h * h * self.b1 + phi * h * self.a1)
        bound = x0 + v0 * h * self.nodes + phi * v0 + delta - ahead_x
        return row, bound


def _normalised(rows: list[FloatArray], bounds: list[FloatArray]) -> tuple[FloatArray, FloatArray]:
    c = np.vstack(rows)
    b = np.concatenate(bounds)
    norms = np.sqrt(np.einsum("ij,ij->i", c, c))
    return c / norms[:, None], b / norms


def _nodes(h: float, x0: float, v0: float, u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """x and v at the N + 1 nodes, as LongitudinalTrajectory.nodes computes them."""
    v = v0 + h * np.concatenate(([0.0], np.cumsum(u)))
    x = x0 + np.concatenate(([0.0], np.cumsum(h * v[:-1] + 0.5 * h * h * u)))
    return x, v


def _trapezoid(x0: float, h: float, v: FloatArray) -> FloatArray:
    """Node positions of a piecewise-constant-acceleration profile from its node speeds."""
    x: FloatArray = x0 + np.concatenate(([0.0], np.cumsum(0.5 * h * (v[:-1] + v[1:]))))
    return x


class FastFixedHorizonOcp:
    """Eqs. 14, 15, 19 and lane keeping: closed form, else the dual active-set QP."""

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        self._n = settings.intervals
        self._grid = _Grid(self._n)

    def solve(self, problem: FixedHorizonProblem, exact_feasibility: bool = True) -> OcpResult:
        """Solve one QP; the same contract as :meth:`planner.ocp.FixedHorizonOcp.solve`."""
        n, lim = self._n, self.limits
        if problem.horizon_s <= 0:
            raise ValueError("a fixed-horizon OCP needs a positive horizon")
        x_pred = (
            None
            if problem.predecessor_x_m is None
            else np.asarray(problem.predecessor_x_m, dtype=float)
        )
        u_ref = (
            np.zeros(n)
            if problem.reference_accel_mps2 is None
            else np.asarray(problem.reference_accel_mps2, dtype=float)
        )
        if (x_pred is not None and x_pred.shape != (n + 1,)) or u_ref.shape != (n,):
            raise ValueError("predecessor positions need N+1 nodes, reference controls N values")
        started = time.perf_counter()
        h = problem.horizon_s / n
        w_u, w_r, w_v = problem.weight_accel, problem.weight_tracking, problem.weight_speed
        alpha, beta = 2.0 * h * (w_u + w_r), 2.0 * w_v * h * h
        linear = -2.0 * w_r * h * u_ref + 2.0 * w_v * h * (
            problem.v0_mps - problem.desired_speed_mps
        )
        u = unconstrained_minimiser(alpha, beta, linear)
        iterations, message = 0, "closed form"
        # A feasible unconstrained optimum needs no feasibility test; the exact pre-checks
        # only ever prove infeasibility, so they run when it is not.
        if not self._holds(problem, u, h, x_pred):
            if (
                exact_feasibility
                and lim.speed_min_mps <= problem.v0_mps <= lim.speed_max_mps
                and self._decided_infeasible(problem, h, x_pred)
            ):
                return OcpResult(
                    problem.kind,
                    SolveStatus.INFEASIBLE,
                    INF,
                    None,
                    time.perf_counter() - started,
                    "infeasible by the extreme-profile test",
                )
            rows, bounds = self._constraints(problem, h, x_pred)
            solution = solve_dual_active_set(hessian_root(alpha, beta, n), u, rows, bounds)
            iterations = solution.iterations
            if solution.u is None:
                elapsed = time.perf_counter() - started
                return OcpResult(
                    problem.kind, solution.status, INF, None, elapsed, "active set", iterations
                )
            u, message = solution.u, "active set"
        _, v = _nodes(h, problem.x0_m, problem.v0_mps, u)
        cost = (
            w_u * h * float(u @ u)
            + w_r * h * float((u - u_ref) @ (u - u_ref))
            + w_v * (float(v[-1]) - problem.desired_speed_mps) ** 2
        )
        traj = LongitudinalTrajectory(problem.start_s, h, problem.x0_m, problem.v0_mps, u)
        elapsed = time.perf_counter() - started
        return OcpResult(
            problem.kind, SolveStatus.OPTIMAL, cost, traj, elapsed, message, iterations
        )

    def _holds(
        self, problem: FixedHorizonProblem, u: FloatArray, h: float, x_pred: FloatArray | None
    ) -> bool:
        """Every constraint of the QP at u, on the nodes, in physical units."""
        lim, tol = self.limits, ACCEPT_TOL
        if u.min() < lim.accel_min_mps2 - tol or u.max() > lim.accel_max_mps2 + tol:
            return False
        x, v = _nodes(h, problem.x0_m, problem.v0_mps, u)
        if v[1:].min() < lim.speed_min_mps - tol or v[1:].max() > lim.speed_max_mps + tol:
            return False
        d = self.safety.distance_m(v)
        if x_pred is not None and np.min((x_pred - x - d)[1:]) < -tol:
            return False
        if problem.kind is OcpKind.FRONT:
            return bool(x[-1] - problem.merge_x_m - problem.merge_gap_m >= -tol)
        if problem.kind is OcpKind.REAR:
            return bool(problem.merge_x_m - x[-1] - d[-1] >= -tol)
        return True

    def _decided_infeasible(
        self, problem: FixedHorizonProblem, h: float, x_pred: FloatArray | None
    ) -> bool:
        """:func:`planner.ocp.decided_infeasible` with the extreme profiles in closed form:
        braking at u_min until v_min (full throttle at u_max until v_max) on the nodes."""
        lim, d = self.limits, self.safety.distance_m
        steps = h * np.arange(self._n + 1)
        v0 = problem.v0_mps
        v_brake = np.maximum(v0 + lim.accel_min_mps2 * steps, min(lim.speed_min_mps, v0))
        x_brake = _trapezoid(problem.x0_m, h, v_brake)
        if x_pred is not None and np.min((x_pred - x_brake - d(v_brake))[1:]) < -PRECHECK_TOL:
            return True
        if problem.kind is OcpKind.REAR:
            return bool(problem.merge_x_m - x_brake[-1] - d(v_brake[-1]) < -PRECHECK_TOL)
        if problem.kind is OcpKind.FRONT:
            v_full = np.minimum(v0 + lim.accel_max_mps2 * steps, max(lim.speed_max_mps, v0))
            x_full = _trapezoid(problem.x0_m, h, v_full)
            return bool(x_full[-1] - problem.merge_x_m - problem.merge_gap_m < -PRECHECK_TOL)
        return False

    def _constraints(
        self, problem: FixedHorizonProblem, h: float, x_pred: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        grid, safety = self._grid, self.safety
        x0, v0, n = problem.x0_m, problem.v0_mps, self._n
        rows, bounds = grid.box_and_speed(h, v0, self.limits)
        if x_pred is not None:
            row, bound = grid.gap_rows(h, x0, v0, x_pred[1:], safety)
            rows.append(row)
            bounds.append(bound)
        if problem.kind is OcpKind.FRONT:
            rows.append(h * h * grid.b_end[None, :])
            bounds.append(np.array([problem.merge_x_m + problem.merge_gap_m - x0 - v0 * h * n]))
        elif problem.kind is OcpKind.REAR:
            row, bound = grid.gap_rows(
                h, x0, v0, np.full(n, problem.merge_x_m), safety
            )  # the merge constraint 11d is the gap row of the last node
            rows.append(row[-1:])
            bounds.append(bound[-1:])
        return _normalised(rows, bounds)


class FastMergingCavOcp:
    """C's OCP, eq. 13: the analytic optimum, else a 1-D search over the horizon."""

    kind = OcpKind.MERGING_CAV

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        self._n = settings.intervals
        self._grid = _Grid(self._n)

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
        """The same contract as :meth:`planner.ocp.MergingCavOcp.solve`."""
        if horizon_max_s < horizon_min_s:
            return OcpResult(self.kind, SolveStatus.INFEASIBLE, INF, None, 0.0, "t_f > T")
        started = time.perf_counter()
        delta_v = _speed_change_needed(v0_mps, desired_speed_mps, speed_tolerance_mps)
        tau = analytic_merging_time(
            v0_mps, desired_speed_mps, speed_tolerance_mps, alpha_t, alpha_u
        )
        horizon0 = min(max(tau, horizon_min_s), horizon_max_s)

        def value(horizon: float) -> tuple[float, FloatArray | None]:
            return self._fixed_horizon(
                horizon,
                x0_m,
                v0_mps,
                desired_speed_mps,
                speed_tolerance_mps,
                obstacle_x_m,
                obstacle_speed_mps,
                alpha_t,
                alpha_u,
            )

        accel = delta_v / horizon0
        u = np.full(self._n, accel)
        if self._holds(horizon0, u, x0_m, v0_mps, obstacle_x_m, obstacle_speed_mps):
            horizon, message, evaluations = horizon0, "closed form", 0
            cost = alpha_t * horizon0 + 0.5 * alpha_u * horizon0 * accel * accel
        else:
            horizon, cost, found, evaluations = _search_horizon(
                value, horizon_min_s, horizon_max_s, horizon0
            )
            elapsed = time.perf_counter() - started
            if found is None:
                return OcpResult(
                    self.kind,
                    SolveStatus.INFEASIBLE,
                    INF,
                    None,
                    elapsed,
                    "no feasible horizon",
                    evaluations,
                )
            u, message = found, "horizon search"
        traj = LongitudinalTrajectory(start_s, horizon / self._n, x0_m, v0_mps, u)
        elapsed = time.perf_counter() - started
        return OcpResult(self.kind, SolveStatus.OPTIMAL, cost, traj, elapsed, message, evaluations)

    def _holds(
        self,
        horizon: float,
        u: FloatArray,
        x0: float,
        v0: float,
        obstacle_x: float,
        obstacle_v: float,
    ) -> bool:
        lim, tol = self.limits, ACCEPT_TOL
        if u.min() < lim.accel_min_mps2 - tol or u.max() > lim.accel_max_mps2 + tol:
            return False
        h = horizon / self._n
        x, v = _nodes(h, x0, v0, u)
        if v[1:].min() < lim.speed_min_mps - tol or v[1:].max() > lim.speed_max_mps + tol:
            return False
        ahead = obstacle_x + obstacle_v * h * np.arange(self._n + 1)
        return bool(np.min((ahead - x - self.safety.distance_m(v))[1:]) >= -tol)

    def _fixed_horizon(
        self,
        horizon: float,
        x0: float,
        v0: float,
        vd: float,
        tol: float,
        obstacle_x: float,
        obstacle_v: float,
        alpha_t: float,
        alpha_u: float,
    ) -> tuple[float, FloatArray | None]:
        """J(H) = alpha_t H + min_u alpha_u/2 h |u|^2 at a fixed horizon (inf: infeasible)."""
        n, grid = self._n, self._grid
        h = horizon / n
        rows, bounds = grid.box_and_speed(h, v0, self.limits)
        ahead = obstacle_x + obstacle_v * h * grid.nodes
        row, bound = grid.gap_rows(h, x0, v0, ahead, self.safety)
        rows += [row, h * np.ones((1, n)), -h * np.ones((1, n))]
        bounds += [bound, np.array([vd - tol - v0]), np.array([v0 - vd - tol])]
        c, b = _normalised(rows, bounds)
        alpha = alpha_u * h
        solution = solve_dual_active_set(hessian_root(alpha, 0.0, n), np.zeros(n), c, b)
        if solution.u is None:
            return INF, None
        u = solution.u
        return alpha_t * horizon + 0.5 * alpha * float(u @ u), u


def _search_horizon(
    value: Callable[[float], tuple[float, FloatArray | None]],
    low: float,
    high: float,
    guess: float,
) -> tuple[float, float, FloatArray | None, int]:
    """min_H value(H) on [low, high]: a grid, then Brent's method on the best bracket."""
    seen: dict[float, tuple[float, FloatArray | None]] = {}

    def cost(horizon: float) -> float:
        if horizon not in seen:
            seen[horizon] = value(horizon)
        return seen[horizon][0]

    points = sorted({*np.linspace(low, high, HORIZON_GRID).tolist(), guess})
    costs = [cost(p) for p in points]
    best = int(np.argmin(costs))
    if math.isfinite(costs[best]) and high - low > HORIZON_XTOL_S:
        left = points[max(best - 1, 0)]
        right = points[min(best + 1, len(points) - 1)]
        _brent(cost, left, right)
    horizon = min(seen, key=lambda k: (seen[k][0], k))
    best_cost, u = seen[horizon]
    return horizon, best_cost, u, len(seen)


def _brent(f: Callable[[float], float], a: float, b: float) -> None:
    """Brent's bounded minimisation (golden section with parabolic steps) of f on [a, b];
    every evaluation is remembered by f, the caller picks the best."""
    golden = 0.5 * (3.0 - math.sqrt(5.0))
    sqrt_eps = math.sqrt(2.2e-16)
    x = w = v = a + golden * (b - a)
    fx = fw = fv = f(x)
    d = e = 0.0
    for _ in range(HORIZON_MAX_EVALUATIONS):
        middle = 0.5 * (a + b)
        tol1 = sqrt_eps * abs(x) + HORIZON_XTOL_S / 3.0
        tol2 = 2.0 * tol1
        if abs(x - middle) <= tol2 - 0.5 * (b - a):
            return
        parabolic = False
        if abs(e) > tol1 and math.isfinite(fx) and math.isfinite(fw) and math.isfinite(fv):
            r = (x - w) * (fx - fv)
            q = (x - v) * (fx - fw)
            p = (x - v) * q - (x - w) * r
            q = 2.0 * (q - r)
            if q > 0:
                p = -p
            q = abs(q)
            r, e = e, d
            if abs(p) < abs(0.5 * q * r) and q * (a - x) < p < q * (b - x):
                d = p / q
                trial = x + d
                if trial - a < tol2 or b - trial < tol2:
                    d = tol1 if x < middle else -tol1
                parabolic = True
        if not parabolic:
            e = (b - x) if x < middle else (a - x)
            d = golden * e
        trial = x + (d if abs(d) >= tol1 else math.copysign(tol1, d))
        ft = f(trial)
        if ft <= fx:
            if trial < x:
                b = x
            else:
                a = x
            v, fv, w, fw, x, fx = w, fw, x, fx, trial, ft
        else:
            if trial < x:
                a = trial
            else:
                b = trial
            if ft <= fw or w == x:
                v, fv, w, fw = w, fw, trial, ft
            elif ft <= fv or v in (x, w):
                v, fv = trial, ft
