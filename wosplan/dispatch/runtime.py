"""A simulated cell ready to run: world, drivers, boxes, dispatchers and their threads."""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import partial
from typing import Any, Literal

from wosplan.config.schema import CellConfig
from wosplan.dispatch.box import TrajectoryBox
from wosplan.dispatch.clock import LockstepClock, RealtimeClock
from wosplan.dispatch.dispatcher import Dispatcher
from wosplan.dispatch.runner import LockstepRunner
from wosplan.drivers.base import Driver
from wosplan.drivers.factory import create_sim_driver
from wosplan.drivers.process import SimProcess
from wosplan.drivers.process import supported as process_supported
from wosplan.drivers.world import SimWorld
from wosplan.errors import ValidationError

__all__ = ["DEFAULT_SWITCH_INTERVAL", "CellEventFn", "PhysicsMode", "SimRuntime", "resolve_physics"]

DEFAULT_SWITCH_INTERVAL = 0.0005
"""[s] GIL switch interval while a real-time runtime runs."""

PhysicsMode = Literal["process", "thread"]
"""Where a realtime cell's physics runs: a child process (:mod:`wosplan.drivers.process`) or a
thread of this process (lockstep always steps the world here)."""

def resolve_physics(physics: PhysicsMode | None, clock_mode: str, gui: bool) -> PhysicsMode:
    """Where a runtime's physics runs: ``physics``, or by default ``process`` in real time without
    the GUI where :func:`~wosplan.drivers.process.supported`, else ``thread``.

    Raises:
        ValidationError: an unknown mode, or ``process`` with the lockstep clock or the GUI (both
            step the world in this process).
    """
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
    return physics


CellEventFn = Callable[[str, str, "str | None", float, dict[str, Any]], None]
"""``on_event(robot_id, kind, motion_id, t, info)``."""


class SimRuntime:
    """Everything that runs a simulated cell.

    Args:
        cell: the cell. clock_mode: ``"realtime"`` (a dispatcher thread per robot and a physics
            thread) or ``"lockstep"`` (one :class:`LockstepRunner` thread on a simulated clock).
        gui: open the pybullet GUI. on_event: ``fn(robot_id, kind, motion_id, t, info)`` for every
            dispatcher (each dispatcher's ``on_event`` attribute can also be set afterwards).
        trace_seconds: trace history per robot [s].
        switch_interval: in real time, the CPython GIL switch interval [s] set while running
            (restored by :meth:`stop`); the default 5 ms lets any Python thread delay a waking
            dispatcher by up to 5 ms. None leaves it alone.
        rt_priority: opt-in ``SCHED_FIFO`` priority (1..99) of the dispatcher threads and, one
            below, of the physics thread (:mod:`wosplan.dispatch.priority`); None: normal.
        physics: ``"process"`` (the default in real time without GUI, on POSIX: pybullet and the
            drivers' physics-rate hooks in a child process, off this interpreter's GIL) or
            ``"thread"`` (a physics thread here; always so in lockstep).

    Attributes:
        clock, world (physics="thread") or sim (physics="process"), drivers, boxes, dispatchers
        (dicts by robot id), runner (lockstep only).
    """

    def __init__(
        self,
        cell: CellConfig,
        *,
        clock_mode: Literal["realtime", "lockstep"] = "realtime",
        gui: bool = False,
        on_event: CellEventFn | None = None,
        trace_seconds: float = 60.0,
        switch_interval: float | None = DEFAULT_SWITCH_INTERVAL,
        rt_priority: int | None = None,
        physics: PhysicsMode | None = None,
    ) -> None:
        if clock_mode not in ("realtime", "lockstep"):
            raise ValidationError(
                f"clock_mode must be 'realtime' or 'lockstep', got {clock_mode!r}", field="clock_mode"
            )
        physics = resolve_physics(physics, clock_mode, gui)
        self.cell = cell
        self.clock_mode = clock_mode
        self.physics = physics
        self.clock: RealtimeClock | LockstepClock = (
            LockstepClock(cell.physics_dt) if clock_mode == "lockstep" else RealtimeClock()
        )
        #: the in-process world (physics="thread"), or None
        self.world: SimWorld | None = None
        #: the physics process (physics="process"), or None
        self.sim: SimProcess | None = None
        self.drivers: dict[str, Driver] = {}
        self.boxes: dict[str, TrajectoryBox] = {}
        self.dispatchers: dict[str, Dispatcher] = {}
        self.runner: LockstepRunner | None = None
        self._started = False
        self._closed = False
        self.switch_interval = switch_interval
        self._saved_switch_interval: float | None = None
        prio = None if rt_priority is None else max(1, rt_priority - 1)  # physics one below
        try:
            if physics == "process":
                self.sim = SimProcess(cell, self.clock, rt_priority=prio)
            else:
                self.world = SimWorld(cell, gui=gui, clock=self.clock)
                self.world.rt_priority = prio
            for cfg in cell.robots:
                driver = (
                    self.sim.drivers[cfg.id] if self.sim is not None else create_sim_driver(self.world, cfg)
                )
                self.drivers[cfg.id] = driver
                box = TrajectoryBox(cfg.dof, cfg.home)
                self.boxes[cfg.id] = box
                self.dispatchers[cfg.id] = Dispatcher(
                    cfg.id, driver, cfg.control_hz, self.clock, box, trace_seconds=trace_seconds,
                    on_event=partial(on_event, cfg.id) if on_event is not None else None,
                    rt_priority=rt_priority,
                )
            if clock_mode == "lockstep":
                self.runner = LockstepRunner(self.world, self.dispatchers.values(), self.clock)  # type: ignore[arg-type]
        except BaseException:
            self.stop()
            raise

    @property
    def is_lockstep(self) -> bool:
        return self.clock_mode == "lockstep"

    def start(self, *, paused: bool = False) -> None:
        """Start the threads: lockstep runner (``paused``: parked at t = 0 until advanced), or the
        physics thread and one dispatcher thread per robot."""
        if self._closed:
            raise ValidationError("this runtime was stopped; build a new one", field="runtime")
        self._started = True
        if self.runner is not None:
            self.runner.start(paused=paused)
            return
        if self.switch_interval is not None and self._saved_switch_interval is None:
            self._saved_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval)
        if self.sim is not None:
            self.sim.start()
        else:
            self.world.start()  # type: ignore[union-attr]
        for d in self.dispatchers.values():
            d.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Join every thread this runtime started, close the drivers and pybullet (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.runner is not None:
            self.runner.stop(timeout)
        for d in self.dispatchers.values():
            d.stop(timeout)
        if self.world is not None:
            self.world.stop(timeout)
        for drv in self.drivers.values():
            drv.close()
        if self.world is not None:
            self.world.close()
        if self.sim is not None:
            self.sim.close(timeout)
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    def __enter__(self) -> SimRuntime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
