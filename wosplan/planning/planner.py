"""The min-jerk multi-segment planner: validation, fast path, OSQP, and infeasibility policies.

Building a problem (:class:`~wosplan.planning.qp.QPStructure`, cached by durations) is separate
from solving it (:meth:`Planner.solve`, which returns a :class:`Solution` saying whether it was
found). :meth:`Planner.plan` is the raising form.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from wosplan.errors import InfeasibleError, SolverError, ValidationError
from wosplan.planning.active_set import dual_active_set
from wosplan.planning.limits import JointLimits
from wosplan.planning.qp import CostKind, QPStructure, hull_bounds
from wosplan.planning.trajectory import Trajectory

__all__ = ["InfeasiblePolicy", "Planner", "QPSolver", "Solution"]

InfeasiblePolicy = Literal["reject", "stretch", "tail"]
QPSolver = Literal["active-set", "osqp"]
#: What solves a binding joint unless the planner is told otherwise (issue 3: OSQP).
DEFAULT_QP_SOLVER: QPSolver = "osqp"
_POLICIES = ("reject", "stretch", "tail")

#: Relative slack on the sampled limits, and absolute floor (scaled units).
_LIMIT_RTOL = 1e-9
#: Largest uniform duration scale the stretch search tries.
MAX_SCALE = 64.0
#: OSQP iterations the min_scale refinement may spend before it settles for the best scale so far.
REFINE_ITER_BUDGET = 8_000
#: Step cap of the dual active-set solver in quick looks (policy search trials, robust = 0).
QUICK_ACTIVE_SET_STEPS = 60
#: What settles binding joints in the policy searches' trials, whatever ``qp_solver`` is: the
#: exact active set proves infeasibility outright and is charged per step against the searches'
#: budgets, so the scale a search finds does not depend on the solver. A plan a search found is
#: solved again by ``qp_solver`` at the durations found (:meth:`Planner.solve`).
SEARCH_SOLVER: QPSolver = "active-set"
#: OSQP iterations a quick look (robust = 0) may spend on one joint's screened OSQP solve.
QUICK_OSQP_BUDGET = 500
#: What one step of the dual active-set solver is charged against search budgets, in OSQP iterations.
ACTIVE_SET_STEP_COST = 10
#: Grid of the ``tail`` policy's stretch fallback: scales (1 + step)^k.
TAIL_STRETCH_STEP = 0.01
#: Largest tail the tail policy tries before it falls back to stretch [s].
MAX_TAIL = 10.0


@dataclass
class Solution:
    """The outcome of one planning request.

    found: whether a trajectory within all limits was found.
    trajectory: the planned trajectory (``None`` when not found).
    path: ``fast`` (equality-only optimum, exact when no limit binds), ``qp`` (every joint needed
        the QP) or ``mixed``; ``joint_paths`` gives it per joint: ``fast``, or the solver that
        produced the joint's answer, ``active-set`` or ``osqp``.
    durations: the segment durations used [s] (after any policy). requested_durations: as asked.
    policy: the ``on_infeasible`` policy asked; applied: ``none``, ``stretch`` or ``tail``.
    scale: uniform duration scale applied (1.0 unless stretched).
    tail_extension: how much the last segment was lengthened [s] (0.0 unless tail).
    waypoint_error: largest |q(T_i) - d_i| over joints and waypoints [rad].
    error: the :class:`InfeasibleError` when not found.
    timing: ``build_ms`` (structures), ``solve_ms`` (QP work), ``total_ms``; ``osqp_iters``.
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
    osqp_iters: int = 0
    searches: int = 0


class _InfeasibleError(Exception):
    """Internal: a solver proved one joint's QP infeasible."""


@dataclass
class _Attempt:
    """Internal: one solve at fixed durations."""

    ok: bool
    X: np.ndarray | None
    joint_paths: list[str]
    error: InfeasibleError | None
    osqp_iters: int = 0
    tables: np.ndarray | None = None
    solver: QPSolver = "active-set"  # what settled the binding joints first (the attempt's ``solver``)


