"""What the planner does when the requested durations cannot meet the limits: ``reject`` (with
the smallest working scale), ``stretch`` (every duration by one scale) or ``tail`` (lengthen the
last segment first: the streaming policy).

Every policy works over one callable, ``solve_at(durations, look) -> Attempt``: one attempt at
fixed durations, with a :class:`Look` saying how much it may do. The searches decide durations
only. Their QP trials settle binding joints with
:data:`~wosplan.planning.solvers.SEARCH_SOLVERS` (the exact active set first), whatever the
planner's ``qp_solver``, so the scale or tail a search finds does not depend on the configured
solver. The planner then solves a plan a search's QP trial produced again with its own solvers
(:meth:`~wosplan.planning.Planner.solve`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from wosplan.errors import SolverError
from wosplan.planning.budget import Budget
from wosplan.planning.solvers import FULL, QUICK, Effort

__all__ = ["Look", "Outcome", "TailPolicy", "reject", "resolve_search_plan", "search_scale", "stretch"]

#: Largest uniform duration scale the stretch search tries.
MAX_SCALE = 64.0
#: OSQP iterations the min_scale refinement may spend before it settles for the best scale so far.
REFINE_ITER_BUDGET = 8_000
#: Share of the request's work budget the refinement may spend: its QP trials near the
#: feasibility boundary cost the most, and on a request of hundreds of waypoints one of them could
#: otherwise spend the whole budget (and ~1 s) on a scale the fast path's already bounds.
REFINE_WORK_SHARE = 0.25
#: Grid of the ``tail`` policy's stretch fallback: scales (1 + step)^k.
TAIL_STRETCH_STEP = 0.01
#: What a ``reject`` failure says when the search found no scale.
NO_SCALE_WORKS = f"; no duration scale up to {MAX_SCALE:g} works"
#: Largest tail the tail policy tries before it falls back to stretch [s].
MAX_TAIL = 10.0


@dataclass(frozen=True)
class Look:
    """How much one attempt at fixed durations may do.

    qp: solve the QP of a joint whose equality optimum breaks a limit (else the attempt fails
    there: a fast-path-only trial, one matrix product). effort: what each such joint may spend.
    search: settle with the search solvers (else the planner's own). locate: describe a failure
    (joint, segment, limit); else the first failing joint ends the attempt with a bare error.
    """

    qp: bool = True
    effort: Effort = FULL
    search: bool = False
    locate: bool = True


#: A request's own attempt.
REQUEST = Look()
#: The request's durations, fast path only (the ``tail`` policy's first look). Its failure is never
#: the one reported (the policy ends with the request's own attempt), so it is not described: on a
#: stream's hot path the description cost more than the look.
FAST_LOOK = Look(qp=False, locate=False)
#: The request's QP with a quick look's effort (also the re-solve of a search's plan).
QUICK_LOOK = Look(effort=QUICK)
#: Search trials: fast path only; QP with a quick look's effort; QP at full effort (refinement).
FAST_TRIAL = Look(qp=False, effort=QUICK, locate=False)
QUICK_TRIAL = Look(effort=QUICK, search=True, locate=False)
REFINE_TRIAL = Look(effort=FULL, search=True, locate=False)

SolveAt = Callable[[np.ndarray, Look], Any]  # (durations, look) -> Attempt


@dataclass
class Outcome:
    """What a policy settled on: the durations, the attempt there, what it applied (``none``,
    ``stretch``, ``tail``), the scale and tail extension [s], and how many trials it made."""

    durations: np.ndarray
    attempt: Any
    applied: str = "none"
    scale: float = 1.0
    tail_extension: float = 0.0
    searches: int = 0


def resolve_search_plan(solve_at: SolveAt, out: Outcome, timing: dict, own_solvers: bool) -> None:
    """The one rule between the searches and the configured solver: a plan that a search's QP
    trial settled (with the search solvers, see the module's docstring) is solved again at its
    durations by the planner's own solvers (``own_solvers``: they differ from the search
    solvers), with a quick look's effort (the same QP, at the boundary of feasibility where a
    stretch lands, and hard for OSQP there). If that does not settle, or OSQP raises, the
    search's plan, exact and checked, stands. ``timing`` gets ``resolve_ms``."""
    att = out.attempt
    if not (att.ok and att.searched and own_solvers):
        return
    tr = time.perf_counter()
    try:
        again = solve_at(out.durations, QUICK_LOOK)
    except SolverError:
        again = None
    timing["resolve_ms"] = (time.perf_counter() - tr) * 1e3
    if again is not None and again.ok:
        again.qp_effort += att.qp_effort
        out.attempt = again


