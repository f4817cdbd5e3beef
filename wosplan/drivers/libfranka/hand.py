"""The Franka Hand through ``pylibfranka.Gripper``, behind the ``/gripper`` contract.

``open`` is ``Gripper.move(width, speed)``; ``close`` is ``Gripper.grasp(width, speed, force)``,
which answers whether an object is held (the hand's own grasp check: the fingers stopped between
``width - epsilon_inner`` and ``width + epsilon_outer``). A close to the smallest width (the default)
accepts any object: its outer tolerance is the hand's whole stroke. Commands block the calling
thread (the robot's gripper worker) while the hand moves; :meth:`state` returns what the last
command and read left, without a network call.
"""

from __future__ import annotations

import threading
from typing import Any

from wosplan.config.schema import RobotConfig
from wosplan.drivers.gripper import SimGripper
from wosplan.errors import DriverError, NoGripperError

__all__ = ["EPSILON", "FrankaHand"]

EPSILON = 0.005
"""[m] libfranka's default grasp tolerance (inner, and outer for a close to a given width)."""


class FrankaHand:
    """The Franka Hand of robot ``cfg.id`` at ``host`` (connects at construction).

    Raises:
        NoGripperError: the robot file has no ``[gripper]``.
        DriverError: the hand is unreachable (``details["field"] == "host"``).
    """

    validate = SimGripper.validate  # the same checks and messages as the simulated hand

    def __init__(self, cfg: RobotConfig, host: str, pf: Any) -> None:
        if cfg.gripper is None:
            raise NoGripperError(f"robot {cfg.id!r} has no gripper", robot_id=cfg.id)
        self.robot_id = cfg.id
        self.gc = cfg.gripper
        self.host = host
        self.pf = pf
        self._lock = threading.Lock()  # one command at a time on the connection
        self._closed = False
        self._grasped = False
        self._moving = False
        self._hand: Any = None
        self._width = 0.0
        self._connect()

    def _connect(self) -> None:
        try:
            self._hand = self.pf.Gripper(self.host)
            self._width = float(self._hand.read_once().width)
        except Exception as exc:
            self._hand = None
            raise DriverError(
                f"robot {self.robot_id!r}: cannot reach the Franka Hand at driver.host {self.host!r}: "
                f"{type(exc).__name__}: {exc}",
                robot_id=self.robot_id,
                field="host",
                value=self.host,
            ) from exc

    def command(
        self, action: str, width: float | None = None, force: float | None = None, *, timeout: float = 10.0
    ) -> dict[str, Any]:
        """Open or close; see :meth:`SimGripper.command` for the contract. ``timeout`` is the
        hand's own (libfranka waits for the hand's answer)."""
        action, w, f = self.validate(action, width, force)
        with self._lock:
            if self._closed:
                raise DriverError(f"robot {self.robot_id!r} gripper is shut down", robot_id=self.robot_id)
            try:
                if self._hand is None:
                    self._connect()
                self._moving = True
                if action == "open":
                    self._grasped = False
                    self._hand.move(w, self.gc.speed)
                    grasped = False
                else:
                    outer = self.gc.width_max if w <= self.gc.width_min + 1e-9 else EPSILON
                    grasped = bool(self._hand.grasp(w, self.gc.speed, f, EPSILON, outer))
                self._width = float(self._hand.read_once().width)
            except DriverError:
                raise
            except Exception as exc:
                self._hand = None  # reconnect on the next command
                raise DriverError(
                    f"robot {self.robot_id!r} gripper {action} failed: "
                    f"libfranka: {type(exc).__name__}: {exc}",
                    robot_id=self.robot_id,
                    action=action,
                ) from exc
            finally:
                self._moving = False
            self._grasped = grasped
            return {"action": action, "width": self._width, "grasped": grasped}

    def state(self) -> dict[str, Any]:
        return {"width": self._width, "grasped": self._grasped, "moving": self._moving}

    def close(self) -> None:
        self._closed = True
        self._hand = None
