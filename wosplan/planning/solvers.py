"""One joint's QP at fixed durations, and the solvers that settle it, in an order that is data.

Every solver has one method, ``solve(qp, effort) -> QPResult``: :class:`JointQP` is the joint's
problem (its structure, equality right-hand sides, bounds and equality optimum), :class:`Effort`
what it may spend. :func:`solve_joint` runs an ordered tuple of solvers until one settles the
joint. It trusts no solver's word: an answer counts only after an exact equality projection and a
check of every sample row (the reduced OSQP answer is also checked for optimality, KKT, by
:mod:`wosplan.planning.screened`), and an infeasibility verdict ends the joint only from a solver
that proves it (:attr:`proves_infeasibility`).

* :class:`ScreenedOSQP` - OSQP on the reduced QP over a working set of sample rows (the design's
  QP solver on binding joints, the default);
* :class:`ActiveSet` - the exact dual active set on the reduced QP: an optimum or a proof of
  infeasibility (what finishes after OSQP, or what goes first with ``qp_solver="active-set"``);
* :class:`FullOSQP` - OSQP on the whole QP, for what has no reduced form (long requests: large
  equalities or too many sample rows) or, at full effort, what neither reduced solver settled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Literal, Protocol

import numpy as np

from wosplan.errors import SolverError
from wosplan.planning.active_set import dual_active_set
from wosplan.planning.budget import Budget
from wosplan.planning.qp import FULL_OSQP_MAX_ITER, QPStructure
from wosplan.planning.screened import thread_pool

__all__ = [
    "DEFAULT_QP_SOLVER",
    "DEFAULT_SOLVERS",
    "FULL",
    "QUICK",
    "SEARCH_SOLVERS",
    "SOLVER_ORDERS",
    "ActiveSet",
    "Effort",
    "FullOSQP",
    "JointQP",
    "QPResult",
    "QPSolver",
    "QPStatus",
    "ScreenedOSQP",
    "Solver",
    "solve_joint",
]

QPSolver = Literal["active-set", "osqp"]
#: What solves a binding joint unless the planner is told otherwise: OSQP, as the design asks.
DEFAULT_QP_SOLVER: QPSolver = "osqp"

#: What one step of the dual active-set solver is charged, in OSQP iterations (effort budgets).
ACTIVE_SET_STEP_COST = 10


class QPStatus(Enum):
    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    GAVE_UP = "gave up"  # not settled within the effort, or an answer that failed the check
    SKIPPED = "skipped"  # not applicable to this joint at this effort


@dataclass(frozen=True)
class Effort:
    """What one joint's QP may spend.

    screened_iterations: OSQP iterations of the screened solver, all rounds (None: its pool's
    budget). active_set_steps: step cap of the dual active set. full_problem: OSQP on the whole QP
    also where a reduced form exists, with both its settings (else only where there is none, with
    its first setting). full_work: row-iterations full-problem OSQP may spend on the joint (None:
    as its settings allow). budget: the request's :class:`~wosplan.planning.budget.Budget`, shared
    by every joint and trial (None: unbounded); no solver starts work it does not cover.
    """

    screened_iterations: int | None
    active_set_steps: int
    full_problem: bool
    full_work: int | None = None
    budget: Budget | None = field(default=None, compare=False)

    def left(self) -> int | None:
        """Row-iterations the request's budget still covers (None: unbounded)."""
        return None if self.budget is None else self.budget.left()

    def charge(self, work: int) -> None:
        if self.budget is not None:
            self.budget.charge(work)

    def decline(self) -> None:
        """Mark the request's budget out (what is left covers no useful work)."""
        if self.budget is not None:
            self.budget.decline()


#: A request's own QP.
FULL = Effort(screened_iterations=None, active_set_steps=400, full_problem=True)
#: A quick look (policy search trials, the re-solve of a search's plan): a joint that the
#: reduced solvers do not settle counts as infeasible, and full-problem OSQP (long requests) stops
#: at ~0.1 s of work instead of 4000 iterations over 10^4..10^5 rows.
QUICK = Effort(screened_iterations=500, active_set_steps=60, full_problem=False, full_work=4_000_000)
#: Fewest OSQP iterations worth starting a full-problem solve for.
FULL_MIN_ITER = 50


