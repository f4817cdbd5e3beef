"""Position interface: pybullet's position control with velocity feed-forward (FR3, Lite 6)."""

from __future__ import annotations

import numpy as np
import pybullet as p

from wosplan.config.schema import RobotConfig
from wosplan.drivers.sim import PybulletDriver
from wosplan.drivers.world import SimWorld

__all__ = ["PositionDriver"]

DEFAULT_POSITION_GAIN = 0.3
"""pybullet POSITION_CONTROL ``positionGain`` (dimensionless, the fraction of the position error
corrected per step); tuned on the drawing trajectories, see tests/drivers."""
DEFAULT_VELOCITY_GAIN = 1.0
"""pybullet POSITION_CONTROL ``velocityGain`` (dimensionless)."""


class PositionDriver(PybulletDriver):
    """Sends ``targetPositions = q_ref``, ``targetVelocities = qd_ref`` at every physics step.

    Args:
        world, config: as :class:`~wosplan.drivers.sim.PybulletDriver`.
        position_gain, velocity_gain: pybullet's motor gains.
    """

    def __init__(
        self,
        world: SimWorld,
        config: RobotConfig,
        *,
        position_gain: float = DEFAULT_POSITION_GAIN,
        velocity_gain: float = DEFAULT_VELOCITY_GAIN,
    ) -> None:
        self._kp = [float(position_gain)] * config.dof
        self._kv = [float(velocity_gain)] * config.dof
        super().__init__(world, config)

    def _command(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self._body, self._idx, p.POSITION_CONTROL,
            targetPositions=q.tolist(), targetVelocities=qd.tolist(), forces=self._forces,
            positionGains=self._kp, velocityGains=self._kv, physicsClientId=self._cid,
        )
