"""When a limit binds: both QP solvers (the dual active set and OSQP) against an independent SLSQP
reference; fast path against forced OSQP."""

from __future__ import annotations

import numpy as np
import pytest
from planning_reference import (
    build_reference,
    condition_residuals,
    jerk_cost,
    limit_excess,
    solve_equality_only,
    solve_slsqp,
)
from planning_util import FC, make_limits

from wosplan.planning.planner import Planner

# name: (limit kwargs, degree, waypoints, durations, initial velocity)
BINDING = {
    "velocity": (dict(v=1.7, a=10.0), 5, [0.5, 1.0], [0.5, 0.5], 0.0),
    "velocity_moving_start": (dict(v=1.5, a=20.0), 5, [0.2, 0.6, 1.0, 1.1], [0.3, 0.3, 0.3, 0.4], 0.8),
    "acceleration": (dict(v=5.0, a=2.9), 6, [0.1, 0.4, 0.7, 0.8], [0.3, 0.3, 0.3, 0.4], 0.0),
    "position": (dict(q=1.0, v=10.0, a=100.0), 5, [0.6, 0.95, 0.3], [0.4, 0.4, 0.6], 0.0),
}




@pytest.mark.parametrize("solver", ["active-set", "osqp"])
@pytest.mark.parametrize("between", [True, False], ids=["between_ticks", "ticks_only"])
@pytest.mark.parametrize("name", list(BINDING))
def test_qp_matches_an_independent_slsqp_reference_when_a_limit_binds(
    name: str, between: bool, solver: str
) -> None:
    kw, L, W, D, v0 = BINDING[name]
    lim = make_limits(1, **kw)
    W, D = np.array(W), np.array(D)
    init = np.array([[0.0], [v0], [0.0]])
    bounds = dict(v_max=lim.v_max[0], a_max=lim.a_max[0], q_lim=(lim.q_min[0], lim.q_max[0]))
    free = build_reference(D, 0.0, v0, 0.0, W, L=L)
    x_free = solve_equality_only(free)
    ref = build_reference(D, 0.0, v0, 0.0, W, L=L, between_ticks=between, **bounds)
    assert (ref.G @ x_free - ref.h).max() > 1e-3, "the limit must bind for this test to mean anything"
    x_ref = solve_slsqp(ref)

    planner = Planner(lim, degree=L, control_hz=FC, between_ticks=between, qp_solver=solver)
    sol = planner.solve(init, W[:, None], D)
    assert sol.found, sol.error
    assert sol.path == "qp"
    # each solver settles these itself (with OSQP first, the active set would finish what OSQP
    # did not, and the path would say so)
    assert sol.joint_paths == (solver,)
    assert sol.qp_effort > 0
    t = np.concatenate([ref.ticks, np.linspace(0.0, D.sum(), 301)[:-1]])
    got = sol.trajectory.sample(t)
    np.testing.assert_allclose(got[:, 0, 0], ref.evaluate(x_ref, t), rtol=0, atol=1e-6)
    np.testing.assert_allclose(got[:, 1, 0], ref.evaluate(x_ref, t, 1), rtol=0, atol=1e-5)
    # same objective (jerk integral computed independently on both), above the free optimum
    c_plan, c_ref, c_free = jerk_cost(sol.trajectory), ref.cost(x_ref), free.cost(x_free)
    assert c_plan == pytest.approx(c_ref, rel=1e-6)
    assert c_plan > c_free * (1.0 + 1e-6)
    assert max(limit_excess(sol.trajectory, lim, FC, between_ticks=between).values()) <= 1e-6
    assert max(condition_residuals(sol.trajectory, init, W[:, None]).values()) <= 1e-6


def test_limits_hold_between_the_ticks_only_with_the_hull_rows() -> None:
    """The paper's QP bounds velocity at the ticks only; here the ticks-only plan exceeds v_max
    between them (so the check can fail) and the default plan, with the hull rows, does not."""
    kw, L, W, D, v0 = BINDING["velocity_moving_start"]
    lim = make_limits(1, **kw)
    init = np.array([[0.0], [v0], [0.0]])
    W, D = np.array(W)[:, None], np.array(D)
    paper = Planner(lim, degree=L, control_hz=FC, between_ticks=False).solve(init, W, D)
    ours = Planner(lim, degree=L, control_hz=FC).solve(init, W, D)
    assert paper.found and ours.found
    assert max(limit_excess(paper.trajectory, lim, FC, between_ticks=False).values()) <= 1e-6
    assert limit_excess(paper.trajectory, lim, FC)["velocity"] > 1e-6
    assert max(limit_excess(ours.trajectory, lim, FC).values()) <= 1e-6
    # the hull is conservative, but only just: the extra jerk is small
    assert jerk_cost(ours.trajectory) >= jerk_cost(paper.trajectory)
    assert jerk_cost(ours.trajectory) <= 1.05 * jerk_cost(paper.trajectory)


