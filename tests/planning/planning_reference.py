"""An independent reference for the planner tests, built from the paper's math, not from QPStructure.

Basis: per segment k, monomials in the *unnormalised* local time ``tau = t - T_k`` in seconds,
``q_k(tau) = sum_m a[k, m] tau^m`` (different from the planner's normalised ``s``). The jerk cost is
the exact integral computed by Gauss-Legendre quadrature (exact for polynomials of this degree),
or the paper's sampled sum (eq. 7) at the control-rate ticks. Equalities are the 4N + 2 rows of
the paper's list (written out here row by row), inequalities are |qd|, |qdd| (and optionally |q|,
|jerk|) at the ticks ``t_j = j / f_c``, j >= 1, and (``between_ticks``, as the planner does by
default) |qd|, |qdd| between the ticks: the Bernstein coefficients of each piece between ticks and
segment breaks, from the monomial expansion in the piece's own time (the planner collocates).

Solvers: the equality-only optimum by a direct KKT solve (numpy ``lstsq``), the inequality QP by
scipy's SLSQP.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from math import factorial

import numpy as np
from scipy.optimize import minimize


def basis_row(L: int, order: int, tau: float) -> np.ndarray:
    """d^order/dtau^order of [1, tau, ..., tau^L] at tau [s]."""
    row = np.zeros(L + 1)
    for m in range(order, L + 1):
        row[m] = factorial(m) / factorial(m - order) * tau ** (m - order)
    return row


@dataclass
class RefProblem:
    """One joint's QP in the reference basis: x = [a[0, 0..L], a[1, 0..L], ...]."""

    D: np.ndarray
    L: int
    fc: float
    H: np.ndarray
    A_eq: np.ndarray
    b_eq: np.ndarray
    G: np.ndarray  # inequality rows, G x <= h
    h: np.ndarray
    ticks: np.ndarray

    @property
    def n_coef(self) -> int:
        return self.L + 1

    def coeffs(self, x: np.ndarray) -> np.ndarray:
        return x.reshape(self.D.size, self.n_coef)

    def evaluate(self, x: np.ndarray, t: np.ndarray, order: int = 0) -> np.ndarray:
        """Derivative ``order`` of the reference trajectory at times t [s from start]."""
        a = self.coeffs(x)
        breaks = np.concatenate(([0.0], np.cumsum(self.D)))
        out = np.empty(len(t))
        for i, ti in enumerate(t):
            k = int(np.clip(np.searchsorted(breaks, ti, side="right") - 1, 0, self.D.size - 1))
            out[i] = basis_row(self.L, order, ti - breaks[k]) @ a[k]
        return out

    def cost(self, x: np.ndarray) -> float:
        return float(x @ self.H @ x)


def tick_times(total: float, fc: float) -> np.ndarray:
    """Control-rate ticks j / fc for j = 1 .. floor(total * fc) [s]."""
    J = int(np.floor(total * fc + 1e-9))
    return np.arange(1, J + 1) / fc


def build_reference(
    D: np.ndarray,
    q0: float,
    v0: float,
    a0: float,
    d: np.ndarray,
    *,
    L: int = 5,
    fc: float = 100.0,
    v_max: float | None = None,
    a_max: float | None = None,
    q_lim: tuple[float, float] | None = None,
    j_max: float | None = None,
    cost: str = "exact",
    between_ticks: bool = True,
) -> RefProblem:
    """The reference QP of one joint (see the module docstring)."""
    D = np.asarray(D, dtype=float)
    d = np.asarray(d, dtype=float)
    N, C = D.size, L + 1
    n = N * C
    breaks = np.concatenate(([0.0], np.cumsum(D)))
    ticks = tick_times(float(breaks[-1]), fc)
    # cost
    H = np.zeros((n, n))
    if cost == "exact":
        xg, wg = np.polynomial.legendre.leggauss(L + 2)
        for k in range(N):
            taus = 0.5 * D[k] * (xg + 1.0)
            w = 0.5 * D[k] * wg
            for tau, wi in zip(taus, w, strict=True):
                r = basis_row(L, 3, tau)
                H[k * C : (k + 1) * C, k * C : (k + 1) * C] += wi * np.outer(r, r)
    else:
        for t in ticks:
            k = int(np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, N - 1))
            r = basis_row(L, 3, t - breaks[k])
            H[k * C : (k + 1) * C, k * C : (k + 1) * C] += np.outer(r, r)
    # equalities: written as the paper lists them
    rows, rhs = [], []

    def row(k: int, order: int, tau: float) -> np.ndarray:
        r = np.zeros(n)
        r[k * C : (k + 1) * C] = basis_row(L, order, tau)
        return r

    for order, val in ((0, q0), (1, v0), (2, a0)):  # initial state
        rows.append(row(0, order, 0.0))
        rhs.append(val)
    for k in range(N):  # pass through d_k at T_k
        rows.append(row(k, 0, D[k]))
        rhs.append(d[k])
    for k in range(N - 1):  # junctions: continuity of q, qd, qdd
        for order in range(3):
            rows.append(row(k, order, D[k]) - row(k + 1, order, 0.0))
            rhs.append(0.0)
    for order in (1, 2):  # terminal rest
        rows.append(row(N - 1, order, D[-1]))
        rhs.append(0.0)
    A_eq, b_eq = np.array(rows), np.array(rhs)
    # inequalities at the ticks
    G, h = [], []
    for t in ticks:
        k = int(np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, N - 1))
        tau = t - breaks[k]
        for order, bound in ((1, v_max), (2, a_max), (3, j_max)):
            if bound is not None:
                r = row(k, order, tau)
                G += [r, -r]
                h += [bound, bound]
        if q_lim is not None:
            r = row(k, 0, tau)
            G += [r, -r]
            h += [q_lim[1], -q_lim[0]]
    if between_ticks:
        for r, k, ta, tb, bound in _pieces(breaks, ticks, L, ((1, v_max), (2, a_max))):
            for b_row in _bernstein_rows(L, r, ta - breaks[k], tb - ta, skip_start=_on_grid(ta, fc)):
                full = np.zeros(n)
                full[k * C : (k + 1) * C] = b_row
                G += [full, -full]
                h += [bound, bound]
    G_arr = np.array(G) if G else np.zeros((0, n))
    return RefProblem(D, L, fc, H, A_eq, b_eq, G_arr, np.array(h), ticks)


