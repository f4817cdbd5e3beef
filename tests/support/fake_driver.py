"""An in-memory driver without a simulator, for the dispatch layer's tests."""

from __future__ import annotations

import numpy as np

from wosplan.dispatch.driver import Driver

__all__ = ["FakeDriver"]


class FakeDriver(Driver):
    """An ideal arm that reaches each commanded reference one write later.

    ``read`` after the n-th ``write`` returns the (n-1)-th reference: measured position lags the
    reference by one tick, like a real arm that is read in the same tick it is commanded.

    Args:
        dof: joints. q0: initial position [rad] (zeros by default).
    """

    def __init__(self, dof: int, q0: np.ndarray | None = None) -> None:
        self.dof = int(dof)
        self.fault = None
        self._q = np.zeros(self.dof) if q0 is None else np.array(q0, dtype=float).reshape(self.dof)
        self._qd = np.zeros(self.dof)
        self._next_q = self._q.copy()
        self._next_qd = self._qd.copy()
        self.writes = 0
        self.resets = 0

    def write(self, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> None:
        self._check()
        self._q, self._qd = self._next_q, self._next_qd
        self._next_q = np.array(q_ref, dtype=float)
        self._next_qd = np.array(qd_ref, dtype=float)
        self.writes += 1

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        self._check()
        return self._q.copy(), self._qd.copy()

    def reset(self) -> None:
        self.fault = None
        self.resets += 1
