"""Piecewise-polynomial joint trajectories in local, normalised time.

A :class:`Trajectory` knows nothing of servers, threads or simulators: it is built from segment
durations and coefficients and evaluated at any time on the robot clock.
"""

from __future__ import annotations

import bisect
import itertools
from functools import lru_cache
from math import factorial

import numpy as np

__all__ = ["Trajectory"]

_N_DERIV = 4  # position, velocity, acceleration, jerk


@lru_cache(maxsize=16)
def _derivative_map(n_coef: int) -> np.ndarray:
    """(4·C, C) map from coefficients of s^m to those of s^p of the d-th s-derivative, d = 0..3:
    row d·C + p, column p + d holds (p+d)!/p!."""
    out = np.zeros((_N_DERIV * n_coef, n_coef))
    for d in range(_N_DERIV):
        for p in range(n_coef - d):
            out[d * n_coef + p, p + d] = factorial(p + d) / factorial(p)
    return out


@lru_cache(maxsize=16)
def _exponents(n_coef: int) -> np.ndarray:
    """0, 1, ..., L as floats (read-only)."""
    e = np.arange(n_coef, dtype=float)
    e.flags.writeable = False
    return e


@lru_cache(maxsize=16)
def _ones(n: int) -> np.ndarray:
    o = np.ones(n)
    o.flags.writeable = False
    return o


def table_map(durations: np.ndarray, n_coef: int) -> np.ndarray:
    """The linear map from stacked coefficients (N·C rows, one column per joint) to the evaluation
    tables of :class:`Trajectory` (N·C·4 rows, row (k·C + p)·4 + d: the coefficient of s^p in the
    d-th time derivative of segment k). Block diagonal, shape (N·C·4, N·C)."""
    D = np.asarray(durations, dtype=float).reshape(-1)
    N, C = D.size, n_coef
    base = _derivative_map(C).reshape(_N_DERIV, C, C).transpose(1, 0, 2).reshape(C * _N_DERIV, C)
    scale = 1.0 / D[:, None] ** np.arange(_N_DERIV)[None, :]  # (N, 4)
    out = np.zeros((N * C * _N_DERIV, N * C))
    for k in range(N):
        rows = slice(k * C * _N_DERIV, (k + 1) * C * _N_DERIV)
        out[rows, k * C : (k + 1) * C] = base * np.tile(scale[k], C)[:, None]
    return out


