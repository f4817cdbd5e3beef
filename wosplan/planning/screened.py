"""OSQP on one joint's reduced QP, over a working set of sample rows grown by constraint generation.

The planner's per-joint QP, after eliminating its equalities (:mod:`wosplan.planning.active_set`),
is the projection ``min ||y||²`` s.t. ``lo <= c + G y <= hi`` in a few unknowns, but with hundreds
to thousands of sample rows, most of them far from binding. OSQP on all of them is slow (one
set-up of ~0.5 ms per duration set, and ADMM iterations over every row). Here OSQP sees only a
working set:

1. start at ``y = 0`` (the equality optimum) with an empty working set;
2. add the most violated rows (at most ``add`` per round, skipping a row nearly parallel to one
   already in the set: consecutive samples of one peak, which make the active set degenerate and
   OSQP's polish fail);
3. solve the working-set QP with OSQP, polished; repeat from 2 at its answer until no row of the
   whole problem is violated.

Dropping rows only relaxes a QP, so an answer of the working-set QP that passes the optimality
check (:func:`_kkt_holds`) and meets every row is the exact optimum of the whole QP. OSQP's
certificate that the working set is infeasible shows the whole QP infeasible to OSQP's tolerance
(the planner has the exact active set confirm it). Anything else (iteration cap, a polish that
failed, the working set full) is reported as ``max_iter``, and the caller finishes with the exact
active-set solver.

One OSQP problem per shape (unknowns; 8, 16, 32 or ``capacity`` rows) is set up once, with a dense
constraint matrix, and kept in an :class:`OSQPPool` (least recently used first out, bounded by
bytes: :mod:`wosplan.planning.cache`). Each round rewrites its values and bounds
(``update``, the matrix before the bounds), unused rows get infinite bounds, and every solve
restarts rho and starts from the round's own warm start, so neither the answer nor its iteration
count depends on what the problem solved before. There is no set-up per
round, joint or request.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp

from wosplan.errors import SolverError
from wosplan.planning.active_set import ReducedQP
from wosplan.planning.cache import ByteLRU

__all__ = ["OSQPPool", "ScreenedOSQP", "ScreenedResult", "thread_pool"]

ScreenedStatus = Literal["solved", "infeasible", "max_iter"]

#: Working-set sizes the pool sets problems up for, below the capacity (an OSQP iteration costs
#: about 0.3 µs at 8 rows and 0.9 µs at 48 on the 2-core VM).
_TIERS = (8, 16, 32)

#: Memory one thread's pool may hold [bytes]: every shape of degree 5 and N = 2 .. 48 takes ~20 MB.
POOL_BYTES = 32 * 2**20

#: OSQP's ``status_polish`` when the polish succeeded.
_POLISH_OK = 1


@dataclass
class ScreenedResult:
    """Outcome of :meth:`ScreenedOSQP.solve`.

    y: (p,) the answer in reduced coordinates (meaningful when ``status`` is ``solved``).
    status: ``solved``, ``infeasible`` or ``max_iter``. iterations: OSQP iterations, all rounds.
    rounds: OSQP solves. working: rows in the final working set.
    """

    y: np.ndarray
    status: ScreenedStatus
    iterations: int
    rounds: int
    working: int


class OSQPPool:
    """Set-up OSQP problems for :class:`ScreenedOSQP`, one per shape (unknowns, working-set rows).

    A working-set problem's cost (``½ y'y``) depends only on the number of unknowns, and every solve
    rewrites its constraint values and bounds, so one set-up serves every structure, joint and
    request of that shape. Not thread-safe: :func:`thread_pool` gives each thread its own. Memory:
    one problem per (unknowns, tier) used, estimated as a dense KKT factor (16 (p + rows)² bytes),
    the least recently used evicted beyond ``nbytes`` (a stream touches a few shapes).
    eps: OSQP's absolute and relative tolerances, tried in turn: a round whose polished answer does
    not pass the optimality check (:func:`_kkt_holds`) goes on, warm, at the next one. max_iter:
    iterations per OSQP solve. budget: iterations per :meth:`ScreenedOSQP.solve`, all rounds; no
    round starts beyond it (so one joint costs at most ``budget + len(eps) * max_iter``, ~4 ms,
    where rounds of 4000 iterations once added up to 100 ms), and the exact active set finishes.
    rho: OSQP's step size at the start of every solve (adaptive after; 4 is about where adaptive
    rho ends on bench qp's binding joints, and takes the fewest iterations). nbytes: the pool's
    memory budget [bytes].
    """

    def __init__(
        self,
        *,
        eps: tuple[float, ...] = (1e-4, 1e-6),
        max_iter: int = 1000,
        budget: int = 3000,
        rho: float = 4.0,
        nbytes: int = POOL_BYTES,
    ) -> None:
        if not eps or any(not (0.0 < e < 1.0) for e in eps):
            raise ValueError(f"eps must be a non-empty sequence of tolerances in (0, 1), got {eps!r}")
        self.eps = tuple(float(e) for e in eps)
        self.rho = float(rho)
        self.budget = int(budget)
        self._settings = dict(eps_abs=self.eps[0], eps_rel=self.eps[0], max_iter=max_iter)
        self._problems: ByteLRU[object] = ByteLRU(nbytes)
        self._now: dict[tuple[int, int], float] = {}  # the tolerance each problem is set to

    def get(self, p: int, rows: int):
        """The problem with ``p`` unknowns and ``rows`` constraint rows, set up on first use (a
        dense constraint pattern, every row unbounded). Raises :class:`SolverError` if OSQP does."""
        prob = self._problems.get((p, rows))
        if prob is None:
            import osqp

            try:
                prob = osqp.OSQP(algebra="builtin")  # naming it skips a failed import per set-up
                prob.setup(
                    P=sp.identity(p, format="csc"),  # cost ½ y'y: the same minimiser as ||y||²
                    q=np.zeros(p),
                    A=sp.csc_matrix(np.ones((rows, p))),
                    l=np.full(rows, -np.inf),
                    u=np.full(rows, np.inf),
                    verbose=False,
                    polishing=True,  # OSQP's polish settles ~2x as many rounds as ours alone
                    polish_refine_iter=5,
                    warm_starting=True,
                    eps_prim_inf=1e-6,
                    # measured on bench qp's binding joints: 21 % fewer iterations, p99 -33 %,
                    # than OSQP's defaults (50 and 25); both stay iteration-based, so deterministic
                    adaptive_rho_interval=25,
                    check_termination=5,
                    rho=self.rho,
                    **self._settings,
                )
            except Exception as exc:  # osqp raises its own ValueError/OSQPException types
                raise SolverError(f"OSQP set-up failed: {exc}") from exc
            self._problems.put((p, rows), prob, 16 * (p + rows) ** 2)
            self._now[(p, rows)] = self.eps[0]
        return prob

    def configure(self, p: int, rows: int, eps: float, *, reset_rho: bool = False) -> None:
        """Set the tolerance of the problem of that shape (made by :meth:`get`) if it differs from
        what it has, and with ``reset_rho`` its step size back to :attr:`rho` (one settings call)."""
        changed: dict[str, float] = {}
        if self._now[(p, rows)] != eps:
            changed.update(eps_abs=eps, eps_rel=eps)
            self._now[(p, rows)] = eps
        if reset_rho:
            changed["rho"] = self.rho
        if changed:
            self._problems.peek((p, rows)).update_settings(**changed)


def _kkt_holds(A: np.ndarray, lower: np.ndarray, upper: np.ndarray, y: np.ndarray, mu: np.ndarray) -> bool:
    """Whether ``y`` with multipliers ``mu`` is optimal for ``min ½||y||²`` s.t.
    ``lower <= A y <= upper`` (rows of A of unit norm), to 1e-9: stationarity ``y + A'mu = 0``,
    and a row with a multiplier of either sign holds at the bound of that sign (OSQP's convention:
    ``mu > 0`` upper, ``mu < 0`` lower). Primal feasibility is the caller's check, over every row."""
    scale = 1.0 + float(np.abs(y).max(initial=0.0))
    if float(np.abs(y + A.T @ mu).max(initial=0.0)) > 1e-9 * scale:
        return False
    v = A @ y
    up, lo = mu > 1e-12 * scale, mu < -1e-12 * scale
    gap = np.concatenate((np.abs(v[up] - upper[up]), np.abs(v[lo] - lower[lo])))
    return bool(gap.size == 0 or gap.max() <= 1e-9 * scale)


