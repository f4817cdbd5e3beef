"""Simple trajectories built without the planner: for tests, examples and drills of the dispatcher."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from wosplan.planning.trajectory import Trajectory

__all__ = ["min_jerk", "quintic_from_state"]

# Rows: conditions at s = 1 on q, dq/ds, d²q/ds² for the coefficients of s³, s⁴, s⁵.
_END = np.array([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]])


def quintic_from_state(t0: float, state: np.ndarray, q1: np.ndarray, duration: float) -> Trajectory:
    """One quintic segment from ``state`` (rows q [rad], qd [rad/s], qdd [rad/s²]) at ``t0`` [s] to
    ``q1`` at rest after ``duration`` [s] -- continuous in q, qd and qdd at ``t0``."""
    q0, v0, a0 = (np.asarray(state[i], dtype=float) for i in range(3))
    D = float(duration)
    c0, c1, c2 = q0, v0 * D, 0.5 * a0 * D**2
    rhs = np.stack([np.asarray(q1, dtype=float) - c0 - c1 - c2, -c1 - 2.0 * c2, -2.0 * c2])
    c3, c4, c5 = np.linalg.solve(_END, rhs)
    return Trajectory(t0, np.array([D]), np.stack([c0, c1, c2, c3, c4, c5])[None])


def min_jerk(t0: float, waypoints: Sequence[np.ndarray], durations: Sequence[float]) -> Trajectory:
    """Rest-to-rest min-jerk segments ``q0 + Δ(10s³ − 15s⁴ + 6s⁵)`` through ``waypoints`` [rad]
    (the first is the start), segment ``k`` lasting ``durations[k]`` [s], starting at ``t0`` [s]."""
    coeffs = []
    for a, b in itertools.pairwise(waypoints):
        a = np.asarray(a, dtype=float)
        d = np.asarray(b, dtype=float) - a
        z = np.zeros_like(d)
        coeffs.append([a, z, z, 10.0 * d, -15.0 * d, 6.0 * d])
    return Trajectory(t0, np.asarray(durations, dtype=float), np.array(coeffs))
