"""A served cell: a runtime plus one :class:`RobotService` per robot."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Literal

from wosplan.config.schema import CellConfig, RobotConfig
from wosplan.dispatch.driver import Gripper
from wosplan.dispatch.priority import request_priorities
from wosplan.errors import UnknownRobotError
from wosplan.planning.blas import limit_blas_threads
from wosplan.runtime.cell import CellRuntime
from wosplan.service.robot import RobotService, ServiceLimits

__all__ = ["CellService"]

log = logging.getLogger("wosplan.service")

MotionSink = Callable[[str, dict[str, Any]], None]
RuntimeFactory = Callable[..., Any]
"""``factory(cell, *, clock_mode, gui, on_event, trace_seconds, rt_priority, physics)`` -> a runtime
with ``clock``, ``is_lockstep``, ``dispatchers``, ``boxes``, ``gripper(robot_id)``, ``start`` and
``stop`` (:class:`wosplan.runtime.CellRuntime`)."""


class CellService:
    """All robots one daemon serves.

    Args:
        cell: the cell config. clock_mode: ``realtime`` or ``lockstep``. gui: pybullet GUI.
        limits: request caps, shared by all robots. trace_seconds: trace history [s].
        rt_priority: opt-in SCHED_FIFO priority of the dispatchers (the planning threads run
            below it, :func:`~wosplan.dispatch.priority.request_priorities`). physics: where the pybullet
            family's realtime physics runs (``process`` by default, or ``thread``; see CellRuntime).
        runtime_factory: builds the runtime (default :class:`wosplan.runtime.CellRuntime`, whose
            driver families come from the registry); the service never names a driver.

    Attributes:
        runtime: the runtime (:class:`~wosplan.runtime.CellRuntime`). robots: services by id.
        on_motion: set by the server: ``fn(robot_id, {"id", "status"})`` on status changes.
    """

    def __init__(
        self,
        cell: CellConfig,
        *,
        clock_mode: Literal["realtime", "lockstep"] = "realtime",
        gui: bool = False,
        limits: ServiceLimits | None = None,
        trace_seconds: float = 60.0,
        rt_priority: int | None = None,
        physics: str | None = None,
        runtime_factory: RuntimeFactory | None = None,
    ) -> None:
        self.cell = cell
        self.on_motion: MotionSink | None = None
        limit_blas_threads(1)  # small matrices: BLAS threads only fight the daemon's (planning/blas.py)
        self.runtime = (runtime_factory or CellRuntime)(
            cell,
            clock_mode=clock_mode,
            gui=gui,
            on_event=self._on_event,
            trace_seconds=trace_seconds,
            rt_priority=rt_priority,
            physics=physics,
        )
        self.robots: dict[str, RobotService] = {}
        planning_priority = request_priorities(rt_priority)[1]
        try:
            for cfg in cell.robots:
                self.robots[cfg.id] = RobotService(
                    cfg,
                    self.runtime.dispatchers[cfg.id],
                    self.runtime.boxes[cfg.id],
                    limits=limits,
                    on_motion=self._publish,
                    gripper=self._make_gripper(cfg),
                    rt_priority=planning_priority,
                )
        except BaseException:
            self.runtime.stop()
            raise

    def _make_gripper(self, cfg: RobotConfig) -> Gripper | None:
        """The robot's gripper from its driver family, or None for a robot without one."""
        if cfg.gripper is None:
            return None
        return self.runtime.gripper(cfg.id)

    # -- events ----------------------------------------------------------------------------------
    def _on_event(
        self, robot_id: str, kind: str, motion_id: str | None, t: float, info: dict[str, Any]
    ) -> None:
        svc = self.robots.get(robot_id)
        if svc is not None:
            svc.handle_event(kind, motion_id, t, info)
        if kind == "fault":
            log.error("robot %s faulted at t=%.3f: %s", robot_id, t, info.get("reason"))

    def _publish(self, robot_id: str, event: dict[str, Any]) -> None:
        fn = self.on_motion
        if fn is not None:
            fn(robot_id, event)

    # -- access ------------------------------------------------------------------------------------
    def robot(self, robot_id: str) -> RobotService:
        """The robot's service; raises UnknownRobotError naming the robots served."""
        svc = self.robots.get(robot_id)
        if svc is None:
            raise UnknownRobotError(
                f"no robot {robot_id!r}; this daemon serves {', '.join(sorted(self.robots))}",
                robot_id=robot_id,
                robots=sorted(self.robots),
            )
        return svc

    @property
    def clock(self):
        return self.runtime.clock

    @property
    def is_lockstep(self) -> bool:
        return self.runtime.is_lockstep

    def now(self) -> float:
        """Robot-clock time [s]."""
        return self.runtime.clock.now()

    def group_metrics(self) -> dict[str, Any]:
        """Each driver family's shared counters, by family name (a runtime without them: none)."""
        fn = getattr(self.runtime, "group_metrics", None)
        return {} if fn is None else fn()

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self, *, paused: bool = False) -> None:
        """Start dispatching (lockstep: ``paused`` parks the simulated clock at 0 until advanced)."""
        self.runtime.start(paused=paused)

    def stop(self) -> None:
        """Stop planning workers, dispatchers and the simulator; joins every thread (idempotent)."""
        for svc in self.robots.values():
            svc.close()
        for svc in self.robots.values():
            if svc.gripper is not None:
                svc.gripper.close()
        self.runtime.stop()

    def __enter__(self) -> CellService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
