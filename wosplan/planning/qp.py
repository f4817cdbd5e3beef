"""The QP structure shared by all joints of a request: everything that depends on durations only.

Per joint, segment ``k`` is ``q(s) = sum_m c[k, m] s^m`` with local normalised time
``s = (t - T_k) / D_k`` in ``[0, 1]``. The decision vector of one joint is
``x = [c[0, 0..L], c[1, 0..L], ...]`` of length ``n = N (L + 1)``.

Equality rows (4N + 2 of them; the paper's "N + 5" undercounts):

* 3 initial rows: q, qd, qdd of segment 0 at s = 0,
* N waypoint rows: q of segment k at s = 1 equals d_k,
* 3 (N - 1) junction rows: qd and qdd continuous, and q of segment k + 1 at s = 0 equals d_k,
* 2 terminal rows: qd and qdd of the last segment at s = 1 are zero.

A time derivative of order r carries ``1 / D^r``. Every row of order r is multiplied by a local
``D^r`` (the shorter duration at a junction), so all rows are O(1) whatever the durations (an
equilibration by construction). The jerk cost block of segment k is ``H0 / D_k^5`` (exact
integral) and the whole cost is divided by its largest entry.

Inequalities are sampled at the control-rate ticks ``t_j = j / f_c`` after the plan's start
(j >= 1; the tick at t = 0 is the switch tick itself, fixed by the initial state). Velocity and
acceleration are also bounded between the ticks, by the Bernstein coefficients of each piece
between consecutive ticks and segment breaks (convex hull; see ``QPStructure._hull_pieces``). Sample
rows of order r are scaled by ``D_min^r``.

The equality-only optimum comes from the KKT system of the rows and the cost (``_Core``, shared by
structures with the same duration ratios), or, while a structure has no core and the cost is exact
with L >= 5, from the closed-form clamped quintic spline (:mod:`wosplan.planning.spline`). The
core, like the sample rows, is built only when something needs it (QP work, the fast maps of a
second use), so a new-durations request that passes the hull test builds neither.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from math import factorial
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.sparse as sp
import scipy.sparse.linalg

from wosplan.errors import InfeasibleError, SolverError
from wosplan.planning.cache import ByteLRU
from wosplan.planning.spline import SPLINE_MAX_SPREAD, clamped_quintic_spline

__all__ = ["CostKind", "QPStructure", "hull_bounds"]

#: Sample rows are kept as a dense matrix (one matmul per check) up to this many entries.
DENSE_MAX_SAMPLE_ENTRIES = 400_000
#: The active-set solver's reduced rows (sample rows x free unknowns) up to this many entries.
DENSE_MAX_REDUCED_ENTRIES = 2_000_000

CostKind = Literal["exact", "sampled"]

#: Slack of :meth:`QPStructure.breach`, in the rows' form ``hi + rtol (1 + |hi|)`` (scaled units)
#: and far above the sample check's: it must never fail a trial that the rows would pass.
JUNCTION_RTOL = 1e-6
#: The symbol and unit of each limit bounded by a magnitude, for :meth:`QPStructure.violation`.
_DERIVATIVES = {"velocity": ("qd", "rad/s"), "acceleration": ("qdd", "rad/s²"), "jerk": ("qddd", "rad/s³")}
#: Full-problem OSQP's iterations per solve, by ``fixed_rho`` (:meth:`QPStructure.full_osqp`).
FULL_OSQP_MAX_ITER = {False: 4000, True: 10000}

#: Largest ratio of the longest to the shortest duration for which the dense KKT matrix is
#: factorised without Ruiz equilibration (its cost blocks then span at most RUIZ_FREE_SPREAD^5).
RUIZ_FREE_SPREAD = 2.0

#: Problems up to this many segments keep a dense explicit solution map (one matmul per request);
#: larger ones keep a sparse LU factorisation of the KKT matrix instead.
DENSE_MAX_SEGMENTS = 48


@lru_cache(maxsize=64)
def _factor_table(n_coef: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(factors m!/(m-r)!, exponents m-r clipped at 0) of the r-th derivative of s^m."""
    m = np.arange(n_coef)
    fac = np.array([factorial(k) / factorial(k - order) if k >= order else 0.0 for k in m])
    return fac, np.maximum(m - order, 0).astype(float)


def _deriv_factors(n_coef: int, order: int, s: np.ndarray) -> np.ndarray:
    """Rows of d^order/ds^order of [1, s, ..., s^L] at each s: shape (len(s), n_coef)."""
    fac, exps = _factor_table(n_coef, order)
    s = np.asarray(s, dtype=float).reshape(-1, 1)
    return fac * s**exps


def _deriv_stack(n_coef: int, orders: tuple[int, ...], s: np.ndarray) -> np.ndarray:
    """Rows of d^r/ds^r [1, s, ..., s^L] for each r in ``orders`` at each s (1-D):
    shape (len(orders), len(s), n_coef). Powers by repeated products (a float ``**`` costs far more)."""
    s = np.asarray(s, dtype=float)
    pw = np.empty((n_coef, s.size))  # powers by rows: contiguous products
    pw[0] = 1.0
    for k in range(1, n_coef):
        np.multiply(pw[k - 1], s, out=pw[k])
    out = np.zeros((len(orders), n_coef, s.size))
    for i, r in enumerate(orders):
        out[i, r:] = pw[: n_coef - r] * _factor_table(n_coef, r)[0][r:, None]
    return out.transpose(0, 2, 1)


@lru_cache(maxsize=16)
def _jerk_gram(n_coef: int) -> np.ndarray:
    """H0[m, n] = integral over [0, 1] of (d³/ds³ s^m)(d³/ds³ s^n) ds (closed form)."""
    H0 = np.zeros((n_coef, n_coef))
    for m in range(3, n_coef):
        for n in range(3, n_coef):
            H0[m, n] = (m * (m - 1) * (m - 2) * n * (n - 1) * (n - 2)) / (m + n - 5)
    H0.flags.writeable = False
    return H0


