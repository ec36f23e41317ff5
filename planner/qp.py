"""A dense dual active-set QP solver (Goldfarb-Idnani) for the small condensed QPs, compiled.

    min 1/2 u' G u + a' u   s.t.   C u >= b

with G = alpha I + beta 1 1' (alpha > 0, beta >= 0), the only Hessians the longitudinal
OCPs have: w_u int u^2 + w_r int (u - u_ref)^2 gives alpha, the terminal-speed term
w_v (v(t_f) - v_d)^2 with v(t_f) = v0 + h 1'u gives beta. G^-1 and its square root
S = (I - kappa 1 1') / sqrt(alpha) are closed form (Sherman-Morrison), and so is the
unconstrained minimiser -G^-1 a.

The dual method starts from that minimiser and adds the most violated constraint at each
step, dropping active constraints whose multipliers would turn negative, so every iterate
is optimal for the constraints active so far. A constraint that no primal step or freed
multiplier can satisfy proves the QP infeasible: an exact certificate, returned as a status,
never an exception. In the variables y = S^-1 u the Hessian is the identity; the active
normals S c_i are kept as a QR factorisation, extended by Gram-Schmidt (twice) when a
constraint is added and rebuilt when one is dropped. No normal equations, so parallel
constraints (a speed bound and the terminal speed band on the last node) are detected as
dependent instead of being squared into noise.

The kernels are compiled with numba (explicit loops, no BLAS): at N = 20 a whole QP, rows
included, costs microseconds, where a generic solver call costs tens of microseconds of call
overhead alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from planner.problems import SolveStatus
from planner.vehicles import FloatArray

# Violation (in the units of the row-normalised constraints) below which a constraint holds.
PRIMAL_TOL = 1e-9
# |projection of S c_p off the active normals| below this fraction of |S c_p|: the constraint
# is linearly dependent on the active ones.
DEPENDENCE_TOL = 1e-9
# Violation of any constraint at the final point above which the solve counts as failed.
CHECK_TOL = 1e-7
MAX_ITERATIONS = 400

# kernel status codes
OPTIMAL, INFEASIBLE, FAILED = 0, 1, 2
_STATUS = {
    OPTIMAL: SolveStatus.OPTIMAL,
    INFEASIBLE: SolveStatus.INFEASIBLE,
    FAILED: SolveStatus.FAILED,
}


@dataclass(frozen=True)
class QpSolution:
    status: SolveStatus
    u: FloatArray | None
    iterations: int
    """Active-set changes (0: the unconstrained minimiser was feasible)."""
    active: tuple[int, ...] = ()


def root_kappa(alpha: float, beta: float, n: int) -> float:
    """kappa with ((I - kappa 1 1') / sqrt(alpha))^2 = G^-1 = (I - gamma 1 1') / alpha,
    gamma = beta / (alpha + n beta): kappa = (1 - sqrt(1 - n gamma)) / n."""
    if not alpha > 0:
        raise ValueError("the QP needs a positive-definite Hessian (w_u + w_r > 0)")
    gamma = beta / (alpha + n * beta)
    return (1.0 - math.sqrt(1.0 - n * gamma)) / n


def solve_dual_active_set(
    alpha: float,
    beta: float,
    start: FloatArray,
    rows: FloatArray,
    bounds: FloatArray,
    max_iterations: int = MAX_ITERATIONS,
) -> QpSolution:
    """Goldfarb-Idnani on min 1/2 u'Gu + a'u s.t. rows u >= bounds, from start = -G^-1 a,
    G = alpha I + beta 1 1'. ``rows`` are normalised here (unit 2-norm)."""
    kappa = root_kappa(alpha, beta, start.shape[0])
    c = np.ascontiguousarray(rows, dtype=float)
    norms = np.sqrt(np.einsum("ij,ij->i", c, c))
    code, u, iterations, active = dual_active_set(
        alpha,
        kappa,
        np.array(start, dtype=float),
        c / norms[:, None],
        np.asarray(bounds, dtype=float) / norms,
        max_iterations,
    )
    solution = u if code == OPTIMAL else None
    return QpSolution(_STATUS[code], solution, iterations, tuple(int(i) for i in active))


@njit(cache=True)
def _dot(a: FloatArray, b: FloatArray) -> float:
    total = 0.0
    for k in range(a.shape[0]):
        total += a[k] * b[k]
    return total


@njit(cache=True)
def _normal(rows: FloatArray, i: int, alpha: float, kappa: float, out: FloatArray) -> None:
    """out = S c_i with S = (I - kappa 1 1') / sqrt(alpha)."""
    n = rows.shape[1]
    total = 0.0
    for k in range(n):
        total += rows[i, k]
    scale = 1.0 / math.sqrt(alpha)
    for k in range(n):
        out[k] = (rows[i, k] - kappa * total) * scale


@njit(cache=True)
def _most_violated(rows, bounds, u, is_active):  # compiled
    """The inactive constraint violated most (beyond PRIMAL_TOL), or -1."""
    p = -1
    worst = -PRIMAL_TOL
    for i in range(rows.shape[0]):
        if not is_active[i]:
            s = _dot(rows[i], u) - bounds[i]
            if s < worst:
                worst, p = s, i
    return p


@njit(cache=True)
def _project(n_p, basis, upper, q, w, coords, r):  # compiled
    """w = n_p off the span of the q active normals (Gram-Schmidt, twice), coords its
    components along them, r = R^-1 coords (the multipliers' rates of change)."""
    n = n_p.shape[0]
    for k in range(n):
        w[k] = n_p[k]
    for k in range(q):
        coords[k] = 0.0
    for _ in range(2):
        for j in range(q):
            c = 0.0
            for k in range(n):
                c += basis[k, j] * w[k]
            coords[j] += c
            for k in range(n):
                w[k] -= c * basis[k, j]
    for j in range(q - 1, -1, -1):  # R r = coords
        s = coords[j]
        for k in range(j + 1, q):
            s -= upper[j, k] * r[k]
        r[j] = s / upper[j, j]


@njit(cache=True)
def _dual_step(multipliers, r, q):  # compiled
    """The largest step before an active multiplier turns negative, and which one."""
    t_dual, drop = math.inf, -1
    for j in range(q):
        if r[j] > 0.0:
            ratio = multipliers[j] / r[j]
            if ratio < t_dual:
                t_dual, drop = ratio, j
    return t_dual, drop


@njit(cache=True)
def _add_active(basis, upper, coords, w, w_norm, q):  # compiled
    """Extend Q R by the new normal's component w (its coordinates on Q in coords)."""
    for j in range(q):
        upper[j, q] = coords[j]
        upper[q, j] = 0.0
    upper[q, q] = w_norm
    for k in range(w.shape[0]):
        basis[k, q] = w[k] / w_norm


@njit(cache=True)
def _rebuild(rows, active, q, alpha, kappa, basis, upper, scratch):  # compiled
    """Q R of the q remaining active normals, from scratch (Gram-Schmidt, twice)."""
    n = basis.shape[0]
    for j in range(q):
        _normal(rows, active[j], alpha, kappa, scratch)
        for i in range(n):
            upper[i, j] = 0.0
        for _ in range(2):
            for i in range(j):
                c = 0.0
                for k in range(n):
                    c += basis[k, i] * scratch[k]
                upper[i, j] += c
                for k in range(n):
                    scratch[k] -= c * basis[k, i]
        norm = math.sqrt(_dot(scratch, scratch))
        upper[j, j] = norm
        for k in range(n):
            basis[k, j] = scratch[k] / norm


@njit(cache=True)
def dual_active_set(  # compiled
    alpha, kappa, u, rows, bounds, max_iterations
):
    m, n = rows.shape
    basis = np.zeros((n, n))  # Q, columns 0..q-1
    upper = np.zeros((n, n))  # R
    active = np.zeros(n, dtype=np.int64)
    multipliers = np.zeros(n)
    is_active = np.zeros(m, dtype=np.bool_)
    n_p, w, coords, r, scratch = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    q = 0
    iterations = 0
    scale = 1.0 / math.sqrt(alpha)
    while True:
        p = _most_violated(rows, bounds, u, is_active)
        if p < 0:
            for i in range(m):
                if _dot(rows[i], u) - bounds[i] < -CHECK_TOL:
                    return FAILED, u, iterations, active[:0].copy()
            return OPTIMAL, u, iterations, active[:q].copy()
        _normal(rows, p, alpha, kappa, n_p)
        norm_p = math.sqrt(_dot(n_p, n_p))
        lam_p = 0.0
        while True:
            iterations += 1
            if iterations > max_iterations:
                return FAILED, u, iterations, active[:0].copy()
            _project(n_p, basis, upper, q, w, coords, r)
            t_dual, drop = _dual_step(multipliers, r, q)
            s_p = _dot(rows[p], u) - bounds[p]
            w_norm = math.sqrt(_dot(w, w))
            dependent = w_norm <= DEPENDENCE_TOL * norm_p
            t_primal = math.inf if dependent else -s_p / (w_norm * w_norm)
            step = min(t_dual, t_primal)
            if not step < math.inf:
                return INFEASIBLE, u, iterations, active[:0].copy()
            if not dependent:
                total = 0.0
                for k in range(n):
                    total += w[k]
                for k in range(n):
                    u[k] += step * (w[k] - kappa * total) * scale
            for j in range(q):
                multipliers[j] -= step * r[j]
            lam_p += step
            if step == t_primal:
                _add_active(basis, upper, coords, w, w_norm, q)
                active[q] = p
                multipliers[q] = lam_p
                is_active[p] = True
                q += 1
                break
            is_active[active[drop]] = False
            for j in range(drop, q - 1):
                active[j] = active[j + 1]
                multipliers[j] = multipliers[j + 1]
            q -= 1
            _rebuild(rows, active, q, alpha, kappa, basis, upper, scratch)
