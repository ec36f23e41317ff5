"""A dense dual active-set QP solver (Goldfarb-Idnani) for the small condensed QPs.

    min 1/2 u' G u + a' u   s.t.   C u >= b

with G = alpha I + beta 1 1' (alpha > 0, beta >= 0), the only Hessians the longitudinal
OCPs have: w_u int u^2 + w_r int (u - u_ref)^2 gives alpha, the terminal-speed term
w_v (v(t_f) - v_d)^2 with v(t_f) = v0 + h 1'u gives beta. G^-1 is then closed form
(Sherman-Morrison), and so is the unconstrained minimiser -G^-1 a.

The dual method starts from that minimiser and adds the most violated constraint at each
step, dropping active constraints whose multipliers would turn negative, so every iterate
is optimal for the constraints active so far. A constraint that cannot be satisfied by any
primal step or freed multiplier proves the QP infeasible: an exact certificate, returned
as a status, never an exception. At N = 20 variables one solve costs a few numpy calls per
active constraint, far below a generic solver call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.ocp import SolveStatus
from planner.vehicles import FloatArray

# Violation (in the units of the row-normalised constraints) below which a constraint holds.
PRIMAL_TOL = 1e-9
# |projection of S c_p off the active normals| below this fraction of |S c_p|: the constraint
# is linearly dependent on the active ones.
DEPENDENCE_TOL = 1e-9
# Violation of any constraint at the final point above which the solve counts as failed.
CHECK_TOL = 1e-7


@dataclass(frozen=True)
class QpSolution:
    status: SolveStatus
    u: FloatArray | None
    iterations: int
    """Active-set changes (0: the unconstrained minimiser was feasible)."""
    active: tuple[int, ...] = ()


def hessian_root(alpha: float, beta: float, n: int) -> FloatArray:
    """S = S' with S S = G^-1 for G = alpha I + beta 1 1': S = (I - kappa 1 1') / sqrt(alpha).

    G^-1 = (I - gamma 1 1') / alpha with gamma = beta / (alpha + n beta), and
    (I - kappa 1 1')^2 = I - gamma 1 1' for kappa = (1 - sqrt(1 - n gamma)) / n.
    """
    if not alpha > 0:
        raise ValueError("the QP needs a positive-definite Hessian (w_u + w_r > 0)")
    gamma = beta / (alpha + n * beta)
    kappa = (1.0 - math.sqrt(1.0 - n * gamma)) / n
    root = np.full((n, n), -kappa / math.sqrt(alpha))
    root[np.diag_indices(n)] += 1.0 / math.sqrt(alpha)
    return root


def unconstrained_minimiser(alpha: float, beta: float, linear: FloatArray) -> FloatArray:
    """-G^-1 a for G = alpha I + beta 1 1', in O(n)."""
    n = linear.shape[0]
    total = float(np.sum(linear))
    result: FloatArray = -(linear - beta * total / (alpha + n * beta)) / alpha
    return result


def solve_dual_active_set(
    root: FloatArray,
    start: FloatArray,
    rows: FloatArray,
    bounds: FloatArray,
    max_iterations: int = 400,
) -> QpSolution:
    """Goldfarb-Idnani on min 1/2 u'Gu + a'u s.t. rows u >= bounds, from start = -G^-1 a.

    ``root`` is S with S S = G^-1 (:func:`hessian_root`). In the variables y = S^-1 u the
    Hessian is the identity, and the active constraints' normals S c_i are kept as a QR
    factorisation (q <= N columns of N rows): extended by Gram-Schmidt (twice) when a
    constraint is added, recomputed when one is dropped. No normal equations, so
    near-dependent active sets are detected, not squared into noise.
    ``rows`` must be normalised (unit 2-norm) so that PRIMAL_TOL is one tolerance for all.
    """
    u = start.copy()
    normals = rows @ root  # row i: (S c_i)'
    active: list[int] = []
    multipliers: list[float] = []
    basis = np.zeros((start.shape[0], 0))  # Q: orthonormal basis of the active normals
    upper = np.zeros((0, 0))  # R: active normals = Q R
    iterations = 0
    while True:
        slack = rows @ u - bounds
        if active:
            slack[active] = 0.0
        p = int(np.argmin(slack))
        if slack[p] >= -PRIMAL_TOL:
            if float(np.min(rows @ u - bounds)) < -CHECK_TOL:
                return QpSolution(SolveStatus.FAILED, None, iterations)
            return QpSolution(SolveStatus.OPTIMAL, u, iterations, tuple(active))
        n_p = normals[p]
        norm_p = float(np.linalg.norm(n_p))
        lam_p = 0.0
        while True:
            iterations += 1
            if iterations > max_iterations:
                return QpSolution(SolveStatus.FAILED, None, iterations)
            if active:
                # Gram-Schmidt against the basis, twice (once more restores orthogonality)
                coords = basis.T @ n_p
                w = n_p - basis @ coords
                again = basis.T @ w
                w = w - basis @ again
                coords = coords + again
                r = np.linalg.solve(upper, coords)
            else:
                coords, w, r = np.zeros(0), n_p, np.zeros(0)
            # dual step: the first active multiplier driven to zero
            t_dual, drop = math.inf, -1
            for j, rj in enumerate(r):
                if rj > 0:
                    ratio = multipliers[j] / rj
                    if ratio < t_dual:
                        t_dual, drop = ratio, j
            s_p = float(rows[p] @ u - bounds[p])
            w_norm = float(np.linalg.norm(w))
            dependent = w_norm <= DEPENDENCE_TOL * norm_p
            t_primal = math.inf if dependent else -s_p / (w_norm * w_norm)
            step = min(t_dual, t_primal)
            if not math.isfinite(step):
                return QpSolution(SolveStatus.INFEASIBLE, None, iterations)
            if not dependent:
                u = u + step * (root @ w)
            for j in range(len(multipliers)):
                multipliers[j] -= step * float(r[j])
            lam_p += step
            if step == t_primal:
                active.append(p)
                multipliers.append(lam_p)
                q = len(active)
                grown = np.zeros((q, q))
                grown[: q - 1, : q - 1] = upper
                grown[: q - 1, q - 1] = coords
                grown[q - 1, q - 1] = w_norm
                upper = grown
                basis = np.column_stack((basis, w / w_norm))
                break
            del active[drop]
            del multipliers[drop]
            if active:
                basis, upper = np.linalg.qr(normals[active].T)
            else:
                basis, upper = np.zeros((start.shape[0], 0)), np.zeros((0, 0))
