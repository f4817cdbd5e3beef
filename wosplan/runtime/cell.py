"""The composition root: a cell ready to run, built from its config.

:class:`CellRuntime` builds the robot clock, asks the driver family of every robot (by its
``[driver] kind``, :mod:`wosplan.config.families`) to open its robots, and wires each driver to a
:class:`~wosplan.dispatch.box.TrajectoryBox` and a :class:`~wosplan.dispatch.dispatcher.Dispatcher`.
In lockstep one :class:`~wosplan.runtime.lockstep.LockstepRunner` ticks them all and steps every
family's physics; in real time each dispatcher has a thread and each family starts its own.
A cell may mix families (pybullet arms beside a real arm, in real time).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any, Literal

from wosplan.config.families import family_for_kind
from wosplan.config.schema import CellConfig, RobotConfig
from wosplan.dispatch.box import TrajectoryBox
from wosplan.dispatch.clock import LockstepClock, RealtimeClock
from wosplan.dispatch.dispatcher import Dispatcher
from wosplan.dispatch.driver import Driver, DriverFamily, DriverGroup, FamilyContext, Gripper
from wosplan.errors import ConfigError, DriverError, ValidationError
from wosplan.runtime.lockstep import LockstepRunner, chain_steps

__all__ = ["DEFAULT_SWITCH_INTERVAL", "CellEventFn", "CellRuntime", "SimRuntime"]

DEFAULT_SWITCH_INTERVAL = 0.0005
"""[s] GIL switch interval while a real-time runtime runs."""

CellEventFn = Callable[[str, str, "str | None", float, dict[str, Any]], None]
"""``on_event(robot_id, kind, motion_id, t, info)``."""


def _families_of(cell: CellConfig, lockstep: bool) -> list[tuple[DriverFamily, tuple[RobotConfig, ...]]]:
    """Each family with its robots, in the cell's order of first appearance."""
    order: dict[str, tuple[DriverFamily, list[RobotConfig]]] = {}
    for cfg in cell.robots:
        kind = cfg.driver.kind
        field = f"robots.{cfg.id}.driver.kind"
        try:
            fam = family_for_kind(kind)
        except ConfigError as exc:
            raise ConfigError(f"{field}: {exc.message}", **{**exc.details, "field": field}) from exc
        if lockstep and not getattr(fam, "lockstep", True):
            raise ConfigError(
                f"{field}: robot {cfg.id!r} uses driver kind {kind!r} (family {fam.name!r}), which cannot "
                "run on the lockstep clock (it drives hardware in real time); serve this cell with the "
                "realtime clock (--clock realtime)",
                field=field, value=kind, family=fam.name,
            )
        order.setdefault(fam.name, (fam, []))[1].append(cfg)
    return [(fam, tuple(robots)) for fam, robots in order.values()]


def _open(fam: DriverFamily, context: FamilyContext) -> DriverGroup:
    try:
        group = fam.open(context)
    except ImportError as exc:
        extra = getattr(fam, "extra", None)
        how = f": pip install 'wosplan[{extra}]'" if extra else ""
        ids = [r.id for r in context.robots]
        raise ConfigError(
            f"driver family {fam.name!r} (robots {ids}) cannot load its dependencies ({exc}); "
            f"install them{how}",
            field=f"robots.{ids[0]}.driver.kind", family=fam.name, extra=extra, missing=exc.name,
        ) from exc
    missing = [r.id for r in context.robots if r.id not in group.drivers]
    if missing:
        group.close()
        raise DriverError(f"driver family {fam.name!r} built no driver for robots {missing}",
                          family=fam.name, robots=missing)
    return group


