"""Plain dataclasses describing a robot and a cell, as loaded from ``configs/``.

These are the internal form: the loader (:mod:`wosplan.config.loader`) validates the TOML files and
builds them. Arrays are float64 numpy arrays, one entry per arm joint, in ``joint_names`` order.
Units: metres, radians, seconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from wosplan.planning.limits import JointLimits

DriverKind = Literal["position", "velocity", "torque"]
"""The pybullet family's kinds; other families add their own (:mod:`wosplan.config.families`)."""


@dataclass(frozen=True)
class UrdfSource:
    """Where a robot's URDF comes from.

    package: ``"example-robot-data"`` to look ``path`` up inside that installed distribution, or
        ``None`` when ``path`` is a file (absolute, or relative to the config file's folder).
    path: the URDF path, e.g. ``"panda_description/urdf/panda.urdf"``.
    """

    package: str | None
    path: str


@dataclass(frozen=True)
class PIDGains:
    """Joint-space PID gains of the torque driver, one entry per joint.

    kp: [N·m/rad], kd: [N·m·s/rad], ki: [N·m/(rad·s)].
    """

    kp: np.ndarray
    kd: np.ndarray
    ki: np.ndarray


@dataclass(frozen=True)
class DriverConfig:
    """How the robot is commanded.

    kind: the driver kind, which selects the driver family (:mod:`wosplan.config.families`). The
        pybullet family's are ``position`` (position control with velocity feedforward),
        ``velocity`` and ``torque`` (motors disabled; wosplan closes the loop with PID + RNEA
        feedforward).
    gains: PID gains, required for ``torque``.
    max_force: per-joint force/torque cap of the simulated motors [N·m].
    options: family-specific settings, as the family validated them (e.g. a real arm's ``host``).
    """

    kind: str
    gains: PIDGains | None = None
    max_force: np.ndarray | None = None
    options: Mapping[str, Any] = field(default_factory=dict)


#: Default smallest accepted gripper force [N]. Measured in the pybullet sim (SimGripper, 1 kHz
#: lockstep) by sweeping the force of full and half-stroke open and close commands, with gravity
#: also turned along the finger axis so that one finger lifts its own weight: below about 0.25 N
#: (FR3 hand and Lite 6: finger weight 0.15 / 0.2 N plus joint damping at full speed) the fingers
#: lag and miss the goal; at 1e-3 N and less they barely move, yet the command answered. No
#: documented floor is in docs/robots/FACTS.md, so the default is 4x the measured one.
MIN_FORCE = 1.0


@dataclass(frozen=True)
class GripperConfig:
    """A parallel two-finger gripper.

    kind: gripper type, e.g. ``"franka_hand"`` or ``"parallel"``.
    joint_names: the finger joints in the URDF (prismatic).
    finger_min / finger_max: travel of each finger [m]; the gripper width is twice the finger
        position.
    speed: finger speed [m/s]. force: default grasp force [N]; max_force: largest accepted [N];
    min_force: smallest accepted [N] (below it the fingers may not reach the goal), 0 < min_force
        <= force.
    """

    kind: str
    joint_names: tuple[str, ...]
    finger_min: float
    finger_max: float
    speed: float
    force: float
    max_force: float
    min_force: float = MIN_FORCE

    @property
    def width_min(self) -> float:
        """Smallest gripper width [m]."""
        return 2.0 * self.finger_min

    @property
    def width_max(self) -> float:
        """Largest gripper width [m]."""
        return 2.0 * self.finger_max


@dataclass(frozen=True)
class IKConfig:
    """Inverse-kinematics settings.

    pos_tol [m], rot_tol [rad]: convergence tolerances. max_iters: iteration cap per pose.
    damping: DLS damping. max_branch_jump [rad]: the largest joint change allowed between
    consecutive waypoints' solutions before it counts as a branch jump. nullspace_gain: pull of
    the redundant DoF toward the seed/home (7-joint arms). cache_size: poses kept in the IK cache.
    """

    pos_tol: float = 1e-6
    rot_tol: float = 1e-5
    max_iters: int = 100
    damping: float = 1e-6
    max_branch_jump: float = 1.0
    nullspace_gain: float = 0.1
    cache_size: int = 4096


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned Cartesian box, in the robot's base frame [m]."""

    lower: np.ndarray
    upper: np.ndarray

    def contains(self, p: np.ndarray) -> bool:
        """Whether position ``p`` (3,) [m] is inside the box (bounds included). In Python floats:
        it runs once per new IK target, where numpy's per-call cost exceeds the comparisons."""
        lo, hi = self.lower.tolist(), self.upper.tolist()
        x, y, z = p.tolist()
        return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]


@dataclass(frozen=True)
class RobotConfig:
    """One robot, as a config file describes it.

    id: the robot's id on the wire (``fr3``). model: human model name.
    urdf: where the URDF is. base_pose: base placement in the world, ``[x, y, z, roll, pitch, yaw]``.
    ee_frame: end-effector frame name. ee_parent / ee_offset: if ``ee_frame`` is not in the URDF, it
        is added as a fixed frame on link ``ee_parent`` at ``ee_offset`` ``[x, y, z, r, p, y]``.
    joint_names: the arm joints, in order. limits: per-joint limits.
    control_hz: dispatcher rate [Hz]. driver: how it is commanded. home: home configuration [rad].
    workspace: Cartesian box poses must lie in. gripper: ``None`` when it has none.
    degree: polynomial degree L of the planner. ik: IK settings.
    source: the file this was loaded from (for messages).
    """

    id: str
    model: str
    urdf: UrdfSource
    base_pose: np.ndarray
    ee_frame: str
    joint_names: tuple[str, ...]
    limits: JointLimits
    control_hz: float
    driver: DriverConfig
    home: np.ndarray
    workspace: Workspace
    ee_parent: str | None = None
    ee_offset: np.ndarray | None = None
    gripper: GripperConfig | None = None
    degree: int = 5
    ik: IKConfig = field(default_factory=IKConfig)
    source: Path | None = None

    @property
    def dof(self) -> int:
        return len(self.joint_names)


@dataclass(frozen=True)
class CellConfig:
    """The robots one daemon serves, in one simulated world.

    robots: the robot configs, each with its base pose in the world already applied.
    physics_dt: simulator step [s] (1 ms or finer). gravity: [m/s²].
    source: the cell file.
    """

    robots: tuple[RobotConfig, ...]
    physics_dt: float = 0.001
    gravity: float = -9.81
    source: Path | None = None

    def robot(self, robot_id: str) -> RobotConfig:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(robot_id)