@lru_cache(maxsize=16)
def _unit_nodes(k: int) -> np.ndarray:
    """k equally spaced points on [0, 1] (read-only)."""
    u = np.linspace(0.0, 1.0, k)
    u.flags.writeable = False
    return u


@lru_cache(maxsize=16)
def _bernstein_interior(n: int) -> np.ndarray:
    """Map from the values of a polynomial of degree <= n at u = 0, 1/n, ..., 1 to its interior
    degree-n Bernstein coefficients (i = 1 .. n - 1): shape (n - 1, n + 1)."""
    from math import comb

    u = _unit_nodes(n + 1)
    B = np.array([[comb(n, i) * x**i * (1.0 - x) ** (n - i) for i in range(n + 1)] for x in u])
    return np.linalg.inv(B)[1:n]


@lru_cache(maxsize=64)
def _equality_pattern(N: int, C: int) -> tuple[np.ndarray, ...]:
    """Where the 4N + 2 equality rows put their values (module docstring), for N segments of C
    coefficients: ``(row, column, value)`` of every entry, and per block of C entries its junction
    (-1 for none), the order r of its row and its segment; a junction block is later scaled by
    ``(D_min / D_seg)^r``. Read-only arrays."""
    at0 = [_deriv_factors(C, r, np.array([0.0]))[0] for r in range(3)]
    at1 = [_deriv_factors(C, r, np.array([1.0]))[0] for r in range(3)]
    # (row, segment, values, junction or -1, order r of a junction row) of every block
    put: list[tuple[int, int, np.ndarray, int, int]] = []
    row = 0
    for r in range(3):  # initial state: RHS q0, qd0*D0, qdd0*D0^2
        put.append((row, 0, at0[r], -1, 0))
        row += 1
    for k in range(N):  # waypoints
        put.append((row, k, at1[0], -1, 0))
        row += 1
    for k in range(N - 1):  # junctions: next segment starts at the waypoint; qd, qdd continuous
        put.append((row, k + 1, at0[0], -1, 0))
        row += 1
        for r in (1, 2):
            put.append((row, k, at1[r], k, r))
            put.append((row, k + 1, -at0[r], k, r))
            row += 1
    for r in (1, 2):  # terminal rest
        put.append((row, N - 1, at1[r], -1, 0))
        row += 1
    rows = [e[0] for e in put]
    segs = [e[1] for e in put]
    vals = [e[2] for e in put]
    junction = [e[3] for e in put]
    order = [e[4] for e in put]
    if row != 4 * N + 2:  # construction invariant
        raise RuntimeError(f"built {row} equality rows, expected {4 * N + 2}")
    out = (
        np.repeat(np.array(rows), C),
        (np.array(segs)[:, None] * C + np.arange(C)[None, :]).reshape(-1),
        np.concatenate(vals),
        np.array(junction),
        np.array(order),
        np.array(segs),
    )
    for a in out:
        a.flags.writeable = False
    return out


#: Pieces per segment of the whole-segment hull test (:meth:`QPStructure.hull_within`): 1 passed
#: 31 % of a teleop stream's new-duration requests, 2 passed 99.5 %, 4 all.
HULL_TEST_PIECES = 4


@lru_cache(maxsize=16)
def _bernstein_map(
    n_coef: int, with_jerk: bool, pieces: int = HULL_TEST_PIECES
) -> tuple[np.ndarray, np.ndarray]:
    """``(B, order)``: B maps a segment's power coefficients c_0..c_L (in s) to the Bernstein
    coefficients of its derivatives d^r/ds^r, r = 0, 1, 2 (and 3 with jerk), on each of ``pieces``
    equal parts of [0, 1], stacked; ``order[i]`` is the r of row i. For a part [u0, u0 + h] the
    derivative (power coefficients a_m = (m + r)! / m! c_{m + r}, degree n = L - r) is re-expanded
    in t with s = u0 + h t, then b_i = sum_{m <= i} C(i, m) / C(n, m) a'_m. Read-only."""
    from math import comb

    L = n_coef - 1
    blocks, order = [], []
    for r in (0, 1, 2, 3) if with_jerk else (0, 1, 2):
        n = L - r
        deriv = np.zeros((n + 1, n_coef))
        for m in range(n + 1):
            deriv[m, m + r] = factorial(m + r) / factorial(m)
        to_bern = np.array(
            [[comb(i, m) / comb(n, m) if m <= i else 0.0 for m in range(n + 1)] for i in range(n + 1)]
        )
        for p in range(pieces):
            u0, h = p / pieces, 1.0 / pieces
            shift = np.array(
                [
                    [comb(m, k) * u0 ** (m - k) * h**k if m >= k else 0.0 for m in range(n + 1)]
                    for k in range(n + 1)
                ]
            )
            blocks.append(to_bern @ shift @ deriv)
            order += [r] * (n + 1)
    B, o = np.vstack(blocks), np.array(order, dtype=float)
    B.flags.writeable = False
    o.flags.writeable = False
    return B, o