def _polish_on_active(
    A: np.ndarray, lower: np.ndarray, upper: np.ndarray, y: np.ndarray, mu: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The exact optimum on the rows OSQP's iterate holds active, if it passes :func:`_kkt_holds`.

    A row is taken as active if its dual is non-zero or its value is within ``10 eps`` of a bound;
    the step is the least-norm ``y`` with those rows at their bounds (least squares, so a
    degenerate set is fine), its multipliers solve ``y = -Ga' mu``. Returns ``(y, mu)`` or None.
    """
    v = A @ y
    tol = 10.0 * eps * (1.0 + np.maximum(np.abs(lower), np.abs(upper)))
    at_up = (mu > 0.0) | (np.abs(v - upper) <= tol)
    at_lo = ((mu < 0.0) | (np.abs(v - lower) <= tol)) & ~at_up
    act = np.flatnonzero(at_up | at_lo)
    if act.size == 0:
        return None
    Ga = A[act]
    target = np.where(at_up[act], upper[act], lower[act])
    y_new = np.linalg.lstsq(Ga, target, rcond=None)[0]  # the least-norm y on those rows' bounds
    lam = np.linalg.lstsq(Ga.T, y_new, rcond=None)[0]  # y = Ga' lam, so mu = -lam
    mu_new = np.zeros(A.shape[0])
    mu_new[act] = -lam
    if not (np.all(np.isfinite(y_new)) and _kkt_holds(A, lower, upper, y_new, mu_new)):
        return None
    # feasible on the working rows too (a row not taken as active must not be broken)
    v_new = A @ y_new
    slack = 1e-9 * (1.0 + np.maximum(np.abs(lower), np.abs(upper)))
    if (v_new > upper + slack).any() or (v_new < lower - slack).any():
        return None
    return y_new, mu_new


_local = threading.local()


def thread_pool() -> OSQPPool:
    """This thread's :class:`OSQPPool` (made on first use; a few set-ups of ~0.3 ms, then reused by
    every planner planning on this thread)."""
    pool = getattr(_local, "pool", None)
    if pool is None:
        pool = _local.pool = OSQPPool()
    return pool


class ScreenedOSQP:
    """OSQP on a :class:`ReducedQP` with a working set of its rows (module docstring).

    rq: the reduced QP (shared by every joint of a request). pool: where the OSQP problems come
    from (if None, the solving thread's, :func:`thread_pool`, looked up at each solve). capacity:
    rows the working set may hold. add: rows added per round. parallel: a row whose normalised
    normal has a dot product above this with one already in the set is skipped in that round.
    max_rounds: working-set rounds.
    """

    def __init__(
        self,
        rq: ReducedQP,
        pool: OSQPPool | None = None,
        *,
        capacity: int = 48,
        add: int = 4,
        parallel: float = 0.99,
        max_rounds: int = 16,
    ) -> None:
        self.rq = rq
        self.pool = pool
        self.p = rq.G.shape[1]
        self.capacity = max(1, capacity)
        self.add = add
        self.parallel = parallel
        self.max_rounds = max_rounds

    def solve(
        self,
        c: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        *,
        tol: float = 1e-10,
        budget: int | None = None,
    ) -> ScreenedResult:
        """Solve ``min ||y||²`` s.t. ``lo <= c + G y <= hi``.

        c, lo, hi: (rows,) the joint's sample values at the equality optimum and their bounds
        (scaled units, as for :func:`~wosplan.planning.active_set.dual_active_set`). tol: violation
        accepted, relative to ``1 + |bound|``. budget: OSQP iterations this solve may spend before
        no further round starts (the pool's if None). Raises :class:`SolverError` if OSQP raises or
        the arrays do not match the reduced QP's rows.
        """
        G = self.rq.G
        rows = G.shape[0]
        if not (c.shape == lo.shape == hi.shape == (rows,)):
            raise SolverError(
                f"screened OSQP: sample values and bounds must have shape ({rows},), got "
                f"{c.shape}, {lo.shape}, {hi.shape}"
            )
        p = self.p
        y = np.zeros(p)
        normed = self.rq.normalised(c, lo, hi, tol)  # rows no y can move are settled here
        if normed is None:
            return ScreenedResult(y, "infeasible", 0, 0, 0)
        c_n, lo_n, hi_n, tol_n = normed
        lower, upper = lo_n - c_n, hi_n - c_n  # lower <= G y <= upper (|G row| = 1)
        pool = self.pool or thread_pool()
        work: list[int] = []
        iters = 0
        cap = pool.budget if budget is None else int(budget)
        duals = np.zeros(0)  # warm start: a row keeps its place in the set, so its dual carries over
        last = None  # the OSQP problem of the previous round
        for rnd in range(self.max_rounds + 1):
            v = G @ y
            over = np.maximum(v - upper, lower - v) - tol_n
            bad = np.nonzero(over > 0.0)[0]
            if bad.size == 0:
                return ScreenedResult(y, "solved", iters, rnd, len(work))
            if rnd == self.max_rounds or iters >= cap:
                break  # bounded effort: the exact active set finishes
            grown = self._grow(work, bad[np.argsort(-over[bad])])
            if grown is None or len(grown) > self.capacity:
                break  # a row OSQP already held is still violated, or the set is full
            work = grown
            k = len(work)
            # the smallest pooled problem that holds the set (an iteration costs ~ its rows)
            K = next(t for t in (*_TIERS, self.capacity) if t >= k)
            A = np.empty((K, p))
            A[:k] = G[work]
            A[k:] = G[work[0]]  # unused rows: any values, unbounded
            lk, uk = np.full(K, -np.inf), np.full(K, np.inf)
            lk[:k], uk[:k] = lower[work], upper[work]
            warm = np.zeros(K)
            warm[: duals.size] = duals[:K]
            prob = pool.get(p, K)
            try:
                # the matrix first, then the bounds: in one call the bounds are scaled with the
                # previous matrix's equilibration, which leaves rounding from the problem solved before
                prob.update(Ax=A.ravel(order="F"))  # dense CSC data is column-major
                prob.update(l=lk, u=uk)
            except Exception as exc:  # osqp raises its own ValueError/OSQPException types
                raise SolverError(f"OSQP failed: {exc}") from exc
            x, mu = y, warm
            settled = False
            for eps in pool.eps:
                try:
                    # rho is the problem's state, left by whatever it solved last (another joint
                    # or request): restart it, so that this solve depends on its own rounds only
                    pool.configure(p, K, eps, reset_rho=prob is not last)
                    last = prob
                    prob.warm_start(x=x, y=mu)
                    res = prob.solve(raise_error=False)
                except Exception as exc:  # osqp raises its own ValueError/OSQPException types
                    raise SolverError(f"OSQP failed: {exc}") from exc
                iters += int(res.info.iter)
                if res.info.status == "primal infeasible":  # a certificate, not "... inaccurate"
                    return ScreenedResult(y, "infeasible", iters, rnd + 1, k)
                if res.x is None or not (np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.y))):
                    break
                x, mu = np.asarray(res.x, dtype=float), np.asarray(res.y, dtype=float)
                if res.info.status != "solved":
                    continue  # (iteration cap, inaccurate): on, warm, at the next tolerance
                Ak, lo_k, up_k = A[:k], lk[:k], uk[:k]
                if res.info.status_polish == _POLISH_OK and _kkt_holds(Ak, lo_k, up_k, x, mu[:k]):
                    settled = True
                    break
                # OSQP's polish failed, or found no active row (a barely broken one: its dual is
                # below OSQP's threshold): the exact step on the rows that look active, checked
                polished = _polish_on_active(Ak, lo_k, up_k, x, mu[:k], eps)
                if polished is not None:
                    x, mu[:k] = polished
                    mu[k:] = 0.0
                    settled = True
                    break
                # not certified at this tolerance: go on from here at the next, tighter one
            if not settled:
                break
            y, duals = x, mu[:k]
        return ScreenedResult(y, "max_iter", iters, rnd, len(work))

    def _grow(self, work: list[int], order: np.ndarray) -> list[int] | None:
        """The working set plus up to ``add`` of the violated rows ``order`` (worst first), skipping
        rows nearly parallel to one already in the set; at least the worst row joins. None if that
        row is in the set already (OSQP's answer broke a row it held: no progress to make)."""
        G = self.rq.G
        cand = order[: 12 * self.add]
        Gc = G[cand]
        # |cosine| of the candidates with each other and with the set (rows are unit vectors)
        cos = np.abs(Gc @ (np.vstack((Gc, G[work])) if work else Gc).T) > self.parallel
        free = ~cos[:, cand.size :].any(axis=1) if work else np.ones(cand.size, bool)
        out = list(work)
        taken: list[int] = []  # positions in cand, worst first
        while len(taken) < self.add and free.any():
            i = int(free.argmax())  # the worst candidate left
            taken.append(i)
            free &= ~cos[i, : cand.size]
        if not taken:
            worst = int(order[0])
            if worst in work:
                return None
            out.append(worst)  # all parallel to the set: the worst row still joins
            return out
        out.extend(int(cand[i]) for i in taken)
        return out
