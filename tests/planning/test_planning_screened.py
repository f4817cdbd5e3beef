"""OSQP on the reduced QP over a working set of rows (the default QP path): against the exact dual
active set on random projections and on real structures, its optimality check, its independence
from what the pooled OSQP problems solved before, and the planner's fallback when it gives up."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from planning_util import FC, make_limits

from wosplan.planning import screened
from wosplan.planning.active_set import ReducedQP, dual_active_set
from wosplan.planning.planner import Planner
from wosplan.planning.screened import OSQPPool, ScreenedOSQP, ScreenedResult, _kkt_holds, thread_pool


def _plain(G: np.ndarray) -> ReducedQP:
    norms = np.linalg.norm(G, axis=1)
    return ReducedQP(np.eye(G.shape[1]), G / norms[:, None], norms)


def _random_problem(rng: np.random.Generator, feasible: bool):
    p, rows = int(rng.integers(1, 10)), int(rng.integers(20, 400))
    G = rng.normal(size=(rows, p))
    lo, hi = -np.abs(rng.normal(size=rows)) - 0.3, np.abs(rng.normal(size=rows)) + 0.3
    if feasible:  # y_f meets every row; the optimum is elsewhere
        c = rng.uniform(lo, hi) - G @ rng.normal(size=p)
    else:
        c = rng.normal(size=rows) * 2.0
    return _plain(G), c, lo, hi


def test_random_projections_agree_with_the_exact_active_set(rng: np.random.Generator) -> None:
    settled = verdicts = 0
    pool = OSQPPool()
    for k in range(120):
        rq, c, lo, hi = _random_problem(rng, feasible=k % 3 != 0)
        ref = dual_active_set(rq, c, lo, hi)
        assert ref.status in ("solved", "infeasible")
        got = ScreenedOSQP(rq, pool).solve(c, lo, hi)
        if got.status == "max_iter":
            continue  # the planner's exact finish takes over (tested below)
        assert got.status == ref.status, k
        if got.status == "solved":
            settled += 1
            np.testing.assert_allclose(got.y, ref.y, rtol=0, atol=1e-8)
            v = c + rq.G @ got.y * rq.norms
            assert (v <= hi + 1e-8).all() and (v >= lo - 1e-8).all()
            assert 0 < got.working <= 48 and got.working < rq.G.shape[0]  # a subset of the rows
        else:
            verdicts += 1
    assert settled >= 60 and verdicts >= 20, (settled, verdicts)


LIM = make_limits(1, v=1.2, a=6.0)


def _binding_joints(n: int, rng: np.random.Generator, *, feasible: bool = True):
    """Joints of real requests whose equality optimum breaks a limit, as (structure, sample
    values, lo, hi, waypoints, durations): the durations between the shortest the QP can meet and
    the shortest the equality optimum can (``feasible``), or 20 % below the QP's (mostly
    infeasible: the ``stretch`` scale can be a few % above the least, under its effort budget)."""
    search = Planner(LIM, degree=5, control_hz=FC, qp_solver="active-set")
    zero = np.zeros(1)
    out = []
    while len(out) < n:
        N = int(rng.integers(2, 6))
        D0 = rng.uniform(0.3, 0.7, N)
        W = np.cumsum(rng.uniform(-0.6, 0.6, N))[:, None]
        a_fast = search.fast_min_scale(np.zeros((3, 1)), W, D0)
        sol = search.solve(np.zeros((3, 1)), W, D0, policy="stretch")
        if a_fast is None or not sol.found or a_fast < sol.scale * 1.01:
            continue
        D = D0 * (rng.uniform(sol.scale * 1.002, a_fast) if feasible else sol.scale / 1.2)
        st = search.structure(D)
        vals = st.sample_values(st.rhs_optimum(st.rhs(zero, zero, zero, W)))[:, 0]
        lo, hi, *_ = st.bounds(LIM, zero, zero, zero)
        out.append((st, vals, lo[:, 0], hi[:, 0], W, D))
    return out


def test_real_binding_joints_match_the_active_set_and_use_few_rows(rng: np.random.Generator) -> None:
    statuses: dict[str, int] = {}
    cases = _binding_joints(25, rng) + _binding_joints(10, rng, feasible=False)
    for st, vals, lo, hi, _, _ in cases:
        rq = st.reduced()
        ref = dual_active_set(rq, vals, lo, hi)
        expected = ref.status
        got = st.screened_osqp().solve(vals, lo, hi)
        statuses[got.status] = statuses.get(got.status, 0) + 1
        if got.status == "max_iter":
            continue
        assert got.status == expected
        if expected == "solved":
            # the same optimum, in coefficients
            np.testing.assert_allclose(rq.Z @ got.y, rq.Z @ ref.y, rtol=0, atol=1e-8)
            assert got.working <= 48 < rq.G.shape[0]
    assert statuses.get("solved", 0) >= 22 and statuses.get("infeasible", 0) >= 8, statuses


def test_the_answer_does_not_depend_on_what_the_pool_solved_before(rng: np.random.Generator) -> None:
    """The pooled OSQP problems keep state (rho, scaling, settings) between solves. Each problem,
    solved after many others of the same shape, gives bitwise the answer and the iteration count it
    gives in a fresh pool (regression: the bounds used to be scaled with the previous problem's
    equilibration, and rho used to carry over)."""
    jobs = [_random_problem(rng, feasible=True) for _ in range(40)]
    jobs = [j for j in jobs if j[0].G.shape[1] == jobs[0][0].G.shape[1]] or jobs[:1]
    for _ in range(60):  # more of the same number of unknowns, so the shared problems get reused
        rq, c, lo, hi = _random_problem(rng, feasible=True)
        if rq.G.shape[1] == jobs[0][0].G.shape[1]:
            jobs.append((rq, c, lo, hi))
    assert len(jobs) >= 8
    fresh = [ScreenedOSQP(rq, OSQPPool()).solve(c, lo, hi) for rq, c, lo, hi in jobs]
    shared = OSQPPool()
    for order in (range(len(jobs)), reversed(range(len(jobs)))):
        for i in order:
            rq, c, lo, hi = jobs[i]
            got = ScreenedOSQP(rq, shared).solve(c, lo, hi)
            assert got.status == fresh[i].status and got.iterations == fresh[i].iterations, i
            assert np.array_equal(got.y, fresh[i].y), i


def test_each_thread_has_its_own_pool() -> None:
    pools = []
    t = threading.Thread(target=lambda: pools.append(thread_pool()))
    t.start()
    t.join()
    assert thread_pool() is thread_pool()
    assert pools[0] is not thread_pool()


def test_a_full_working_set_gives_up_and_the_planner_finishes_exactly(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    st, vals, lo, hi, W, D = next(
        j for j in _binding_joints(10, rng) if len(dual_active_set(j[0].reduced(), *j[1:4]).active) >= 2
    )
    # two rows must hold at the optimum: a working set of one cannot settle it
    assert ScreenedOSQP(st.reduced(), capacity=1).solve(vals, lo, hi).status == "max_iter"
    init = np.zeros((3, 1))
    by_osqp = Planner(LIM, degree=5, control_hz=FC).solve(init, W, D)
    assert by_osqp.found and by_osqp.joint_paths == ("osqp",)
    # OSQP gives up on every joint: the exact active set settles it, and the path says so
    monkeypatch.setattr(
        ScreenedOSQP, "solve", lambda self, *a, **k: ScreenedResult(np.zeros(self.p), "max_iter", 7, 1, 1)
    )
    sol = Planner(LIM, degree=5, control_hz=FC).solve(init, W, D)
    assert sol.found, sol.error
    assert sol.joint_paths == ("active-set",)
    assert sol.qp_effort >= 7
    np.testing.assert_allclose(sol.trajectory.coeffs, by_osqp.trajectory.coeffs, rtol=0, atol=1e-9)


def test_kkt_check_refuses_a_wrong_sign_a_loose_bound_and_a_non_stationary_point() -> None:
    A = np.array([[1.0, 0.0], [0.0, 1.0]])
    lower, upper = np.array([-np.inf, 1.0]), np.array([-1.0, np.inf])  # y0 <= -1, y1 >= 1
    y, mu = np.array([-1.0, 1.0]), np.array([1.0, -1.0])  # y + A'mu = 0, both rows at their bound
    assert _kkt_holds(A, lower, upper, y, mu)
    assert not _kkt_holds(A, lower, upper, y, -mu)  # signs say the other bounds hold
    assert not _kkt_holds(A, lower, upper, np.array([-1.5, 1.0]), np.array([1.5, -1.0]))  # off bound
    assert not _kkt_holds(A, lower, upper, y, mu * 0.5)  # not stationary


def test_pool_refuses_bad_tolerances() -> None:
    for eps in ((), (0.0,), (1e-4, 2.0)):
        with pytest.raises(ValueError, match="eps"):
            OSQPPool(eps=eps)


def test_the_default_planner_solves_a_binding_joint_with_osqp() -> None:
    """OSQP solves the QP when a limit binds (the default), exactly."""
    lim = make_limits(1, v=1.7, a=10.0)
    sol = Planner(lim, degree=5, control_hz=FC).solve(
        np.zeros((3, 1)), np.array([[0.5], [1.0]]), np.array([0.5, 0.5])
    )
    assert sol.found, sol.error
    assert sol.path == "qp" and sol.joint_paths == ("osqp",)
    assert sol.qp_effort > 0
    assert sol.waypoint_error <= 1e-9


def test_stretch_and_min_scale_do_not_depend_on_the_solver(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The policy searches settle their trials with the exact active set whatever ``qp_solver`` is
    (OSQP's iterations would eat the refinement's budget: stretch 5.14 instead of 4.28); the plan
    a search found is then solved again by the configured solver, OSQP."""
    calls = []
    real = ScreenedOSQP.solve
    monkeypatch.setattr(ScreenedOSQP, "solve", lambda self, *a, **k: calls.append(1) or real(self, *a, **k))
    resolved = 0
    for _st, _vals, _lo, _hi, W, D in _binding_joints(6, rng):
        for fast in (D / 1.3, D / 2.0):  # too fast: stretch must slow it down, reject names a scale
            by = {s: Planner(LIM, degree=5, control_hz=FC, qp_solver=s) for s in ("osqp", "active-set")}
            del calls[:]
            st = {s: p.solve(np.zeros((3, 1)), W, fast, policy="stretch") for s, p in by.items()}
            n_stretch = len(calls)
            rj = {s: p.solve(np.zeros((3, 1)), W, fast, policy="reject") for s, p in by.items()}
            assert st["osqp"].found == st["active-set"].found
            assert st["osqp"].scale == st["active-set"].scale
            assert rj["osqp"].error.min_scale == rj["active-set"].error.min_scale
            if st["osqp"].found and st["osqp"].path != "fast":
                resolved += 1
                assert n_stretch >= 2  # the request's own attempt, and the plan at the scale found
                np.testing.assert_allclose(
                    st["osqp"].trajectory.coeffs, st["active-set"].trajectory.coeffs, rtol=0, atol=1e-8
                )
    assert resolved >= 3