@dataclass(frozen=True)
class _Bisection:
    """One bracket-and-bisect run of :func:`search_scale`: the start bracket, the trials' look,
    the ratio it stops at, and an effort budget in OSQP iterations (None: no budget)."""

    lo: float
    hi: float
    look: Look
    ratio: float = 1.001
    budget: int | None = None


def search_scale(
    solve_at: SolveAt,
    D: np.ndarray,
    *,
    refine: bool = True,
    qp_fallback: bool = True,
    budget: Budget | None = None,
):
    """Smallest uniform scale alpha >= 1 at which the limits hold.

    Phase 1 brackets and bisects (to 0.1 %) with fast-path trials, which cost one matrix product
    each. Phase 2 (``refine``) bisects below that with QP trials at full effort (a QP with active
    limits can often do with a little less; deterministic budgets: :data:`REFINE_ITER_BUDGET` OSQP
    iterations, and :data:`REFINE_WORK_SHARE` of the request's ``budget``).
    Without a fast-path bracket (e.g. a position limit the unconstrained optimum overshoots at any
    scale), the whole search uses quick QP trials (``qp_fallback``).
    Returns ``(alpha, attempt at alpha, trials)`` or ``(None, None, trials)``.
    """
    alpha, best, n = _bracket_and_bisect(solve_at, D, _Bisection(1.0, 2.0, FAST_TRIAL), None)
    if alpha is None and qp_fallback:
        alpha, best, m = _bracket_and_bisect(solve_at, D, _Bisection(1.0, 2.0, QUICK_TRIAL), None)
        n += m
    elif alpha is not None and refine and alpha > 1.001:
        # the refinement decides the reported min_scale: full-effort QP trials
        run = _Bisection(1.0, alpha, REFINE_TRIAL, ratio=1.005, budget=REFINE_ITER_BUDGET)
        with budget.share(REFINE_WORK_SHARE) if budget is not None else nullcontext():
            alpha, best, m = _bracket_and_bisect(solve_at, D, run, best)
        n += m
    return alpha, best, n


def _bracket_and_bisect(solve_at: SolveAt, D: np.ndarray, run: _Bisection, best):
    """Bracket (doubling up to :data:`MAX_SCALE`, unless ``best`` passes at ``run.hi`` already)
    and bisect geometrically: ``(alpha, attempt, trials)`` or ``(None, None, trials)``."""
    lo, hi, n = run.lo, run.hi, 0
    while best is None:
        n += 1
        att = solve_at(D * hi, run.look)
        if att.ok:
            best = att
            break
        lo, hi = hi, hi * 2.0
        if hi > MAX_SCALE or att.out_of_budget:
            return None, None, n
    spent = 0
    while hi / lo > run.ratio:
        if run.budget is not None and spent > run.budget:
            break  # deterministic budget (OSQP iterations): keep the best scale found so far
        mid = math.sqrt(lo * hi)
        n += 1
        att = solve_at(D * mid, run.look)
        spent += att.qp_effort
        if att.ok:
            hi, best = mid, att
        elif att.out_of_budget:
            break  # the request's budget ran out: the best scale so far (checked) stands
        else:
            lo = mid
    return hi, best, n


def reject(solve_at: SolveAt, D: np.ndarray, first, budget: Budget | None = None) -> Outcome:
    """``reject``: the request's failure, told the smallest scale that would work."""
    alpha, _, n = search_scale(solve_at, D, refine=True, budget=budget)
    err = first.error
    err.min_scale = alpha
    err.details["min_scale"] = alpha
    if alpha is not None:
        err.message += f"; scaling all durations by {alpha:.4g} would work"
    else:
        err.message += NO_SCALE_WORKS
    err.args = (err.message,)
    return Outcome(D, first, searches=n)


