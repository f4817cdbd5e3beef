"""The driver interface: read the joint state, write a reference, report a fault."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from wosplan.errors import DriverError

__all__ = ["Driver"]


class Driver(ABC):
    """One robot's low-level interface, as the dispatcher sees it.

    ``read`` and ``write`` raise :class:`~wosplan.errors.DriverError` on failure and while the driver
    is faulted; :meth:`reset` re-initialises it. Implementations are called from the dispatcher
    thread (read/write) and from any thread for reset/close/inject_fault.

    Attributes:
        dof: number of joints. fault: ``None``, or why the driver is faulted.
    """

    dof: int
    fault: str | None = None

    @abstractmethod
    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured joint positions [rad] and velocities [rad/s], as new (dof,) arrays."""

    @abstractmethod
    def write(self, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> None:
        """Command the reference q [rad], qd [rad/s], qdd [rad/s²] (each (dof,)); not retained."""

    def reset(self) -> None:
        """Clear the fault and re-initialise (hold the current position).

        Raises:
            DriverError: re-initialisation failed.
        """
        self.fault = None

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (idempotent)."""

    def inject_fault(self, reason: str = "injected fault") -> None:
        """Fault drill: from now on read/write raise DriverError(reason) until :meth:`reset`."""
        self.fault = reason

    def _check(self) -> None:
        """Raise DriverError if faulted."""
        if self.fault is not None:
            raise DriverError(f"driver faulted: {self.fault}", reason=self.fault)
