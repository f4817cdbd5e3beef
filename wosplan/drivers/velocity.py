"""Velocity interface: pybullet's velocity control with a position correction."""

from __future__ import annotations

import numpy as np
import pybullet as p

from wosplan.config.schema import RobotConfig
from wosplan.drivers.sim import PybulletDriver
from wosplan.drivers.world import SimWorld

__all__ = ["VelocityDriver"]

DEFAULT_CORRECTION_GAIN = 50.0
"""[1/s] gain k of ``qd_cmd = qd_ref + k·(q_ref − q)``."""


class VelocityDriver(PybulletDriver):
    """Sends ``targetVelocities = qd_ref + k·(q_ref − q)`` at every physics step.

    Args:
        world, config: as :class:`~wosplan.drivers.sim.PybulletDriver`.
        correction_gain: k [1/s].
    """

    def __init__(
        self, world: SimWorld, config: RobotConfig, *, correction_gain: float = DEFAULT_CORRECTION_GAIN
    ) -> None:
        self.correction_gain = float(correction_gain)
        self._cmd = np.zeros(config.dof)
        super().__init__(world, config)

    def _command(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        np.subtract(q, self._meas[0], out=self._cmd)
        self._cmd *= self.correction_gain
        self._cmd += qd
        p.setJointMotorControlArray(
            self._body, self._idx, p.VELOCITY_CONTROL,
            targetVelocities=self._cmd.tolist(), forces=self._forces, physicsClientId=self._cid,
        )