@dataclass(frozen=True)
class JointQP:
    """One joint's QP: ``min x'Hx`` s.t. ``A_eq x = b``, ``lo <= S x <= hi`` on structure ``st``.

    x0: the equality-only optimum (the fast path's answer), vals0: its sample values ``S x0``.
    """

    st: QPStructure
    b: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    x0: np.ndarray
    vals0: np.ndarray

    def checked(self, x: np.ndarray) -> np.ndarray | None:
        """``x`` projected exactly onto the equalities, if it then meets every sample row."""
        x = self.st.project(self.b, x)
        return x if within(self.st.sample_values(x), self.lo, self.hi) else None

    def from_reduced(self, y: np.ndarray) -> np.ndarray | None:
        """:meth:`checked` of the coefficients of reduced coordinates ``y``."""
        return self.checked(self.x0 + self.st.reduced().Z @ y)


@dataclass(frozen=True)
class QPResult:
    """What a solver made of a joint: ``x`` (n,) when SOLVED (checked), the effort spent in OSQP
    iterations (:data:`ACTIVE_SET_STEP_COST` per active-set step), and which solver answered."""

    status: QPStatus
    x: np.ndarray | None
    iterations: int
    solver: str


class Solver(Protocol):
    name: str  # what a joint path reports
    proves_infeasibility: bool  # an INFEASIBLE verdict ends the joint (else the next solver runs)

    def solve(self, qp: JointQP, effort: Effort) -> QPResult: ...


class ScreenedOSQP:
    """OSQP on the reduced QP over a working set of rows (:mod:`wosplan.planning.screened`). Its
    infeasibility certificate holds only to OSQP's tolerance, so the next solver confirms it."""

    name = "osqp"
    proves_infeasibility = False

    def solve(self, qp: JointQP, effort: Effort) -> QPResult:
        if qp.st.reduced() is None:
            return QPResult(QPStatus.SKIPPED, None, 0, self.name)
        screened = qp.st.screened_osqp()
        iters, left = effort.screened_iterations, effort.left()
        if left is not None:  # an iteration costs at most the working set's capacity in rows
            cap = left // screened.capacity
            if cap <= 0:
                effort.decline()
                return QPResult(QPStatus.GAVE_UP, None, 0, self.name)
            iters = min(cap, (screened.pool or thread_pool()).budget if iters is None else iters)
        # OSQP problems: this thread's pool
        res = screened.solve(qp.vals0, qp.lo, qp.hi, budget=iters)
        effort.charge(res.iterations * screened.capacity)
        if res.status == "infeasible":
            return QPResult(QPStatus.INFEASIBLE, None, res.iterations, self.name)
        x = qp.from_reduced(res.y) if res.status == "solved" else None
        return QPResult(QPStatus.GAVE_UP if x is None else QPStatus.SOLVED, x, res.iterations, self.name)


