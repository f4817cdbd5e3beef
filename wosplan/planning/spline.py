"""The equality-only optimum in closed form: the clamped quintic spline.

With the exact jerk cost and degree L >= 5, the minimum of ``∫ jerk²`` under the planner's equalities
(start state, waypoints at their times, C2 junctions, end at rest) is the clamped quintic spline:
over all C2 functions through the waypoints with those end conditions, the minimiser is quintic
on each segment and C4 at the junctions (the Euler-Lagrange equation of ``∫ q'''²`` and its natural
conditions). It is itself a C2 piecewise polynomial of degree 5 <= L, so it is also the optimum over
the planner's degree-L pieces: the coefficients above s^5 are zero.

Each segment is the quintic Hermite interpolant of its end states (q, qd, qdd). The unknowns are
qd and qdd at the N - 1 interior knots; jerk and snap continuity there give a block-tridiagonal
system of 2(N - 1) equations, whatever the number of joints (they share it: one solve, one column
per joint). Against the (4N + 2)-row KKT system of the general path (``qp._Core``) this builds and
factorises an 8 x 8 matrix for N = 5 instead of a 52 x 52 one, and needs no cost matrix: the path
of a request whose durations are new (``QPStructure.rhs_optimum``).

Scaling: unknowns are ``τ qd`` and ``τ² qdd`` with ``τ`` the shortest duration, and the equations
are multiplied by ``τ³`` (jerk) and ``τ⁴`` (snap), so entries are polynomials in ``τ / D_k <= 1``.
It is used up to :data:`SPLINE_MAX_SPREAD` between the longest and the shortest duration.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.linalg.lapack

__all__ = ["SPLINE_MAX_SPREAD", "clamped_quintic_spline"]

#: Largest ratio of the longest to the shortest duration the closed form is used for (beyond, the
#: KKT path with its equilibration and refinement is used: the knot matrix's entries scale like
#: (τ/D)^1..3 and the right-hand sides like (τ/D)^3..4, so long segments' rows get small).
SPLINE_MAX_SPREAD = 8.0

# Quintic Hermite on s in [0, 1]: coefficients of s^0..s^5 from (p0, V0, A0, p1, V1, A1), where V and
# A are the end velocity and acceleration in local time (D qd, D² qdd).
_HERMITE = np.array(
    [
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.5, 0.0, 0.0, 0.0],
        [-10.0, -6.0, -1.5, 10.0, -4.0, 0.5],
        [15.0, 8.0, 1.5, -15.0, 7.0, -1.0],
        [-6.0, -3.0, -0.5, 6.0, -3.0, 0.5],
    ]
)
_HERMITE.flags.writeable = False

# Entries of the knot equations as combinations of (r_L, r_L², r_L³, r_R, r_R², r_R³), r = τ / D of
# the segment left (L) and right (R) of the knot. Columns: the 2 x 2 blocks (row jerk/snap, column
# qd/qdd) coupling the knot to the previous knot, to itself and to the next one.
#   jerk: -24 rL² v₋ - 3 rL a₋ + 36 (rR² - rL²) v + 9 (rL + rR) a + 24 rR² v₊ - 3 rR a₊
#   snap: -168 rL³ v₋ - 24 rL² a₋ - 192 (rL³ + rR³) v + 36 (rL² - rR²) a - 168 rR³ v₊ + 24 rR² a₊
_BLOCKS = np.zeros((6, 12))
# previous knot: [[-24 rL², -3 rL], [-168 rL³, -24 rL²]]
_BLOCKS[1, 0], _BLOCKS[0, 1], _BLOCKS[2, 2], _BLOCKS[1, 3] = -24.0, -3.0, -168.0, -24.0
# this knot: [[36 (rR² - rL²), 9 (rL + rR)], [-192 (rL³ + rR³), 36 (rL² - rR²)]]
_BLOCKS[4, 4], _BLOCKS[1, 4] = 36.0, -36.0
_BLOCKS[0, 5], _BLOCKS[3, 5] = 9.0, 9.0
_BLOCKS[2, 6], _BLOCKS[5, 6] = -192.0, -192.0
_BLOCKS[1, 7], _BLOCKS[4, 7] = 36.0, -36.0
# next knot: [[24 rR², -3 rR], [-168 rR³, 24 rR²]]
_BLOCKS[4, 8], _BLOCKS[3, 9], _BLOCKS[5, 10], _BLOCKS[4, 11] = 24.0, -3.0, -168.0, 24.0
_BLOCKS.flags.writeable = False
_POWERS = np.arange(5.0)  # r^0 .. r^4
_RHS_SCALE = np.array([60.0, -360.0])  # of r³Δ (jerk) and r⁴Δ (snap)
_RHS_SIGN = np.array([[-1.0], [1.0]])  # jerk: right minus left; snap: right plus left
_HERMITE_SCALE = np.array([0, 1, 2, 0, 1, 2])  # columns of r^-p that scale (q, τqd, τ²qdd) x 2


@lru_cache(maxsize=64)
def _pattern(N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the knot equations' block entries go in the flattened 2(N-1) x 2(N-1) matrix:
    ``(flat index, entry index)`` for every entry that exists (no previous knot at the first
    interior knot, no next one at the last), and the (N-1, 6) indices into the flattened (N, 5)
    powers of r that give each interior knot's (r_L, r_L², r_L³, r_R, r_R², r_R³). Read-only."""
    n = N - 1
    flat: list[int] = []
    src: list[int] = []
    for i in range(n):
        for blk, j in ((0, i - 1), (1, i), (2, i + 1)):
            if not 0 <= j < n:
                continue
            for e in range(4):
                row, col = 2 * i + e // 2, 2 * j + e % 2
                flat.append(row * 2 * n + col)
                src.append(i * 12 + blk * 4 + e)
    knot = np.arange(n)[:, None]
    left = np.concatenate((knot * 5 + np.arange(1, 4), (knot + 1) * 5 + np.arange(1, 4)), axis=1)
    out = (np.array(flat), np.array(src), left)
    for a in out:
        a.flags.writeable = False
    return out