class Trajectory:
    """A piecewise polynomial joint trajectory.

    Segment ``k`` spans ``[T_k, T_k + D_k]`` on the robot clock and, with the local normalised time
    ``s = (t - T_k) / D_k`` in ``[0, 1]``, is ``q(t) = sum_m coeffs[k, m] * s**m`` per joint.

    Args:
        start_time: time at which the trajectory starts [s, robot clock].
        durations: segment durations D_k [s], shape (N,).
        coeffs: coefficients in normalised time [rad], shape (N, L+1, dof).
        initial_state: (4, dof) state returned before ``start_time`` (q, qd, qdd, jerk); defaults to
            the trajectory's own value at ``start_time``.

    Before ``start_time`` it holds the initial state; after its end, the final position at rest.
    :meth:`evaluate_into` is the allocation-free hot path for one thread (the dispatcher);
    :meth:`state_at` and :meth:`sample` allocate and may be called from any thread.
    """

    __slots__ = (
        "_G",
        "_breaks",
        "_breaks_list",
        "_durations",
        "_exps",
        "_final",
        "_flat",
        "_initial",
        "_out",
        "_pows",
        "coeffs",
        "degree",
        "dof",
        "duration",
        "end_time",
        "start_time",
    )

    def __init__(
        self,
        start_time: float,
        durations: np.ndarray,
        coeffs: np.ndarray,
        initial_state: np.ndarray | None = None,
        *,
        tables: np.ndarray | None = None,
    ) -> None:
        durations = np.asarray(durations, dtype=float).reshape(-1)
        coeffs = np.asarray(coeffs, dtype=float)
        if coeffs.ndim != 3 or coeffs.shape[0] != durations.size:
            raise ValueError(
                f"coeffs must have shape (N, L+1, dof) with N={durations.size}, got {coeffs.shape}"
            )
        d_list = durations.tolist()
        if not d_list or not all(d > 0 for d in d_list):  # (NaN fails too)
            raise ValueError("durations must be positive")
        n_seg, n_coef, dof = coeffs.shape
        self.start_time = float(start_time)
        self.coeffs = coeffs
        self.degree = n_coef - 1
        self.dof = dof
        self._durations = durations
        # in Python floats: cheaper than numpy calls for the few segments of a request
        acc = list(itertools.accumulate(d_list, initial=self.start_time))
        self._breaks = np.array(acc)
        self._breaks_list = acc[:-1]
        self.end_time = float(self._breaks[-1])
        self.duration = self.end_time - self.start_time
        # G[k, p, d*dof + j] = (p+d)!/p! * c[k, p+d, j] / D_k^d: the d-th time derivative's coefficient
        # of s^p, so that one dot product with [1, s, ..., s^L] yields q, qd, qdd and jerk together.
        # one matmul: (4C x C) derivative map times each segment's (C x dof) coefficients
        if tables is not None:  # precomputed by the planner (table_map(...) @ coefficients)
            self._G = tables.reshape(n_seg, n_coef, _N_DERIV * dof)
        else:
            Gd = np.matmul(_derivative_map(n_coef), coeffs).reshape(n_seg, _N_DERIV, n_coef, dof)
            Gd *= (1.0 / durations[:, None] ** np.arange(_N_DERIV))[:, :, None, None]
            self._G = np.ascontiguousarray(Gd.transpose(0, 2, 1, 3)).reshape(n_seg, n_coef, _N_DERIV * dof)
        self._exps = _exponents(n_coef)
        self._pows = np.empty(n_coef)
        self._flat = np.empty(_N_DERIV * dof)
        self._out = self._flat.reshape(_N_DERIV, dof)
        final = np.zeros((_N_DERIV, dof))
        final[0] = _ones(n_coef) @ coeffs[-1]  # q at s = 1 (a product: cheaper than a sum here)
        self._final = final
        if initial_state is None:
            initial_state = self._segment_state(0, 0.0)
        self._initial = np.array(initial_state, dtype=float).reshape(_N_DERIV, dof)

    # -- construction helpers -------------------------------------------------------------------
    @classmethod
    def hold(cls, q: np.ndarray, start_time: float = 0.0) -> Trajectory:
        """A trajectory that rests at ``q`` forever (one constant segment)."""
        q = np.asarray(q, dtype=float).reshape(-1)
        coeffs = np.zeros((1, 6, q.size))
        coeffs[0, 0] = q
        return cls(start_time, np.array([1.0]), coeffs)

    # -- evaluation -----------------------------------------------------------------------------
    def _segment_state(self, k: int, s: float) -> np.ndarray:
        pows = np.power(s, self._exps)
        return (pows @ self._G[k]).reshape(_N_DERIV, self.dof)

    def _locate(self, t: float) -> tuple[int, float]:
        k = bisect.bisect_right(self._breaks_list, t) - 1
        return k, (t - self._breaks_list[k]) / self._durations[k]

    def evaluate_into(self, t: float, out: np.ndarray) -> np.ndarray:
        """Write the state at ``t`` into ``out`` (shape (4, dof): q, qd, qdd, jerk) and return it.

        Allocation-free apart from small temporaries; not re-entrant (one caller thread).
        """
        if t < self.start_time:
            out[...] = self._initial
        elif t >= self.end_time:
            out[...] = self._final
        else:
            k, s = self._locate(t)
            np.power(s, self._exps, out=self._pows)
            np.dot(self._pows, self._G[k], out=self._flat)
            out[...] = self._out
        return out

    def state_at(self, t: float) -> np.ndarray:
        """The state at ``t`` as a new (4, dof) array (q, qd, qdd, jerk). Thread-safe."""
        if t < self.start_time:
            return self._initial.copy()
        if t >= self.end_time:
            return self._final.copy()
        k, s = self._locate(t)
        return self._segment_state(k, s)

    def sample(self, times: np.ndarray) -> np.ndarray:
        """States at many times, shape (len(times), 4, dof). Thread-safe, vectorised."""
        times = np.asarray(times, dtype=float).reshape(-1)
        out = np.empty((times.size, _N_DERIV, self.dof))
        before = times < self.start_time
        after = times >= self.end_time
        inside = ~(before | after)
        out[before] = self._initial
        out[after] = self._final
        if np.any(inside):
            ti = times[inside]
            k = np.clip(np.searchsorted(self._breaks, ti, side="right") - 1, 0, self._durations.size - 1)
            s = (ti - self._breaks[k]) / self._durations[k]
            pows = s[:, None] ** self._exps[None, :]
            out[inside] = np.einsum("ip,ipc->ic", pows, self._G[k]).reshape(-1, _N_DERIV, self.dof)
        return out

    # -- properties -----------------------------------------------------------------------------
    @property
    def durations(self) -> np.ndarray:
        return self._durations.copy()

    @property
    def breaks(self) -> np.ndarray:
        """Segment boundary times on the robot clock, shape (N+1,)."""
        return self._breaks.copy()

    @property
    def waypoints(self) -> np.ndarray:
        """Joint positions at each segment end, shape (N, dof)."""
        return self.coeffs.sum(axis=1)

    @property
    def initial_state(self) -> np.ndarray:
        return self._initial.copy()

    @property
    def final_position(self) -> np.ndarray:
        return self._final[0].copy()

    def __repr__(self) -> str:
        return (
            f"Trajectory(start={self.start_time:.4f}s, duration={self.duration:.4f}s, "
            f"segments={self._durations.size}, dof={self.dof}, L={self.degree})"
        )
