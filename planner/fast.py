"""Fast solvers of the longitudinal OCPs: the same discretised problems as :mod:`planner.ipopt`.

Same interfaces (:class:`~planner.problems.MergingCavSolver`,
:class:`~planner.problems.FixedHorizonSolver`),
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

>>> from sim.scenario import load_scenario
>>> p = load_scenario().planner_params()
>>> ocp = FastMergingCavOcp(p.limits, p.safety, p.settings)
>>> problem = MergingCavProblem(0, 30, 23, 30, 0.5, 80, 22, 0.6, 0.4, 0.1, 4.0)
>>> round(ocp.solve(problem).trajectory.end_s, 2)
3.75
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
from numba import njit

from planner.problems import (
    INF,
    PRECHECK_TOL,
    FixedHorizonProblem,
    MergingCavProblem,
    OcpKind,
    OcpResult,
    SolverSettings,
    SolveStatus,
    analytic_merging_time,
    speed_change_needed,
)
from planner.qp import FAILED, INFEASIBLE, MAX_ITERATIONS, OPTIMAL, dual_active_set
from planner.vehicles import (
    FloatArray,
    LongitudinalTrajectory,
    SafetyParams,
    VehicleLimits,
    node_states,
)

# Violation (m, m/s, m/s^2) a closed-form candidate may show and still be accepted: below
# IPOPT's constr_viol_tol, so both paths call the same points feasible.
ACCEPT_TOL = 1e-9
# Grid points of C's horizon search before Brent's method refines the best bracket.
HORIZON_GRID = 9
HORIZON_XTOL_S = 1e-8
HORIZON_MAX_EVALUATIONS = 60


_STATUS = {
    OPTIMAL: SolveStatus.OPTIMAL,
    INFEASIBLE: SolveStatus.INFEASIBLE,
    FAILED: SolveStatus.FAILED,
}
_KIND_CODE = {OcpKind.FRONT: 1, OcpKind.REAR: 2}  # every other kind: no merge constraint
CLOSED_FORM, ACTIVE_SET, PRECHECK = 0, 1, 2
_MESSAGE = {
    CLOSED_FORM: "closed form",
    ACTIVE_SET: "active set",
    PRECHECK: "infeasible by the extreme-profile test",
}


def _constants(limits: VehicleLimits, safety: SafetyParams) -> FloatArray:
    """(u_min, u_max, v_min, v_max, phi, delta): packed once, one kernel argument."""
    return np.array(
        (
            limits.accel_min_mps2,
            limits.accel_max_mps2,
            limits.speed_min_mps,
            limits.speed_max_mps,
            safety.reaction_time_s,
            safety.standstill_gap_m,
        ),
        dtype=float,
    )


class FastFixedHorizonOcp:
    """Eqs. 14, 15, 19 and lane keeping: closed form, else the dual active-set QP."""

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        self._n = settings.intervals
        self._no_pred = np.zeros(self._n + 1)
        self._no_ref = np.zeros(self._n)
        self._constants = _constants(limits, safety)

    def solve(self, problem: FixedHorizonProblem, exact_feasibility: bool = True) -> OcpResult:
        """Solve one QP; the same contract as :meth:`planner.ocp.FixedHorizonOcp.solve`.

        The unconstrained optimum is accepted when it satisfies every constraint; the exact
        pre-checks (which can only prove infeasibility) run when it does not, then the
        active-set method."""
        n, lim = self._n, self.limits
        if problem.horizon_s <= 0:
            raise ValueError("a fixed-horizon OCP needs a positive horizon")
        has_pred = problem.predecessor_x_m is not None
        x_pred = (
            np.ascontiguousarray(problem.predecessor_x_m, dtype=float)
            if has_pred
            else self._no_pred
        )
        u_ref = (
            self._no_ref
            if problem.reference_accel_mps2 is None
            else np.ascontiguousarray(problem.reference_accel_mps2, dtype=float)
        )
        if x_pred.shape != (n + 1,) or u_ref.shape != (n,):
            raise ValueError("predecessor positions need N+1 nodes, reference controls N values")
        if not problem.weight_accel + problem.weight_tracking > 0:
            raise ValueError("the QP needs a positive-definite Hessian (w_u + w_r > 0)")
        started = time.perf_counter()
        scalars = np.array(
            (
                problem.horizon_s / n,
                problem.x0_m,
                problem.v0_mps,
                problem.desired_speed_mps,
                problem.weight_accel,
                problem.weight_tracking,
                problem.weight_speed,
                problem.merge_x_m,
                problem.merge_gap_m,
            ),
            dtype=float,
        )
        constants = self._constants
        if problem.speed_max_mps is not None or problem.speed_min_mps is not None:
            lim = problem.limits_for(lim)  # the vehicle's own floor and top speed
            constants = constants.copy()
            constants[2], constants[3] = lim.speed_min_mps, lim.speed_max_mps
        precheck = exact_feasibility and lim.speed_min_mps <= problem.v0_mps <= lim.speed_max_mps
        code, how, u, cost, iterations = _fixed_horizon_kernel(
            scalars,
            constants,
            u_ref,
            has_pred,
            x_pred,
            _KIND_CODE.get(problem.kind, 0),
            bool(precheck),
        )
        message = _MESSAGE[how]
        if code != OPTIMAL:
            elapsed = time.perf_counter() - started
            return OcpResult(problem.kind, _STATUS[code], INF, None, elapsed, message, iterations)
        traj = LongitudinalTrajectory(
            problem.start_s, problem.horizon_s / n, problem.x0_m, problem.v0_mps, u
        )
        elapsed = time.perf_counter() - started
        return OcpResult(
            problem.kind, SolveStatus.OPTIMAL, cost, traj, elapsed, message, iterations
        )


@njit(cache=True)
def _fixed_holds(  # compiled
    u, h, x0, v0, has_pred, x_pred, kind, merge_x, merge_gap, umin, umax, vmin, vmax, phi, delta
):
    """Every constraint of the QP at u, on the nodes, in physical units."""
    n = u.shape[0]
    for j in range(n):
        if u[j] < umin - ACCEPT_TOL or u[j] > umax + ACCEPT_TOL:
            return False
    x, v = np.empty(n + 1), np.empty(n + 1)
    node_states(h, x0, v0, u, x, v)
    for j in range(1, n + 1):
        if v[j] < vmin - ACCEPT_TOL or v[j] > vmax + ACCEPT_TOL:
            return False
        if has_pred and x_pred[j] - x[j] - (phi * v[j] + delta) < -ACCEPT_TOL:
            return False
    if kind == 1:
        return x[n] - merge_x - merge_gap >= -ACCEPT_TOL
    if kind == 2:
        return merge_x - x[n] - (phi * v[n] + delta) >= -ACCEPT_TOL
    return True


@njit(cache=True)
def _fixed_infeasible(  # compiled
    n, h, x0, v0, has_pred, x_pred, kind, merge_x, merge_gap, umin, umax, vmin, vmax, phi, delta
):
    """planner.problems.decided_infeasible with the extreme profiles in closed form: braking at
    u_min until v_min (full throttle at u_max until v_max) on the nodes."""
    floor, ceiling = min(vmin, v0), max(vmax, v0)
    position = x0
    speed = v0
    for j in range(1, n + 1):
        nxt = max(v0 + umin * (h * j), floor)
        position += 0.5 * h * (speed + nxt)
        speed = nxt
        if has_pred and x_pred[j] - position - (phi * speed + delta) < -PRECHECK_TOL:
            return True
    if kind == 2:
        return merge_x - position - (phi * speed + delta) < -PRECHECK_TOL
    if kind == 1:
        position, speed = x0, v0
        for j in range(1, n + 1):
            nxt = min(v0 + umax * (h * j), ceiling)
            position += 0.5 * h * (speed + nxt)
            speed = nxt
        return position - merge_x - merge_gap < -PRECHECK_TOL
    return False


@njit(cache=True)
def _box_and_speed_rows(rows, bounds, h, v0, umin, umax, vmin, vmax):  # compiled
    """Rows 0..4N-1: u >= u_min, -u >= -u_max, v_j >= v_min, -v_j >= -v_max (j = 1..N)."""
    n = rows.shape[1]
    for i in range(n):
        rows[i, i] = 1.0
        bounds[i] = umin
        rows[n + i, i] = -1.0
        bounds[n + i] = -umax
    for j in range(1, n + 1):
        for m in range(j):
            rows[2 * n + j - 1, m] = h
            rows[3 * n + j - 1, m] = -h
        bounds[2 * n + j - 1] = vmin - v0
        bounds[3 * n + j - 1] = v0 - vmax


@njit(cache=True)
def _gap_row(rows, bounds, i, j, h, x0, v0, ahead, phi, delta):  # compiled
    """ahead - x_j - d(v_j) >= 0 as row i: -(h^2 B_j + phi h A_j) u >= x0 + v0 h j + ..."""
    for m in range(j):
        rows[i, m] = -(h * h * (j - m - 0.5) + phi * h)
    bounds[i] = x0 + v0 * h * j + phi * v0 + delta - ahead


@njit(cache=True)
def _normalise(rows, bounds):  # compiled
    for i in range(rows.shape[0]):
        norm = 0.0
        for k in range(rows.shape[1]):
            norm += rows[i, k] * rows[i, k]
        norm = math.sqrt(norm)
        for k in range(rows.shape[1]):
            rows[i, k] /= norm
        bounds[i] /= norm


@njit(cache=True)
def _fixed_rows(h, x0, v0, has_pred, x_pred, kind, merge_x, merge_gap, constants, n):  # compiled
    """Every constraint of the fixed-horizon QP as rows u >= bounds, normalised."""
    umin, umax, vmin, vmax, phi, delta = constants
    m = 4 * n + (n if has_pred else 0) + (1 if kind != 0 else 0)
    rows = np.zeros((m, n))
    bounds = np.zeros(m)
    _box_and_speed_rows(rows, bounds, h, v0, umin, umax, vmin, vmax)
    i = 4 * n
    if has_pred:
        for j in range(1, n + 1):
            _gap_row(rows, bounds, i, j, h, x0, v0, x_pred[j], phi, delta)
            i += 1
    if kind == 1:
        for k in range(n):
            rows[i, k] = h * h * (n - k - 0.5)
        bounds[i] = merge_x + merge_gap - x0 - v0 * h * n
    elif kind == 2:
        _gap_row(rows, bounds, i, n, h, x0, v0, merge_x, phi, delta)
    _normalise(rows, bounds)
    return rows, bounds


@njit(cache=True)
def _fixed_horizon_kernel(  # compiled
    scalars, constants, u_ref, has_pred, x_pred, kind, precheck
):
    """One fixed-horizon QP: (status, how, u, cost, iterations). Few arguments: numba's
    dispatch costs per argument."""
    h, x0, v0, vd, w_u, w_r, w_v, merge_x, merge_gap = scalars
    umin, umax, vmin, vmax, phi, delta = constants
    n = u_ref.shape[0]
    alpha, beta = 2.0 * h * (w_u + w_r), 2.0 * w_v * h * h
    linear = np.empty(n)
    total = 0.0
    for j in range(n):
        linear[j] = -2.0 * w_r * h * u_ref[j] + 2.0 * w_v * h * (v0 - vd)
        total += linear[j]
    u = np.empty(n)
    for j in range(n):
        u[j] = -(linear[j] - beta * total / (alpha + n * beta)) / alpha
    how = CLOSED_FORM
    iterations = 0
    if not _fixed_holds(
        u, h, x0, v0, has_pred, x_pred, kind, merge_x, merge_gap, umin, umax, vmin, vmax, phi, delta
    ):
        if precheck and _fixed_infeasible(
            n,
            h,
            x0,
            v0,
            has_pred,
            x_pred,
            kind,
            merge_x,
            merge_gap,
            umin,
            umax,
            vmin,
            vmax,
            phi,
            delta,
        ):
            return INFEASIBLE, PRECHECK, u, math.inf, 0
        rows, bounds = _fixed_rows(
            h, x0, v0, has_pred, x_pred, kind, merge_x, merge_gap, constants, n
        )
        gamma = beta / (alpha + n * beta)
        kappa = (1.0 - math.sqrt(1.0 - n * gamma)) / n
        code, u, iterations, _ = dual_active_set(alpha, kappa, u, rows, bounds, MAX_ITERATIONS)
        how = ACTIVE_SET
        if code != OPTIMAL:
            return code, how, u, math.inf, iterations
    speed_sum, energy, tracking = 0.0, 0.0, 0.0
    for j in range(n):
        speed_sum += u[j]
        energy += u[j] * u[j]
        tracking += (u[j] - u_ref[j]) * (u[j] - u_ref[j])
    v_end = v0 + h * speed_sum
    cost = w_u * h * energy + w_r * h * tracking + w_v * (v_end - vd) ** 2
    return OPTIMAL, how, u, cost, iterations


@njit(cache=True)
def _cav_fixed_horizon_kernel(  # compiled
    n,
    horizon,
    x0,
    v0,
    vd,
    tol,
    obstacle_x,
    obstacle_v,
    alpha_t,
    alpha_u,
    umin,
    umax,
    vmin,
    vmax,
    phi,
    delta,
    max_iterations,
):
    """J(H) = alpha_t H + min_u alpha_u/2 h |u|^2 at a fixed horizon: (ok, cost, u)."""
    h = horizon / n
    m = 5 * n + 2
    rows = np.zeros((m, n))
    bounds = np.zeros(m)
    _box_and_speed_rows(rows, bounds, h, v0, umin, umax, vmin, vmax)
    for j in range(1, n + 1):
        _gap_row(
            rows, bounds, 4 * n + j - 1, j, h, x0, v0, obstacle_x + obstacle_v * h * j, phi, delta
        )
    for k in range(n):
        rows[5 * n, k] = h
        rows[5 * n + 1, k] = -h
    bounds[5 * n] = vd - tol - v0
    bounds[5 * n + 1] = v0 - vd - tol
    _normalise(rows, bounds)
    alpha = alpha_u * h
    code, u, _, _ = dual_active_set(alpha, 0.0, np.zeros(n), rows, bounds, max_iterations)
    if code != OPTIMAL:
        return False, math.inf, u
    energy = 0.0
    for k in range(n):
        energy += u[k] * u[k]
    return True, alpha_t * horizon + 0.5 * alpha * energy, u


class FastMergingCavOcp:
    """C's OCP, eq. 13: the analytic optimum, else a 1-D search over the horizon."""

    kind = OcpKind.MERGING_CAV

    def __init__(
        self, limits: VehicleLimits, safety: SafetyParams, settings: SolverSettings
    ) -> None:
        self.limits, self.safety, self.settings = limits, safety, settings
        self._n = settings.intervals
        self._constants = _constants(limits, safety)

    def solve(self, problem: MergingCavProblem) -> OcpResult:
        """The same contract as :meth:`planner.ipopt.MergingCavOcp.solve`."""
        q = problem
        if q.horizon_max_s < q.horizon_min_s:
            return OcpResult(self.kind, SolveStatus.INFEASIBLE, INF, None, 0.0, "t_f > T")
        started = time.perf_counter()
        delta_v = speed_change_needed(q.v0_mps, q.desired_speed_mps, q.speed_tolerance_mps)
        tau = analytic_merging_time(
            q.v0_mps, q.desired_speed_mps, q.speed_tolerance_mps, q.alpha_t, q.alpha_u
        )
        horizon0 = min(max(tau, q.horizon_min_s), q.horizon_max_s)
        accel = delta_v / horizon0
        u = np.full(self._n, accel)
        if self._holds(horizon0, u, q.x0_m, q.v0_mps, q.obstacle_x_m, q.obstacle_speed_mps):
            horizon, message, evaluations = horizon0, "closed form", 0
            cost = q.alpha_t * horizon0 + 0.5 * q.alpha_u * horizon0 * accel * accel
        else:
            horizon, cost, found, evaluations = _search_horizon(
                lambda h: self._value(q, h), q.horizon_min_s, q.horizon_max_s, horizon0
            )
            if found is None:
                return OcpResult(
                    self.kind,
                    SolveStatus.INFEASIBLE,
                    INF,
                    None,
                    time.perf_counter() - started,
                    "no feasible horizon",
                    evaluations,
                )
            u, message = found, "horizon search"
        traj = LongitudinalTrajectory(q.start_s, horizon / self._n, q.x0_m, q.v0_mps, u)
        elapsed = time.perf_counter() - started
        return OcpResult(self.kind, SolveStatus.OPTIMAL, cost, traj, elapsed, message, evaluations)

    def _value(self, q: MergingCavProblem, horizon: float) -> tuple[float, FloatArray | None]:
        """J(H) and its controls at a fixed horizon H (inf, None when infeasible)."""
        lim, safety = self.limits, self.safety
        ok, cost, u = _cav_fixed_horizon_kernel(
            self._n,
            horizon,
            float(q.x0_m),
            float(q.v0_mps),
            float(q.desired_speed_mps),
            float(q.speed_tolerance_mps),
            float(q.obstacle_x_m),
            float(q.obstacle_speed_mps),
            float(q.alpha_t),
            float(q.alpha_u),
            lim.accel_min_mps2,
            lim.accel_max_mps2,
            lim.speed_min_mps,
            lim.speed_max_mps,
            safety.reaction_time_s,
            safety.standstill_gap_m,
            MAX_ITERATIONS,
        )
        return (cost, u) if ok else (INF, None)

    def _holds(
        self,
        horizon: float,
        u: FloatArray,
        x0: float,
        v0: float,
        obstacle_x: float,
        obstacle_v: float,
    ) -> bool:
        """Every constraint of eq. 13 at (H, u) on the nodes (the speed band holds by
        construction of the analytic control)."""
        return bool(
            _cav_holds(
                float(horizon),
                u,
                float(x0),
                float(v0),
                float(obstacle_x),
                float(obstacle_v),
                self._constants,
            )
        )


@njit(cache=True)
def _cav_holds(horizon, u, x0, v0, obstacle_x, obstacle_v, constants):  # compiled
    umin, umax, vmin, vmax, phi, delta = constants
    n = u.shape[0]
    for j in range(n):
        if u[j] < umin - ACCEPT_TOL or u[j] > umax + ACCEPT_TOL:
            return False
    h = horizon / n
    x, v = np.empty(n + 1), np.empty(n + 1)
    node_states(h, x0, v0, u, x, v)
    for j in range(1, n + 1):
        if v[j] < vmin - ACCEPT_TOL or v[j] > vmax + ACCEPT_TOL:
            return False
        if obstacle_x + obstacle_v * h * j - x[j] - (phi * v[j] + delta) < -ACCEPT_TOL:
            return False
    return True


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
