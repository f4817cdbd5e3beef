"""The closed-form equality optimum (clamped quintic spline) against the KKT path, its own
continuity, the min-jerk quintic, and where QPStructure uses it."""

from __future__ import annotations

import numpy as np
import pytest

import wosplan.planning.spline as spline
from wosplan.planning.qp import QPStructure
from wosplan.planning.spline import SPLINE_MAX_SPREAD, clamped_quintic_spline

FC = 100.0


def _problem(rng: np.random.Generator, N: int, spread: float, degree: int = 5, dof: int = 6):
    D = rng.uniform(0.05, 0.05 * spread, N)
    D[rng.integers(N)] = 0.05  # the shortest one sets the scale
    st = QPStructure(D, degree, FC)
    q0, qd0, qdd0 = rng.normal(size=dof), rng.normal(size=dof), 10 * rng.normal(size=dof)
    W = rng.normal(size=(N, dof))
    return st, st.rhs(q0, qd0, qdd0, W), (q0, qd0, qdd0, W)


def _derivs(X: np.ndarray, D: np.ndarray, C: int, s: float, order: int) -> np.ndarray:
    """The order-th time derivative of every segment at local time s, shape (N, dof)."""
    N = D.size
    c = X.reshape(N, C, -1)
    out = np.zeros((N, c.shape[2]))
    for m in range(order, C):
        f = np.prod(np.arange(m - order + 1, m + 1)) if order else 1.0
        out += f * s ** (m - order) * c[:, m]
    return out / D[:, None] ** order


@pytest.mark.parametrize("degree", [5, 6, 7])
def test_it_is_the_kkt_optimum(degree: int) -> None:
    rng = np.random.default_rng(degree)
    for _ in range(120):
        N = int(rng.integers(1, 40))
        spread = float(rng.choice([1.0, 1.5, 2.0, SPLINE_MAX_SPREAD]))
        st, b, _ = _problem(rng, N, spread, degree)
        X_kkt = st.core.solve(b)
        X = clamped_quintic_spline(st.durations, b, degree + 1)
        assert X is not None and X.shape == X_kkt.shape
        assert np.abs(X - X_kkt).max() <= 1e-9 * (1.0 + np.abs(X_kkt).max())
        if degree > 5:  # the optimum over degree-L pieces is quintic
            assert np.all(X.reshape(N, degree + 1, -1)[:, 6:] == 0.0)


def test_boundary_waypoints_and_c4_junctions() -> None:
    rng = np.random.default_rng(11)
    st, b, (q0, qd0, qdd0, W) = _problem(rng, 9, 3.0)
    D, C = st.durations, 6
    X = clamped_quintic_spline(D, b, C)
    assert X is not None
    start = [_derivs(X, D, C, 0.0, r)[0] for r in range(3)]
    np.testing.assert_allclose(start, [q0, qd0, qdd0], atol=1e-9)
    np.testing.assert_allclose(_derivs(X, D, C, 1.0, 0), W, atol=1e-12)
    for r in (1, 2):  # at rest at the end
        np.testing.assert_allclose(_derivs(X, D, C, 1.0, r)[-1], 0.0, atol=1e-8)
    for r in range(5):  # q .. snap continuous at every interior knot (C2 asked, C4 optimal)
        left, right = _derivs(X, D, C, 1.0, r)[:-1], _derivs(X, D, C, 0.0, r)[1:]
        scale = 1.0 + np.abs(left).max()
        assert np.abs(left - right).max() <= 1e-8 * scale, f"order {r}"


def test_one_segment_from_rest_is_the_minimum_jerk_quintic() -> None:
    D = np.array([1.3])
    st = QPStructure(D, 5, FC)
    q0, q1 = np.array([0.2, -1.0]), np.array([1.1, 0.5])
    X = clamped_quintic_spline(D, st.rhs(q0, np.zeros(2), np.zeros(2), q1[None, :]), 6)
    assert X is not None
    expected = np.zeros((6, 2))
    expected[0] = q0
    expected[3], expected[4], expected[5] = 10 * (q1 - q0), -15 * (q1 - q0), 6 * (q1 - q0)
    np.testing.assert_allclose(X, expected, atol=1e-12)


def test_structure_uses_it_for_new_durations_without_building_a_core() -> None:
    rng = np.random.default_rng(5)
    st, b, _ = _problem(rng, 5, 1.4)
    X = st.rhs_optimum(b)
    assert not st.has_core  # neither the KKT matrix nor its factorisation was built
    np.testing.assert_allclose(X, st.core.solve(b), atol=1e-10)
    assert st.has_core
    np.testing.assert_allclose(st.rhs_optimum(b), X, atol=1e-10)  # now from the core


@pytest.mark.parametrize(
    "degree, cost, spread",
    [(4, "exact", 1.5), (5, "sampled", 1.5), (5, "exact", 2 * SPLINE_MAX_SPREAD)],
)
def test_structure_keeps_the_kkt_path_where_the_closed_form_does_not_apply(degree, cost, spread) -> None:
    rng = np.random.default_rng(9)
    D = rng.uniform(0.05, 0.05 * spread, 6)
    D[0], D[1] = 0.05, 0.05 * spread
    st = QPStructure(D, degree, FC, cost=cost)
    b = st.rhs(rng.normal(size=3), rng.normal(size=3), rng.normal(size=3), rng.normal(size=(6, 3)))
    X = st.rhs_optimum(b)
    assert st.has_core
    assert np.abs(st.A_eq @ X - b).max() <= 1e-9 * (1 + np.abs(b).max())


def test_a_singular_knot_system_falls_back_to_the_kkt_path(monkeypatch) -> None:
    rng = np.random.default_rng(3)
    st, b, _ = _problem(rng, 4, 1.2)
    real = spline.scipy.linalg.lapack.dgesv

    def singular(a, rhs):
        lu, piv, x, _ = real(a, rhs)
        return lu, piv, x * np.nan, 1

    monkeypatch.setattr(spline.scipy.linalg.lapack, "dgesv", singular)
    assert clamped_quintic_spline(st.durations, b, 6) is None
    X = st.rhs_optimum(b)
    assert np.isfinite(X).all() and st.has_core
    assert np.abs(st.A_eq @ X - b).max() <= 1e-9 * (1 + np.abs(b).max())


def test_a_general_right_hand_side_takes_the_kkt_path() -> None:
    """equality_optimum answers A_eq x = b for any b (the QP's projections), which the spline,
    reading b in rhs()'s layout, could not: it never takes the closed form."""
    rng = np.random.default_rng(21)
    st, b, _ = _problem(rng, 5, 1.3)
    g = b + rng.normal(size=b.shape)  # junction and terminal rows no longer as rhs() builds them
    X = st.equality_optimum(g)
    assert np.abs(st.A_eq @ X - g).max() <= 1e-9 * (1 + np.abs(g).max())
