"""Common machinery of the pybullet drivers.

A simulated driver does not command pybullet from the dispatcher thread: :meth:`write` only stores
the reference, and a step hook of the :class:`~wosplan.drivers.world.SimWorld` sends the command
before every physics step, with the reference extrapolated from the last tick
(``q + qd·τ + ½·qdd·τ²``, ``qd + qdd·τ``, with τ the time since the write), so the motors follow a
smooth reference at the physics rate whatever the control rate. Likewise :meth:`read` does not
call pybullet: a post-step hook publishes the joint state after every physics step (an atomic
swap of a tuple), so the dispatcher never waits for the world lock or the physics thread.
"""

from __future__ import annotations

import contextlib
import threading
from abc import abstractmethod

import numpy as np
import pybullet as p

from wosplan.config.schema import RobotConfig
from wosplan.dispatch.driver import Driver
from wosplan.drivers.world import SimWorld
from wosplan.errors import DriverError

__all__ = ["PybulletDriver"]


class PybulletDriver(Driver):
    """A robot of a :class:`SimWorld`, commanded by a physics-rate step hook.

    Args:
        world: the shared world. config: the robot's config (``driver.max_force`` caps the motors;
            default: the URDF's effort limits).

    Subclasses implement :meth:`_command` (called in the physics thread with the world lock held).
    """

    def __init__(self, world: SimWorld, config: RobotConfig) -> None:
        self.world = world
        self.config = config
        self.robot_id = config.id
        self.dof = config.dof
        self.fault = None
        self._cid = world.client_id
        self._body = world.body_of(config.id)
        self._idx = world.joint_indices(config.id)
        self._dt = world.physics_dt
        with world.lock:
            efforts = [p.getJointInfo(self._body, j, physicsClientId=self._cid)[10] for j in self._idx]
        if config.driver.max_force is not None:
            self.max_force = np.asarray(config.driver.max_force, dtype=float).copy()
        else:
            self.max_force = np.asarray(efforts, dtype=float)
        self._forces = self.max_force.tolist()
        self._ref = np.zeros((3, self.dof))
        self._ref_lock = threading.Lock()
        self._since = 0  # physics steps since the last write
        q, qd = self._state()
        self._ref[0] = q
        self._meas: tuple[np.ndarray, np.ndarray] = (q, qd)  # published after every physics step
        # buffers of the hook (physics thread)
        self._q_ext = np.zeros(self.dof)
        self._qd_ext = np.zeros(self.dof)
        self._qdd_ext = np.zeros(self.dof)
        self._closed = False
        self._init_motors()
        world.add_step_hook(self._hook)
        world.add_post_step_hook(self._sample)

    # -- pybullet helpers -----------------------------------------------------------------------
    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        try:
            with self.world.lock:
                states = p.getJointStates(self._body, self._idx, physicsClientId=self._cid)
        except p.error as exc:
            reason = f"pybullet read failed: {exc}"
            self.fault = reason
            raise DriverError(reason, robot_id=self.robot_id) from exc
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def _brake(self) -> None:
        """Hold the joints with velocity motors at zero speed (the simulated brakes)."""
        with contextlib.suppress(p.error), self.world.lock:
            p.setJointMotorControlArray(
                self._body, self._idx, p.VELOCITY_CONTROL, targetVelocities=[0.0] * self.dof,
                forces=self._forces, physicsClientId=self._cid,
            )

    def _init_motors(self) -> None:
        """Put the motors in the mode this driver needs (at construction and reset)."""

    @abstractmethod
    def _command(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> None:
        """Send the extrapolated reference to pybullet (physics thread, world lock held)."""

    # -- Driver interface -----------------------------------------------------------------------
    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint state after the latest physics step (copies); no pybullet call."""
        self._check()
        q, qd = self._meas
        return q.copy(), qd.copy()

    def _sample(self) -> None:
        if self.fault is not None:
            return
        with contextlib.suppress(DriverError):  # _state() records the fault; read/write raise it
            self._meas = self._state()

    def write(self, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> None:
        self._check()
        with self._ref_lock:
            self._ref[0] = q_ref
            self._ref[1] = qd_ref
            self._ref[2] = qdd_ref
            self._since = 0

    def _hook(self) -> None:
        if self.fault is not None:
            return
        with self._ref_lock:
            tau = self._since * self._dt
            self._since += 1
            ref = self._ref
            # q + qd τ + ½ qdd τ², qd + qdd τ, qdd -- into preallocated buffers
            np.multiply(ref[2], 0.5 * tau * tau, out=self._q_ext)
            self._q_ext += ref[0]
            np.multiply(ref[1], tau, out=self._qd_ext)
            self._q_ext += self._qd_ext
            np.multiply(ref[2], tau, out=self._qd_ext)
            self._qd_ext += ref[1]
            self._qdd_ext[:] = ref[2]
        try:
            self._command(self._q_ext, self._qd_ext, self._qdd_ext)
        except p.error as exc:
            self.fault = f"pybullet command failed: {exc}"
        except DriverError as exc:
            self.fault = str(exc)

    def reset(self) -> None:
        """Clear the fault, hold the current position and re-initialise the motors.

        Raises:
            DriverError: the simulator is gone.
        """
        if self._closed or not self.world.connected:
            raise DriverError("cannot reset: the simulator is disconnected", robot_id=self.robot_id)
        self.fault = None
        q, qd = self._state()
        self._meas = (q, qd)
        with self._ref_lock:
            self._ref[0] = q
            self._ref[1:] = 0.0
            self._since = 0
        self._init_motors()

    def inject_fault(self, reason: str = "injected fault") -> None:
        """Fault drill: read/write raise DriverError until reset; the brakes hold the joints."""
        self.fault = reason
        self._brake()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.world.remove_step_hook(self._hook)
            self.world.remove_step_hook(self._sample)
