"""Torque interface with wosplan's PID: the paper's "Robot C", which exposes joint torques only.

The default pybullet motors are disabled, and at every physics step::

    tau = RNEA(q_r, qd_r, qdd_r) + Kp (q_r − q) + Kd (qd_r − qd) + Ki ∫(q_r − q) dt

with the reference extrapolated from the last dispatcher tick and RNEA from Pinocchio on the same
URDF as the simulator, with gravity expressed in the robot's base frame.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as p

from wosplan.config.schema import PIDGains, RobotConfig
from wosplan.drivers.sim import PybulletDriver
from wosplan.drivers.world import SimWorld
from wosplan.errors import ConfigError
from wosplan.kinematics.model import RobotModel
from wosplan.kinematics.poses import rpy_to_matrix

__all__ = ["TorqueDriver"]

INTEGRAL_LIMIT_FRACTION = 0.2
"""Anti-windup: |Ki·∫e| is clamped to this fraction of the joint's max torque."""


class TorqueDriver(PybulletDriver):
    """PID around RNEA feed-forward, computed at the physics rate, sent as TORQUE_CONTROL.

    Args:
        world, config: as :class:`~wosplan.drivers.sim.PybulletDriver`; ``config.driver.gains`` is
            required. gains: overrides the config's gains.

    Attributes:
        gains: the PID gains in use. last_torque: the last torque sent [N·m].
    """

    def __init__(self, world: SimWorld, config: RobotConfig, *, gains: PIDGains | None = None) -> None:
        gains = gains or config.driver.gains
        if gains is None:
            raise ConfigError(
                f"robot {config.id!r}: the torque driver needs driver.gains", field="driver.gains"
            )
        self.gains = gains
        self._kp = np.asarray(gains.kp, dtype=float)
        self._kd = np.asarray(gains.kd, dtype=float)
        self._ki = np.asarray(gains.ki, dtype=float)
        for name, g in (("kp", self._kp), ("kd", self._kd), ("ki", self._ki)):
            if g.shape != (config.dof,):
                raise ConfigError(
                    f"robot {config.id!r}: driver.gains.{name} needs {config.dof} entries, got {g.size}",
                    field=f"driver.gains.{name}",
                )
        # own model (own pin.Data, physics thread only); gravity of the world seen from the base
        self._model = RobotModel(config)
        R = rpy_to_matrix(*np.asarray(config.base_pose, dtype=float)[3:6])
        g_base = R.T @ np.array([0.0, 0.0, world.cell.gravity])
        self._model.model.gravity = pin.Motion(g_base, np.zeros(3))
        self._pin_model = self._model.model
        self._pin_data = self._model.data
        self._integral = np.zeros(config.dof)
        self._e = np.zeros(config.dof)
        self._tau = np.zeros(config.dof)
        self.last_torque = np.zeros(config.dof)
        self._int_max = np.full(config.dof, np.inf)  # |∫e| bound [rad·s], set once max_force is known
        super().__init__(world, config)
        limit = INTEGRAL_LIMIT_FRACTION * self.max_force
        self._int_max[:] = np.where(self._ki > 0, limit / np.where(self._ki > 0, self._ki, 1.0), np.inf)

    def _init_motors(self) -> None:
        """Disable the default velocity motors (force 0) so only our torques act."""
        self._integral[:] = 0.0
        with self.world.lock:
            p.setJointMotorControlArray(
                self._body, self._idx, p.VELOCITY_CONTROL, targetVelocities=[0.0] * self.dof,
                forces=[0.0] * self.dof, physicsClientId=self._cid,
            )

    def _command(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        q_meas, qd_meas = self._meas  # the state after the previous physics step = now
        tau = self._tau
        tau[:] = pin.rnea(self._pin_model, self._pin_data, q, qd, qdd)
        e = self._e
        np.subtract(q, q_meas, out=e)
        tau += self._kp * e
        self._integral += e * self._dt
        np.clip(self._integral, -self._int_max, self._int_max, out=self._integral)
        tau += self._ki * self._integral
        np.subtract(qd, qd_meas, out=e)
        tau += self._kd * e
        np.clip(tau, -self.max_force, self.max_force, out=tau)
        self.last_torque[:] = tau
        p.setJointMotorControlArray(
            self._body, self._idx, p.TORQUE_CONTROL, forces=tau.tolist(), physicsClientId=self._cid
        )