class Planner:
    """Plans min-jerk piecewise-polynomial trajectories through joint waypoints for one arm.

    limits: the arm's joint limits. degree: polynomial degree L (>= 4). control_hz: rate of the
    inequality samples, the dispatcher's rate [Hz]. cost: ``exact`` jerk integral or the paper's
    ``sampled`` sum. max_waypoints: cap on N. cache_size: QP structures kept (by durations).
    cache_bytes: memory the kept structures may hold [bytes] (their arrays and OSQP set-ups, as
    measured when used); the least recently used go first when either cap is reached.
    between_ticks: also keep velocity and acceleration within their limits between the control
    ticks (convex-hull rows, default), not only at them as the paper does; a realtime tick that
    runs late samples between the ticks.
    qp_solver: what solves a joint whose equality optimum breaks a limit: ``osqp`` (default, as the
    paper and issue 3 ask: OSQP on the QP with its equalities eliminated, over a working set of
    sample rows, :mod:`wosplan.planning.screened`; the exact active-set solver finishes what OSQP
    does not settle) or ``active-set`` (the exact dual active-set solver first, which is a little
    faster, :mod:`wosplan.planning.active_set`). See :meth:`_qp_joint`.

    Not thread-safe: use one planner per planning thread (the daemon plans each robot's requests
    one at a time).
    """

    def __init__(
        self,
        limits: JointLimits,
        *,
        degree: int = 5,
        control_hz: float = 100.0,
        cost: CostKind = "exact",
        max_waypoints: int = 10_000,
        cache_size: int = 256,
        cache_bytes: int = 48 * 2**20,
        between_ticks: bool = True,
        qp_solver: QPSolver = DEFAULT_QP_SOLVER,
    ) -> None:
        if not isinstance(degree, int | np.integer) or degree < 4:
            raise ValidationError(
                f"degree must be an integer >= 4, got {degree!r}", field="degree", value=degree
            )
        if not (isinstance(control_hz, int | float) and math.isfinite(control_hz) and control_hz > 0):
            raise ValidationError(
                f"control_hz must be a positive number, got {control_hz!r}", field="control_hz"
            )
        if cost not in ("exact", "sampled"):
            raise ValidationError(f"cost must be 'exact' or 'sampled', got {cost!r}", field="cost")
        if not (isinstance(max_waypoints, int) and max_waypoints >= 1):
            raise ValidationError("max_waypoints must be an integer >= 1", field="max_waypoints")
        self.limits = limits
        self.degree = int(degree)
        self.control_hz = float(control_hz)
        self.cost = cost
        self.max_waypoints = max_waypoints
        self.cache_size = cache_size
        self.cache_bytes = cache_bytes
        self._cache: OrderedDict[bytes, QPStructure] = OrderedDict()
        self._cache_sizes: dict[bytes, int] = {}
        self.cached_bytes = 0
        self._last_stretch_k = 1  # where the tail policy's stretch search starts (streams repeat)
        self._last_applied = "none"  # what the tail policy applied last
        self.cache_hits = 0
        self.cache_misses = 0
        self._with_jerk = limits.j_max is not None
        self.between_ticks = bool(between_ticks)
        if qp_solver not in ("active-set", "osqp"):
            raise ValidationError(
                f"qp_solver must be 'active-set' or 'osqp', got {qp_solver!r}", field="qp_solver"
            )
        self.qp_solver = qp_solver
        self._hull_bounds = hull_bounds(limits, self.degree + 1, self._with_jerk)

    @property
    def dof(self) -> int:
        return self.limits.dof

    # -- structure cache -------------------------------------------------------------------------
    def structure(self, durations: np.ndarray, key: bytes | None = None) -> QPStructure:
        """The (cached) QP structure for these durations (``key``: ``durations.tobytes()`` if the
        caller has it already)."""
        if key is None:
            key = durations.tobytes()
        st = self._cache.get(key)
        if st is not None:
            self._cache.move_to_end(key)
            self.cache_hits += 1
            return st
        self.cache_misses += 1
        st = QPStructure(
            durations, self.degree, self.control_hz, self.cost, self._with_jerk, hull=self.between_ticks
        )
        self._cache[key] = st
        self._account(key, st)
        return st

    def _account(self, key: bytes, st: QPStructure) -> None:
        """Re-measure a structure after use (they grow: sample matrices, solution maps, OSQP
        set-ups), then evict the least recently used beyond ``cache_size`` / ``cache_bytes``."""
        if self._cache.get(key) is not st:
            return  # already evicted
        size = st.nbytes()
        self.cached_bytes += size - self._cache_sizes.get(key, 0)
        self._cache_sizes[key] = size
        while len(self._cache) > 1 and (
            len(self._cache) > self.cache_size or self.cached_bytes > self.cache_bytes
        ):
            old, _ = self._cache.popitem(last=False)
            self.cached_bytes -= self._cache_sizes.pop(old)

    # -- validation ------------------------------------------------------------------------------
    def validate(
        self, initial: np.ndarray, waypoints: np.ndarray, durations: np.ndarray, policy: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Check shapes, finiteness, durations and position limits; return float arrays.

        initial: (3, dof) or (4, dof) rows q, qd, qdd [, jerk]. waypoints: (N, dof) [rad].
        durations: (N,) [s]. Raises :class:`ValidationError` or :class:`InfeasibleError`.
        """
        dof = self.dof
        try:
            init = np.asarray(initial, dtype=float)
            W = np.asarray(waypoints, dtype=float)
            D = np.asarray(durations, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValidationError(f"initial state, waypoints and durations must be numeric: {exc}") from exc
        if init.ndim != 2 or init.shape[0] not in (3, 4) or init.shape[1] != dof:
            raise ValidationError(
                f"initial state must have shape (3, {dof}) (q, qd, qdd), got {init.shape}", field="initial"
            )
        if not np.isfinite(init[:3]).all():
            raise ValidationError("initial state must be finite", field="initial")
        if D.ndim != 1 or D.size == 0:
            raise ValidationError("durations must be a non-empty list", field="durations")
        N = D.size
        if self.max_waypoints < N:
            raise ValidationError(
                f"{N} waypoints is more than the cap of {self.max_waypoints}",
                field="waypoints",
                count=N,
                cap=self.max_waypoints,
            )
        if W.ndim != 2 or W.shape != (N, dof):
            raise ValidationError(
                f"waypoints must have shape ({N}, {dof}) to match {N} durations and {dof} joints, "
                f"got {W.shape}",
                field="waypoints",
            )
        lim = self.limits
        dt = 1.0 / self.control_hz
        d_lo = dt - 1e-9
        if (
            # NaN compares False, and inf fails the bound: both fall to the detailed checks below
            all(d_lo <= d < math.inf for d in D.tolist())
            and (lim.q_min <= W).all()
            and (lim.q_max >= W).all()
            and policy in _POLICIES
            and (self.degree > 4 or N > 1)
        ):
            return init, W, D  # the common case: all checks pass (each is repeated below on failure)
        bad = np.argwhere(~np.isfinite(W)) if not np.isfinite(W).all() else ()
        if len(bad):
            i, j = (int(v) for v in bad[0])
            raise ValidationError(
                f"waypoint {i} joint {j} is {W[i, j]}; every value must be finite",
                field=f"waypoints[{i}][{j}]",
                waypoint=i,
                joint=j,
            )
        bad_d = (
            np.nonzero(~np.isfinite(D) | (D <= 0))[0] if not (np.isfinite(D).all() and D.min() > 0) else ()
        )
        if len(bad_d):
            i = int(bad_d[0])
            raise ValidationError(
                f"duration of waypoint {i} is {D[i]}; durations must be finite and > 0 [s]",
                field=f"durations[{i}]",
                waypoint=i,
                value=float(D[i]),
            )
        if D.min() < d_lo:
            i = int(np.argmin(D))
            # the limits are kept at the control ticks: a segment shorter than one tick has no tick
            # inside it, so nothing would bound it (and policy searches on it blow up)
            raise ValidationError(
                f"duration of waypoint {i} is {D[i]:.6g} s, shorter than one control period of this "
                f"robot ({dt:.6g} s at {self.control_hz:g} Hz); waypoints must be at least one "
                "dispatcher tick apart",
                field=f"durations[{i}]",
                waypoint=i,
                value=float(D[i]),
                bound=dt,
            )
        if self.degree == 4 and N < 2:
            raise ValidationError(
                "degree 4 cannot meet the 6 boundary conditions of a single segment; "
                "use degree >= 5 or at least 2 waypoints",
                field="degree",
            )
        if policy not in _POLICIES:
            raise ValidationError(
                f"on_infeasible must be one of {', '.join(_POLICIES)}; got {policy!r}", field="on_infeasible"
            )
        outside = (lim.q_min > W) | (lim.q_max < W)
        out = np.argwhere(outside) if outside.any() else ()
        if len(out):
            i, j = (int(v) for v in out[0])
            raise InfeasibleError(
                f"waypoint {i}: {lim.joint_name(j)} = {W[i, j]:.6g} rad is outside its position limits "
                f"[{lim.q_min[j]:.6g}, {lim.q_max[j]:.6g}]; no timing can fix that",
                joint=j,
                joint_name=lim.joint_name(j),
                segment=i,
                limit="position",
                value=float(W[i, j]),
                bound=float(lim.q_max[j] if W[i, j] > lim.q_max[j] else lim.q_min[j]),
                min_scale=None,
            )
        return init, W, D

    # -- solving -----------------------------------------------------------------------------------
    def plan(
        self,
        initial: np.ndarray,
        waypoints: np.ndarray,
        durations: np.ndarray,
        *,
        start_time: float = 0.0,
        policy: InfeasiblePolicy = "reject",
    ) -> Solution:
        """Like :meth:`solve`, but raises the :class:`InfeasibleError` when nothing was found."""
        sol = self.solve(initial, waypoints, durations, start_time=start_time, policy=policy)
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
    ) -> Solution:
        """Plan from ``initial`` through ``waypoints`` with ``durations``.

        initial: (3, dof) q [rad], qd [rad/s], qdd [rad/s²] at ``start_time``.
        waypoints: (N, dof) joint positions d_i [rad]. durations: (N,) time to reach each from the
        previous [s]. start_time: robot-clock time of the first sample, a dispatcher tick [s].
        policy: what to do when the limits cannot be met (``reject``, ``stretch``, ``tail``).

        Raises :class:`ValidationError` for malformed input (and :class:`InfeasibleError` for a
        waypoint outside the position limits); limit infeasibility is reported in the Solution.
        """
        t0 = time.perf_counter()
        init, W, D = self.validate(initial, waypoints, durations, policy)
        q0, qd0, qdd0 = init[0], init[1], init[2]
        timing = {"build_ms": 0.0, "solve_ms": 0.0}
        searches = 0
        # Under `tail`, the first look is fast-path only: a stream's buffer nearly always breaks a
        # limit in its last (stop) segment, and proving that with OSQP first would cost more than the
        # whole tail search (see _search_tail).
        att = self._attempt(D, q0, qd0, qdd0, W, timing, use_osqp=policy != "tail")
        used, applied, scale, tail = D, "none", 1.0, 0.0
        if not att.ok and policy == "tail":
            used, att, applied, scale, tail, n = self._tail_policy(D, q0, qd0, qdd0, W, timing, att)
            searches += n
        elif not att.ok and policy == "stretch":
            alpha, att2, n = self._search_scale(D, q0, qd0, qdd0, W, timing, refine=True)
            searches += n
            if att2 is not None:
                used, att, applied, scale = D * alpha, att2, "stretch", alpha
        elif not att.ok:
            # reject: still tell the client the smallest scale that would work
            alpha, _, n = self._search_scale(D, q0, qd0, qdd0, W, timing)
            searches += n
            err = att.error
            err.min_scale = alpha
            err.details["min_scale"] = alpha
            if alpha is not None:
                err.message += f"; scaling all durations by {alpha:.4g} would work"
            else:
                err.message += f"; no duration scale up to {MAX_SCALE:g} works"
            err.args = (err.message,)
        if (
            att.ok
            and att.solver == SEARCH_SOLVER != self.qp_solver
            and any(p != "fast" for p in att.joint_paths)
        ):
            # a search found these durations with the exact active set: the plan is solved by the
            # configured solver there, with a quick look's budget (the same QP, at the boundary of
            # feasibility where a stretch lands, and hard for OSQP there: the search's answer stays
            # if it is not settled)
            tr = time.perf_counter()
            try:
                again = self._attempt(used, q0, qd0, qdd0, W, timing, robust=0)
            except SolverError:
                again = None
            timing["resolve_ms"] = (time.perf_counter() - tr) * 1e3
            if again is not None and again.ok:
                again.osqp_iters += att.osqp_iters
                att = again
        timing["total_ms"] = (time.perf_counter() - t0) * 1e3
        paths = tuple(att.joint_paths)
        n_fast = paths.count("fast")
        path = "fast" if n_fast == len(paths) else ("qp" if n_fast == 0 else "mixed")
        if not att.ok:
            return Solution(
                False,
                None,
                path,
                paths,
                used,
                D,
                policy,
                applied,
                scale,
                tail,
                error=att.error,
                timing=timing,
                osqp_iters=att.osqp_iters,
                searches=searches,
            )
        coeffs = att.X.reshape(used.size, self.degree + 1, self.dof)
        traj = Trajectory(start_time, used, coeffs, initial_state=_pad_state(init), tables=att.tables)
        wp_err = float(np.abs(coeffs.sum(axis=1) - W).max())
        return Solution(
            True,
            traj,
            path,
            paths,
            used,
            D,
            policy,
            applied,
            scale,
            tail,
            wp_err,
            None,
            timing,
            att.osqp_iters,
            searches,
        )

    # -- one attempt at fixed durations ----------------------------------------------------------
    def _attempt(
        self,
        D,
        q0,
        qd0,
        qdd0,
        W,
        timing,
        *,
        locate: bool = True,
        use_osqp: bool = True,
        robust: int | None = None,
        solver: QPSolver | None = None,
    ) -> _Attempt:
        """Solve at fixed durations: fast path for every joint, the QP for joints that break a limit.

        locate: describe the failure (joint, segment, limit); without it, the first failing joint
        ends the attempt (feasibility trials of the policy searches). use_osqp: False makes the
        attempt fast-path only (a limit broken by the equality optimum fails the attempt).
        robust: effort per joint after OSQP and the exact active-set finish: 0 nothing more, 1 the
        robust OSQP set-up with a short cap, 2 with a long one (default: 2 with ``locate``, else 0).
        solver: what settles a binding joint first (default ``qp_solver``; the searches pass
        :data:`SEARCH_SOLVER`).
        """
        if robust is None:
            robust = 2 if locate else 0
        solver = solver or self.qp_solver
        tb = time.perf_counter()
        key = D.tobytes()
        st = self.structure(D, key)
        ts = time.perf_counter()
        timing["build_ms"] += (ts - tb) * 1e3
        b = st.rhs(q0, qd0, qdd0, W)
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
            # new durations: a whole-segment hull test first, which needs no sample rows at all
            if not st.hull_within(X, *self._hull_bounds):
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
        iters = 0
        error = None
        for j in bad_joints:
            if use_osqp:
                xj, paths[j], it, ok = self._qp_joint(
                    st, b[:, j], lo[:, j], hi[:, j], X[:, j], vals[:, j], robust=robust, solver=solver
                )
                iters += it
            else:
                ok = False
            if ok:
                X[:, j] = xj
                continue
            error = (
                self._describe(st, j, vals[:, j], lo[:, j], hi[:, j])
                if locate
                else InfeasibleError("infeasible", joint=int(j))
            )
            break
        timing["solve_ms"] += (time.perf_counter() - ts) * 1e3
        if fresh or len(bad_joints):
            self._account(key, st)
        if len(bad_joints):
            tables = None  # the QP changed some joints: the tables are rebuilt from X
        return _Attempt(error is None, X, paths, error, iters, tables, solver)

    def _qp_joint(
        self, st: QPStructure, b, lo, hi, x0, vals0, *, robust: int = 2, solver: QPSolver | None = None
    ) -> tuple[np.ndarray, str, int, bool]:
        """Solve one joint's QP exactly.

        x0, vals0: the joint's equality-only optimum and its sample values. solver: what goes first
        (default ``qp_solver``).

        * ``osqp`` (the default ``qp_solver``): OSQP on the reduced QP (the equalities eliminated, a few
          unknowns) over a working set of sample rows grown until no row is violated
          (:mod:`wosplan.planning.screened`). Its answer is checked for optimality (KKT) and
          feasibility on every row, so it is exact. OSQP's infeasibility certificate for the
          working set holds only to its tolerance, so the exact active-set solver confirms it; it
          also finishes what OSQP does not settle (reported as ``active-set``).
        * ``active-set``: the dual active-set solver
          (:mod:`wosplan.planning.active_set`) settles the QP from the equality optimum, optimum or
          proof of infeasibility, in the same reduced form.

        Either way, OSQP on the full problem (set up once per structure) solves what has no reduced
        form (too large for it) or what neither settled; its robust set-up (fixed rho) is the last
        resort when ``robust >= 1``. With ``robust == 0`` (a policy search's quick look) a joint
        that neither reduced solver settles counts as infeasible. Every answer ends with an exact
        equality projection. Returns ``(x, solver, effort in OSQP iterations, within limits)``.
        """
        st.prepare_qp()
        lower = np.concatenate((b, lo))
        upper = np.concatenate((b, hi))
        iters = 0
        feasible: list[np.ndarray] = []  # within limits but not polished (near, not at, the optimum)

        def run_osqp(use_robust: bool) -> tuple[np.ndarray, bool] | None:
            """(x, polished) within the limits, or None; raises _InfeasibleError on a clear verdict."""
            nonlocal iters
            prob = st.osqp_solver(use_robust)
            try:
                if use_robust:  # searches get a shorter leash than the request's own attempt
                    prob.update_settings(max_iter=10000 if robust >= 2 else 3000)
                prob.update(l=lower, u=upper)
                prob.warm_start(x=x0)
                res = prob.solve(raise_error=False)
            except Exception as exc:  # osqp raises its own ValueError/OSQPException types
                raise SolverError(f"OSQP failed: {exc}") from exc
            iters += int(res.info.iter)
            status = res.info.status
            if res.x is None or not np.all(np.isfinite(res.x)):
                return None
            if status.startswith(("primal infeasible", "dual infeasible")) and not status.endswith(
                "inaccurate"
            ):
                raise _InfeasibleError
            x = self._project(st, b, res.x)
            if not _within(st.sample_values(x), lo, hi):
                return None
            return x, status == "solved" and getattr(res.info, "status_polish", 1) == 1

        def run_active_set() -> np.ndarray | None:
            """The exact optimum, or None (step cap); raises _InfeasibleError on a proof."""
            nonlocal iters
            rq = st.reduced()
            if rq is None:
                return None
            res = dual_active_set(rq, vals0, lo, hi, max_steps=400 if robust else QUICK_ACTIVE_SET_STEPS)
            iters += res.steps * ACTIVE_SET_STEP_COST
            if res.status == "infeasible":
                raise _InfeasibleError
            if res.status != "solved":
                return None
            return from_reduced(res.y)

        def from_reduced(y: np.ndarray) -> np.ndarray | None:
            """The coefficients of reduced coordinates ``y``, projected onto the equalities, if
            they are within the limits at every row."""
            x = self._project(st, b, x0 + st.reduced().Z @ y)
            return x if _within(st.sample_values(x), lo, hi) else None

        def run_screened() -> np.ndarray | None:
            """OSQP's exact optimum over a working set of rows, or None."""
            nonlocal iters
            # OSQP problems: this thread's pool; a quick look (robust 0) gets a short budget
            res = st.screened_osqp().solve(vals0, lo, hi, budget=None if robust else QUICK_OSQP_BUDGET)
            iters += res.iterations
            if res.status != "solved":
                # not settled, or OSQP's infeasibility certificate for the working set, which holds
                # only to its tolerance: the exact active set settles or proves it
                return None
            return from_reduced(res.y)

        solver = solver or self.qp_solver
        reduced = st.reduced() is not None
        try:
            if reduced:
                if solver == "osqp":
                    x = run_screened()
                    if x is not None:
                        return x, "osqp", iters, True
                x = run_active_set()  # first, or what OSQP did not settle
                if x is not None:
                    return x, "active-set", iters, True
                if robust == 0:
                    raise _InfeasibleError  # a quick look (policy search trials) ends at the step cap
            solver = "osqp"
            got = run_osqp(False)
            if got is not None:
                if got[1]:
                    return got[0], "osqp", iters, True
                feasible.append(got[0])
            if robust >= 1:
                got = run_osqp(True)
                if got is not None:
                    feasible.append(got[0])
        except _InfeasibleError:
            pass
        if feasible:
            return min(feasible, key=lambda z: float(z @ (st.H @ z))), solver, iters, True
        return x0, solver, iters, False

    @staticmethod
    def _project(st: QPStructure, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Exact equality projection: the smallest-jerk correction that restores every equality row."""
        x = x.reshape(-1, 1)
        # the smallest-jerk change y with A_eq y = residual is the equality optimum of the residual
        return (x + st.equality_optimum(b.reshape(-1, 1) - st.A_eq @ x))[:, 0]

    def _describe(self, st: QPStructure, j: int, vals, lo, hi) -> InfeasibleError:
        """An InfeasibleError naming the joint, segment and limit that binds worst."""
        span = np.maximum(np.abs(hi), 1e-12)
        excess = np.maximum(vals - hi, lo - vals) / span
        row = int(np.argmax(excess))
        limit, seg, t, factor = st.unscale_row(row)
        value = float(vals[row] * factor)
        bound = float((hi[row] if vals[row] > hi[row] else lo[row]) * factor)
        name = self.limits.joint_name(j)
        return InfeasibleError(
            f"{name} cannot meet its {limit} limit in segment {seg}: the plan needs {value:.6g} at "
            f"t = {t:.3f} s but the limit is {bound:.6g}",
            joint=int(j),
            joint_name=name,
            segment=seg,
            limit=limit,
            value=value,
            bound=bound,
            min_scale=None,
            time=t,
        )

    # -- policies ------------------------------------------------------------------------------
    def _search_scale(
        self, D, q0, qd0, qdd0, W, timing, *, refine: bool = True, osqp_fallback: bool = True
    ) -> tuple[float | None, _Attempt | None, int]:
        """Smallest uniform scale alpha >= 1 at which the limits hold.

        Phase 1 brackets and bisects (to 0.1 %) with fast-path-only trials, which cost one matrix
        product each. Phase 2 (``refine``) bisects below that with QP trials (:data:`SEARCH_SOLVER`),
        since a QP with active limits can often do with a little less. Without a fast-path bracket
        (e.g. a position limit that the unconstrained optimum overshoots at any scale), the whole
        search uses QP trials.
        Returns ``(alpha, attempt at alpha, trials)`` or ``(None, None, trials)``.
        """
        n = 0

        def bracket_and_bisect(lo: float, hi: float, use_osqp: bool, best: _Attempt | None, robust: int = 0):
            nonlocal n
            if best is None:
                while True:
                    n += 1
                    att = self._attempt(
                        D * hi, q0, qd0, qdd0, W, timing, locate=False, use_osqp=use_osqp, robust=robust,
                        solver=SEARCH_SOLVER,
                    )
                    if att.ok:
                        best = att
                        break
                    lo, hi = hi, hi * 2.0
                    if hi > MAX_SCALE:
                        return None, None
            spent = 0
            while hi / lo > (1.001 if not robust else 1.005):
                if robust and spent > REFINE_ITER_BUDGET:
                    break  # deterministic budget (OSQP iterations): keep the best scale found so far
                mid = math.sqrt(lo * hi)
                n += 1
                att = self._attempt(
                    D * mid, q0, qd0, qdd0, W, timing, locate=False, use_osqp=use_osqp, robust=robust,
                    solver=SEARCH_SOLVER,
                )
                spent += att.osqp_iters
                if att.ok:
                    hi, best = mid, att
                else:
                    lo = mid
            return hi, best

        alpha, best = bracket_and_bisect(1.0, 2.0, False, None)
        if alpha is None and osqp_fallback:
            alpha, best = bracket_and_bisect(1.0, 2.0, True, None)
        elif refine and alpha > 1.001:
            # the refinement decides the reported min_scale: full-effort QP trials
            alpha, best = bracket_and_bisect(1.0, alpha, True, best, robust=2)
        return alpha, best, n

    def _tail_policy(self, D, q0, qd0, qdd0, W, timing, first: _Attempt):
        """The ``tail`` policy, cheapest options first (it is on the streaming hot path):

        1. lengthen the last segment, fast-path trials only (one matmul each);
        2. else the QP at the original durations (one attempt: a limit that binds mid-buffer);
        3. else stretch all durations on a 1 % grid of scales, fast-path trials (the grid makes
           repeated stream requests hit the structure cache);
        4. else lengthen the last segment with QP trials, then stretch with QP trials.

        Returns ``(durations, attempt, applied, scale, tail_extension, trials)``.
        """
        n_total = 0
        # a stream that needed a stretch last time is catching up: its first segments bind, so the
        # longest tail is tried first (one trial when, as usual then, even that fails)
        catching_up = self._last_applied == "stretch"
        Dk, att_k, n = self._search_tail(
            D, q0, qd0, qdd0, W, timing, first, use_osqp=False, longest_first=catching_up
        )
        n_total += n
        if att_k is not None:
            return self._tail_done(Dk, att_k, "tail", 1.0, float(Dk[-1] - D[-1]), n_total)
        att = self._attempt(D, q0, qd0, qdd0, W, timing, robust=0)  # a quick look, the request's QP
        if att.ok:
            return self._tail_done(D, att, "none", 1.0, 0.0, n_total)
        alpha, att_s, n = self._search_scale_grid(D, q0, qd0, qdd0, W, timing)
        n_total += n
        if att_s is not None:
            return self._tail_done(D * alpha, att_s, "stretch", alpha, 0.0, n_total)
        Dk, att_k, n = self._search_tail(D, q0, qd0, qdd0, W, timing, first, use_osqp=True)
        n_total += n
        if att_k is not None:
            return self._tail_done(Dk, att_k, "tail", 1.0, float(Dk[-1] - D[-1]), n_total)
        alpha, att_s, n = self._search_scale(D, q0, qd0, qdd0, W, timing, refine=False)
        n_total += n
        if att_s is not None:
            return self._tail_done(D * alpha, att_s, "stretch", alpha, 0.0, n_total)
        # nothing worked: a full-effort QP at the original durations (the quick looks above may
        # have stopped at a step cap), whose failure is the one reported
        att = self._attempt(D, q0, qd0, qdd0, W, timing)
        return self._tail_done(D, att, "none", 1.0, 0.0, n_total)

    def _tail_done(self, D, att: _Attempt, applied: str, scale: float, tail: float, n: int):
        """Record what the tail policy applied (the next request's search order) and return it."""
        self._last_applied = applied
        return D, att, applied, scale, tail, n

    def _search_scale_grid(
        self, D, q0, qd0, qdd0, W, timing, step: float = TAIL_STRETCH_STEP
    ) -> tuple[float | None, _Attempt | None, int]:
        """Smallest scale ``(1 + step)^k``, k >= 1, at which the equality optimum is within limits
        (fast-path trials). The search starts at the k this planner found last (a stream's
        consecutive requests need similar scales), brackets by doubling the distance from it, then
        bisects. Returns ``(alpha, attempt, trials)`` or ``(None, None, trials)``."""
        k_max = int(math.log(MAX_SCALE) / math.log1p(step))
        trials = _Trials(
            lambda k: self._attempt(
                D * (1.0 + step) ** k, q0, qd0, qdd0, W, timing, locate=False, use_osqp=False
            )
        )
        ok = trials.ok
        k0 = min(max(1, self._last_stretch_k), k_max)
        if ok(k0):  # bracket below: lo fails (k = 0 is the original durations, known to fail)
            hi, d = k0, 1
            lo = max(0, k0 - d)
            while lo > 0 and ok(lo):
                hi, d = lo, 2 * d
                lo = max(0, hi - d)
        else:  # bracket above
            lo, d = k0, 1
            hi = min(k_max, k0 + d)
            while not ok(hi):
                if hi == k_max:
                    return None, None, trials.n
                lo, d = hi, 2 * d
                hi = min(k_max, hi + d)
        hi = _smallest_passing(ok, lo, hi)
        self._last_stretch_k = hi
        return (1.0 + step) ** hi, trials(hi), trials.n

    def _search_tail(
        self, D, q0, qd0, qdd0, W, timing, first: _Attempt, *, use_osqp: bool, longest_first: bool = False
    ) -> tuple[np.ndarray | None, _Attempt | None, int]:
        """Shortest last segment, on the control-period grid, that makes the plan feasible.

        With ``use_osqp`` False a candidate counts only if the equality optimum itself is within
        limits (no QP: the streaming hot path); the caller retries with OSQP when that finds none.

        The start guess comes from the streaming-stop bound (peak acceleration ~ 3 v / D for a stop
        within D from speed v, ``../shared/NOTES.md``) at the junction before the last waypoint;
        then doubling and an integer bisection. Extensions are whole control periods, so repeated
        stream requests hit the structure cache.
        """
        dt = 1.0 / self.control_hz
        N = D.size
        X = first.X
        C = self.degree + 1
        # velocity at the start of the last segment of the (infeasible) equality optimum
        if N > 1:
            c_last = X[(N - 1) * C : N * C]
            v = np.abs(c_last[1] / D[-1])
        else:
            v = np.abs(qd0)
        need = float(np.max(3.0 * v / self.limits.a_max))
        k_guess = max(1, math.ceil(max(need - D[-1], 0.0) / dt))

        def with_tail(k: int) -> np.ndarray:
            Dk = D.copy()
            Dk[-1] = D[-1] + k * dt
            return Dk

        trials = _Trials(
            lambda k: self._attempt(
                with_tail(k), q0, qd0, qdd0, W, timing, locate=False, use_osqp=use_osqp, solver=SEARCH_SOLVER
            )
        )
        ok = trials.ok
        # a stop that needs far more than the streaming-stop bound will not be found by lengthening
        k_max = max(1, min(int(MAX_TAIL / dt), math.ceil(max(1.0, 4.0 * need) / dt)))
        k_guess = min(k_guess, k_max)  # a wild speed estimate must never size a huge problem
        if longest_first and not ok(k_max):
            return None, None, trials.n
        lo, hi = 0, k_guess
        if not ok(hi):
            # the longest tail next: when even that fails (a limit that binds before the stop, as
            # in a stream that must catch up), the search ends after two trials
            if not ok(k_max):
                return None, None, trials.n
            while not ok(hi):
                lo, hi = hi, min(2 * hi, k_max)
        best_k = _smallest_passing(ok, lo, hi)
        return with_tail(best_k), trials(best_k), trials.n


class _Trials:
    """Memoised feasibility trials on an integer grid (tail lengths, scale exponents).

    make: k -> the attempt at grid point k. ``n``: attempts actually made.
    """

    def __init__(self, make: Callable[[int], _Attempt]) -> None:
        self._make = make
        self._seen: dict[int, _Attempt] = {}

    def __call__(self, k: int) -> _Attempt:
        att = self._seen.get(k)
        if att is None:
            att = self._seen[k] = self._make(k)
        return att

    def ok(self, k: int) -> bool:
        return self(k).ok

    @property
    def n(self) -> int:
        return len(self._seen)


def _smallest_passing(ok: Callable[[int], bool], lo: int, hi: int) -> int:
    """Integer bisection: the smallest k in (lo, hi] with ``ok(k)``, given ``ok(hi)``, not ``ok(lo)``
    and a monotone ``ok``."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi


def _within(vals: np.ndarray, lo: np.ndarray, hi: np.ndarray, rtol: float = 1e-6) -> bool:
    """Whether scaled sample values lie within their bounds, with a relative slack."""
    slack = rtol * (1.0 + np.abs(hi))
    return bool(np.all(vals <= hi + slack) and np.all(vals >= lo - slack))


def _pad_state(init: np.ndarray) -> np.ndarray:
    out = np.zeros((4, init.shape[1]))
    out[: init.shape[0]] = init
    return out
