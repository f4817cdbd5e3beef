"""What the control layer drives: a robot's :class:`Driver`, its :class:`Gripper`, and the
:class:`DriverFamily` that builds both for the robots of a cell.

A *driver family* (the pybullet simulator, a real arm's library, a test's in-memory arm) is
selected per robot by its config's ``[driver] kind`` (:mod:`wosplan.config.families` holds the
registry). For the robots of one cell that name its kinds the family opens one
:class:`DriverGroup`: their drivers, their grippers and whatever they share (a simulated world, a
physics process, network connections). The composition root (:mod:`wosplan.runtime`) builds the
clock, asks each family for its group, and wires every driver to a dispatcher. Nothing here
knows any family.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from wosplan.config.loader import ConfigTable
from wosplan.config.schema import CellConfig, DriverConfig, RobotConfig
from wosplan.errors import DriverError

__all__ = ["Driver", "DriverFamily", "DriverGroup", "FamilyContext", "Gripper"]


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
    #: robot time [s] at which the reference being written was evaluated, set by the dispatcher
    #: right before :meth:`write` (a driver that interpolates between ticks needs it exactly)
    tick_time: float = 0.0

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


@runtime_checkable
class Gripper(Protocol):
    """A robot's gripper behind ``/gripper``, as the service and the server use it.

    ``command`` is called on the robot's gripper thread (never a dispatcher or the event loop) and
    may block until the fingers stop; ``state`` from any thread, and it must not block.
    """

    def command(
        self, action: str, width: float | None = None, force: float | None = None, *, timeout: float = 10.0
    ) -> dict[str, Any]:
        """Open (``"open"``) or close (``"close"``) to ``width`` [m] with at most ``force`` [N]
        (None: the config's defaults) and block until the fingers stop.

        Returns ``{"action", "width" [m], "grasped"}``. Raises ValidationError for a bad action,
        width or force (nothing commanded), DriverError when the gripper fails or times out."""
        ...

    def state(self) -> dict[str, Any]:
        """``{"width" [m], "grasped", "moving"}`` now."""
        ...

    def close(self) -> None:
        """Release it; a waiting command raises DriverError (idempotent)."""
        ...


@dataclass(frozen=True)
class FamilyContext:
    """What a family gets to open its robots of a cell.

    cell: the whole cell (``physics_dt``, ``gravity``, every robot). robots: this family's robots,
    in the cell's order. clock: the robot clock every dispatcher runs on (``clock.is_lockstep``;
    a :class:`~wosplan.dispatch.clock.RealtimeClock` has an ``origin``). rt_priority: the
    dispatchers' opt-in SCHED_FIFO priority (None: normal); a family's own timing threads usually
    take one below. gui, physics: simulator settings from the command line (``--gui``,
    ``--physics``); a family without a simulator ignores them.
    """

    cell: CellConfig
    robots: tuple[RobotConfig, ...]
    clock: Any
    rt_priority: int | None = None
    gui: bool = False
    physics: str | None = None


class DriverGroup:
    """The drivers one family runs for its robots of a cell, and what they share.

    Lifecycle, driven by the runtime: built by :meth:`DriverFamily.open`; then :meth:`start` once
    in real time (before the dispatcher threads start) or, in lockstep, :meth:`step` once per
    physics step from the runner thread; :meth:`stop` after the dispatchers stopped; :meth:`close`
    last (also after a failed start; idempotent). The defaults do nothing except close the drivers
    and the grippers handed out.

    Attributes:
        drivers: a :class:`Driver` per robot id, every robot of the context.
    """

    drivers: Mapping[str, Driver]

    def __init__(self, drivers: Mapping[str, Driver] | None = None) -> None:
        self.drivers = dict(drivers or {})
        self._grippers: list[Gripper] = []

    def gripper(self, robot: RobotConfig) -> Gripper | None:
        """The robot's gripper (called at most once per robot with ``robot.gripper`` set), or None."""
        return None

    def step(self) -> None:
        """Lockstep: advance the family's physics by one ``cell.physics_dt`` (runner thread, after
        the dispatchers' ticks of that step). Raise DriverError if the simulator is gone."""

    def start(self) -> None:
        """Real time: start the family's own threads or processes (physics, connections)."""

    def stop(self, timeout: float = 5.0) -> None:
        """Stop and join what :meth:`start` started (the dispatchers are stopped already)."""

    def metrics(self) -> Mapping[str, float]:
        """Counters of what the family's robots share, for ``/metrics``: ``physics_steps`` and
        ``physics_missed_steps`` (real-time steps a simulator dropped); ``/metrics`` shows those
        names only. Default: none."""
        return {}

    def close(self) -> None:
        """Close every driver, then release what they share (idempotent)."""
        for drv in self.drivers.values():
            drv.close()


class DriverFamily:
    """A kind of robot driver that a cell can use: registered by name, chosen by ``[driver] kind``.

    Subclass it (or provide the same attributes) and register an instance with
    :func:`wosplan.runtime.register_family` or the entry-point group ``wosplan.driver_families``.

    Attributes:
        name: the family's name (``"pybullet"``). kinds: the ``[driver] kind`` values it builds.
        lockstep: whether it can run on the simulated lockstep clock (a simulator can; a real arm
            cannot: a lockstep cell with it is refused with a clear error).
        extra: the pip extra that installs its dependencies, named when they are missing.
    """

    name: str = ""
    kinds: tuple[str, ...] = ()
    lockstep: bool = True
    extra: str | None = None

    def driver_config(self, kind: str, table: ConfigTable, dof: int) -> DriverConfig:
        """Validate the robot file's ``[driver]`` table (``kind`` already read) and build its
        :class:`~wosplan.config.schema.DriverConfig`; family-specific settings go into
        ``options``. Raise ``table.error(table.field(key), message)`` naming the field. The default
        accepts no other key."""
        table.finish()
        return DriverConfig(kind=kind)

    def open(self, context: FamilyContext) -> DriverGroup:
        """Build the drivers of ``context.robots`` (and what they share) on ``context.clock``.

        Raises:
            ConfigError / DriverError: naming what is wrong; nothing is left running.
        """
        raise NotImplementedError