def hull_bounds(limits, n_coef: int, with_jerk: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``, shape (rows, dof): the limits of each row of :func:`_bernstein_map` in
    physical units (position, velocity, acceleration, jerk), for :meth:`QPStructure.hull_within`."""
    _, order = _bernstein_map(n_coef, with_jerk)
    per = {
        0: (limits.q_min, limits.q_max),
        1: (-limits.v_max, limits.v_max),
        2: (-limits.a_max, limits.a_max),
    }
    if with_jerk:
        per[3] = (-limits.j_max, limits.j_max)
    lo = np.stack([np.asarray(per[int(r)][0], dtype=float) for r in order])
    hi = np.stack([np.asarray(per[int(r)][1], dtype=float) for r in order])
    return lo, hi


#: Equality/cost cores by duration *ratios*, shared by every planner of the process. With the
#: local row scaling and the normalised cost, A_eq, H and the solution map are invariant under a
#: uniform scaling of all durations, so a stream whose durations change only in scale (or stay
#: equal) reuses one factorisation.
CORES: ByteLRU[_Core] = ByteLRU(64 * 2**20, locked=True)


def _array_bytes(a: object) -> int:
    """Bytes of a dense array, a scipy sparse matrix or a SuperLU factorisation (else 0)."""
    if a is None:
        return 0
    if isinstance(a, np.ndarray):
        return a.nbytes
    if sp.issparse(a):
        return a.data.nbytes + getattr(a, "indices", np.zeros(0)).nbytes
    if hasattr(a, "L") and hasattr(a, "U"):  # SuperLU
        return _array_bytes(a.L) + _array_bytes(a.U)
    return 0


def _core_for(st: QPStructure) -> _Core:
    """The :class:`_Core` of a structure, shared between structures with the same ratios."""
    D = st.durations
    if st.cost == "exact":
        key = (st.degree, "exact", np.round(D / D.min(), 12).tobytes())
    else:  # the sampled cost depends on where the samples fall: no sharing across scales
        key = (st.degree, "sampled", st.control_hz, D.tobytes())
    core = CORES.get(key)
    if core is None:
        core = _Core(st._build_equalities(), st._build_cost(), st.dense, float(D.max() / D.min()))
        core = CORES.put(key, core, core.nbytes())
    return core


class _Core:
    """The equality rows, the cost and the equality-only solution of one set of duration ratios.

    Dense (small N): the KKT matrix ``[[H, A'], [A, 0]]``, equilibrated by symmetric Ruiz scaling
    and LU-factorised once; :meth:`solve` is a pair of triangular solves plus one step of iterative
    refinement. The explicit map :attr:`solution_map` (``x = M b``, the warm fast path's) is built
    from the same factorisation on first use, so a structure used once (new durations) never pays
    for it.
    Sparse (large N): a sparse LU of the KKT matrix. Shared between threads: the lazy map is
    computed idempotently (a race computes it twice, both equal).
    """

    __slots__ = ("A", "H", "_K", "_M", "_d", "_lu", "dense", "m", "n")

    def __init__(self, A, H, dense: bool, spread: float = np.inf) -> None:
        self.A, self.H, self.dense = A, H, dense
        self.m, self.n = A.shape
        self._M: np.ndarray | None = None
        n, m = self.n, self.m
        if dense:
            K = np.zeros((n + m, n + m))
            K[:n, :n] = H
            K[:n, n:] = A.T
            K[n:, :n] = A
            if spread <= RUIZ_FREE_SPREAD:
                # durations within a factor 2: the cost blocks span <= 2^5 and the rows are O(1)
                d = None
                Ks = K
            else:
                # symmetric Ruiz equilibration (the rows are pre-scaled, so few passes do)
                d = np.ones(n + m)
                Ks = K
                for _ in range(3):
                    norms = np.sqrt(np.abs(Ks).max(axis=1))
                    norms[norms == 0] = 1.0
                    d /= norms
                    Ks = K * d[:, None] * d[None, :]
                d = d[:, None]
            lu, piv, info = scipy.linalg.lapack.dgetrf(Ks)
            if info != 0:
                raise SolverError(f"the equality system is singular (LAPACK dgetrf info {info})")
            self._K, self._d, self._lu = K, d, (lu, piv)
        else:
            K = sp.bmat([[sp.csc_matrix(H), sp.csr_matrix(A).T], [sp.csr_matrix(A), None]], format="csc")
            self._K, self._d = K, None
            self._lu = scipy.sparse.linalg.splu(K)

    def _kkt_solve(self, rhs: np.ndarray) -> np.ndarray:
        if not self.dense:
            return self._lu.solve(rhs)
        lu, piv = self._lu
        d = self._d
        if d is None:
            return scipy.linalg.lapack.dgetrs(lu, piv, rhs)[0]
        return d * scipy.linalg.lapack.dgetrs(lu, piv, d * rhs)[0]

    def solve(self, b: np.ndarray) -> np.ndarray:
        """The minimum-cost x with A x = b: shape (n, k) for b of shape (m, k) (with one step of
        iterative refinement unless the durations are within RUIZ_FREE_SPREAD)."""
        n = self.n
        rhs = np.zeros((n + self.m, b.shape[1]))
        rhs[n:] = b
        z = self._kkt_solve(rhs)
        if self._d is not None or not self.dense:  # equilibrated or sparse: one refinement step
            z += self._kkt_solve(rhs - self._K @ z)
        return z[:n]

    @property
    def solution_map(self) -> np.ndarray | None:
        """The explicit solution map (n, m), x = M b (dense only; built on first use)."""
        if not self.dense:
            return None
        if self._M is None:
            self._M = self.solve(np.eye(self.m))
        return self._M

    def nbytes(self) -> int:
        """Bytes held, the lazy map counted as if built (so the cache's budget is an upper bound)."""
        total = _array_bytes(self.A) + _array_bytes(self.H) + _array_bytes(self._K)
        if self.dense:
            total += self._lu[0].nbytes + self.n * self.m * 8
        else:
            total += _array_bytes(self._lu)
        return total


@dataclass(frozen=True)
class SampleLayout:
    """Where the control-rate samples fall: absolute index j, segment and local time s."""

    times: np.ndarray  # [s] since the plan's start, shape (J,)
    segment: np.ndarray  # int, shape (J,)
    s: np.ndarray  # local normalised time, shape (J,)


@dataclass(frozen=True)
class SampleRows:
    """The inequality rows of a structure (:attr:`QPStructure.rows`): per row its L + 1 values
    on its segment's coefficients, its derivative order, segment and time [s] since the plan's
    start, and the runs of equal order ``(order of each run, its length)``; ``layout``: the ticks."""

    values: np.ndarray
    order: np.ndarray
    segment: np.ndarray
    time: np.ndarray
    order_runs: tuple[np.ndarray, np.ndarray]
    layout: SampleLayout


class QPStructure:
    """Matrices of the per-joint QP for one set of durations, built once and reused.

    durations: segment durations D_k [s]. degree: polynomial degree L >= 4.
    control_hz: rate of the inequality samples [Hz]. cost: ``exact`` jerk integral or the paper's
    ``sampled`` sum at the control-rate samples. with_jerk: add jerk sample rows. hull: add the
    rows that bound velocity and acceleration between the samples (:meth:`_hull_pieces`).
    """

    def __init__(
        self,
        durations: np.ndarray,
        degree: int,
        control_hz: float,
        cost: CostKind = "exact",
        with_jerk: bool = False,
        hull: bool = True,
    ) -> None:
        D = np.asarray(durations, dtype=float).reshape(-1)
        self.durations = D
        self.degree = degree
        self.control_hz = control_hz
        self.cost = cost
        self.with_jerk = with_jerk
        self.hull = hull
        N = D.size
        C = degree + 1
        self.n_seg, self.n_coef = N, C
        self.n = N * C
        self.m_eq = 4 * N + 2
        self.total = float(D.sum())
        self.d_ref = float(D.min())
        self.dense = N <= DENSE_MAX_SEGMENTS
        # the sample rows and the core are built on first use (cached properties): a request whose
        # equality optimum is the closed-form spline and passes the whole-segment hull test
        # (hull_within) needs neither
        self._spline = (
            cost == "exact" and degree >= 5 and self.dense and self.total > 0
            and float(D.max()) <= SPLINE_MAX_SPREAD * self.d_ref
        )
        self._wp_rows = slice(3, 3 + N)  # the waypoint rows, then every third junction row
        self._jp_rows = slice(3 + N, 3 + N + 3 * (N - 1), 3)
        self._osqp: dict[bool, object] = {False: None, True: None}  # full_osqp by fixed_rho
        self._reduced = None
        self._screened = None
        self._fast_maps: tuple[np.ndarray, int, int] | None = None
        self._uses = 0
        self._bounds_cache: dict[tuple[int, float], tuple] = {}
        self._S_dense: np.ndarray | bool | None = None  # built on first use when small

    @cached_property
    def core(self) -> _Core:
        """The equality rows, the cost and their equality-only solution (shared between structures
        of the same duration ratios, :data:`CORES`), built on first use."""
        return _core_for(self)

    @property
    def A_eq(self):  # noqa: N802 - the math's name
        """The 4N + 2 scaled equality rows (dense, or sparse CSR for large N)."""
        return self.core.A

    @property
    def H(self):  # noqa: N802 - the math's name
        """The normalised jerk cost (dense, or sparse CSC for large N)."""
        return self.core.H

    @property
    def has_core(self) -> bool:
        """Whether the core has been built (:attr:`core`)."""
        return "core" in self.__dict__

    @property
    def has_rows(self) -> bool:
        """Whether the sample rows have been built (:attr:`rows`)."""
        return "rows" in self.__dict__

    # -- equalities -------------------------------------------------------------------------------
    def _build_equalities(self):
        """The 4N + 2 equality rows: dense (small problems) or sparse CSR (large ones).

        Their pattern depends on N and L only (:func:`_equality_pattern`); the durations enter as
        the junction rows' scale factors ``(D_min / D_k)^r``.
        """
        N, C, D = self.n_seg, self.n_coef, self.durations
        r_idx, c_idx, base, junction, order, seg = _equality_pattern(N, C)
        factor = np.ones(junction.size)
        if N > 1:
            dmin = np.minimum(D[:-1], D[1:])
            j = junction >= 0
            factor[j] = (dmin[junction[j]] / D[seg[j]]) ** order[j]
        data = base * np.repeat(factor, C)
        if self.dense:
            A = np.zeros((self.m_eq, self.n))
            A[r_idx, c_idx] = data  # every (row, column) appears once
            return A
        return sp.csr_matrix((data, (r_idx, c_idx)), shape=(self.m_eq, self.n))

    def _build_cost(self):
        """The block-diagonal jerk cost, normalised to a largest entry of 1 (dense or sparse CSC)."""
        N, C, D = self.n_seg, self.n_coef, self.durations
        H0 = _jerk_gram(C)
        if self.cost == "exact":
            blocks = H0[None, :, :] / D[:, None, None] ** 5
        elif self.cost == "sampled":
            layout = self.rows.layout
            bounds = np.searchsorted(layout.segment, np.arange(N + 1))
            blocks = np.empty((N, C, C))
            for k in range(N):
                sk = layout.s[bounds[k] : bounds[k + 1]]
                B3 = _deriv_factors(C, 3, sk) / D[k] ** 3
                # a tiny share of the exact integral keeps the KKT matrix regular when a segment
                # has fewer samples than free coefficients (short segments)
                blocks[k] = B3.T @ B3 + 1e-9 * H0 / D[k] ** 5
        else:
            raise ValueError(f"cost must be 'exact' or 'sampled', got {self.cost!r}")
        blocks /= np.abs(blocks).max()
        if self.dense:
            H = np.zeros((self.n, self.n))
            ar = np.arange(N)
            H.reshape(N, C, N, C)[ar, :, ar, :] = blocks
            return H
        base = np.arange(N)[:, None, None] * C
        r_idx = np.broadcast_to(base + np.arange(C)[None, :, None], blocks.shape).reshape(-1)
        c_idx = np.broadcast_to(base + np.arange(C)[None, None, :], blocks.shape).reshape(-1)
        return sp.csc_matrix((blocks.reshape(-1), (r_idx, c_idx)), shape=(self.n, self.n))

    def rhs(self, q0: np.ndarray, qd0: np.ndarray, qdd0: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
        """Equality right-hand sides for all joints, shape (4N + 2, dof)."""
        dof = q0.size
        b = np.zeros((self.m_eq, dof))
        D0 = self.durations[0]
        b[0] = q0
        b[1] = qd0 * D0
        b[2] = qdd0 * (D0 * D0)
        b[self._wp_rows] = waypoints
        if self.n_seg > 1:
            b[self._jp_rows] = waypoints[:-1]
        return b

    # -- cost ---------------------------------------------------------------------------------------
    # -- samples --------------------------------------------------------------------------------
    def _sample_layout(self) -> SampleLayout:
        fc = self.control_hz
        J = int(np.floor(self.total * fc + 1e-9))
        t = np.arange(1, J + 1, dtype=float) / fc
        breaks = np.concatenate(([0.0], np.cumsum(self.durations)))
        seg = np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, self.n_seg - 1)
        s = np.clip((t - breaks[seg]) / self.durations[seg], 0.0, 1.0)
        return SampleLayout(t, seg, s)

    @cached_property
    def rows(self) -> SampleRows:
        """The inequality rows: q, qd, qdd (and jerk) at the ticks, then the hull rows
        (:meth:`_hull_pieces`); values, order, segment and time of every row. One evaluation of
        the derivative rows serves both (this runs once per new set of durations)."""
        layout = self._sample_layout()
        C, D = self.n_coef, self.durations
        J = layout.times.size
        orders = (0, 1, 2, 3) if self.with_jerk else (0, 1, 2)
        # Position samples that fall on a waypoint are fixed by an equality row (and waypoints are
        # validated within the position limits): a duplicate bound there makes the QP degenerate
        # when the waypoint sits on a limit, so those rows are left out.
        breaks = np.cumsum(D)
        near = np.clip(np.searchsorted(breaks, layout.times), 0, breaks.size - 1)
        on_wp = (np.abs(breaks[near] - layout.times) <= 1e-9) | (
            np.abs(breaks[np.maximum(near - 1, 0)] - layout.times) <= 1e-9
        )
        if self.hull:
            a, seg_p, nodes, free = self._hull_pieces()
            P, n_nodes = nodes.shape
        else:
            a, seg_p, free = np.zeros(0), np.zeros(0, dtype=int), np.zeros(0, dtype=bool)
            nodes = np.zeros((0, 0))
            P = n_nodes = 0
        seg_all = np.concatenate((layout.segment, np.repeat(seg_p, n_nodes)))
        ratio = self.d_ref / D[seg_all]
        stack = _deriv_stack(C, orders, np.concatenate((layout.s, nodes.reshape(-1))))
        scale = ratio
        for i in range(1, len(orders)):  # row of order r times ratio^r
            stack[i] *= scale[:, None]
            scale = scale * ratio
        keep0 = ~on_wp
        vals = [stack[0, :J][keep0]] + [stack[i, :J] for i in range(1, len(orders))]
        order = [np.zeros(int(keep0.sum()), dtype=int)] + [np.full(J, r) for r in orders[1:]]
        segs = [layout.segment[keep0]] + [layout.segment] * (len(orders) - 1)
        times = [layout.times[keep0]] + [layout.times] * (len(orders) - 1)
        if P:
            n = n_nodes - 1
            at_nodes = stack[1:3, J:].reshape(2, P, n_nodes, C)
            vals.append(np.matmul(_bernstein_interior(n), at_nodes).reshape(-1, C))
            order.append(np.repeat(np.array([1, 2]), P * (n - 1)))
            seg_i, t_i = np.repeat(seg_p, n - 1), np.repeat(a, n - 1)
            segs += [seg_i, seg_i]
            times += [t_i, t_i]
            if free.any():  # the value at a break between two ticks (the start of its piece)
                vals.append(at_nodes[:, free, 0, :].reshape(-1, C))
                order.append(np.repeat(np.array([1, 2]), int(free.sum())))
                segs += [seg_p[free]] * 2
                times += [a[free]] * 2
        order = np.concatenate(order)
        # runs of equal order (the rows come in a few blocks): (order of each run, its length)
        starts = np.flatnonzero(np.concatenate(([True], np.diff(order) != 0)))
        runs = (order[starts], np.diff(np.append(starts, order.size)))
        return SampleRows(
            np.concatenate(vals), order, np.concatenate(segs), np.concatenate(times), runs, layout
        )

    def _hull_pieces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where the rows that keep velocity and acceleration within their limits *between* the
        ticks are evaluated.

        Between two knots (the ticks and the segment breaks), velocity and acceleration are
        polynomials of degree <= L - 1; their degree-(L - 1) Bernstein coefficients on that piece
        bound them (convex hull property), and they are linear in the segment's coefficients (here
        from the values at L equally spaced nodes of the piece). The end coefficients are the values
        at the knots: ticks have their own rows, the start and the end are fixed by the equalities,
        so only the interior coefficients, and the values at breaks that fall between ticks, are
        rows. A dispatcher tick that runs late samples between the ticks; with these rows it still
        sees a reference within the limits.

        Returns ``(start [s], segment, nodes, free)`` per piece: its start time since the plan's
        start, its segment, the local times s of its L nodes, and whether it starts at a break
        strictly between two ticks.
        """
        D, fc = self.durations, self.control_hz
        breaks = np.concatenate(([0.0], np.cumsum(D)))
        ticks = np.arange(0, int(np.floor(self.total * fc + 1e-9)) + 1, dtype=float) / fc
        knots = np.concatenate((ticks, breaks))
        knots.sort()
        knots = knots[np.concatenate(([True], np.diff(knots) > 1e-9 * (1.0 + self.total)))]
        a, b = knots[:-1], knots[1:]
        seg = np.searchsorted(breaks, 0.5 * (a + b), side="right") - 1
        np.minimum(seg, self.n_seg - 1, out=seg)
        Dk = D[seg]
        nodes = ((a - breaks[seg]) / Dk)[:, None] + ((b - a) / Dk)[:, None] * _unit_nodes(self.n_coef - 1)
        np.clip(nodes, 0.0, 1.0, out=nodes)
        free = (np.abs(a * fc - np.round(a * fc)) > 1e-6) & (a > 0.0)
        return a, seg, nodes, free

    def hull_within(self, X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Whether coefficients ``X`` (n, dof) keep every joint within ``lo``/``hi``
        (:func:`hull_bounds`) over every whole segment: the Bernstein coefficients of q, qd, qdd
        (and jerk) of each segment lie within the limits. Every value of a segment, and every
        Bernstein coefficient of a piece of it (the tick and hull rows), is a convex combination of
        those, so True proves that all sample rows hold; False only means "check the rows" (the
        test is sufficient, not necessary). Needs no sample rows: ~4 array operations."""
        B, _ = _bernstein_map(self.n_coef, self.with_jerk)
        inv = self._inv_dpow
        N, C = self.n_seg, self.n_coef
        dof = X.shape[1] if X.ndim == 2 else 1
        # one 2-D product: columns (segment, joint)
        Y = (B @ X.reshape(N, C, dof).transpose(1, 0, 2).reshape(C, N * dof)).reshape(B.shape[0], N, dof)
        Y *= inv
        return bool((hi[:, None, :] >= Y).all() and (lo[:, None, :] <= Y).all())

    def breach(self, X: np.ndarray, limits, init: np.ndarray) -> int | None:
        """A joint whose velocity or acceleration at a waypoint between two segments is beyond the
        limits (widened to the initial state ``init``, (3, dof), as :meth:`bounds` widens them) by
        more than the rows' slack with :data:`JUNCTION_RTOL` (scaled units, as the rows compare),
        else None. With hull rows every such waypoint is a sample (a tick row, or a value row at a
        break between ticks), so a breach here fails the rows as well: a necessary check that
        needs no sample rows (a trial at new durations far from feasible, as when a stream is
        behind its buffer, is settled by it without building them). None without hull rows."""
        N, C = self.n_seg, self.n_coef
        if N < 2 or not self.hull:
            return None
        dr = self.d_ref
        v, a = limits.widened(init[1], init[2])
        v, a = v * dr, a * dr**2
        Xs = X.reshape(N, C, -1)[1:]
        r = dr / self.durations[1:, None]  # d_ref / D_k: scaled d/dt of segment k's s-coefficients
        over = np.maximum(
            np.abs(Xs[:, 1]) * r - (v + JUNCTION_RTOL * (1.0 + v)),
            np.abs(2.0 * Xs[:, 2]) * r**2 - (a + JUNCTION_RTOL * (1.0 + a)),
        ).max(axis=0)
        j = int(over.argmax())
        return j if over[j] > 0.0 else None

    @cached_property
    def _inv_dpow(self) -> np.ndarray:
        """1 / D_k^r per hull-test row order r and segment k: d^r/dt^r = D^-r d^r/ds^r."""
        _, order = _bernstein_map(self.n_coef, self.with_jerk)
        return (1.0 / self.durations[None, :] ** order[:, None])[:, :, None]

    def dense_samples(self) -> np.ndarray | None:
        """The sample rows as a dense (rows, n) matrix, built on first use; None when too large."""
        if self._S_dense is None:
            rows, C = self.rows.values.shape
            if self.n_seg == 1:  # one segment: the rows are the matrix
                self._S_dense = self.rows.values
            elif rows * self.n <= DENSE_MAX_SAMPLE_ENTRIES:
                S = np.zeros((rows, self.n))
                cols = self.rows.segment[:, None] * C + np.arange(C)[None, :]
                S[np.arange(rows)[:, None], cols] = self.rows.values
                self._S_dense = S
            else:
                self._S_dense = False
        return None if self._S_dense is False else self._S_dense

    def sample_values(self, X: np.ndarray) -> np.ndarray:
        """Scaled sample-row values of coefficients ``X`` (n,) or (n, dof): shape (rows,) or (rows, dof).

        ``S @ X`` with the dense matrix when it is small; for large problems the row-block form,
        where each row touches only its segment's L + 1 coefficients.
        """
        S = self.dense_samples()
        if S is not None:
            return S @ X
        flat = X.ndim == 1
        Xr = X.reshape(self.n_seg, self.n_coef, -1)
        out = np.einsum("rc,rcd->rd", self.rows.values, Xr[self.rows.segment])
        return out[:, 0] if flat else out

    def sample_matrix_sparse(self) -> sp.csr_matrix:
        """The sample rows as a sparse matrix (for OSQP and large problems)."""
        vals = self.rows.values
        C = self.n_coef
        rows = np.repeat(np.arange(vals.shape[0]), C)
        cols = (self.rows.segment[:, None] * C + np.arange(C)[None, :]).reshape(-1)
        return sp.csr_matrix((vals.reshape(-1), (rows, cols)), shape=(vals.shape[0], self.n))

    def bounds(
        self, limits, q0: np.ndarray, qd0: np.ndarray, qdd0: np.ndarray, slack_rtol: float = 1e-9
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Scaled bounds of the sample rows, shape (rows, dof) each: ``(lo, hi, lo_t, hi_t)``, the last
        two widened by a relative ``slack_rtol`` for feasibility checks. Do not modify them.

        Bounds are widened to include the initial state, so a robot that starts marginally out of
        a limit (numerics, a changed config) can still be brought back. For an initial state within
        the limits they are :meth:`limit_bounds` (cached).
        """
        inside = bool(
            (np.abs(qd0) <= limits.v_max).all()
            and (np.abs(qdd0) <= limits.a_max).all()
            and (q0 >= limits.q_min).all()
            and (q0 <= limits.q_max).all()
        )
        if inside:
            return self.limit_bounds(limits, slack_rtol)
        return self._make_bounds(limits, slack_rtol, q0, qd0, qdd0)

    def limit_bounds(
        self, limits, slack_rtol: float = 1e-9
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`bounds` of the limits themselves (no widening), cached per limits object. Values
        within these are within :meth:`bounds` for any initial state (which only widens them)."""
        key = (id(limits), slack_rtol)
        hit = self._bounds_cache.get(key)
        if hit is not None and hit[0] is limits:
            return hit[1], hit[2], hit[3], hit[4]
        out = self._make_bounds(limits, slack_rtol)
        self._bounds_cache[key] = (limits, *out)
        return out

    def _make_bounds(self, limits, slack_rtol: float, q0=None, qd0=None, qdd0=None):
        dr = self.d_ref
        if q0 is None:
            lo_parts, hi_parts = [limits.q_min], [limits.q_max]
            v, a = limits.v_max * dr, limits.a_max * dr**2
        else:
            lo_parts = [np.minimum(limits.q_min, q0)]
            hi_parts = [np.maximum(limits.q_max, q0)]
            v, a = limits.widened(qd0, qdd0)
            v, a = v * dr, a * dr**2
        lo_parts += [-v, -a]
        hi_parts += [v, a]
        if self.with_jerk:
            jm = limits.j_max * dr**3
            lo_parts.append(-jm)
            hi_parts.append(jm)
        # per order first, then one repeat per array over the rows' runs of equal order
        small_lo, small_hi = np.stack(lo_parts), np.stack(hi_parts)
        slack = slack_rtol * (1.0 + np.abs(small_hi))
        seq, counts = self.rows.order_runs
        parts = (small_lo, small_hi, small_lo - slack, small_hi + slack)
        lo, hi, lo_t, hi_t = (np.repeat(x[seq], counts, axis=0) for x in parts)
        return lo, hi, lo_t, hi_t

    def violation(self, limits, j: int, vals: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> InfeasibleError:
        """An InfeasibleError naming the joint ``j``, segment and limit that binds worst, from its
        sample-row values and bounds."""
        span = np.maximum(np.abs(hi), 1e-12)
        excess = np.maximum(vals - hi, lo - vals) / span
        row = int(np.argmax(excess))
        limit, seg, t, factor = self.unscale_row(row)
        value = float(vals[row] * factor)
        bound = float((hi[row] if vals[row] > hi[row] else lo[row]) * factor)
        name = limits.joint_name(j)
        if limit == "position":  # q_min and q_max are places, not a magnitude: each keeps its sign
            side = "above the upper" if value > bound else "below the lower"
            need = f"q reaches {value:.6g} rad at t = {t:.3f} s, {side} limit of {bound:.6g} rad"
        else:  # a symmetric bound, |x| <= limit: named as the magnitude it is
            sym, unit = _DERIVATIVES[limit]
            need = (
                f"|{sym}| reaches {abs(value):.6g} {unit} at t = {t:.3f} s, above the limit of "
                f"{abs(bound):.6g} {unit}"
            )
        return InfeasibleError(
            f"{name} cannot meet its {limit} limit in segment {seg}: {need}",
            joint=int(j),
            joint_name=name,
            segment=seg,
            limit=limit,
            value=value,
            bound=bound,
            min_scale=None,
            time=t,
        )

    def unscale_row(self, row: int) -> tuple[str, int, float, float]:
        """(limit name, segment, time [s] since the plan's start, factor to physical units) of a
        sample row (for a row between ticks, the time of the piece's start)."""
        order = int(self.rows.order[row])
        name = {0: "position", 1: "velocity", 2: "acceleration", 3: "jerk"}[order]
        return name, int(self.rows.segment[row]), float(self.rows.time[row]), 1.0 / self.d_ref**order

    # -- equality-only optimum ----------------------------------------------------------------------
    def fast_maps(self, *, warm: bool = False) -> tuple[np.ndarray, int, int] | None:
        """``(F, rows, tables)`` for the dense case, with ``F = [S·M; T·M; M]``: one matmul ``F @ b``
        gives the sample-row values (the first ``rows`` rows), the trajectory tables (the next
        ``tables`` rows) and the coefficients (the rest) of the equality optimum straight from the
        right-hand sides; None when large, or on a structure's first use (``warm``: build now)."""
        if self._fast_maps is None:
            # built on the second use: a structure seen once (new durations) would pay more to
            # build the maps than one request saves
            self._uses += 2 if warm else 1
            S = self.dense_samples() if self._uses >= 2 and self.dense else None
            if S is None:
                return None
            from wosplan.planning.trajectory import table_map

            M = self.core.solution_map
            T = table_map(self.durations, self.n_coef)
            self._fast_maps = (np.vstack((S @ M, T @ M, M)), S.shape[0], T.shape[0])
            if S is not self.rows.values:
                self._S_dense = None  # the largest array; rebuilt on demand (QP checks only)
        return self._fast_maps

    def prepare_qp(self) -> None:
        """Before QP work on this structure: build the explicit solution map (dense; once per
        duration ratios, shared), so that the QP's many equality projections are products."""
        if self.dense:
            self.core.solution_map  # noqa: B018 - built and cached on access

    def equality_optimum(self, b: np.ndarray) -> np.ndarray:
        """The minimum-cost coefficients with ``A_eq x = b`` for any right-hand sides ``b`` (m, k),
        shape (n, k): the core's explicit map or its factorisation (the QP's projections)."""
        core = self.core
        return core._M @ b if core._M is not None else core.solve(b)

    def rhs_optimum(self, b: np.ndarray) -> np.ndarray:
        """The minimum-jerk coefficients of every joint under the equalities only, shape (n, dof),
        for ``b`` as :meth:`rhs` builds it (a request's start state and waypoints).

        While the structure has no core (new durations), the closed-form clamped quintic spline
        where it applies (:mod:`~wosplan.planning.spline`: exact cost, L >= 5, spread within
        SPLINE_MAX_SPREAD), which reads ``b`` in that layout; else :meth:`equality_optimum`."""
        if self._spline and not self.has_core:
            X = clamped_quintic_spline(self.durations, b, self.n_coef)
            if X is not None:
                return X
        return self.equality_optimum(b)

    def nbytes(self) -> int:
        """Memory held by this structure's own arrays and OSQP set-ups [bytes] (approximate for
        OSQP: its matrices and factorisation, ~40 bytes per stored entry). The core (equality rows,
        cost, solution map) is shared between structures of the same duration ratios and bounded
        by its own cache (:data:`CORES`), so it is not counted here."""
        total = 0
        if self.has_rows:  # (not building them here)
            for v in (self.rows.values, self.rows.order, self.rows.segment, self.rows.time):
                total += v.nbytes
            if isinstance(self._S_dense, np.ndarray) and self._S_dense is not self.rows.values:
                total += self._S_dense.nbytes
        if self._fast_maps is not None:
            total += self._fast_maps[0].nbytes
        if self._reduced:
            total += self._reduced.G.nbytes + self._reduced.Z.nbytes
        for hit in self._bounds_cache.values():
            total += sum(a.nbytes for a in hit[1:])
        for prob in self._osqp.values():
            if prob is not None:
                total += 40 * (self.rows.values.size + self.m_eq * self.n_coef + self.n * self.n_coef)
        return total

    def reduced(self):
        """The null-space form of the per-joint QP (:class:`~wosplan.planning.active_set.ReducedQP`),
        built on first use through :meth:`sample_values` (block by block when the sample matrix
        would be too large to hold);
        None when the equalities are sparse (large N) or the reduced rows would be too large."""
        if self._reduced is None:
            p = self.n - self.m_eq
            if not self.dense or self.rows.values.shape[0] * max(p, 1) > DENSE_MAX_REDUCED_ENTRIES:
                self._reduced = False
            else:
                from wosplan.planning.active_set import ReducedQP

                self._reduced = ReducedQP.build(self.A_eq, self.H, self.sample_values)
        return self._reduced or None

    def project(self, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Exact equality projection of one joint's coefficients ``x`` (n,) onto ``A_eq x = b``:
        the smallest-jerk correction that restores every equality row."""
        x = x.reshape(-1, 1)
        # the smallest-jerk change y with A_eq y = residual is the equality optimum of the residual
        return (x + self.equality_optimum(b.reshape(-1, 1) - self.A_eq @ x))[:, 0]

    # -- OSQP ------------------------------------------------------------------------------------
    def screened_osqp(self):
        """OSQP on the reduced QP over a working set of rows
        (:class:`~wosplan.planning.screened.ScreenedOSQP`), made once per structure and shared by
        its joints; its OSQP problems are the solving thread's
        (:func:`~wosplan.planning.screened.thread_pool`). Requires :meth:`reduced` (raises
        :class:`SolverError` without it)."""
        if self._screened is None:
            from wosplan.planning.screened import ScreenedOSQP

            rq = self.reduced()
            if rq is None:
                raise SolverError("this structure has no reduced form for the screened OSQP solver")
            self._screened = ScreenedOSQP(rq)
        return self._screened

    def full_osqp(self, fixed_rho: bool = False):
        """OSQP on this structure's whole QP (all unknowns, every equality and sample row), set up
        and factorised once per setting, shared by its joints (:class:`~wosplan.planning.solvers.
        FullOSQP`, for what has no reduced form).

        fixed_rho=False: adaptive rho, 4000 iterations. fixed_rho=True: rho = 1 (the problems are
        normalised) and 10000 iterations, which converges where adaptive rho stalls, e.g. a
        position limit touched near a waypoint. Both polish, so loose termination is exact enough.
        """
        prob = self._osqp[fixed_rho]
        if prob is None:
            import osqp

            P = sp.triu(sp.csc_matrix(self.H), format="csc")  # works for dense and sparse H
            A = sp.vstack([sp.csr_matrix(self.A_eq), self.sample_matrix_sparse()], format="csc")
            m = A.shape[0]
            prob = osqp.OSQP(algebra="builtin")  # naming it skips a failed import per set-up
            extra = (
                dict(rho=1.0, adaptive_rho=False, eps_abs=1e-5, eps_rel=1e-5)
                if fixed_rho
                else dict(eps_abs=1e-5, eps_rel=1e-5)
            )
            prob.setup(
                P=P,
                q=np.zeros(self.n),
                A=A,
                l=-np.ones(m),
                u=np.ones(m),
                verbose=False,
                eps_prim_inf=1e-4,
                eps_dual_inf=1e-4,
                polishing=True,
                polish_refine_iter=10,
                warm_starting=True,
                max_iter=FULL_OSQP_MAX_ITER[fixed_rho],
                **extra,
            )
            self._osqp[fixed_rho] = prob
        return prob