def test_osqp_on_the_full_problem_solves_what_both_reduced_solvers_give_up_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from wosplan.planning import solvers as solvers_mod
    from wosplan.planning.active_set import ActiveSetResult

    lim = make_limits(1, v=1.7, a=10.0)
    init, W, D = np.zeros((3, 1)), np.array([[0.5], [1.0]]), np.array([0.5, 0.5])
    exact = Planner(lim, degree=5, control_hz=FC).solve(init, W, D)
    monkeypatch.setattr(
        ScreenedOSQP, "solve", lambda self, *a, **k: ScreenedResult(np.zeros(self.p), "max_iter", 3, 1, 1)
    )
    monkeypatch.setattr(
        solvers_mod, "dual_active_set", lambda rq, *a, **k: ActiveSetResult(np.zeros(0), "max_iter", 5, ())
    )
    sol = Planner(lim, degree=5, control_hz=FC).solve(init, W, D)
    assert sol.found, sol.error
    assert sol.joint_paths == ("osqp",) and sol.qp_effort > 3 + 5 * solvers_mod.ACTIVE_SET_STEP_COST
    np.testing.assert_allclose(sol.trajectory.coeffs, exact.trajectory.coeffs, rtol=0, atol=1e-5)
    assert sol.waypoint_error <= 1e-9  # the equality projection after OSQP