@pytest.mark.parametrize(
    "W, D",
    [([0.8, 0.97, 0.5], [0.5, 0.5, 0.5]), ([0.95, 0.99, 0.2], [0.6, 0.3, 0.6])],
    ids=["peak097", "peak099"],
)
def test_feasible_position_bound_problems_are_solved(W: list[float], D: list[float]) -> None:
    """Feasible problems whose optimum touches q_max: OSQP alone (eps 1e-9) can stop at max_iter
    here with an iterate breaking q_max by ~3e-5, and a planner trusting it answers "no duration
    scale up to 64 works" after ~35 s of search."""
    W_arr, D_arr = np.array(W), np.array(D)
    lim = make_limits(1, q=1.0, v=10.0, a=100.0)
    # feasible: the independent reference meets every constraint exactly, q touches q_max
    ref = build_reference(D_arr, 0.0, 0.0, 0.0, W_arr, v_max=10.0, a_max=100.0, q_lim=(-1.0, 1.0))
    x_ref = solve_slsqp(ref)
    assert ref.evaluate(x_ref, ref.ticks).max() == pytest.approx(1.0, abs=1e-9)
    init = np.zeros((3, 1))
    sol = Planner(lim, degree=5, control_hz=FC).solve(init, W_arr[:, None], D_arr)
    assert sol.found, sol.error
    assert sol.applied == "none"
    assert max(limit_excess(sol.trajectory, lim, FC).values()) <= 1e-6
    assert max(condition_residuals(sol.trajectory, init, W_arr[:, None]).values()) <= 1e-6
    assert jerk_cost(sol.trajectory) == pytest.approx(ref.cost(x_ref), rel=1e-6)


def test_fast_path_and_forced_osqp_agree_when_nothing_binds(rng: np.random.Generator) -> None:
    lim = make_limits(6, v=3.0, a=30.0)
    planner = Planner(lim, degree=5, control_hz=FC, qp_solver="osqp")
    D = np.array([0.4, 0.3, 0.5, 0.4, 0.6])
    init = np.stack([rng.uniform(-1, 1, 6), rng.uniform(-0.3, 0.3, 6), rng.uniform(-1, 1, 6)])
    W = init[0] + np.cumsum(rng.uniform(-0.2, 0.2, (5, 6)), axis=0)
    sol = planner.plan(init, W, D)
    assert sol.path == "fast"
    X_fast = sol.trajectory.coeffs.reshape(-1, 6, order="C")  # (N*(L+1), dof) like the QP vector
    st = planner.structure(D)
    b = st.rhs(init[0], init[1], init[2], W)
    lo, hi, *_ = st.bounds(lim, init[0], init[1], init[2])
    vals = st.sample_values(X_fast)
    for j in range(6):
        # OSQP on the full problem, cold-started from zero: its raw answer, then the planner's
        # exact equality projection of it
        prob = st.full_osqp()
        prob.update(l=np.concatenate((b[:, j], lo[:, j])), u=np.concatenate((b[:, j], hi[:, j])))
        prob.warm_start(x=np.zeros(st.n))
        res = prob.solve(raise_error=False)
        assert res.info.status == "solved", res.info.status
        assert res.info.iter > 0
        np.testing.assert_allclose(res.x, X_fast[:, j], rtol=0, atol=1e-5)
        np.testing.assert_allclose(st.project(b[:, j], res.x), X_fast[:, j], rtol=0, atol=1e-6)
        # the default OSQP path (reduced, screened) finds nothing to add and keeps the optimum
        scr = st.screened_osqp().solve(vals[:, j], lo[:, j], hi[:, j])
        assert scr.status == "solved" and scr.rounds == 0 and scr.iterations == 0
        assert not scr.y.any()


def test_a_position_bound_problem_too_large_for_the_dense_sample_matrix_is_solved_exactly() -> None:
    """With the between-ticks rows, 16 segments of
    0.3-0.6 s exceed the dense sample-matrix cap; the reduced solvers must still get their reduced
    rows (built block by block), or OSQP on the full problem stalls at the touched position limit
    and the request is refused."""
    from wosplan.planning import qp

    N = 16
    W = np.array([0.95, 0.99, 0.2] + [0.2] * (N - 3))[:, None]
    D = np.array([0.6, 0.3, 0.6] + [0.5] * (N - 3))
    lim = make_limits(1, q=1.0, v=10.0, a=100.0)
    planner = Planner(lim, degree=5, control_hz=FC)
    st = planner.structure(D)
    assert st.dense_samples() is None  # the case: no dense sample matrix
    assert st.rows.values.shape[0] * st.n > qp.DENSE_MAX_SAMPLE_ENTRIES
    sol = planner.solve(np.zeros((3, 1)), W, D)
    assert sol.found, sol.error
    assert sol.joint_paths == ("osqp",)
    assert max(limit_excess(sol.trajectory, lim, FC).values()) <= 1e-6
    assert max(condition_residuals(sol.trajectory, np.zeros((3, 1)), W).values()) <= 1e-6
