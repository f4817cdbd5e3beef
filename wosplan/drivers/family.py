"""The pybullet driver family: kinds ``position``, ``velocity`` and ``torque``.

All pybullet robots of a cell share one simulated world: a :class:`~wosplan.drivers.world.SimWorld`
in this process (``physics="thread"``, and always in lockstep, where the runner steps it), or one
physics child process (``physics="process"``, :mod:`wosplan.drivers.process`), the default in real
time without the GUI where it is supported.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from wosplan.config.loader import ConfigTable
from wosplan.config.schema import CellConfig, DriverConfig, PIDGains, RobotConfig
from wosplan.dispatch.driver import DriverFamily, DriverGroup, FamilyContext, Gripper
from wosplan.dispatch.priority import timing_priority
from wosplan.errors import ValidationError

__all__ = ["PhysicsMode", "PybulletFamily", "PybulletGroup", "resolve_physics"]

PhysicsMode = Literal["process", "thread"]
"""Where a realtime cell's physics runs: a child process (:mod:`wosplan.drivers.process`) or a
thread of this process (lockstep always steps the world here)."""


def resolve_physics(physics: PhysicsMode | str | None, clock_mode: str, gui: bool) -> PhysicsMode:
    """Where a runtime's physics runs: ``physics``, or by default ``process`` in real time without
    the GUI where :func:`~wosplan.drivers.process.supported`, else ``thread``.

    Raises:
        ValidationError: an unknown mode, or ``process`` with the lockstep clock or the GUI (both
            step the world in this process).
    """
    from wosplan.drivers.process import supported as process_supported

    if physics is None:
        return "process" if clock_mode == "realtime" and not gui and process_supported() else "thread"
    if physics not in ("process", "thread"):
        raise ValidationError(f"physics must be 'process' or 'thread', got {physics!r}", field="physics")
    if physics == "process" and (clock_mode == "lockstep" or gui):
        raise ValidationError(
            "physics='process' needs the realtime clock without the GUI (lockstep and the GUI step "
            "the world in the daemon's own process); use physics='thread' (--physics thread) or "
            "leave it out",
            field="physics",
        )
    return physics  # type: ignore[return-value]


def _nonneg(t: ConfigTable, key: str, n: int, unit: str) -> np.ndarray:
    v = t.vector(key, n, what=f" (one per joint: {n}){unit}")
    if np.any(v < 0):
        i = int(np.argmin(v))
        raise t.error(f"{t.field(key)}[{i}]", f"expected gains >= 0, entry {i} is {v[i]}")
    return v


class PybulletGroup(DriverGroup):
    """The pybullet robots of a cell in one world (``world``) or one physics process (``sim``).

    Attributes:
        physics: ``"thread"`` or ``"process"``. world: the in-process SimWorld, or None. sim: the
            SimProcess, or None.
    """

    def __init__(self, context: FamilyContext) -> None:
        super().__init__()
        clock = context.clock
        mode = "lockstep" if clock.is_lockstep else "realtime"
        self.physics = resolve_physics(context.physics, mode, context.gui)
        # the family's robots only: a mixed cell's other robots are not in this world
        cell = context.cell
        if tuple(context.robots) != tuple(cell.robots):
            cell = CellConfig(robots=tuple(context.robots), physics_dt=cell.physics_dt,
                              gravity=cell.gravity, source=cell.source)
        self.cell = cell
        self.world = None
        self.sim = None
        prio = timing_priority(context.rt_priority)
        try:
            if self.physics == "process":
                from wosplan.drivers.process import SimProcess

                self.sim = SimProcess(cell, clock, rt_priority=prio)
                self.drivers = dict(self.sim.drivers)
            else:
                from wosplan.drivers.factory import create_sim_driver
                from wosplan.drivers.world import SimWorld

                self.world = SimWorld(cell, gui=context.gui, clock=clock)
                self.world.rt_priority = prio
                for cfg in cell.robots:
                    self.drivers[cfg.id] = create_sim_driver(self.world, cfg)
        except BaseException:
            self.close()
            raise
        if self.world is not None:
            self.step = self.world.step  # the runner calls it every physics step: no extra frame

    def gripper(self, robot: RobotConfig) -> Gripper | None:
        if robot.gripper is None:
            return None
        if self.sim is not None:
            return self.sim.grippers[robot.id]
        from wosplan.drivers.gripper import SimGripper

        return SimGripper(self.world, robot)

    def step(self) -> None:  # replaced by the world's own step in __init__
        self.world.step()  # type: ignore[union-attr]

    def start(self) -> None:
        if self.sim is not None:
            self.sim.start()
        else:
            self.world.start()  # type: ignore[union-attr]

    def stop(self, timeout: float = 5.0) -> None:
        if self.world is not None:
            self.world.stop(timeout)

    def metrics(self) -> dict[str, float]:
        physics = self.sim if self.sim is not None else self.world
        if physics is None:
            return {}
        return {"physics_steps": physics.steps, "physics_missed_steps": physics.missed_steps}

    def close(self, timeout: float = 5.0) -> None:
        super().close()
        if self.world is not None:
            self.world.close()
        if self.sim is not None:
            self.sim.close(timeout)


class PybulletFamily(DriverFamily):
    """pybullet arms: position, velocity or torque control of a simulated world."""

    name = "pybullet"
    kinds = ("position", "velocity", "torque")
    lockstep = True

    def driver_config(self, kind: str, table: ConfigTable, dof: int) -> DriverConfig:
        """``max_force`` (per joint [N·m], optional) and, for ``torque``, ``gains`` kp, kd, ki."""
        t, n = table, dof
        max_force = t.vector("max_force", n, required=False, what=" [N·m]", positive=True)
        gains = None
        g = t.table("gains", required=kind == "torque")
        if g is not None:
            gains = PIDGains(
                kp=_nonneg(g, "kp", n, " [N·m/rad]"),
                kd=_nonneg(g, "kd", n, " [N·m·s/rad]"),
                ki=_nonneg(g, "ki", n, " [N·m/(rad·s)]"),
            )
            g.finish()
        t.finish()
        return DriverConfig(kind=kind, gains=gains, max_force=max_force)

    def open(self, context: FamilyContext) -> PybulletGroup:
        return PybulletGroup(context)