class ActiveSet:
    """The exact dual active set on the reduced QP (:mod:`wosplan.planning.active_set`)."""

    name = "active-set"
    proves_infeasibility = True

    def solve(self, qp: JointQP, effort: Effort) -> QPResult:
        rq = qp.st.reduced()
        if rq is None:
            return QPResult(QPStatus.SKIPPED, None, 0, self.name)
        rows, steps, left = rq.G.shape[0], effort.active_set_steps, effort.left()
        if left is not None:  # a step checks every row
            steps = min(steps, left // max(rows, 1))
            if steps <= 0:
                effort.decline()
                return QPResult(QPStatus.GAVE_UP, None, 0, self.name)
        res = dual_active_set(rq, qp.vals0, qp.lo, qp.hi, max_steps=steps)
        effort.charge(res.steps * rows)
        spent = res.steps * ACTIVE_SET_STEP_COST
        if res.status == "infeasible":
            return QPResult(QPStatus.INFEASIBLE, None, spent, self.name)
        x = qp.from_reduced(res.y) if res.status == "solved" else None
        return QPResult(QPStatus.GAVE_UP if x is None else QPStatus.SOLVED, x, spent, self.name)


_NO_TIME_LIMIT = 1e10  # OSQP's own default


class FullOSQP:
    """OSQP on the whole QP (:meth:`QPStructure.full_osqp`, set up once per structure), warm from
    the equality optimum. Its settings are tried in turn (adaptive rho, then fixed rho at full
    effort); a polished answer within the limits ends the search, else the cheapest answer within
    the limits (an unpolished one is near, not at, the optimum) is the joint's."""

    name = "osqp"
    proves_infeasibility = True

    def solve(self, qp: JointQP, effort: Effort) -> QPResult:
        st = qp.st
        if st.reduced() is not None and not effort.full_problem:
            return QPResult(QPStatus.SKIPPED, None, 0, self.name)
        st.prepare_qp()
        lower, upper = np.concatenate((qp.b, qp.lo)), np.concatenate((qp.b, qp.hi))
        m = lower.size
        spent, found, proof = 0, [], False
        for fixed_rho in (False, True) if effort.full_problem else (False,):
            # what this solve may spend: its setting's iterations, within the joint's and the
            # request's work (an iteration costs ~ every row), and the request's deadline
            if effort.budget is not None and effort.budget.out():
                break  # the deadline may pass during the first setting's solve
            max_iter = FULL_OSQP_MAX_ITER[fixed_rho]
            if effort.full_work is not None:
                max_iter = min(max_iter, (effort.full_work - spent * m) // m)
            left = effort.left()
            if left is not None and left // m < FULL_MIN_ITER:
                effort.decline()  # the request's budget cannot pay for a useful solve
                break
            if left is not None:
                max_iter = min(max_iter, left // m)
            if max_iter < FULL_MIN_ITER:
                break
            seconds = None if effort.budget is None else effort.budget.seconds_left()
            prob = st.full_osqp(fixed_rho)
            try:
                prob.update(l=lower, u=upper)
                # every solve sets both, so no solve depends on what the one before it was allowed
                limit = _NO_TIME_LIMIT if seconds is None else max(seconds, 1e-6)  # 0: no limit
                prob.update_settings(max_iter=int(max_iter), time_limit=limit)
                prob.warm_start(x=qp.x0)
                res = prob.solve(raise_error=False)
            except Exception as exc:  # osqp raises its own ValueError/OSQPException types
                raise SolverError(f"OSQP failed: {exc}") from exc
            spent += int(res.info.iter)
            effort.charge(int(res.info.iter) * m)
            status = res.info.status
            if res.x is None or not np.all(np.isfinite(res.x)):
                continue
            if status.startswith(("primal infeasible", "dual infeasible")) and not status.endswith(
                "inaccurate"
            ):
                proof = True
                break
            x = qp.checked(res.x)
            if x is None:
                continue
            found.append(x)
            if status == "solved" and getattr(res.info, "status_polish", 1) == 1:
                break
        if found:
            costs = [float(x @ (st.H @ x)) for x in found]
            return QPResult(QPStatus.SOLVED, found[int(np.argmin(costs))], spent, self.name)
        return QPResult(QPStatus.INFEASIBLE if proof else QPStatus.GAVE_UP, None, spent, self.name)


#: The solver orders ``qp_solver`` names: OSQP first (the design's), or the exact active set
#: first (a little faster on small problems). Full-problem OSQP ends both.
SOLVER_ORDERS: dict[str, tuple[Solver, ...]] = {
    "osqp": (ScreenedOSQP(), ActiveSet(), FullOSQP()),
    "active-set": (ActiveSet(), FullOSQP()),
}
DEFAULT_SOLVERS = SOLVER_ORDERS[DEFAULT_QP_SOLVER]
#: What the policy searches' QP trials use, whatever ``qp_solver`` is: the exact active set proves
#: infeasibility outright and is charged per step, so the scale a search finds does not depend on
#: the configured solver (:mod:`wosplan.planning.policies`).
SEARCH_SOLVERS = SOLVER_ORDERS["active-set"]


def solve_joint(qp: JointQP, solvers: tuple[Solver, ...], effort: Effort) -> QPResult:
    """Run ``solvers`` in order until one settles the joint (SOLVED, or INFEASIBLE from a solver
    that proves it). Returns that result with the effort of every solver that ran, or the verdict
    of the last one that ran (GAVE_UP or an unproved INFEASIBLE: not settled)."""
    spent = 0
    last = QPResult(QPStatus.GAVE_UP, None, 0, solvers[0].name)
    for solver in solvers:
        if effort.budget is not None and effort.budget.out():
            break  # the request's budget ran out: not settled
        res = solver.solve(qp, effort)
        if res.status is QPStatus.SKIPPED:
            continue
        spent += res.iterations
        last = res
        proved = res.status is QPStatus.INFEASIBLE and solver.proves_infeasibility
        if res.status is QPStatus.SOLVED or proved:
            break
    return QPResult(last.status, last.x, spent, last.solver)


def within(vals: np.ndarray, lo: np.ndarray, hi: np.ndarray, rtol: float = 1e-6) -> bool:
    """Whether scaled sample values lie within their bounds, with a relative slack."""
    slack = rtol * (1.0 + np.abs(hi))
    return bool(np.all(vals <= hi + slack) and np.all(vals >= lo - slack))
