"""The min-jerk multi-segment planner: validate -> attempt -> policy.

Building a problem (:class:`~wosplan.planning.qp.QPStructure`, cached by durations) is separate
from solving it (:meth:`Planner.solve`, a :class:`Solution` saying whether it was found;
:meth:`Planner.plan` raises instead). One attempt at fixed durations takes the fast path (the
equality-only optimum) for every joint and settles a joint that breaks a limit with the solver
order (:mod:`wosplan.planning.solvers`); the policies work over attempts (:mod:`.policies`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

from wosplan.errors import InfeasibleError
from wosplan.planning import policies
from wosplan.planning.budget import Budget
from wosplan.planning.cache import ByteLRU
from wosplan.planning.inputs import InfeasiblePolicy, PlannerOptions, validate_request
from wosplan.planning.limits import JointLimits
from wosplan.planning.policies import FAST_LOOK, REQUEST, Look, Outcome, Stop, TailPolicy
from wosplan.planning.qp import QPStructure, hull_bounds
from wosplan.planning.solvers import (
    DEFAULT_QP_SOLVER,
    SEARCH_SOLVERS,
    SOLVER_ORDERS,
    JointQP,
    QPSolver,
    QPStatus,
    solve_joint,
)
from wosplan.planning.trajectory import Trajectory

__all__ = ["DEFAULT_QP_SOLVER", "InfeasiblePolicy", "Planner", "PlannerOptions", "QPSolver", "Solution"]

#: Relative slack on the sampled limits, and absolute floor (scaled units).
_LIMIT_RTOL = 1e-9


@dataclass
class Solution:
    """The outcome of one planning request.

    found: whether a trajectory within all limits was found.
    trajectory: the planned trajectory (``None`` when not found).
    path: ``fast`` (equality-only optimum, exact when no limit binds), ``qp`` (every joint needed
        the QP) or ``mixed``; ``joint_paths`` gives it per joint: ``fast``, or the solver that
        produced the joint's answer (or its verdict), ``active-set`` or ``osqp``.
    durations: the segment durations used [s] (after any policy). requested_durations: as asked.
    policy: ``on_infeasible`` as asked; applied: ``none``, ``stretch`` or ``tail``; scale: the
    uniform duration scale (1.0 unless stretched); tail_extension: the last segment's lengthening [s].
    waypoint_error: largest |q(T_i) - d_i| over joints and waypoints [rad].
    error: the :class:`InfeasibleError` when not found.
    timing: ``build_ms`` (structures), ``solve_ms`` (QP work), ``total_ms`` (and ``resolve_ms``
        when a search's plan was solved again).
    qp_effort: QP work of the answer, in OSQP iterations (an active-set step counts
        :data:`~wosplan.planning.solvers.ACTIVE_SET_STEP_COST`). searches: policy trials made.
    work: QP work of the whole request, every trial, in row-iterations (what its budget counts,
        :mod:`wosplan.planning.budget`). budget_out: ``effort``, ``deadline`` or ``interrupted``
        when the request's budget ran out (a search then stopped early: its best scale so far, or
        not found), else None.
    """

    found: bool
    trajectory: Trajectory | None
    path: str
    joint_paths: tuple[str, ...]
    durations: np.ndarray
    requested_durations: np.ndarray
    policy: str = "reject"
    applied: str = "none"
    scale: float = 1.0
    tail_extension: float = 0.0
    waypoint_error: float = 0.0
    error: InfeasibleError | None = None
    timing: dict[str, float] = field(default_factory=dict)
    qp_effort: int = 0
    searches: int = 0
    work: int = 0
    budget_out: str | None = None


@dataclass
class Attempt:
    """One solve at fixed durations: whether every joint is within limits, coefficients ``X`` (n,
    dof), joint paths, failure, QP effort, the fast maps' trajectory tables (None when rebuilt from
    X), whether a search's QP trial settled it, whether it failed with the budget spent."""

    ok: bool
    X: np.ndarray | None
    joint_paths: list[str]
    error: InfeasibleError | None
    qp_effort: int = 0
    tables: np.ndarray | None = None
    searched: bool = False
    out_of_budget: bool = False


@dataclass(frozen=True)
class _Request:
    """A validated request: initial q, qd, qdd (rows), waypoints, the timing it accumulates, and
    its budget (None: unbounded)."""

    init: np.ndarray
    W: np.ndarray
    timing: dict[str, float]
    budget: Budget | None = None