class CellRuntime:
    """Everything that runs a cell: clock, driver groups, boxes, dispatchers and their threads.

    Args:
        cell: the cell. clock_mode: ``"realtime"`` (a dispatcher thread per robot; each family
            runs its own threads) or ``"lockstep"`` (one :class:`LockstepRunner` thread on a
            simulated clock; every family must support it).
        gui: open the simulator's GUI (pybullet). on_event: ``fn(robot_id, kind, motion_id, t,
            info)`` for every dispatcher (each dispatcher's ``on_event`` can also be set afterwards).
        trace_seconds: trace history per robot [s].
        switch_interval: in real time, the CPython GIL switch interval [s] set while running
            (restored by :meth:`stop`); the default 5 ms lets any Python thread delay a waking
            dispatcher by up to 5 ms. None leaves it alone.
        rt_priority: opt-in ``SCHED_FIFO`` priority (1..99) of the dispatcher threads (a family's
            timing threads take one below; :mod:`wosplan.dispatch.priority`); None: normal.
        physics: where the pybullet family's realtime physics runs: ``"process"`` (its default in
            real time without GUI, on POSIX x86) or ``"thread"`` (always so in lockstep).

    Raises:
        ConfigError: a kind no family builds, or a family that cannot run on the lockstep clock;
            the field names the robot. ValidationError / DriverError from a family.

    Attributes:
        clock, groups (by family name), drivers, boxes, dispatchers (dicts by robot id), runner
        (lockstep only), world / sim (the pybullet family's world or physics process, if any).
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
        physics: str | None = None,
    ) -> None:
        if clock_mode not in ("realtime", "lockstep"):
            raise ValidationError(
                f"clock_mode must be 'realtime' or 'lockstep', got {clock_mode!r}", field="clock_mode"
            )
        lockstep = clock_mode == "lockstep"
        families = _families_of(cell, lockstep)
        self.cell = cell
        self.clock_mode = clock_mode
        self.clock: RealtimeClock | LockstepClock = (
            LockstepClock(cell.physics_dt) if lockstep else RealtimeClock()
        )
        self.groups: dict[str, DriverGroup] = {}
        self._group_of: dict[str, DriverGroup] = {}
        self.drivers: dict[str, Driver] = {}
        self.boxes: dict[str, TrajectoryBox] = {}
        self.dispatchers: dict[str, Dispatcher] = {}
        self.runner: LockstepRunner | None = None
        self._started = False
        self._closed = False
        self._realtime_only: list[str] = []
        self.switch_interval = switch_interval
        self._saved_switch_interval: float | None = None
        try:
            for fam, robots in families:
                ctx = FamilyContext(cell=cell, robots=robots, clock=self.clock, rt_priority=rt_priority,
                                    gui=gui, physics=physics)
                group = _open(fam, ctx)
                self.groups[fam.name] = group
                for cfg in robots:
                    self._group_of[cfg.id] = group
            realtime_only = {cfg.id for fam, robots in families if not getattr(fam, "lockstep", True)
                             for cfg in robots}
            self._realtime_only = sorted(realtime_only)
            for cfg in cell.robots:
                driver = self._group_of[cfg.id].drivers[cfg.id]
                self.drivers[cfg.id] = driver
                # a real arm starts where it stands, not at the config's home
                start = driver.read()[0] if cfg.id in realtime_only else cfg.home
                box = TrajectoryBox(cfg.dof, start)
                self.boxes[cfg.id] = box
                self.dispatchers[cfg.id] = Dispatcher(
                    cfg.id, driver, cfg.control_hz, self.clock, box, trace_seconds=trace_seconds,
                    on_event=partial(on_event, cfg.id) if on_event is not None else None,
                    rt_priority=rt_priority,
                )
            if lockstep:
                step = chain_steps([g.step for g in self.groups.values()])
                self.runner = LockstepRunner(step, self.dispatchers.values(), self.clock)  # type: ignore[arg-type]
        except BaseException:
            self.stop()
            raise

    @property
    def is_lockstep(self) -> bool:
        return self.clock_mode == "lockstep"

    def _shared(self, name: str) -> Any:
        for g in self.groups.values():
            value = getattr(g, name, None)
            if value is not None:
                return value
        return None

    @property
    def world(self) -> Any:
        """The in-process simulated world (pybullet ``physics="thread"``), or None."""
        return self._shared("world")

    @property
    def sim(self) -> Any:
        """The physics process (pybullet ``physics="process"``), or None."""
        return self._shared("sim")

    def group_metrics(self) -> dict[str, Mapping[str, float]]:
        """Each family's shared counters (:meth:`DriverGroup.metrics`), by family name; families
        without any are left out."""
        out = {}
        for name, g in self.groups.items():
            m = g.metrics()
            if m:
                out[name] = m
        return out

    def gripper(self, robot_id: str) -> Gripper | None:
        """The robot's gripper from its family (built on the first call), or None without one."""
        cfg = self.cell.robot(robot_id)
        if cfg.gripper is None:
            return None
        return self._group_of[robot_id].gripper(cfg)

    def start(self, *, paused: bool = False) -> None:
        """Start the threads: lockstep runner (``paused``: parked at t = 0 until advanced), or each
        family's own (physics, connections) and one dispatcher thread per robot."""
        if self._closed:
            raise ValidationError("this runtime was stopped; build a new one", field="runtime")
        self._started = True
        if self.runner is not None:
            self.runner.start(paused=paused)
            return
        if self.switch_interval is not None and self._saved_switch_interval is None:
            self._saved_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval)
        for g in self.groups.values():
            g.start()
        for rid in self._realtime_only:
            # the arm may have been moved by hand since the build: start from where it stands now
            self.dispatchers[rid].hold_at(self.drivers[rid].read()[0])
        for d in self.dispatchers.values():
            d.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Join every thread this runtime started, then close every family's drivers (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self.runner is not None:
            self.runner.stop(timeout)
        for d in self.dispatchers.values():
            d.stop(timeout)
        for g in self.groups.values():
            g.stop(timeout)
        for g in self.groups.values():
            g.close()
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    def __enter__(self) -> CellRuntime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


SimRuntime = CellRuntime
"""The former name of :class:`CellRuntime` (a cell of simulated arms is one case of it)."""
