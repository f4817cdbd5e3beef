"""A ring buffer of every dispatcher tick: time, reference q/qd/qdd and measured q.

One writer (the dispatcher thread) and any number of readers, without a lock: the writer marks
row ``n`` as begun, fills slot ``n % capacity`` in place and publishes it by incrementing ``n``;
a reader copies the rows it wants and afterwards drops any row the writer may have overwritten
meanwhile. The writer never waits for a reader and never allocates.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["TraceBuffer"]


class TraceBuffer:
    """The last ``seconds`` of ticks of one robot.

    Args:
        dof: joints. control_hz: ticks per second [Hz]. seconds: history kept [s].
    """

    def __init__(self, dof: int, control_hz: float, seconds: float = 60.0) -> None:
        if dof <= 0 or not control_hz > 0 or not seconds > 0:
            raise ValueError(f"bad trace size: dof={dof}, control_hz={control_hz}, seconds={seconds}")
        self.dof = int(dof)
        self.control_hz = float(control_hz)
        self.seconds = float(seconds)
        self.capacity = math.ceil(seconds * control_hz) + 1
        self._t = np.zeros(self.capacity)
        self._q_ref = np.zeros((self.capacity, dof))
        self._qd_ref = np.zeros((self.capacity, dof))
        self._qdd_ref = np.zeros((self.capacity, dof))
        self._q = np.zeros((self.capacity, dof))
        self._n = 0  # rows published; row k lives in slot k % capacity
        self._begun = 0  # rows whose writing has begun (_n or _n + 1)

    def __len__(self) -> int:
        return min(self._n, self.capacity)

    @property
    def total(self) -> int:
        """Rows ever written (including overwritten ones)."""
        return self._n

    def record(self, t: float, ref: np.ndarray, q: np.ndarray) -> None:
        """Store one tick in place: ``t`` [s], ``ref`` (>= 3, dof) q/qd/qdd [rad, rad/s, rad/s²],
        measured ``q`` (dof,) [rad]. Called by the single writer thread."""
        n = self._n
        self._begun = n + 1
        i = n % self.capacity
        self._t[i] = t
        self._q_ref[i] = ref[0]
        self._qd_ref[i] = ref[1]
        self._qdd_ref[i] = ref[2]
        self._q[i] = q
        self._n = n + 1  # publish

    def arrays(self, seconds: float | None = None) -> dict[str, np.ndarray]:
        """The last ``seconds`` [s] of ticks (default: the whole buffer), oldest first, as copies:
        ``t`` (n,), ``q_ref``, ``qd_ref``, ``qdd_ref``, ``q`` (n, dof)."""
        n1 = self._n
        want = self.capacity if seconds is None else math.ceil(max(seconds, 0.0) * self.control_hz) + 2
        m = min(n1, self.capacity, want)
        seq = np.arange(n1 - m, n1)
        slots = seq % self.capacity
        out = {
            "t": self._t[slots],
            "q_ref": self._q_ref[slots],
            "qd_ref": self._qd_ref[slots],
            "qdd_ref": self._qdd_ref[slots],
            "q": self._q[slots],
        }
        begun = self._begun
        # Row s shares its slot with row s + capacity: it may have been overwritten during the
        # copy if the writing of that row had begun.
        keep = seq >= begun - self.capacity
        if seconds is not None and m:
            keep &= out["t"] >= out["t"][-1] - seconds - 1e-9
        if not keep.all():
            out = {k: v[keep] for k, v in out.items()}
        return out

    def last(self, seconds: float = 10.0) -> dict[str, Any]:
        """The contract's ``/trace`` body for the last ``seconds`` [s] (at most the buffer):
        ``{"t": [...], "q_ref": [[...]], "qd_ref": [[...]], "qdd_ref": [[...]], "q": [[...]]}``."""
        return {k: v.tolist() for k, v in self.arrays(min(seconds, self.seconds)).items()}