class Planner:
    """Plans min-jerk piecewise-polynomial trajectories through joint waypoints for one arm.

    limits: the arm's joint limits. options: :class:`~wosplan.planning.inputs.PlannerOptions`;
    each of its fields may also be given as a keyword (``Planner(limits, degree=5,
    control_hz=100.0, qp_solver="osqp")``), overriding ``options``.

    Not thread-safe: use one planner per planning thread (the daemon plans each robot's requests
    one at a time).
    """

    def __init__(self, limits: JointLimits, options: PlannerOptions | None = None, **overrides: Any) -> None:
        opts = PlannerOptions.with_overrides(options, overrides)
        self.options = opts
        self.limits = limits
        self.degree = int(opts.degree)
        self.control_hz = float(opts.control_hz)
        self.cost = opts.cost
        self.max_waypoints = opts.max_waypoints
        self.between_ticks = bool(opts.between_ticks)
        self.qp_solver = opts.qp_solver
        self.solvers = SOLVER_ORDERS[opts.qp_solver]
        #: QP structures by durations (:mod:`wosplan.planning.cache`)
        self.structures: ByteLRU[QPStructure] = ByteLRU(opts.cache_bytes)
        self.tail = TailPolicy()
        self.warmed = 0  # structures built ahead of use (:meth:`warm`)
        #: asked whenever a request's budget is (:class:`~wosplan.planning.budget.Budget`): True
        #: ends the request's searches as a spent budget does (None: never)
        self.interrupt: Callable[[], bool] | None = None
        self._with_jerk = limits.j_max is not None
        self._hull_bounds = hull_bounds(limits, self.degree + 1, self._with_jerk)

    @property
    def dof(self) -> int:
        return self.limits.dof

    @property
    def cache_hits(self) -> int:
        return self.structures.hits

    @property
    def cache_misses(self) -> int:
        return self.structures.misses

    def structure(self, durations: np.ndarray, key: bytes | None = None) -> QPStructure:
        """The (cached) QP structure for these durations (``key``: ``durations.tobytes()`` if the
        caller has it already)."""
        key = durations.tobytes() if key is None else key
        st = self.structures.get(key)
        return self._new_structure(durations, key) if st is None else st

    def warm(self, durations: np.ndarray) -> bool:
        """Build the structure for ``durations`` with its fast maps unless cached (idle time: a stream's
        next request finds it ready); counted in ``warmed``, not as a lookup. Whether it built one."""
        D = np.asarray(durations, dtype=float)
        key = D.tobytes()
        if self.structures.peek(key) is not None:
            return False
        self._new_structure(D, key, maps=True)
        self.warmed += 1
        return True

    def _new_structure(self, D: np.ndarray, key: bytes, *, maps: bool = False) -> QPStructure:
        st = QPStructure(D, self.degree, self.control_hz, self.cost, self._with_jerk, hull=self.between_ticks)
        if maps:
            st.fast_maps(warm=True)
        self.structures.put(key, st, st.nbytes())
        return st

    def validate(
        self, initial: np.ndarray, waypoints: np.ndarray, durations: np.ndarray, policy: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`~wosplan.planning.inputs.validate_request` with this planner's options."""
        return validate_request(self.options, self.limits, initial, waypoints, durations, policy)

    # -- solving -----------------------------------------------------------------------------------
    def plan(
        self,
        initial: np.ndarray,
        waypoints: np.ndarray,
        durations: np.ndarray,
        *,
        start_time: float = 0.0,
        policy: InfeasiblePolicy = "reject",
        budget: Budget | None = None,
    ) -> Solution:
        """Like :meth:`solve`, but raises the :class:`InfeasibleError` when nothing was found."""
        sol = self.solve(initial, waypoints, durations, start_time=start_time, policy=policy, budget=budget)
        if not sol.found:
            raise sol.error  # type: ignore[misc]
        return sol

    def solve(
        self,
        initial: np.ndarray,
        waypoints: np.ndarray,
        durations: np.ndarray,
        *,
        start_time: float = 0.0,
        policy: InfeasiblePolicy = "reject",
        budget: Budget | None = None,
    ) -> Solution:
        """Plan from ``initial`` through ``waypoints`` with ``durations``.

        initial: (3, dof) q [rad], qd [rad/s], qdd [rad/s²] at ``start_time``.
        waypoints: (N, dof) joint positions d_i [rad]. durations: (N,) time to reach each from the
        previous [s]. start_time: robot-clock time of the first sample, a dispatcher tick [s].
        policy: what to do when the limits cannot be met (``reject``, ``stretch``, ``tail``).
        budget: what the request may still spend, shared by a caller that plans one request several
        times (linear mode's rounds); None: a fresh one from the options.

        Raises :class:`ValidationError` for malformed input (and :class:`InfeasibleError` for a
        waypoint outside the position limits); limit infeasibility is reported in the Solution."""
        t0 = time.perf_counter()
        init, W, D = self.validate(initial, waypoints, durations, policy)
        if budget is None:
            budget = Budget(self.options.work_budget, self.options.deadline_s, t0, self.interrupt)
        req = _Request(init, W, {"build_ms": 0.0, "solve_ms": 0.0}, budget)
        solve_at = partial(self._attempt, req)
        stop = Stop(1.0 / self.control_hz, self.degree + 1, self.limits.a_max, init[1], self.limits.v_max)
        # tail looks fast-path only: a stream's buffer nearly always breaks a limit in its last
        # (stop) segment, and proving that with the QP would cost more than the tail search
        optimum = partial(self._optimum, req)
        out = self.tail.predicted(solve_at, D, optimum, stop) if policy == "tail" else None
        if out is None:
            first = solve_at(D, FAST_LOOK if policy == "tail" else REQUEST)
            if first.ok:
                out = Outcome(D, first)
            elif policy == "tail":
                out = self.tail.run(solve_at, D, first, stop)
            else:
                search = policies.stretch if policy == "stretch" else policies.reject
                out = search(solve_at, D, first, budget)
        policies.resolve_search_plan(solve_at, out, req.timing, self.solvers != SEARCH_SOLVERS)
        req.timing["total_ms"] = (time.perf_counter() - t0) * 1e3
        if budget.reason is not None and not out.attempt.ok and out.attempt.error is not None:
            budget.explain(out.attempt.error, retract=policies.NO_SCALE_WORKS)
        return self._solution(req, D, policy, out, start_time)

    def attempt(
        self, initial: np.ndarray, waypoints: np.ndarray, durations: np.ndarray, look: Look = REQUEST
    ) -> Attempt:
        """One attempt at fixed durations, no policy (what every policy trial is)."""
        init, W, D = self.validate(initial, waypoints, durations, "reject")
        return self._attempt(_Request(init, W, {"build_ms": 0.0, "solve_ms": 0.0}), D, look)

    def fast_min_scale(
        self, initial: np.ndarray, waypoints: np.ndarray, durations: np.ndarray
    ) -> float | None:
        """The smallest uniform duration scale (to 0.1 %) at which the equality-only optimum meets
        every limit, no QP (None beyond :data:`~wosplan.planning.policies.MAX_SCALE`)."""
        init, W, D = self.validate(initial, waypoints, durations, "reject")
        solve_at = partial(self._attempt, _Request(init, W, {"build_ms": 0.0, "solve_ms": 0.0}))
        return policies.search_scale(solve_at, D, refine=False, qp_fallback=False)[0]

    def _solution(
        self, req: _Request, D: np.ndarray, policy: str, out: Outcome, start_time: float
    ) -> Solution:
        att = out.attempt
        paths = tuple(att.joint_paths)
        n_fast = paths.count("fast")
        kw = dict(
            path="fast" if n_fast == len(paths) else ("qp" if n_fast == 0 else "mixed"),
            joint_paths=paths,
            durations=out.durations,
            requested_durations=D,
            policy=policy,
            applied=out.applied,
            scale=out.scale,
            tail_extension=out.tail_extension,
            timing=req.timing,
            qp_effort=att.qp_effort,
            searches=out.searches,
            work=req.budget.spent,
            budget_out=req.budget.reason,
        )
        if not att.ok:
            return Solution(found=False, trajectory=None, error=att.error, **kw)
        used = out.durations
        coeffs = att.X.reshape(used.size, self.degree + 1, self.dof)
        state = np.zeros((4, self.dof))
        state[: req.init.shape[0]] = req.init
        traj = Trajectory(start_time, used, coeffs, initial_state=state, tables=att.tables)
        wp_err = float(np.abs(coeffs.sum(axis=1) - req.W).max())
        return Solution(found=True, trajectory=traj, waypoint_error=wp_err, **kw)

    def _optimum(self, req: _Request, D: np.ndarray) -> np.ndarray:
        """The equality optimum's coefficients at ``D`` (the fast path's product, no limit check)."""
        st = self.structure(D)
        b = st.rhs(req.init[0], req.init[1], req.init[2], req.W)
        maps = st.fast_maps()
        return st.rhs_optimum(b) if maps is None else maps[0][maps[1] + maps[2] :] @ b

    # -- one attempt at fixed durations ----------------------------------------------------------
    def _attempt(self, req: _Request, D: np.ndarray, look: Look) -> Attempt:
        """Solve at fixed durations ``D``: the fast path for every joint, the QP (as ``look``
        allows) for the joints whose equality optimum breaks a limit, worst first."""
        q0, qd0, qdd0 = req.init[0], req.init[1], req.init[2]
        timing = req.timing
        tb = time.perf_counter()
        key = D.tobytes()
        st = self.structure(D, key)
        ts = time.perf_counter()
        timing["build_ms"] += (ts - tb) * 1e3
        b = st.rhs(q0, qd0, qdd0, req.W)
        fresh = st._fast_maps is None  # else a pure fast-map use: the structure cannot grow
        maps = st.fast_maps()
        vals = None
        if maps is not None:  # dense: sample values, trajectory tables and coefficients from b
            F, rows, n_tab = maps
            Y = F @ b
            vals, tables, X = Y[:rows], Y[rows : rows + n_tab], Y[rows + n_tab :]
        else:
            tables = None
            X = st.rhs_optimum(b)
            # new durations: a whole-segment hull test, then (a bare trial) a test at the waypoints,
            # which need no sample rows at all
            if not st.hull_within(X, *self._hull_bounds):
                bare = not (look.qp or look.locate)
                if bare and (j := st.breach(X, self.limits, req.init)) is not None:
                    return Attempt(False, X, ["fast"] * self.dof, InfeasibleError("infeasible", joint=j))
                vals = st.sample_values(X)
        if vals is None:
            within = True
        else:
            lo, hi, lo_t, hi_t = st.limit_bounds(self.limits, _LIMIT_RTOL)
            within = vals.size == 0 or bool((vals <= hi_t).all() and (vals >= lo_t).all())
        if not within:  # the bounds widened to include the initial state (see QPStructure.bounds)
            lo, hi, lo_t, hi_t = st.bounds(self.limits, q0, qd0, qdd0, _LIMIT_RTOL)
            within = bool((vals <= hi_t).all() and (vals >= lo_t).all())
        if within:
            bad_joints = ()
        else:
            excess = np.maximum(vals - hi, lo - vals) / (1.0 + np.abs(hi))
            worst = excess.max(axis=0)
            # worst joint first: one infeasible joint settles the attempt, so find it early
            bad_joints = [int(j) for j in np.argsort(-worst) if worst[j] > _LIMIT_RTOL]
        paths = ["fast"] * self.dof
        effort = 0
        error = None
        solvers = SEARCH_SOLVERS if look.search else self.solvers
        qp_effort = look.effort
        unbuilt = False
        if look.qp and len(bad_joints) and req.budget is not None:
            qp_effort = dataclasses.replace(qp_effort, budget=req.budget)
            unbuilt = st._reduced is None
        for j in bad_joints:
            if look.qp:
                st.prepare_qp()
                qp = JointQP(st, b[:, j], lo[:, j], hi[:, j], X[:, j], vals[:, j])
                res = solve_joint(qp, solvers, qp_effort)
                paths[j] = res.solver
                effort += res.iterations
                if res.status is QPStatus.SOLVED:
                    X[:, j] = res.x
                    continue
            if look.locate:
                error = st.violation(self.limits, j, vals[:, j], lo[:, j], hi[:, j])
            else:
                error = InfeasibleError("infeasible", joint=int(j))
            break
        if unbuilt and st._reduced:
            # the reduced rows G = S Z were built for this trial: charged as one pass over their
            # entries (at new durations a search's trial costs this more than its QP iterations)
            req.budget.charge(st.rows.values.shape[0] * (st.n - st.m_eq))
        timing["solve_ms"] += (time.perf_counter() - ts) * 1e3
        if fresh or len(bad_joints):
            self.structures.resize(key, st, st.nbytes())  # structures grow as they are used
        if len(bad_joints):
            tables = None  # the QP changed some joints: the tables are rebuilt from X
        searched = look.search and look.qp and len(bad_joints) > 0
        # a failure with the budget spent: the searches stop (a success never pays for the check)
        out = error is not None and req.budget is not None and req.budget.out()
        return Attempt(error is None, X, paths, error, effort, tables, searched, out)