def clamped_quintic_spline(durations: np.ndarray, b: np.ndarray, n_coef: int) -> np.ndarray | None:
    """Coefficients of the clamped quintic spline, in the planner's layout.

    durations: (N,) segment durations D_k [s]. b: (4N + 2, dof) equality right-hand sides
    (``QPStructure.rhs``: q0, qd0·D_0, qdd0·D_0², then the waypoints). n_coef: L + 1 >= 6.
    Returns (N·(L + 1), dof) coefficients of s^0..s^L per segment (zero above s^5), or None when the
    knot system is singular (the caller falls back to the KKT path). Small arrays throughout: each
    numpy call costs ~1 µs here, so the steps are folded into few calls.
    """
    D = durations
    N = D.size
    dof = b.shape[1]
    r = D.min() / D  # τ / D_k <= 1
    rp = r[:, None] ** _POWERS  # (N, 5): 1, r, r², r³, r⁴
    # knots (N + 1, 3, dof): q, τ qd, τ² qdd; the last knot is at rest
    kn = np.zeros((N + 1, 3, dof))
    kn[0, 0] = b[0]
    kn[1:, 0] = b[3 : 3 + N]
    kn[0, 1:] = b[1:3] * rp[0, 1:3, None]  # qd0 D0 (τ / D0) and qdd0 D0² (τ / D0)²
    if N > 1:
        n = 2 * (N - 1)
        flat, src, left = _pattern(N)
        # (N-1, 12): the blocks of every interior knot, from the r of the segments on either side
        entries = rp.reshape(-1)[left] @ _BLOCKS
        M = np.zeros(n * n)
        M[flat] = entries.reshape(-1)[src]
        # right-hand sides: 60 (r³Δ)_R - 60 (r³Δ)_L and -360 (r⁴Δ)_L - 360 (r⁴Δ)_R
        G = (rp[:, 3:] * _RHS_SCALE)[:, :, None] * (kn[1:, 0] - kn[:-1, 0])[:, None, :]
        rhs = G[1:] + G[:-1] * _RHS_SIGN
        # the first interior knot's coupling to the known start state moves to the right-hand side
        rhs[0] -= entries[0, :4].reshape(2, 2) @ kn[0, 1:]
        _, _, x, info = scipy.linalg.lapack.dgesv(M.reshape(n, n), rhs.reshape(n, dof))
        if info != 0:
            return None
        kn[1:N, 1:] = x.reshape(N - 1, 2, dof)
    # segment k: Hermite map, with its local-time scaling (V = D qd = (D/τ) τ qd, A likewise)
    # folded in, applied to the states of knots k and k + 1
    Hk = _HERMITE * (1.0 / rp[:, _HERMITE_SCALE])[:, None, :]
    X = Hk @ np.concatenate((kn[:-1], kn[1:]), axis=1)  # (N, 6, dof)
    if n_coef > 6:
        X = np.concatenate((X, np.zeros((N, n_coef - 6, dof))), axis=1)
    return X.reshape(N * n_coef, dof)