def _on_grid(t: float, fc: float) -> bool:
    return t == 0.0 or abs(t * fc - round(t * fc)) < 1e-6


def _pieces(breaks: np.ndarray, ticks: np.ndarray, L: int, bounds):
    """(order, segment, t_a, t_b, bound) for each piece between consecutive knots (0, ticks, breaks)."""
    knots = sorted(set(np.round(np.concatenate(([0.0], ticks, breaks)), 12)))
    for ta, tb in itertools.pairwise(knots):
        k = int(np.clip(np.searchsorted(breaks, 0.5 * (ta + tb), side="right") - 1, 0, breaks.size - 2))
        for r, bound in bounds:
            if bound is not None and L - r >= 1:
                yield r, k, ta, tb, bound


def _bernstein_rows(L: int, r: int, tau_a: float, h: float, skip_start: bool) -> list[np.ndarray]:
    """Rows (over a segment's monomial coefficients) of the degree-(L - 1) Bernstein coefficients
    of the r-th derivative on [tau_a, tau_a + h] (degree L - r, elevated for r > 1, as the planner
    does): the interior ones, and the first unless ``skip_start``."""
    from math import comb

    n = L - 1
    # e[j] (rows): coefficient of u^j of g(tau_a + h u), g = d^r q / dtau^r = sum_m f_m tau^(m - r)
    e = np.zeros((n + 1, L + 1))  # rows j > L - r stay zero
    for m in range(r, L + 1):
        f = factorial(m) / factorial(m - r)
        p = m - r
        for j in range(p + 1):
            e[j, m] += f * comb(p, j) * tau_a ** (p - j) * h**j
    rows = []
    for i in range(0 if not skip_start else 1, n):
        rows.append(sum(comb(i, j) / comb(n, j) * e[j] for j in range(i + 1)))
    return rows


def solve_equality_only(p: RefProblem) -> np.ndarray:
    """min x'Hx s.t. A_eq x = b_eq by the KKT system (columns scaled for conditioning)."""
    n, m = p.H.shape[0], p.A_eq.shape[0]
    K = np.zeros((n + m, n + m))
    K[:n, :n] = 2.0 * p.H
    K[:n, n:] = p.A_eq.T
    K[n:, :n] = p.A_eq
    rhs = np.concatenate((np.zeros(n), p.b_eq))
    sol = np.linalg.solve(K, rhs)
    return sol[:n]