def stretch(solve_at: SolveAt, D: np.ndarray, first, budget: Budget | None = None) -> Outcome:
    """``stretch``: every duration by the smallest scale that works (:func:`search_scale`)."""
    alpha, att, n = search_scale(solve_at, D, refine=True, budget=budget)
    if att is None:
        return Outcome(D, first, searches=n)
    return Outcome(D * alpha, att, "stretch", alpha, searches=n)


@dataclass(frozen=True)
class Stop:
    """What the tail search's start guess needs: the control period [s], coefficients per
    segment, the acceleration limits, the initial velocity (a one-segment request's) and the
    velocity limits (a speed above them, an optimum far from feasible, sizes no tail)."""

    dt: float
    n_coef: int
    a_max: np.ndarray
    qd0: np.ndarray
    v_max: np.ndarray | None = None


class _Trials:
    """Memoised feasibility trials on an integer grid (tail lengths, scale exponents).

    durations: k -> the durations at grid point k. ``n``: attempts actually made.
    """

    def __init__(
        self, solve_at: SolveAt, durations: Callable[[int], np.ndarray], look: Look, known: dict | None = None
    ) -> None:
        self._solve_at = solve_at
        self.durations = durations
        self._look = look
        self._seen: dict[int, Any] = dict(known or {})
        self._known = len(self._seen)

    def __call__(self, k: int):
        att = self._seen.get(k)
        if att is None:
            att = self._seen[k] = self._solve_at(self.durations(k), self._look)
        return att

    def ok(self, k: int) -> bool:
        return self(k).ok

    @property
    def n(self) -> int:
        return len(self._seen) - self._known


def _scaled(D: np.ndarray, step: float, k: int) -> np.ndarray:
    return D * (1.0 + step) ** k


def _with_tail(D: np.ndarray, dt: float, k: int) -> np.ndarray:
    Dk = D.copy()
    Dk[-1] = D[-1] + k * dt
    return Dk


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