def test_mismatched_rows_are_a_typed_error(rng: np.random.Generator) -> None:
    from wosplan.errors import SolverError

    rq, _, lo, hi = _random_problem(rng, feasible=True)
    with pytest.raises(SolverError, match="shape"):
        ScreenedOSQP(rq).solve(np.zeros(0), lo, hi)


def test_the_module_exports() -> None:
    assert screened.__all__ == ["OSQPPool", "ScreenedOSQP", "ScreenedResult", "thread_pool"]


def test_one_solve_spends_at_most_its_budget_of_iterations(rng: np.random.Generator) -> None:
    """Rounds of OSQP's full iteration cap once added up to ~100 ms on one joint: no round starts
    beyond the pool's budget, and the planner's exact finish takes over."""
    pool = OSQPPool(max_iter=25, budget=50)
    capped = 0
    for st, vals, lo, hi, _, _ in _binding_joints(10, rng):
        got = ScreenedOSQP(st.reduced(), pool).solve(vals, lo, hi)
        assert got.iterations <= pool.budget + len(pool.eps) * 25
        capped += got.status == "max_iter"
        free = ScreenedOSQP(st.reduced(), OSQPPool()).solve(vals, lo, hi)
        if free.iterations > pool.budget + len(pool.eps) * 25:
            assert got.status == "max_iter"  # what needs more, the tight pool gives up on
    assert capped >= 1


