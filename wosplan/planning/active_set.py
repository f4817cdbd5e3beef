"""An exact dual active-set solver for one joint's QP in the null space of its equalities.

Per joint the QP is ``min x'Hx`` subject to ``A_eq x = b`` and ``lo <= S x <= hi``. With ``x*`` the
equality-only optimum (the fast path's answer) and ``Z`` a basis of the null space of ``A_eq``
scaled so that ``Z'HZ = I``, every feasible ``x`` is ``x* + Z y`` and the cost is
``x*'Hx* + y'y`` (``Z'Hx* = 0`` by the optimality of ``x*``). What is left is a projection,

    min ||y||²  subject to  lo <= c + G y <= hi,   c = S x*,  G = S Z,

in ``p = N (L - 3) - 2`` unknowns (8 for the paper's N = 5, L = 5) whatever the number of samples.
:func:`dual_active_set` solves it by the dual method of Goldfarb and Idnani (1983): start at the
unconstrained optimum ``y = 0``, add the most violated constraint, take the step that keeps the
multipliers non-negative (dropping a constraint when one would turn negative), repeat. Every
step raises the dual objective, so it ends in finitely many steps, either at the exact optimum or
with a proof of infeasibility (a violated constraint that no step can satisfy). The planner uses it
after OSQP when OSQP does not settle a joint (:mod:`wosplan.planning.solvers`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg

__all__ = ["ActiveSetResult", "ReducedQP", "dual_active_set"]

ActiveSetStatus = Literal["solved", "infeasible", "max_iter"]


@dataclass(frozen=True)
class ReducedQP:
    """The null-space form of a QPStructure's per-joint QP (shared by all joints of a request).

    Z: (n, p) null-space basis of A_eq with Z'HZ = I. G: (rows, p) = S Z, row-normalised.
    norms: (rows,) the norms of S Z's rows that were divided out (0 for rows that ``y`` cannot move).
    """

    Z: np.ndarray
    G: np.ndarray
    norms: np.ndarray

    @classmethod
    def build(cls, A_eq: np.ndarray, H: np.ndarray, S) -> ReducedQP:
        """From the dense equality rows and cost of a structure, and its sample rows: a matrix, or a
        function ``Z -> S Z`` (so that large sample sets need no dense matrix)."""
        m = A_eq.shape[0]
        Q, _ = np.linalg.qr(A_eq.T, mode="complete")
        Z0 = Q[:, m:]
        if Z0.shape[1]:
            L = np.linalg.cholesky(Z0.T @ H @ Z0)
            Z = scipy.linalg.solve_triangular(L, Z0.T, lower=True).T  # Z0 L^-T
        else:
            Z = Z0
        G = S(Z) if callable(S) else S @ Z
        norms = np.linalg.norm(G, axis=1)
        tiny = norms <= 1e-12 * max(1.0, float(norms.max(initial=0.0)))
        norms[tiny] = 0.0
        scale = np.where(tiny, 1.0, norms)
        return cls(Z, G / scale[:, None], norms)

    def normalised(
        self, c: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """The rows ``lo <= c + S Z y <= hi`` divided by their norms, as ``lo_n <= c_n + G y <= hi_n``:
        ``(c_n, lo_n, hi_n, tol_n)``, with ``tol`` the violation accepted relative to
        ``1 + |bound|`` (``tol_n`` infinite on the rows no ``y`` can move, which are checked here).
        None when such a row breaks its bound: no ``y`` can mend it, the QP is infeasible."""
        slack = tol * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
        fixed = self.norms == 0.0
        if fixed.any() and (
            (c[fixed] > hi[fixed] + slack[fixed]).any() or (c[fixed] < lo[fixed] - slack[fixed]).any()
        ):
            return None
        safe = np.where(fixed, 1.0, self.norms)
        c_n, lo_n, hi_n, tol_n = c / safe, lo / safe, hi / safe, slack / safe
        tol_n[fixed] = np.inf  # already checked
        return c_n, lo_n, hi_n, tol_n


@dataclass
class ActiveSetResult:
    """Outcome of :func:`dual_active_set`: ``y`` (p,), the status, steps taken, active rows."""

    y: np.ndarray
    status: ActiveSetStatus
    steps: int
    active: tuple[int, ...]


def dual_active_set(
    rq: ReducedQP,
    c: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    tol: float = 1e-10,
    max_steps: int = 400,
) -> ActiveSetResult:
    """Solve ``min ||y||²`` s.t. ``lo <= c + G y <= hi`` (module docstring) exactly.

    c, lo, hi: (rows,) sample values of x* and their bounds (scaled units). tol: relative violation
    accepted, in units of ``1 + |bound|``. Returns status ``solved``, ``infeasible`` or ``max_iter``.
    """
    G = rq.G
    p = G.shape[1]
    y = np.zeros(p)
    rows = rq.normalised(c, lo, hi, tol)  # lo_n <= c_n + G y <= hi_n (|G row| = 1)
    if rows is None:
        return ActiveSetResult(y, "infeasible", 0, ())
    c_n, lo_n, hi_n, tol_n = rows
    act_rows: list[int] = []
    act_side: list[float] = []  # +1 upper bound held, -1 lower
    u = np.zeros(0)  # multipliers of the active constraints (>= 0)
    # the active normals N = J R: J (p, q) orthonormal, R (q, q) upper triangular; extended by one
    # Gram-Schmidt column when a constraint joins, refactorised when one leaves
    J = np.zeros((p, 0))
    R = np.zeros((0, 0))
    steps = 0
    while steps < max_steps:
        v = c_n + G @ y
        over = np.maximum(v - hi_n, lo_n - v) - tol_n
        r = int(np.argmax(over))
        if over[r] <= 0.0:
            return ActiveSetResult(y, "solved", steps, tuple(act_rows))
        side = 1.0 if v[r] > hi_n[r] else -1.0
        # constraint n'y >= b: upper row: -g y >= c - hi; lower row: g y >= lo - c
        n_p = -side * G[r]
        b_p = c_n[r] - hi_n[r] if side > 0 else lo_n[r] - c_n[r]
        u_p = 0.0
        while True:
            steps += 1
            if steps > max_steps:
                return ActiveSetResult(y, "max_iter", steps, tuple(act_rows))
            if act_rows:
                d = J.T @ n_p
                z = n_p - J @ d
                d2 = J.T @ z  # re-orthogonalise once ("twice is enough")
                z -= J @ d2
                d += d2
                r_dir = np.linalg.solve(R, d)  # R is triangular; q is small
            else:
                d = np.zeros(0)
                z = n_p.copy()
                r_dir = np.zeros(0)
            # partial (dual) step: the largest t keeping u - t r_dir >= 0
            t1, k = np.inf, -1
            pos = np.nonzero(r_dir > 1e-12)[0]
            if pos.size:
                ratios = u[pos] / r_dir[pos]
                i = int(np.argmin(ratios))
                t1, k = float(ratios[i]), int(pos[i])
            zz = float(z @ z)
            s_p = float(n_p @ y) - b_p  # < 0 while the constraint is violated
            t2 = -s_p / zz if zz > 1e-14 else np.inf
            t = min(t1, t2)
            if not np.isfinite(t):
                return ActiveSetResult(y, "infeasible", steps, tuple(act_rows))
            if np.isfinite(t2):
                y = y + t * z
            u = u - t * r_dir
            u_p += t
            if t2 <= t1:  # full step: the constraint joins the active set
                act_rows.append(r)
                act_side.append(side)
                u = np.concatenate((u, (u_p,)))
                norm = float(np.sqrt(zz))
                q = R.shape[0]
                R_new = np.zeros((q + 1, q + 1))
                R_new[:q, :q] = R
                R_new[:q, q] = d
                R_new[q, q] = norm
                R = R_new
                J = np.column_stack((J, z / norm))
                break
            # partial step: constraint k leaves the active set, then try again
            del act_rows[k]
            del act_side[k]
            u = np.delete(u, k)
            if act_rows:
                J, R = np.linalg.qr((-np.asarray(act_side)[None, :]) * G[act_rows].T)
            else:
                J, R = np.zeros((p, 0)), np.zeros((0, 0))
    return ActiveSetResult(y, "max_iter", steps, tuple(act_rows))
