"""The ``libfranka`` driver family: Franka arms (FR3, Panda) and the Franka Hand through pylibfranka.

A robot file selects it with ``[driver] kind = "libfranka"`` and sets

* ``host``: the arm's address (a real FR3's FCI address, or where franka-sim listens);
* ``realtime``: ``"enforce"`` (libfranka's default, for a real arm on a real-time kernel) or
  ``"ignore"`` (a simulator, or a machine without real-time scheduling);
* ``max_lag`` (optional, [s], default 0.5): how far the 1 kHz loop may fall behind the dispatcher
  before the driver faults. A real arm runs on the robot's clock and never falls behind; a
  simulator slower than real time does, during a motion, and catches up while the arm holds;
* ``joint_names`` (optional): the arm's own names of its 7 joints, in order (default
  ``fr3_joint1`` ... ``fr3_joint7``, franka_description's and the offline MJCF's). libfranka
  addresses joints by position, so these only label them; the robot file's top-level
  ``joint_names`` stay the kinematics URDF's (example-robot-data's ``panda_jointK``), the same
  joints in the same order.

pylibfranka is the optional extra ``pip install 'wosplan[franka]'``; it is imported only when a cell
with such a robot is opened, so loading configs needs no extra. The family cannot run on the
lockstep clock (a real arm cannot wait for the simulated time).
"""

from __future__ import annotations

from typing import Any

from wosplan.config.loader import ConfigTable
from wosplan.config.schema import DriverConfig, RobotConfig
from wosplan.dispatch.driver import DriverFamily, DriverGroup, FamilyContext, Gripper
from wosplan.dispatch.priority import timing_priority
from wosplan.drivers.libfranka.driver import MAX_LAG
from wosplan.errors import ConfigError, DriverError

__all__ = ["FRANKA_DOF", "REALTIME_MODES", "LibfrankaFamily", "LibfrankaGroup", "import_pylibfranka"]

FRANKA_DOF = 7
"""Joints of every arm libfranka drives."""
REALTIME_MODES = ("enforce", "ignore")
"""``[driver] realtime``: libfranka's ``RealtimeConfig.kEnforce`` / ``kIgnore``."""


def import_pylibfranka() -> Any:
    """The pylibfranka module (ImportError when it is not installed; the runtime names the extra)."""
    try:
        import pylibfranka
    except ImportError as exc:
        raise ImportError(f"pylibfranka is not installed ({exc})", name="pylibfranka") from exc
    return pylibfranka


class LibfrankaGroup(DriverGroup):
    """The libfranka arms of a cell: one connection and one 1 kHz loop thread per arm."""

    def __init__(self, context: FamilyContext) -> None:
        super().__init__()
        pf = import_pylibfranka()
        from wosplan.drivers.libfranka.driver import LibfrankaDriver

        self.pf = pf
        self.configs = {cfg.id: cfg for cfg in context.robots}
        prio = timing_priority(context.rt_priority)
        try:
            for cfg in context.robots:
                opts = cfg.driver.options
                try:
                    self.drivers[cfg.id] = LibfrankaDriver(
                        cfg.id,
                        cfg.dof,
                        opts["host"],
                        opts["realtime"],
                        context.clock,
                        cfg.control_hz,
                        cfg.limits,
                        pf,
                        rt_priority=prio,
                        max_lag=opts.get("max_lag", MAX_LAG),
                    )
                except DriverError as exc:
                    field = f"robots.{cfg.id}.driver.{exc.details.get('field', 'host')}"
                    raise ConfigError(f"{field}: {exc.message}", **{**exc.details, "field": field}) from exc
        except BaseException:
            self.close()
            raise

    def gripper(self, robot: RobotConfig) -> Gripper | None:
        if robot.gripper is None:
            return None
        from wosplan.drivers.libfranka.hand import FrankaHand

        hand = FrankaHand(robot, robot.driver.options["host"], self.pf)
        self._grippers.append(hand)
        self.drivers[robot.id].hand = hand  # type: ignore[attr-defined]
        return hand

    def start(self) -> None:
        for drv in self.drivers.values():
            drv.start()  # type: ignore[attr-defined]

    def stop(self, timeout: float = 5.0) -> None:
        for drv in self.drivers.values():
            drv.close()


class LibfrankaFamily(DriverFamily):
    """Franka arms over libfranka (see the module docstring)."""

    name = "libfranka"
    kinds = ("libfranka",)
    lockstep = False
    extra = "franka"

    def driver_config(self, kind: str, table: ConfigTable, dof: int) -> DriverConfig:
        """``host`` (required), ``realtime`` (``enforce`` by default), ``max_lag`` and
        ``joint_names`` (optional)."""
        if dof != FRANKA_DOF:
            robot_field = table.prefix.rsplit(".", 1)[0] if "." in table.prefix else table.prefix
            field = f"{robot_field}.joint_names" if robot_field else "joint_names"
            raise table.error(
                field, f"a Franka arm has {FRANKA_DOF} joints, this robot file lists {dof}", value=dof
            )
        host = table.string("host")
        realtime = table.string("realtime", required=False, choices=REALTIME_MODES) or "enforce"
        max_lag = table.number("max_lag", required=False, positive=True)
        names = table.strings("joint_names", required=False)
        if names is None:
            names = tuple(f"fr3_joint{i}" for i in range(1, FRANKA_DOF + 1))
        elif len(names) != FRANKA_DOF:
            raise table.error(table.field("joint_names"), f"expected {FRANKA_DOF} names, got {len(names)}")
        table.finish()
        return DriverConfig(
            kind=kind,
            options={
                "host": host,
                "realtime": realtime,
                "joint_names": list(names),
                "max_lag": MAX_LAG if max_lag is None else float(max_lag),
            },
        )

    def open(self, context: FamilyContext) -> LibfrankaGroup:
        return LibfrankaGroup(context)