def test_the_tail_policy_solves_the_requests_own_qp_with_osqp_and_no_plan_twice(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under ``tail``, when the QP at the requested durations is the answer (a limit binds mid-
    buffer), that QP is the configured solver's, and a plan is never solved a second time unless
    a search's active-set trial found it (solving it again would only cost time)."""
    attempts = []
    real = Planner._attempt
    monkeypatch.setattr(Planner, "_attempt", lambda self, *a: attempts.append(a[-1]) or real(self, *a))
    outcomes: dict[str, int] = {}
    for _st, _vals, _lo, _hi, W, D in _binding_joints(12, rng):
        del attempts[:]
        sol = Planner(LIM, degree=5, control_hz=FC).solve(np.zeros((3, 1)), W, D, policy="tail")
        assert sol.found, sol.error
        key = f"{sol.applied}/{sol.path}"
        outcomes[key] = outcomes.get(key, 0) + 1
        if sol.applied == "none" and sol.path != "fast":
            assert sol.joint_paths[0] in ("osqp", "active-set")
            assert "resolve_ms" not in sol.timing  # the request's own QP: nothing to solve again
        if "resolve_ms" in sol.timing:  # only after a search's active-set trial
            assert attempts[-2].search and not attempts[-1].search
    assert outcomes.get("none/qp", 0) >= 3, outcomes


def test_a_failing_re_solve_keeps_the_searchs_plan(
    rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    from wosplan.errors import SolverError

    _st, _vals, _lo, _hi, W, D = _binding_joints(1, rng)[0]
    fast = D / 1.3
    ref = Planner(LIM, degree=5, control_hz=FC, qp_solver="active-set").solve(
        np.zeros((3, 1)), W, fast, policy="stretch"
    )
    assert ref.found and ref.applied == "stretch"
    calls = []
    real = ScreenedOSQP.solve

    def solve(self, *a, **k):
        calls.append(1)
        if len(calls) > 1:  # the request's own attempt runs; the re-solve breaks
            raise SolverError("OSQP failed: injected")
        return real(self, *a, **k)

    monkeypatch.setattr(ScreenedOSQP, "solve", solve)
    sol = Planner(LIM, degree=5, control_hz=FC).solve(np.zeros((3, 1)), W, fast, policy="stretch")
    assert sol.found and sol.scale == ref.scale
    if ref.path != "fast":
        assert len(calls) >= 2 and "resolve_ms" in sol.timing
        assert sol.joint_paths == ref.joint_paths  # the search's active-set plan, kept
        np.testing.assert_array_equal(sol.trajectory.coeffs, ref.trajectory.coeffs)


def test_the_pool_is_bounded_by_bytes_and_a_re_made_problem_answers_the_same(
    rng: np.random.Generator,
) -> None:
    """The per-thread pool evicts its least recently used OSQP problems beyond its byte budget; a
    problem made again gives the answer the first one gave (each solve restarts its state)."""
    jobs = [_random_problem(rng, feasible=True) for _ in range(30)]
    roomy = OSQPPool()
    first = [ScreenedOSQP(rq, roomy).solve(c, lo, hi) for rq, c, lo, hi in jobs]
    tight = OSQPPool(nbytes=40_000)  # a couple of problems
    for _ in range(2):
        for (rq, c, lo, hi), ref in zip(jobs, first, strict=True):
            got = ScreenedOSQP(rq, tight).solve(c, lo, hi)
            assert got.status == ref.status and got.iterations == ref.iterations
            assert np.array_equal(got.y, ref.y)
            assert tight._problems.nbytes <= 40_000 or len(tight._problems) == 1
    assert len(tight._problems) < len(roomy._problems)