def solve_slsqp(p: RefProblem) -> np.ndarray:
    """The inequality-constrained QP by SLSQP in the null space of the equalities.

    With a diagonal rescaling ``y = x * D_k^m`` (conditioning only), the equalities are eliminated
    (``y = y_p + Z z``, Z an orthonormal null-space basis), and SLSQP solves the small
    inequality-only problem in z, started from the equality-only optimum (z = 0).
    """
    from scipy.linalg import null_space

    col = np.concatenate([Dk ** np.arange(p.n_coef) for Dk in p.D])  # x = y / col
    H = p.H / col[:, None] / col[None, :]
    H = H / np.abs(H).max()
    A = p.A_eq / col[None, :]
    G = p.G / col[None, :] if p.G.shape[0] else p.G
    y_p = solve_equality_only(p) * col
    Z = null_space(A)
    Hz = Z.T @ H @ Z
    gz = 2.0 * Z.T @ H @ y_p
    Gz = G @ Z
    hz = p.h - G @ y_p
    cons = [{"type": "ineq", "fun": lambda z: hz - Gz @ z, "jac": lambda z: -Gz}] if G.shape[0] else []
    res = minimize(
        lambda z: float(z @ Hz @ z + gz @ z),
        np.zeros(Z.shape[1]),
        jac=lambda z: 2.0 * Hz @ z + gz,
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-15, "maxiter": 2000},
    )
    y = y_p + Z @ res.x
    feasible = not G.shape[0] or float((G @ y - p.h).max()) <= 1e-10
    assert feasible and (res.success or res.status == 8), res.message
    return y / col


# -- checks on planner output, independent of Trajectory's evaluator -------------------------------


def segment_state(coeffs: np.ndarray, D: float, s: float) -> np.ndarray:
    """(q, qd, qdd, jerk) of one normalised-time segment (coeffs (L+1, dof)) at s, shape (4, dof)."""
    C = coeffs.shape[0]
    out = np.zeros((4, coeffs.shape[1]))
    for r in range(4):
        for m in range(r, C):
            out[r] += factorial(m) / factorial(m - r) * s ** (m - r) * coeffs[m]
        out[r] /= D**r
    return out


def condition_residuals(traj, initial: np.ndarray, waypoints: np.ndarray) -> dict[str, float]:
    """Relative residuals of every equality of the plan: initial, waypoints, junctions, terminal.

    Each derivative of order r is compared in units of ``D^r`` (i.e. relative to the natural size
    of that derivative on a segment of that length), so the same tolerance applies to 0.01 s and
    3 s segments.
    """
    D = traj.durations
    c = traj.coeffs
    N = D.size
    s0 = segment_state(c[0], D[0], 0.0)
    res = {
        "initial": max(float(np.abs(s0[r] - initial[r]).max()) * D[0] ** r for r in range(3)),
        "waypoint": 0.0,
        "junction": 0.0,
    }
    for k in range(N):
        end = segment_state(c[k], D[k], 1.0)
        res["waypoint"] = max(res["waypoint"], float(np.abs(end[0] - waypoints[k]).max()))
        if k + 1 < N:
            nxt = segment_state(c[k + 1], D[k + 1], 0.0)
            dm = min(D[k], D[k + 1])
            for r in range(3):
                res["junction"] = max(res["junction"], float(np.abs(end[r] - nxt[r]).max()) * dm**r)
    end = segment_state(c[-1], D[-1], 1.0)
    res["terminal"] = max(float(np.abs(end[r]).max()) * D[-1] ** r for r in (1, 2))
    return res


def limit_excess(traj, limits, fc: float, between_ticks: bool = True) -> dict[str, float]:
    """Largest relative excess over each limit at the ticks start + j / fc, and (``between_ticks``)
    for velocity and acceleration also at 20 points per tick interval (<= 0 when all hold)."""
    t = traj.start_time + tick_times(traj.duration, fc)
    st = traj.sample(t)
    vel_acc = st
    if between_ticks:
        dense = traj.sample(np.linspace(traj.start_time, traj.end_time, 20 * max(len(t), 1) + 1))
        vel_acc = np.concatenate((st, dense))
    out = {
        "position": float(
            max(np.max((st[:, 0] - limits.q_max) / np.abs(limits.q_max).clip(1.0)),
                np.max((limits.q_min - st[:, 0]) / np.abs(limits.q_min).clip(1.0)))
        ),
        "velocity": float(np.max(np.abs(vel_acc[:, 1]) / limits.v_max - 1.0)),
        "acceleration": float(np.max(np.abs(vel_acc[:, 2]) / limits.a_max - 1.0)),
    }
    if limits.j_max is not None:
        out["jerk"] = float(np.max(np.abs(st[:, 3]) / limits.j_max - 1.0))
    return out


def jerk_cost(traj) -> float:
    """Exact integral of the squared jerk of every joint of a planned trajectory [rad²/s⁵].

    Gauss-Legendre on each segment from the normalised coefficients (not the planner's H).
    """
    xg, wg = np.polynomial.legendre.leggauss(traj.degree + 2)
    total = 0.0
    for k, Dk in enumerate(traj.durations):
        for xi, wi in zip(xg, wg, strict=True):
            j = segment_state(traj.coeffs[k], Dk, 0.5 * (xi + 1.0))[3]
            total += 0.5 * Dk * wi * float(j @ j)
    return total
