"""The simulated parallel gripper: a component next to the arm, with a driver of its own.

:class:`SimGripper` drives the two prismatic finger joints of a robot's gripper (``[gripper]`` of
the robot config) in the shared :class:`~wosplan.drivers.world.SimWorld`. Its driver is a step hook
that runs before every physics step (1 kHz, in the physics thread or the lockstep runner, with the
world lock held), independent of the arm's dispatcher:

* a command sets a goal width; the hook ramps each finger's setpoint toward half of it at the
  configured finger speed and sends pybullet ``POSITION_CONTROL`` with the commanded force as the
  motor's force limit. Fingers are never teleported.
* the fingers *stop* when they reach the goal (within :data:`REACH_TOL`) or when they *stall*:
  each finger slower than :data:`STALL_SPEED` while lagging its setpoint by more than
  :data:`STALL_LAG`, for :data:`STALL_TIME` of simulated time. A stalled closing keeps squeezing
  (the motor target stays at the goal, limited to the force), like a real hand holding a part.
* ``grasped``: a closing stopped by contact, with both fingers touching the same body other than
  the robot itself (an object between the fingers, not the other finger or the hand). While
  grasped, the hook re-checks the contacts every :data:`CONTACT_CHECK_STEPS` steps and drops
  ``grasped`` after :data:`RELEASE_TIME` without that contact (the object slipped out). Opening
  releases it (``grasped`` is false as soon as an ``open`` is accepted).

:meth:`SimGripper.command` validates, sets the goal and blocks the calling thread (a server worker)
on a condition variable until the hook reports the stop; it never takes the world lock, so a
gripper command in flight cannot delay an arm tick.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
import pybullet as p

from wosplan.config.schema import GripperConfig, RobotConfig
from wosplan.drivers.world import SimWorld
from wosplan.errors import DriverError, NoGripperError, ValidationError

__all__ = ["ACTIONS", "SimGripper"]

ACTIONS = ("open", "close")
"""Accepted gripper actions."""

REACH_TOL = 0.0005
"""[m] a finger within this distance of its goal has reached it."""
WIDTH_TOL = 2 * REACH_TOL
"""[m] slack of the open / close direction check: fingers that reached a goal may sit this far off
it, and the same command again must still be accepted."""
STALL_SPEED = 0.005
"""[m/s] a finger slower than this (relative to the hand) counts as not moving."""
STALL_LAG = 0.001
"""[m] a finger this far behind its setpoint while not moving is blocked."""
STALL_TIME = 0.02
"""[s] of simulated time a finger must stay blocked before the fingers count as stopped."""
SETTLE_TIME = 2.0
"""[s] of simulated time after the setpoint reaches the goal at which a command ends regardless
(fingers that neither reach nor stall, e.g. jitter against an obstacle)."""
CONTACT_CHECK_STEPS = 10
"""Physics steps between contact checks while an object is held (every 10 ms at 1 kHz)."""
RELEASE_TIME = 0.05
"""[s] without contact on both fingers after which a held object counts as lost."""
FINGER_FRICTION = 1.0
"""Lateral friction coefficient of the finger links (rubber pads)."""
FINGER_SPINNING_FRICTION = 0.001
"""Spinning friction [m] of the finger links, so a held part does not spin about the grasp axis."""
POSITION_GAIN = 0.3
"""pybullet POSITION_CONTROL ``positionGain`` of the finger motors (as the arm's position driver)."""


class SimGripper:
    """The gripper of robot ``cfg.id`` in ``world``, driven by a physics-rate step hook.

    Args:
        world: the shared simulated world (the robot is loaded in it).
        cfg: the robot's config; ``cfg.gripper`` describes the fingers.

    Raises:
        NoGripperError: ``cfg.gripper`` is None.
        DriverError: the finger joints are missing or pybullet failed.
    """

    def __init__(self, world: SimWorld, cfg: RobotConfig) -> None:
        if cfg.gripper is None:
            raise NoGripperError(f"robot {cfg.id!r} has no gripper", robot_id=cfg.id)
        gc: GripperConfig = cfg.gripper
        if len(gc.joint_names) != 2:
            raise DriverError(
                f"robot {cfg.id!r}: a parallel gripper needs 2 finger joints, got {len(gc.joint_names)}",
                robot_id=cfg.id, joint_names=list(gc.joint_names),
            )
        self.world = world
        self.robot_id = cfg.id
        self.gc = gc
        self._cid = world.client_id
        self._dt = world.physics_dt
        try:
            self._body = world.body_of(cfg.id)
            self._idx = [world.joint_index(cfg.id, n) for n in gc.joint_names]
        except KeyError as exc:
            raise DriverError(
                f"robot {cfg.id!r}: finger joint {exc} not found in the simulator", robot_id=cfg.id,
                joint_names=list(gc.joint_names),
            ) from exc
        self._lo = float(gc.finger_min)
        self._hi = float(gc.finger_max)
        self._step_len = float(gc.speed) * self._dt  # [m] setpoint advance per physics step
        self._stall_steps = max(1, round(STALL_TIME / self._dt))
        self._settle_steps = max(1, round(SETTLE_TIME / self._dt))
        self._release_checks = max(1, math.ceil(RELEASE_TIME / (CONTACT_CHECK_STEPS * self._dt)))
        try:
            with world.lock:
                for j in self._idx:
                    p.changeDynamics(
                        self._body, j, lateralFriction=FINGER_FRICTION,
                        spinningFriction=FINGER_SPINNING_FRICTION, frictionAnchor=True,
                        physicsClientId=self._cid,
                    )
                q = [float(s[0]) for s in p.getJointStates(self._body, self._idx, physicsClientId=self._cid)]
        except p.error as exc:
            raise DriverError(f"robot {cfg.id!r}: pybullet failed setting up the gripper: {exc}",
                              robot_id=cfg.id) from exc
        # -- shared state (guarded by _cond) ----------------------------------------------------
        self._cond = threading.Condition(threading.Lock())
        self._gen = 0  # command generation: a newer command preempts the waiters of older ones
        self._pending: tuple[int, str, float, float] | None = None  # (gen, action, goal finger, force)
        self._done_gen = 0  # the last generation whose fingers stopped
        self._width = q[0] + q[1]
        self._grasped = False
        self._moving = False
        self._fault: str | None = None
        self._closed = False
        # -- hook-only state (physics thread) -----------------------------------------------------
        self._set = list(q)  # per-finger setpoint [m]
        self._goal = [min(max(v, self._lo), self._hi) for v in q]
        self._force = float(gc.force)
        self._action = "open"
        self._active_gen = 0
        self._blocked = 0  # consecutive blocked steps
        self._since_goal = 0  # steps since the setpoint reached the goal
        self._hook_steps = 0
        self._misses = 0  # consecutive contact checks without a grasp contact
        world.add_step_hook(self._hook)

    # -- public API --------------------------------------------------------------------------------
    def validate(
        self, action: Any, width: Any = None, force: Any = None
    ) -> tuple[str, float, float]:
        """Check a command and fill in the defaults.

        Args:
            action: ``"open"`` or ``"close"``.
            width: target opening [m] within ``[width_min, width_max]``; default ``width_max`` to
                open, ``width_min`` to close. ``open`` never closes and ``close`` never opens: a
                width below (open) or above (close) the current opening, by more than
                :data:`WIDTH_TOL`, is refused.
            force: force limit [N], ``min_force <= force <= max_force``; default the configured force.

        Returns:
            ``(action, width [m], force [N])``.

        Raises:
            ValidationError: naming the field, the value and what is accepted.
        """
        gc = self.gc
        if not isinstance(action, str) or action not in ACTIONS:
            raise ValidationError(
                f"gripper action must be one of 'open', 'close'; got {action!r}",
                field="action", value=action if isinstance(action, str | int | float) else repr(action),
                accepted=list(ACTIONS),
            )
        if width is None:
            w = gc.width_max if action == "open" else gc.width_min
        else:
            accepted = f"a finite number of metres within [{gc.width_min:g}, {gc.width_max:g}]"
            w = _number("width", width, accepted, self.robot_id)
            if not (math.isfinite(w) and gc.width_min - 1e-12 <= w <= gc.width_max + 1e-12):
                raise ValidationError(
                    f"gripper width must be {accepted} for robot {self.robot_id!r}; got {width!r}",
                    field="width", value=w, min=gc.width_min, max=gc.width_max,
                )
            w = min(max(w, gc.width_min), gc.width_max)
            _check_direction(action, w, float(self.state()["width"]), self.robot_id)
        if force is None:
            f = float(gc.force)
        else:
            accepted = f"a finite number of newtons in [{gc.min_force:g}, {gc.max_force:g}]"
            f = _number("force", force, accepted, self.robot_id)
            if not (math.isfinite(f) and f <= gc.max_force):
                raise ValidationError(
                    f"gripper force must be {accepted} for robot {self.robot_id!r}; got {force!r}",
                    field="force", value=f, min=gc.min_force, max=gc.max_force,
                )
            if f < gc.min_force:  # a weaker motor may not move the fingers, yet would answer
                raise ValidationError(
                    f"gripper force {f:g} N is below min_force {gc.min_force:g} N of robot "
                    f"{self.robot_id!r}, the least with which the fingers reach their goal; "
                    f"accepted: {accepted}",
                    field="force", value=f, min=gc.min_force, max=gc.max_force,
                )
        return action, float(w), f

    def command(
        self, action: str, width: float | None = None, force: float | None = None, *, timeout: float = 10.0
    ) -> dict[str, Any]:
        """Open or close the fingers and block until they stop.

        Args:
            action: ``"open"`` or ``"close"``.
            width: target opening [m] (default: fully open / fully closed).
            force: force limit [N] (default: the configured grasp force).
            timeout: wall-clock seconds to wait for the fingers to stop (the simulation must run;
                in lockstep a paused clock stops the fingers too).

        Returns:
            ``{"action", "width", "grasped"}``: the action, the measured opening [m] once the fingers
            stopped, and whether an object is held. A command preempted by a newer one returns the
            state at that moment.

        Raises:
            ValidationError: bad action, width or force (nothing is commanded).
            DriverError: the fingers did not stop within ``timeout`` s of wall time (the goal stays
                set: the fingers go on once the simulation runs), the simulator failed, or the
                gripper was closed.
        """
        action, w, f = self.validate(action, width, force)
        goal = min(max(0.5 * w, self._lo), self._hi)
        with self._cond:
            self._check_alive()
            self._gen += 1
            gen = self._gen
            self._pending = (gen, action, goal, f)
            self._cond.notify_all()  # a waiter of an older command returns: preempted
            self._moving = True
            if action == "open":
                self._grasped = False
            ok = self._cond.wait_for(
                lambda: self._done_gen >= gen or self._gen != gen or self._fault is not None or self._closed,
                timeout=timeout,
            )
            if self._fault is not None:
                raise DriverError(f"robot {self.robot_id!r} gripper failed: {self._fault}",
                                  robot_id=self.robot_id)
            if self._closed:
                raise DriverError(f"robot {self.robot_id!r} gripper was shut down during the command",
                                  robot_id=self.robot_id)
            if not ok:
                raise DriverError(
                    f"robot {self.robot_id!r} gripper {action} did not finish within {timeout:g} s of "
                    f"wall time (is the simulation running? a paused lockstep clock stops the fingers)",
                    robot_id=self.robot_id, action=action, timeout=timeout, width=self._width,
                )
            return {"action": action, "width": self._width, "grasped": self._grasped}

    def state(self) -> dict[str, Any]:
        """``{"width" [m], "grasped", "moving"}`` from values cached by the hook (no pybullet call)."""
        with self._cond:
            return {"width": self._width, "grasped": self._grasped, "moving": self._moving}

    def close(self) -> None:
        """Remove the step hook and wake any waiting command with a DriverError (idempotent)."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self.world.remove_step_hook(self._hook)

    # -- the driver (physics thread, world lock held) ----------------------------------------------
    def _hook(self) -> None:
        if self._closed or self._fault is not None:
            return
        cond = self._cond
        with cond:
            pending = self._pending
            self._pending = None
            running = self._done_gen < self._active_gen or pending is not None
            held = self._grasped
        try:
            if pending is not None:
                self._accept(pending)
            width, done, grasped = self._drive(running, held)
        except p.error as exc:
            with cond:
                self._fault = f"pybullet failed driving the fingers: {exc}"
                cond.notify_all()
            return
        gen = self._active_gen
        with cond:
            self._width = min(max(width, self.gc.width_min), self.gc.width_max)
            if grasped is not None and self._gen == gen:
                self._grasped = grasped
            if done:
                self._done_gen = gen
                if self._gen == gen:
                    self._moving = False
                cond.notify_all()

    def _accept(self, pending: tuple[int, str, float, float]) -> None:
        """Take a new command: the setpoint restarts from the measured finger positions."""
        self._active_gen, self._action, g, self._force = pending
        self._goal = [g, g]
        states = p.getJointStates(self._body, self._idx, physicsClientId=self._cid)
        # a squeezing setpoint may lie inside the held object: ramp from where the fingers are
        self._set = [min(max(float(st[0]), self._lo), self._hi) for st in states]
        self._blocked = 0
        self._since_goal = 0
        self._misses = 0

    def _drive(self, running: bool, held: bool) -> tuple[float, bool, bool | None]:
        """One physics step of the finger driver.

        Returns:
            ``(width [m], done, grasped)``: the measured opening, whether the running command's
            fingers stopped at this step, and the new ``grasped`` (None: unchanged).
        """
        body, idx, cid = self._body, self._idx, self._cid
        self._hook_steps += 1
        s, goal, d = self._set, self._goal, self._step_len
        v = [0.0, 0.0]
        for i in (0, 1):
            e = goal[i] - s[i]
            if abs(e) <= d:
                s[i] = goal[i]
            else:
                s[i] += math.copysign(d, e)
                v[i] = math.copysign(self.gc.speed, e)
        f = self._force
        p.setJointMotorControlArray(
            body, idx, p.POSITION_CONTROL, targetPositions=s, targetVelocities=v, forces=[f, f],
            positionGains=[POSITION_GAIN, POSITION_GAIN], physicsClientId=cid,
        )
        (q0, v0, *_), (q1, v1, *_) = p.getJointStates(body, idx, physicsClientId=cid)
        width = q0 + q1
        if not running:
            if held and self._hook_steps % CONTACT_CHECK_STEPS == 0:
                if self._holding():
                    self._misses = 0
                else:
                    self._misses += 1
                    if self._misses >= self._release_checks:
                        return width, False, False  # the object slipped out
            return width, False, None
        at_goal = [s[i] == goal[i] and abs(qi - goal[i]) <= REACH_TOL for i, qi in ((0, q0), (1, q1))]
        stuck = [
            abs(vi) < STALL_SPEED and abs(s[i] - qi) > STALL_LAG for i, qi, vi in ((0, q0, v0), (1, q1, v1))
        ]
        if at_goal[0] and at_goal[1]:
            return width, True, False
        blocked = (at_goal[0] or stuck[0]) and (at_goal[1] or stuck[1])
        self._blocked = self._blocked + 1 if blocked else 0
        if s[0] == goal[0] and s[1] == goal[1]:
            self._since_goal += 1
        if self._blocked >= self._stall_steps or self._since_goal >= self._settle_steps:
            return width, True, self._action == "close" and self._holding()
        return width, False, None

    def _holding(self) -> bool:
        """Whether both fingers touch the same body other than the robot (world lock held)."""
        body, cid = self._body, self._cid
        touched: list[set[int]] = []
        for j in self._idx:
            pts = p.getContactPoints(bodyA=body, linkIndexA=j, physicsClientId=cid)
            touched.append({c[2] for c in pts if c[2] != body})
        return bool(touched[0] & touched[1])

    def _check_alive(self) -> None:
        if self._closed:
            raise DriverError(f"robot {self.robot_id!r} gripper is shut down", robot_id=self.robot_id)
        if self._fault is not None:
            raise DriverError(
                f"robot {self.robot_id!r} gripper failed: {self._fault}", robot_id=self.robot_id
            )


def _check_direction(action: str, width: float, current: float, robot_id: str) -> None:
    """Refuse an ``open`` that would close the fingers or a ``close`` that would open them: the
    action names the direction, and a close moving outward would report no grasp while moving."""
    if action == "open" and width < current - WIDTH_TOL:
        other, side = "close", "below"
    elif action == "close" and width > current + WIDTH_TOL:
        other, side = "open", "above"
    else:
        return
    raise ValidationError(
        f"gripper {action} to width {width:g} m would {other} the fingers of robot {robot_id!r}: they "
        f"are {current:.4f} m apart now; use {other} for a width {side} the current opening",
        field="width", value=width, current_width=current, action=action,
    )


def _number(name: str, value: Any, accepted: str, robot_id: str) -> float:
    """``value`` as a float, or a ValidationError naming ``name`` and what is ``accepted``
    (booleans and strings are not numbers)."""
    if isinstance(value, np.floating | np.integer):
        return float(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValidationError(
            f"gripper {name} must be {accepted} for robot {robot_id!r}; got {type(value).__name__} "
            f"{value!r}",
            field=name, value=repr(value),
        )
    return float(value)
