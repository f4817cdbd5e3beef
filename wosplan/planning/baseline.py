"""The paper's planner, implemented literally: a baseline for ``wosplan bench qp``, not for production.

Section III-C of the paper, per joint and per request:

* basis ``b_L(t) = [1, t, ..., t^L]`` with ``t`` in seconds from the request's start (absolute-time
  monomials, eq. 3), so segment ``i`` is ``q_i(t) = b_L(t) p_i`` on ``[T_{i-1}, T_i]``;
* cost ``sum_i p_i^T Q_i p_i`` with ``Q_i = sum_{t in tau_i} b'''(t) b'''(t)^T`` over the control-rate
  samples of the segment (eqs. 6-7);
* equalities (8): initial q, qd, qdd; q(T_i) = d_i; q, qd, qdd continuous at each junction; terminal
  qd = qdd = 0, i.e. ``4N + 2`` rows (the paper's "N + 5" undercounts);
* inequalities (9): ``|qd| <= v_max``, ``|qdd| <= a_max`` at the control-rate samples;
* one fresh OSQP problem per joint per request (set up, factorised and solved every time), with
  OSQP's default settings.

It exists to measure what the paper's method costs next to :class:`~wosplan.planning.Planner` on
the same inputs. It has no equilibration, no fast path, no infeasibility policy and no cache; use
:class:`~wosplan.planning.Planner` for anything real.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
import scipy.sparse as sp

from wosplan.errors import SolverError, ValidationError
from wosplan.planning.limits import JointLimits

__all__ = ["BaselineSolution", "PaperBaselinePlanner"]


@dataclass
class BaselineSolution:
    """One request's result.

    coeffs: absolute-time monomial coefficients, shape (N, L+1, dof) [rad / s^m].
    breaks: segment boundaries ``T_0 = 0, T_1, ..., T_N`` [s from the request's start].
    statuses: OSQP's status string per joint. iterations: OSQP iterations per joint.
    """

    coeffs: np.ndarray
    breaks: np.ndarray
    statuses: tuple[str, ...]
    iterations: tuple[int, ...]

    def position(self, t: np.ndarray) -> np.ndarray:
        """Joint positions at times ``t`` [s from the request's start], shape (len(t), dof) [rad]."""
        t = np.asarray(t, dtype=float).reshape(-1)
        N, C, _ = self.coeffs.shape
        k = np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0, N - 1)
        powers = t[:, None] ** np.arange(C)[None, :]
        return np.einsum("tc,tcd->td", powers, self.coeffs[k])

    def waypoint_positions(self) -> np.ndarray:
        """q(T_i) of each segment's own polynomial at its end, shape (N, dof) [rad]."""
        C = self.coeffs.shape[1]
        powers = self.breaks[1:, None] ** np.arange(C)[None, :]
        return np.einsum("nc,ncd->nd", powers, self.coeffs)

    def waypoint_error(self, waypoints: np.ndarray) -> float:
        """max |q(T_i) - d_i| over joints and waypoints [rad]."""
        return float(np.abs(self.waypoint_positions() - waypoints).max())

    @property
    def solved(self) -> bool:
        """Whether OSQP reported ``solved`` for every joint."""
        return all(s == "solved" for s in self.statuses)


def _basis(L: int, order: int, t: np.ndarray) -> np.ndarray:
    """Rows ``d^order/dt^order [1, t, ..., t^L]`` at each t, shape (len(t), L+1)."""
    t = np.asarray(t, dtype=float).reshape(-1, 1)
    m = np.arange(L + 1)
    fac = np.array([factorial(k) / factorial(k - order) if k >= order else 0.0 for k in m])
    return fac * t ** np.maximum(m - order, 0)


class PaperBaselinePlanner:
    """The paper's per-joint QP with absolute-time monomials and a fresh OSQP problem per joint.

    limits: joint limits (velocity and acceleration are used, eq. 9). degree: L >= 4.
    control_hz: sample rate of the cost (eq. 7) and the inequalities [Hz].
    """

    def __init__(self, limits: JointLimits, degree: int = 5, control_hz: float = 100.0) -> None:
        if int(degree) != degree or degree < 4:
            raise ValidationError(f"degree must be an integer >= 4, got {degree!r}", field="degree")
        if not control_hz > 0:
            raise ValidationError(f"control_hz must be > 0, got {control_hz!r}", field="control_hz")
        self.limits = limits
        self.degree = int(degree)
        self.control_hz = float(control_hz)

    def build(self, durations: np.ndarray) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray, int]:
        """(P upper triangle, A = [A_eq; A_v; A_a], the sample times, m_eq) for these durations."""
        D = np.asarray(durations, dtype=float).reshape(-1)
        N, L = D.size, self.degree
        C = L + 1
        n = N * C
        breaks = np.concatenate(([0.0], np.cumsum(D)))
        J = int(np.floor(breaks[-1] * self.control_hz + 1e-9))
        t = np.arange(1, J + 1) / self.control_hz
        seg = np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, N - 1)
        # cost (7): sampled squared jerk
        B3 = _basis(L, 3, t)
        P = np.zeros((n, n))
        for k in range(N):
            Bk = B3[seg == k]
            P[k * C : (k + 1) * C, k * C : (k + 1) * C] = 2.0 * Bk.T @ Bk
        # equalities (8): 4N + 2 rows
        m_eq = 4 * N + 2
        A_eq = np.zeros((m_eq, n))
        row = 0
        for r in range(3):
            A_eq[row, 0:C] = _basis(L, r, np.array([0.0]))[0]
            row += 1
        for k in range(N):
            A_eq[row, k * C : (k + 1) * C] = _basis(L, 0, breaks[k + 1 : k + 2])[0]
            row += 1
        for k in range(N - 1):
            for r in range(3):
                b = _basis(L, r, breaks[k + 1 : k + 2])[0]
                A_eq[row, k * C : (k + 1) * C] = b
                A_eq[row, (k + 1) * C : (k + 2) * C] = -b
                row += 1
        for r in (1, 2):
            A_eq[row, (N - 1) * C : N * C] = _basis(L, r, breaks[-1:])[0]
            row += 1
        # inequalities (9) at the samples
        A_in = np.zeros((2 * J, n))
        for r, block in ((1, slice(0, J)), (2, slice(J, 2 * J))):
            vals = _basis(L, r, t)
            rows = np.arange(J)[:, None] + block.start
            A_in[rows, seg[:, None] * C + np.arange(C)[None, :]] = vals
        A = sp.csc_matrix(np.vstack([A_eq, A_in]))
        return sp.triu(sp.csc_matrix(P), format="csc"), A, t, m_eq

    def plan(self, initial: np.ndarray, waypoints: np.ndarray, durations: np.ndarray) -> BaselineSolution:
        """Solve every joint's QP, each with its own freshly set-up OSQP problem.

        initial: (3, dof) q [rad], qd [rad/s], qdd [rad/s²] at t = 0. waypoints: (N, dof) [rad].
        durations: (N,) [s]. Raises :class:`SolverError` if OSQP raises or returns no iterate.
        """
        import osqp

        init = np.asarray(initial, dtype=float)
        W = np.asarray(waypoints, dtype=float)
        D = np.asarray(durations, dtype=float).reshape(-1)
        N, dof = W.shape
        C = self.degree + 1
        P, A, t, m_eq = self.build(D)
        J = t.size
        coeffs = np.zeros((N, C, dof))
        statuses, iters = [], []
        for j in range(dof):
            b = np.zeros(m_eq)
            b[0:3] = init[:3, j]
            b[3 : 3 + N] = W[:, j]
            bound = np.concatenate((np.full(J, self.limits.v_max[j]), np.full(J, self.limits.a_max[j])))
            prob = osqp.OSQP()
            try:
                prob.setup(
                    P=P,
                    q=np.zeros(P.shape[0]),
                    A=A,
                    l=np.concatenate((b, -bound)),
                    u=np.concatenate((b, bound)),
                    verbose=False,
                )
                res = prob.solve(raise_error=False)
            except Exception as exc:  # osqp raises its own ValueError/OSQPException types
                raise SolverError(f"baseline OSQP failed on joint {j}: {exc}") from exc
            if res.x is None or not np.all(np.isfinite(res.x)):
                raise SolverError(f"baseline OSQP returned no iterate on joint {j} ({res.info.status})")
            coeffs[:, :, j] = res.x.reshape(N, C)
            statuses.append(str(res.info.status))
            iters.append(int(res.info.iter))
        breaks = np.concatenate(([0.0], np.cumsum(D)))
        return BaselineSolution(coeffs, breaks, tuple(statuses), tuple(iters))