class TailPolicy:
    """The ``tail`` policy, cheapest options first (it is on the streaming hot path):

    1. lengthen the last segment, fast-path trials only (one matmul each);
    2. else the QP at the original durations (one quick look: a limit that binds mid-buffer);
    3. else stretch all durations on a 1 % grid of scales, fast-path trials (the grid makes
       repeated stream requests hit the structure cache);
    4. else lengthen the last segment with QP trials, then stretch with QP trials;
    5. else the request's own attempt at full effort, whose failure is the one reported.

    Within :meth:`looks`, it instead ends after 1: ``"fast"`` there, ``"qp"`` with one QP look at
    the stopping bound's tail (a limit that binds mid-buffer; at the request's own durations a
    stream's buffer could not stop in time), found or not. A caller with cheaper options than a
    search, such as dropping a stream's oldest waypoints, tries those first.

    It remembers, per planner, where its stretch search ended (a stream's consecutive requests
    need similar scales) and what it applied last (a stream that needed a stretch is catching up).
    """

    def __init__(self) -> None:
        self.last_stretch_k = 1
        self.last_applied = "none"
        self._missed: tuple[np.ndarray, int, Any] | None = None  # predicted's failed trial
        self.quick: str | None = None  # see looks()

    @contextmanager
    def looks(self, quick: str | None) -> Iterator[None]:
        """Within it, :meth:`run` makes only its quick looks: ``"fast"`` or ``"qp"`` (see above)."""
        prev, self.quick = self.quick, quick
        try:
            yield
        finally:
            self.quick = prev

    def run(self, solve_at: SolveAt, D: np.ndarray, first, stop: Stop) -> Outcome:
        out = self._choose(solve_at, D, first, stop, self.quick)
        if out.attempt.ok:  # (a failed look says nothing of where the stream is)
            self.last_applied = out.applied
        return out

    def predicted(
        self, solve_at: SolveAt, D: np.ndarray, optimum: Callable[[np.ndarray], np.ndarray], stop: Stop
    ) -> Outcome | None:
        """One fast-path trial at the tail the stopping bound predicts, before any other look: a
        live stream's buffer ends at rest, so its last segment nearly always needs a tail, and this
        settles the request in one trial instead of two (the request's own look, then the tail's).
        The bound reads the speed at the last junction from ``optimum(D)``, the equality optimum's
        coefficients (a product, without the look's limit checks), as :func:`search_tail` does, so
        the tail is the one that search would try first. None when the bound predicts no tail,
        while the stream is catching up (its first segments bind, see :meth:`_choose`), or when the
        trial fails: the caller then looks at the request's durations as without it."""
        self._missed = None
        if self.last_applied == "stretch" or D.size < 2:
            return None
        need, k_guess, k_max = _tail_guess(D, optimum(D), stop)
        if need <= D[-1]:
            return None
        k = tail_candidates(k_guess, k_max)[0]
        Dk = _with_tail(D, stop.dt, k)
        att = solve_at(Dk, FAST_TRIAL)
        if not att.ok:
            self._missed = (D, k, att)  # the tail search's first candidate: not tried again
            return None
        self.last_applied = "tail"
        return Outcome(Dk, att, "tail", 1.0, float(Dk[-1] - D[-1]), 1)

    def _choose(self, solve_at: SolveAt, D: np.ndarray, first, stop: Stop, quick: str | None) -> Outcome:
        # a stream that needed a stretch last time is catching up: its first segments bind, so the
        # longest tail is tried first (one trial when, as usual then, even that fails)
        catching_up = self.last_applied == "stretch"
        missed, self._missed = self._missed, None
        known = {missed[1]: missed[2]} if missed is not None and missed[0] is D else None
        trials = _tail_trials(solve_at, D, stop, FAST_TRIAL, known)
        _, k_guess, k_max = _tail_guess(D, first.X, stop)  # (for every tail look below)
        Dk, att, total = search_tail(trials, k_guess, k_max, catching_up)
        if att is not None:
            return Outcome(Dk, att, "tail", 1.0, float(Dk[-1] - D[-1]), total)
        if quick == "fast":
            return Outcome(D, first, searches=total)
        if quick == "qp":
            Dk = _with_tail(D, stop.dt, tail_candidates(k_guess, k_max)[0])
            att = solve_at(Dk, QUICK_LOOK)
            if att.ok:
                return Outcome(Dk, att, "tail", 1.0, float(Dk[-1] - D[-1]), total + 1)
            return Outcome(D, first, searches=total + 1)  # a failed look applied nothing
        att = solve_at(D, QUICK_LOOK)  # the request's own QP
        if att.ok:
            return Outcome(D, att, searches=total)
        alpha, att, n = self._search_scale_grid(solve_at, D)
        total += n
        if att is not None:
            return Outcome(D * alpha, att, "stretch", alpha, searches=total)
        Dk, att, n = search_tail(_tail_trials(solve_at, D, stop, QUICK_TRIAL), k_guess, k_max, False)
        total += n
        if att is not None:
            return Outcome(Dk, att, "tail", 1.0, float(Dk[-1] - D[-1]), total)
        alpha, att, n = search_scale(solve_at, D, refine=False)
        total += n
        if att is not None:
            return Outcome(D * alpha, att, "stretch", alpha, searches=total)
        # nothing worked: a full-effort QP at the original durations (the quick looks above may
        # have stopped at a step cap), whose failure is the one reported
        return Outcome(D, solve_at(D, REQUEST), searches=total)

    def _search_scale_grid(self, solve_at: SolveAt, D: np.ndarray, step: float = TAIL_STRETCH_STEP):
        """Smallest scale ``(1 + step)^k``, k >= 1, at which the equality optimum is within limits
        (fast-path trials). The search starts at the k found last, brackets by doubling the
        distance from it, then bisects. Returns ``(alpha, attempt, trials)`` or ``(None, None,
        trials)``."""
        k_max = int(math.log(MAX_SCALE) / math.log1p(step))
        trials = _Trials(solve_at, partial(_scaled, D, step), FAST_TRIAL)
        ok = trials.ok
        k0 = min(max(1, self.last_stretch_k), k_max)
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
        self.last_stretch_k = hi
        return (1.0 + step) ** hi, trials(hi), trials.n


