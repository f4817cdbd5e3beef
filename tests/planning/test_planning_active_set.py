"""The dual active-set solver alone: against SLSQP on random projections, its infeasibility proofs,
and the null-space form of a real structure."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from wosplan.planning.active_set import ReducedQP, dual_active_set
from wosplan.planning.qp import QPStructure


def _plain(G: np.ndarray) -> ReducedQP:
    norms = np.linalg.norm(G, axis=1)
    return ReducedQP(np.eye(G.shape[1]), G / norms[:, None], norms)


def _slsqp(G, c, lo, hi):
    cons = [
        {"type": "ineq", "fun": lambda y: hi - (c + G @ y), "jac": lambda y: -G},
        {"type": "ineq", "fun": lambda y: (c + G @ y) - lo, "jac": lambda y: G},
    ]
    res = minimize(
        lambda y: y @ y,
        np.zeros(G.shape[1]),
        jac=lambda y: 2 * y,
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    v = c + G @ res.x
    return res.x if res.success and (v <= hi + 1e-8).all() and (v >= lo - 1e-8).all() else None


def test_random_projections_match_slsqp(rng: np.random.Generator) -> None:
    solved = infeasible = 0
    for k in range(150):
        p, rows = int(rng.integers(1, 12)), int(rng.integers(5, 120))
        G = rng.normal(size=(rows, p))
        lo, hi = -np.abs(rng.normal(size=rows)) - 0.3, np.abs(rng.normal(size=rows)) + 0.3
        if k % 2:  # random offsets: mostly infeasible
            c = rng.normal(size=rows) * 2.0
        else:  # feasible by construction (y_f satisfies every row), optimum elsewhere
            y_f = rng.normal(size=p)
            c = rng.uniform(lo, hi) - G @ y_f
        res = dual_active_set(_plain(G), c, lo, hi)
        ref = _slsqp(G, c, lo, hi)
        assert res.status in ("solved", "infeasible")
        if res.status == "solved":
            solved += 1
            v = c + G @ res.y
            assert (v <= hi + 1e-8).all() and (v >= lo - 1e-8).all()
            if ref is not None:  # never worse than SLSQP (and SLSQP never beats it)
                assert res.y @ res.y <= ref @ ref * (1 + 1e-7) + 1e-12
                assert ref @ ref <= res.y @ res.y * (1 + 1e-5) + 1e-9
        else:
            infeasible += 1
            assert ref is None, "proved infeasible, but SLSQP found a feasible point"
    assert solved >= 30 and infeasible >= 10, (solved, infeasible)


def test_contradictory_rows_are_proved_infeasible() -> None:
    G = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    c = np.zeros(3)
    lo, hi = np.array([1.0, -5.0, -1.0]), np.array([5.0, -1.0, 1.0])  # y0 >= 1 and y0 <= -1
    res = dual_active_set(_plain(G), c, lo, hi)
    assert res.status == "infeasible"


def test_a_row_the_unknowns_cannot_move_decides_alone() -> None:
    G = np.array([[1.0, 0.0], [0.0, 0.0]])
    rq = ReducedQP(np.eye(2), np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([1.0, 0.0]))
    assert dual_active_set(rq, np.array([0.0, 2.0]), -np.ones(2), np.ones(2)).status == "infeasible"
    res = dual_active_set(rq, np.array([3.0, 0.5]), -np.ones(2), np.ones(2))
    assert res.status == "solved" and res.y == pytest.approx([-2.0, 0.0])
    assert G.shape == rq.G.shape


def test_the_null_space_form_of_a_structure() -> None:
    st = QPStructure(np.array([0.3, 0.5, 0.2, 0.4]), 5, 100.0)
    rq = st.reduced()
    assert rq is not None
    N, L = 4, 5
    assert rq.Z.shape == (st.n, N * (L - 3) - 2)  # n - (4N + 2) unknowns
    np.testing.assert_allclose(st.A_eq @ rq.Z, 0.0, atol=1e-10)
    np.testing.assert_allclose(rq.Z.T @ st.H @ rq.Z, np.eye(rq.Z.shape[1]), atol=1e-8)
    S = st.dense_samples()
    keep = rq.norms > 0
    np.testing.assert_allclose((rq.G * rq.norms[:, None])[keep], (S @ rq.Z)[keep], atol=1e-10)
