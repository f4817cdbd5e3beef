"""Simple trajectories built without the planner: for the dispatcher's tests and benchmarks."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from wosplan.planning.trajectory import Trajectory

__all__ = [
    "circle_joint_waypoints", "drawing_trajectory", "joint_waypoints", "line_joint_waypoints", "min_jerk",
    "quintic_from_state", "quintic_hermite",
]

# Rows: conditions at s = 1 on q, dq/ds, d²q/ds² for the coefficients of s³, s⁴, s⁵.
_END = np.array([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]])


class _Kinematics(Protocol):
    def fk_rp(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
    def jacobian(self, q: np.ndarray) -> np.ndarray: ...


def quintic_hermite(
    t0: float, q: np.ndarray, v: np.ndarray, a: np.ndarray, durations: Sequence[float]
) -> Trajectory:
    """Quintic segments matching knot positions ``q`` [rad], velocities ``v`` [rad/s] and
    accelerations ``a`` [rad/s²] (each (N+1, dof)); segment ``k`` lasts ``durations[k]`` [s]."""
    q, v, a = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (q, v, a))
    coeffs = []
    for k, D in enumerate(np.asarray(durations, dtype=float)):
        c0, c1, c2 = q[k], v[k] * D, 0.5 * a[k] * D**2
        rhs = np.stack([q[k + 1] - c0 - c1 - c2, v[k + 1] * D - c1 - 2.0 * c2, a[k + 1] * D**2 - 2.0 * c2])
        c3, c4, c5 = np.linalg.solve(_END, rhs)
        coeffs.append(np.stack([c0, c1, c2, c3, c4, c5]))
    return Trajectory(t0, np.asarray(durations, dtype=float), np.array(coeffs))


def quintic_from_state(t0: float, state: np.ndarray, q1: np.ndarray, duration: float) -> Trajectory:
    """One quintic segment from ``state`` (rows q [rad], qd [rad/s], qdd [rad/s²]) at ``t0`` [s] to
    ``q1`` at rest after ``duration`` [s] -- continuous in q, qd and qdd at ``t0``."""
    z = np.zeros_like(np.asarray(q1, dtype=float))
    return quintic_hermite(t0, [state[0], q1], [state[1], z], [state[2], z], [duration])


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


def joint_waypoints(
    model: _Kinematics, q_seed: np.ndarray, targets: np.ndarray, iters: int = 50
) -> np.ndarray:
    """Joint positions (n, dof) [rad] putting the EE at each of the ``targets`` (n, 3) [m, base
    frame] with the orientation it has at ``q_seed``: damped least squares, each solve seeded by the
    previous one (a small IK for tests; the planner has the real one)."""
    R0, _ = model.fk_rp(q_seed)
    out = []
    q = np.asarray(q_seed, dtype=float).copy()
    for target in np.asarray(targets, dtype=float):
        for _ in range(iters):
            R, p = model.fk_rp(q)
            rot_err = 0.5 * sum(np.cross(R[:, i], R0[:, i]) for i in range(3))
            err = np.concatenate([target - p, rot_err])
            if np.linalg.norm(err) < 1e-9:
                break
            J = model.jacobian(q)
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), err)
        out.append(q.copy())
    return np.array(out)


def circle_joint_waypoints(model: _Kinematics, q_seed: np.ndarray, radius: float, n: int) -> np.ndarray:
    """Joint positions (n+1, dof) [rad] of ``n + 1`` equally spaced points (first = last) of a
    horizontal circle of ``radius`` [m] through the EE position at ``q_seed``."""
    _, p0 = model.fk_rp(q_seed)
    ang = 2.0 * np.pi * np.arange(n + 1) / n
    pts = p0 + radius * np.stack([np.cos(ang) - 1.0, np.sin(ang), np.zeros_like(ang)], axis=1)
    return joint_waypoints(model, q_seed, pts)


def line_joint_waypoints(model: _Kinematics, q_seed: np.ndarray, length: float, n: int) -> np.ndarray:
    """Joint positions (n+1, dof) [rad] of ``n + 1`` equally spaced points of a ``length`` [m] line
    along the base y axis, starting at the EE position at ``q_seed``."""
    _, p0 = model.fk_rp(q_seed)
    s = np.linspace(0.0, length, n + 1)
    return joint_waypoints(model, q_seed, p0 + np.stack([np.zeros_like(s), s, np.zeros_like(s)], axis=1))


def drawing_trajectory(
    t0: float, q_start: np.ndarray, waypoints: np.ndarray, segment_duration: float, approach: float = 1.0
) -> Trajectory:
    """A drawing-like trajectory: a min-jerk approach of ``approach`` [s] from ``q_start`` to
    ``waypoints[0]``, then one quintic segment of ``segment_duration`` [s] per waypoint, through each
    with central-difference velocities (zero at the ends) and zero knot accelerations (C2)."""
    w = np.asarray(waypoints, dtype=float)
    D = float(segment_duration)
    v = np.zeros_like(w)
    v[1:-1] = (w[2:] - w[:-2]) / (2.0 * D)
    q = np.vstack([q_start, w])
    v = np.vstack([np.zeros_like(w[0]), v])
    a = np.zeros_like(q)
    return quintic_hermite(t0, q, v, a, [approach] + [D] * (len(w) - 1))