def tail_candidates(k_guess: int, k_max: int) -> tuple[int, ...]:
    """The tail search's first checks [control periods]: the power of two at or above the
    stopping bound's guess, and the next one (each at most ``k_max``)."""
    first = min(1 << max(0, k_guess - 1).bit_length(), k_max)
    second = min(2 * first, k_max)
    return (first,) if second == first else (first, second)


def _tail_trials(solve_at: SolveAt, D: np.ndarray, stop: Stop, look: Look, known: dict | None = None):
    """Trials of ``D`` with its last segment k control periods longer, under ``look`` (``known``:
    attempts already made, by k)."""
    return _Trials(solve_at, partial(_with_tail, D, stop.dt), look, known)


def search_tail(trials: _Trials, k_guess: int, k_max: int, longest_first: bool):
    """Shortest last segment, on the control-period grid, that makes the plan feasible under the
    ``trials``' look (fast-path trials on the streaming hot path; the caller retries with QP
    trials). ``trials``: :func:`_tail_trials` of the request's durations.

    ``k_guess`` and ``k_max`` [control periods] come from :func:`_tail_guess` of the request's
    equality optimum (it breaks a limit): the guess is the streaming-stop bound (peak
    acceleration ~ 3 v / D for a stop within D from speed v) at the junction before the last
    waypoint. The first two checks are the powers of two (in control
    periods) at or above it (:func:`tail_candidates`): a stream's requests then share a few tail
    lengths, whose structures are cached, and a trial is a cached product rather than a build.
    Only when both fail does the full search run (doubling, then an integer bisection for the
    shortest extension). Returns ``(durations, attempt, trials)`` or ``(None, None, trials)``.
    """
    ok = trials.ok
    if longest_first and not ok(k_max):
        return None, None, trials.n
    for k in tail_candidates(k_guess, k_max):
        if ok(k):
            return trials.durations(k), trials(k), trials.n
    lo, hi = 0, k_guess
    if not ok(hi):
        # the longest tail next: when even that fails (a limit that binds before the stop, as
        # in a stream that must catch up), the search ends after two trials
        if not ok(k_max):
            return None, None, trials.n
        while not ok(hi):
            lo, hi = hi, min(2 * hi, k_max)
    best_k = _smallest_passing(ok, lo, hi)
    return trials.durations(best_k), trials(best_k), trials.n


def _tail_guess(D: np.ndarray, X: np.ndarray, stop: Stop) -> tuple[float, int, int]:
    """The time a stop needs [s], the stopping bound's tail and the longest tail worth a trial
    [control periods], from the equality optimum ``X``'s speed at the start of the last segment
    (see :func:`search_tail`), at most the velocity limits; the longest also covers twice a
    rest-to-rest move over the last segment's distance (a buffer's last waypoint far ahead)."""
    dt, C, N = stop.dt, stop.n_coef, D.size
    v = np.abs(X[(N - 1) * C + 1] / D[-1]) if N > 1 else np.abs(stop.qd0)
    reach = 0.0
    if stop.v_max is not None:
        v = np.minimum(v, stop.v_max)
        # the last segment's distance: X holds its start (s = 0) and the coefficients sum to its end
        d = np.abs(X[(N - 1) * C : N * C].sum(axis=0) - X[(N - 1) * C])
        reach = float(np.max(np.maximum(1.875 * d / stop.v_max, np.sqrt(5.774 * d / stop.a_max))))
    need = float(np.max(3.0 * v / stop.a_max))
    # a stop that needs far more than the streaming-stop bound will not be found by lengthening,
    # nor a last segment twice as long as a rest-to-rest min-jerk move over it (a far target)
    k_max = max(1, min(int(MAX_TAIL / dt), math.ceil(max(1.0, 4.0 * need, 2.0 * reach) / dt)))
    # (a wild speed estimate must never size a huge problem)
    return need, min(max(1, math.ceil(max(need - D[-1], 0.0) / dt)), k_max), k_max
