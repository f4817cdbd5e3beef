"""A driver family of the tests' own, without a simulator: ideal in-memory arms.

It plugs into wosplan only through the public registry (``register_family`` or the entry-point
group), the way a third-party package adds a real arm: kind ``memory``, one option
``lag_ticks`` (the measured position is the reference of that many writes before).
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import numpy as np

from wosplan.config.loader import ConfigTable
from wosplan.config.schema import DriverConfig, RobotConfig
from wosplan.errors import DriverError, ValidationError
from wosplan.runtime import Driver, DriverFamily, DriverGroup, FamilyContext

__all__ = ["MemoryDriver", "MemoryFamily", "MemoryGripper", "MemoryGroup", "RealtimeOnlyFamily"]


class MemoryDriver(Driver):
    """An ideal arm: ``read`` returns the reference written ``lag_ticks`` writes ago (home before)."""

    def __init__(self, config: RobotConfig, lag_ticks: int = 0) -> None:
        self.dof = config.dof
        self.fault = None
        q0 = np.array(config.home, dtype=float)
        self._history: deque[tuple[np.ndarray, np.ndarray]] = deque(
            [(q0, np.zeros(self.dof))] * (lag_ticks + 1), maxlen=lag_ticks + 1
        )
        self.writes = 0
        self.resets = 0
        self.closed = False

    def write(self, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> None:
        self._check()
        self._history.append((np.array(q_ref, dtype=float), np.array(qd_ref, dtype=float)))
        self.writes += 1

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        self._check()
        q, qd = self._history[0]
        return q.copy(), qd.copy()

    def reset(self) -> None:
        q, _ = self._history[-1]
        self._history.extend([(q, np.zeros(self.dof))] * self._history.maxlen)  # type: ignore[operator]
        self.fault = None
        self.resets += 1

    def close(self) -> None:
        self.closed = True


class MemoryGripper:
    """Fingers that reach any commanded width at once."""

    def __init__(self, config: RobotConfig) -> None:
        self.gc = config.gripper
        self.width = self.gc.width_max
        self.closed = False
        self._lock = threading.Lock()

    def command(self, action: str, width: float | None = None, force: float | None = None, *,
                timeout: float = 10.0) -> dict[str, Any]:
        if action not in ("open", "close"):
            raise ValidationError(f"gripper action must be 'open' or 'close', got {action!r}", field="action")
        if self.closed:
            raise DriverError("gripper closed")
        with self._lock:
            self.width = float(width if width is not None else
                               (self.gc.width_max if action == "open" else self.gc.width_min))
            return {"action": action, "width": self.width, "grasped": False}

    def state(self) -> dict[str, Any]:
        return {"width": self.width, "grasped": False, "moving": False}

    def close(self) -> None:
        self.closed = True


class MemoryGroup(DriverGroup):
    """The memory robots of a cell; counts the lockstep physics steps and the lifecycle calls."""

    def __init__(self, context: FamilyContext) -> None:
        super().__init__({
            cfg.id: MemoryDriver(cfg, int(cfg.driver.options.get("lag_ticks", 0))) for cfg in context.robots
        })
        self.context = context
        self.steps = 0
        self.calls: list[str] = []

    def gripper(self, robot: RobotConfig) -> MemoryGripper:
        return MemoryGripper(robot)

    def step(self) -> None:
        self.steps += 1

    def start(self) -> None:
        self.calls.append("start")

    def stop(self, timeout: float = 5.0) -> None:
        self.calls.append("stop")

    def close(self) -> None:
        self.calls.append("close")
        super().close()


class MemoryFamily(DriverFamily):
    """Kind ``memory``: ideal arms in memory; ``lag_ticks`` (integer >= 0, default 0)."""

    name = "memory"
    kinds = ("memory",)

    def __init__(self) -> None:
        self.groups: list[MemoryGroup] = []

    def driver_config(self, kind: str, table: ConfigTable, dof: int) -> DriverConfig:
        lag = table.number("lag_ticks", required=False, integer=True)
        if lag is not None and lag < 0:
            raise table.error(table.field("lag_ticks"), f"expected an integer >= 0, got {lag}")
        table.finish()
        return DriverConfig(kind=kind, options={"lag_ticks": int(lag or 0)})

    def open(self, context: FamilyContext) -> MemoryGroup:
        group = MemoryGroup(context)
        self.groups.append(group)
        return group


class RealtimeOnlyFamily(MemoryFamily):
    """Kind ``memory-rt``: as ``memory``, but like a real arm it cannot run on the lockstep clock."""

    name = "memory-rt"
    kinds = ("memory-rt",)
    lockstep = False
