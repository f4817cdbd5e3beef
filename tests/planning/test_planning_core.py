"""The planning core: closed form, boundary/junction conditions, limits, equality count, conditioning.

Every reference here is built independently of QPStructure (``planning_reference``: unnormalised
local-time monomials, quadrature jerk cost, numpy KKT / SciPy SLSQP).
"""

from __future__ import annotations

import numpy as np
import pytest
from planning_reference import (
    build_reference,
    condition_residuals,
    limit_excess,
    solve_equality_only,
    tick_times,
)
from planning_util import FC, make_limits

from wosplan.planning.planner import Planner
from wosplan.planning.qp import QPStructure


def _rest(q0: np.ndarray) -> np.ndarray:
    init = np.zeros((3, q0.size))
    init[0] = q0
    return init


# -- closed form -----------------------------------------------------------------------------------


def test_single_rest_to_rest_segment_is_the_minimum_jerk_quintic(rng: np.random.Generator) -> None:
    lim = make_limits(6, v=50.0, a=500.0)
    planner = Planner(lim, degree=5, control_hz=FC)
    q0 = rng.uniform(-1.0, 1.0, 6)
    q1 = rng.uniform(-1.0, 1.0, 6)
    T = 1.37
    sol = planner.plan(_rest(q0), q1[None, :], np.array([T]), start_time=2.5)
    assert sol.path == "fast"
    t = 2.5 + np.linspace(0.0, T, 301)[:-1]
    s = (t - 2.5) / T
    st = sol.trajectory.sample(t)
    dq = q1 - q0
    pos = q0 + dq * (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None]
    vel = dq * ((30 * s**2 - 60 * s**3 + 30 * s**4) / T)[:, None]
    acc = dq * ((60 * s - 180 * s**2 + 120 * s**3) / T**2)[:, None]
    np.testing.assert_allclose(st[:, 0], pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(st[:, 1], vel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(st[:, 2], acc, rtol=0, atol=1e-9)


# -- random requests ------------------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["active-set", "osqp"])
def test_random_requests_meet_every_condition_and_limit(rng: np.random.Generator, solver: str) -> None:
    """30 seeded requests, N in 1..20; durations chosen so that most are feasible, some bind."""
    lim = make_limits(6, q=3.0, v=2.0, a=10.0)
    planner = Planner(lim, degree=5, control_hz=FC, qp_solver=solver)
    seen = {"fast": 0, "qp": 0, "infeasible": 0}
    for _ in range(30):
        N = int(rng.integers(1, 21))
        init = np.stack(
            [rng.uniform(-2.0, 2.0, 6), rng.uniform(-0.5, 0.5, 6), rng.uniform(-1.0, 1.0, 6)]
        )
        steps = rng.uniform(-0.3, 0.3, (N, 6))
        W = np.clip(init[0] + np.cumsum(steps, axis=0), -2.8, 2.8)
        D = np.abs(steps).max(axis=1) / rng.uniform(0.5, 1.7, N) + 0.12
        sol = planner.solve(init, W, D)
        if not sol.found:
            seen["infeasible"] += 1
            assert sol.error is not None and sol.error.limit in ("velocity", "acceleration")
            continue
        ran_qp = any(p != "fast" for p in sol.joint_paths)
        seen["qp" if ran_qp else "fast"] += 1
        tol = 1e-6 if ran_qp else 1e-8
        # the planner accepts OSQP answers within 1e-6 of a bound in its scaled units (O(1e-5)
        # relative here, D_min >= 0.12 s); the fast path within 1e-9
        lim_tol = 1e-5 if ran_qp else 1e-9
        res = condition_residuals(sol.trajectory, init, W)
        assert max(res.values()) <= tol, (N, res)
        np.testing.assert_array_equal(sol.trajectory.durations, D)
        excess = limit_excess(sol.trajectory, lim, FC)
        assert max(excess.values()) <= lim_tol, excess
        assert sol.waypoint_error <= tol
    # both paths were exercised, and most requests were feasible
    assert seen["fast"] >= 5 and seen["qp"] >= 5, seen
    assert seen["infeasible"] <= 15, seen


# -- equality count ---------------------------------------------------------------------------------


@pytest.mark.parametrize("N", [1, 2, 3, 7, 20])
@pytest.mark.parametrize("L", [4, 5, 7])
def test_equality_count_is_4n_plus_2_with_full_row_rank(N: int, L: int) -> None:
    if L == 4 and N == 1:
        pytest.skip("L = 4, N = 1 is rejected (6 conditions, 5 coefficients)")
    st = QPStructure(np.linspace(0.2, 0.9, N), L, FC)
    assert st.m_eq == 4 * N + 2
    assert st.A_eq.shape == (4 * N + 2, N * (L + 1))
    assert np.linalg.matrix_rank(st.A_eq) == 4 * N + 2


# -- conditioning: short and mixed durations -------------------------------------------------------

SHORT_MIXED = {
    "short": [0.01] * 6,
    "mixed": [0.01, 0.5, 3.0],
    "mixed2": [3.0, 0.01, 0.5, 0.01, 3.0],
    "d004": [0.04] * 5,
}


def _sane_request(D: np.ndarray, dof: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Initial state and waypoints moving at ~0.3 rad/s, so that short segments move little."""
    v = rng.uniform(-0.3, 0.3, dof)
    init = np.stack([rng.uniform(-0.5, 0.5, dof), v, rng.uniform(-0.2, 0.2, dof)])
    W = init[0] + np.cumsum(D)[:, None] * v[None, :] + rng.normal(0.0, 1e-3, (D.size, dof))
    return init, W


@pytest.mark.parametrize("name", list(SHORT_MIXED))
def test_short_and_mixed_durations_meet_every_constraint(name: str, rng: np.random.Generator) -> None:
    D = np.array(SHORT_MIXED[name])
    lim = make_limits(3, q=100.0, v=1e4, a=1e7)  # nothing binds: the fast path alone
    planner = Planner(lim, degree=5, control_hz=FC)
    init, W = _sane_request(D, 3, rng)
    sol = planner.plan(init, W, D)
    assert sol.path == "fast"
    res = condition_residuals(sol.trajectory, init, W)
    assert max(res.values()) <= 1e-9, res
    # in physical units too: q to 1e-9 rad; qd, qdd relative to their own size
    tr = sol.trajectory
    st0 = tr.sample(np.array([tr.start_time]))[0]
    np.testing.assert_allclose(st0[:3], init, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tr.waypoints, W, rtol=0, atol=1e-9)
    # the same optimum as the independent reference
    t = np.linspace(0.0, D.sum(), 157)
    got = tr.sample(t)
    for j in range(3):
        ref = build_reference(D, init[0, j], init[1, j], init[2, j], W[:, j])
        x = solve_equality_only(ref)
        np.testing.assert_allclose(got[:, 0, j], ref.evaluate(x, t), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name, v_max, L", [("mixed", 1.0, 5), ("mixed2", 0.8, 6)])
def test_mixed_durations_with_a_binding_limit_keep_equalities_exact(
    name: str, v_max: float, L: int, rng: np.random.Generator
) -> None:
    D = np.array(SHORT_MIXED[name])
    init, W = _sane_request(D, 3, rng)
    W[-1] += 1.0  # a long last move that breaks the velocity limit on the fast path
    lim = make_limits(3, q=100.0, v=v_max, a=1e3)
    planner = Planner(lim, degree=L, control_hz=FC)
    sol = planner.solve(init, W, D)
    assert sol.found, sol.error
    assert "osqp" in sol.joint_paths  # the default solver settled the binding joint
    res = condition_residuals(sol.trajectory, init, W)
    assert max(res.values()) <= 1e-9, res
    assert max(limit_excess(sol.trajectory, lim, FC).values()) <= 1e-6


# -- cost option -------------------------------------------------------------------------------------


def test_sampled_cost_minimises_the_papers_sampled_sum(rng: np.random.Generator) -> None:
    fc = 20.0  # coarse samples, so that the sampled sum differs visibly from the integral
    lim = make_limits(2, v=50.0, a=500.0)
    D = np.array([0.3, 0.45, 0.35])
    init = np.array([[0.1, -0.2], [0.4, 0.0], [1.0, -2.0]])
    W = np.array([[0.3, -0.1], [0.1, 0.4], [0.5, 0.2]])
    sampled = Planner(lim, degree=5, control_hz=fc, cost="sampled").plan(init, W, D)
    exact = Planner(lim, degree=5, control_hz=fc, cost="exact").plan(init, W, D)
    res = condition_residuals(sampled.trajectory, init, W)
    assert max(res.values()) <= 1e-8, res
    t = np.linspace(0.0, D.sum(), 101)
    got_s, got_e = sampled.trajectory.sample(t), exact.trajectory.sample(t)
    for j in range(2):
        for cost, got in (("sampled", got_s), ("exact", got_e)):
            ref = build_reference(D, *init[:, j], W[:, j], fc=fc, cost=cost)
            x = solve_equality_only(ref)
            np.testing.assert_allclose(got[:, 0, j], ref.evaluate(x, t), rtol=0, atol=1e-6)
    # the option matters
    assert np.abs(got_s[:, 0] - got_e[:, 0]).max() > 1e-3


# -- jerk limits -----------------------------------------------------------------------------------


def test_jerk_limit_holds_at_the_samples_when_configured() -> None:
    D = np.array([0.4, 0.4, 0.4])
    init = np.zeros((3, 2))
    W = np.array([[0.2, 0.05], [0.5, 0.1], [0.6, 0.15]])
    free = Planner(make_limits(2, v=5.0, a=50.0), degree=6, control_hz=FC).plan(init, W, D)
    j_free = np.abs(free.trajectory.sample(tick_times(D.sum(), FC))[:, 3]).max(axis=0)
    j_max = 0.7 * j_free[0]
    assert j_free[1] < j_max  # joint 1 stays on the fast path
    lim = make_limits(2, v=5.0, a=50.0, j=j_max)
    sol = Planner(lim, degree=6, control_hz=FC).solve(init, W, D)
    assert sol.found, sol.error
    assert sol.joint_paths == ("osqp", "fast")
    exc = limit_excess(sol.trajectory, lim, FC)
    assert exc["jerk"] <= 1e-6, exc
    res = condition_residuals(sol.trajectory, init, W)
    assert max(res.values()) <= 1e-6, res


# -- position limits -------------------------------------------------------------------------------


def test_position_limit_binds_on_an_overshooting_path() -> None:
    lim = make_limits(1, q=1.0, v=10.0, a=100.0)
    D = np.array([0.4, 0.4, 0.6])
    init = np.zeros((3, 1))
    W = np.array([[0.6], [0.95], [0.3]])  # overshoots q_max after 0.95 unless constrained
    ref = build_reference(D, 0.0, 0.0, 0.0, W[:, 0])
    x = solve_equality_only(ref)
    assert ref.evaluate(x, ref.ticks).max() > 1.0 + 5e-3  # the unconstrained optimum overshoots
    sol = Planner(lim, degree=5, control_hz=FC).solve(init, W, D)
    assert sol.found, sol.error
    assert sol.joint_paths == ("osqp",)
    exc = limit_excess(sol.trajectory, lim, FC)
    assert exc["position"] <= 1e-6, exc
    res = condition_residuals(sol.trajectory, init, W)
    assert max(res.values()) <= 1e-6, res


# -- equality-only solution map: lazy, and the same on a structure's first and later uses ---------
def test_the_lazy_solution_map_equals_the_factorised_solve(rng: np.random.Generator) -> None:
    st = QPStructure(np.array([0.05, 0.3, 0.02, 1.5, 0.1]), 5, FC)
    core = st.core
    b = rng.normal(size=(st.m_eq, 6))
    x_solve = core.solve(b)
    tol = 1e-11 * (1 + np.abs(x_solve).max())
    np.testing.assert_allclose(core.solution_map @ b, x_solve, rtol=0, atol=tol)
    np.testing.assert_allclose(st.A_eq @ x_solve, b, atol=1e-10)


def test_a_structure_plans_the_same_on_its_first_and_later_uses(rng: np.random.Generator) -> None:
    """The first use solves with the factorisation; later ones use the stacked maps F @ b."""
    limits = make_limits(6)
    D = rng.uniform(0.3, 0.5, 4)
    D[0] += 1e-7 * rng.random()  # duration ratios no other test uses: a cold shared core too
    init = np.zeros((3, 6))
    init[1] = rng.uniform(-0.2, 0.2, 6)
    W = np.cumsum(rng.uniform(-0.1, 0.1, (4, 6)), axis=0)
    planner = Planner(limits, control_hz=FC)
    first = planner.plan(init, W, D)
    st = planner.structure(D)
    assert st._fast_maps is None  # the first use built no maps
    later = [planner.plan(init, W, D) for _ in range(2)]
    assert st._fast_maps is not None
    for sol in later:
        assert sol.path == "fast"
        np.testing.assert_allclose(sol.trajectory.coeffs, first.trajectory.coeffs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(
            sol.trajectory.sample(np.linspace(0, D.sum(), 50)),
            first.trajectory.sample(np.linspace(0, D.sum(), 50)),
            rtol=0,
            atol=1e-10,
        )


def test_a_start_beyond_a_limit_is_planned_back_within_it() -> None:
    """Bounds widen to include an initial state outside the limits (numerics, a changed config):
    the plan starts there exactly and is within the limits everywhere after the first ticks."""
    limits = make_limits(2, v=1.0, a=10.0)
    init = np.zeros((3, 2))
    init[1] = [1.02, -0.3]  # joint 1 starts 2 % over v_max
    W = np.array([[0.5, -0.1]])
    planner = Planner(limits, control_hz=FC)
    sol = planner.plan(init, W, np.array([1.0]))
    traj = sol.trajectory
    np.testing.assert_allclose(traj.state_at(0.0)[:3], init, atol=1e-9)
    t = np.linspace(0.0, 1.0, 401)
    qd = traj.sample(t)[:, 1]
    assert np.abs(qd).max() <= 1.02 + 1e-6  # never faster than where it started
    late = t >= 0.2
    assert np.abs(qd[late]).max() <= 1.0 + 1e-6
    # the same request from within the limits uses the plain (cached) bounds and is refused or
    # planned like any other: the widened bounds did not leak into the cache
    init[1] = [0.9, -0.3]
    again = planner.solve(init, W, np.array([1.0]))
    assert again.found
    assert np.abs(again.trajectory.sample(t)[:, 1]).max() <= 1.0 + 1e-6


# -- the whole-segment hull test of new durations ---------------------------------------------------
def test_the_piecewise_bernstein_map_bounds_every_derivative(rng: np.random.Generator) -> None:
    from wosplan.planning.qp import HULL_TEST_PIECES, _bernstein_map

    C = 6
    B, order = _bernstein_map(C, True)
    c = rng.normal(size=C)
    coef = B @ c
    s_all = np.linspace(0.0, 1.0, 4001)
    powers = s_all[:, None] ** np.arange(C)[None, :]
    row = 0
    for r in range(4):
        n = C - 1 - r
        # r-th derivative in s of sum c_m s^m, evaluated densely
        dc = np.array([c[m + r] * np.prod(np.arange(m + 1, m + r + 1)) for m in range(n + 1)])
        vals = powers[:, : n + 1] @ dc
        for p in range(HULL_TEST_PIECES):
            b = coef[row : row + n + 1]
            assert (order[row : row + n + 1] == r).all()
            inside = (s_all >= p / HULL_TEST_PIECES) & (s_all <= (p + 1) / HULL_TEST_PIECES)
            piece = vals[inside]
            # ends of the Bernstein polygon are the values at the piece's ends; all values within it
            assert b[0] == pytest.approx(piece[0], abs=1e-9) and b[-1] == pytest.approx(piece[-1], abs=1e-9)
            assert piece.min() >= b.min() - 1e-9 and piece.max() <= b.max() + 1e-9
            row += n + 1
    assert row == B.shape[0]


def test_passing_the_hull_test_implies_every_sample_row_holds(rng: np.random.Generator) -> None:
    """Sufficient: over random requests, whenever hull_within says yes, every tick and between-tick
    row is within its bounds; and a request that fails it is still checked row by row."""
    from wosplan.planning.qp import hull_bounds

    limits = make_limits(6, v=1.0, a=6.0)
    lo, hi = hull_bounds(limits, 6, False)
    passed = failed = 0
    for _ in range(150):
        N = int(rng.integers(1, 6))
        D = rng.uniform(0.1, 0.5, N)
        st = QPStructure(D, 5, FC)
        init = np.zeros((3, 6))
        init[1] = rng.uniform(-0.3, 0.3, 6)
        W = np.cumsum(rng.uniform(-0.1, 0.1, (N, 6)), axis=0)
        X = st.equality_optimum(st.rhs(init[0], init[1], init[2], W))
        vals = st.sample_values(X)
        blo, bhi, _, _ = st.limit_bounds(limits, 1e-9)
        rows_hold = bool((vals <= bhi + 1e-12).all() and (vals >= blo - 1e-12).all())
        if st.hull_within(X, lo, hi):
            passed += 1
            assert rows_hold
        else:
            failed += 1
    assert passed > 20 and failed > 20, (passed, failed)  # both branches were exercised


def test_a_request_passing_the_hull_test_builds_no_sample_rows() -> None:
    limits = make_limits(6)
    planner = Planner(limits, control_hz=FC)
    D = np.array([0.3, 0.4, 0.35]) * (1 + 1e-7)
    W = np.array([[0.05] * 6, [0.1] * 6, [0.12] * 6])
    sol = planner.plan(np.zeros((3, 6)), W, D)
    st = planner.structure(D)
    assert sol.path == "fast"
    assert not st.has_rows  # proven within limits without the rows
    excess = limit_excess(sol.trajectory, limits, FC)
    assert max(excess.values()) <= 0.0
    # the rows are still there on demand (the QP path, policy searches)
    assert st.sample_values(planner.structure(D).core.solve(st.rhs(*np.zeros((3, 6)), W))).shape[0] > 0
