"""A robot arm's kinematic and dynamic model (Pinocchio), reduced to its arm joints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from wosplan.config.schema import RobotConfig
from wosplan.config.urdf import resolve_urdf
from wosplan.errors import ConfigError, ValidationError
from wosplan.kinematics.poses import pose_to_list, rpy_to_matrix

__all__ = ["RobotModel"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class RobotModel:
    """Pinocchio model of one arm: FK, Jacobian and inverse dynamics of the end-effector frame.

    The URDF's joints that are not in ``config.joint_names`` (gripper fingers) are locked at their
    neutral position, so :attr:`model` has exactly ``dof`` arm joints, in ``joint_names`` order.
    Every instance owns its ``pin.Data``: create one per thread that uses it.

    Attributes:
        config: the robot config. dof: number of arm joints. joint_names: arm joints, in order.
        urdf_path: the full URDF file (with fingers; for the simulator).
        model / data: the reduced Pinocchio arm model and its data.
        ee_frame_id: index of the end-effector frame in ``model.frames``.

    All poses are in the robot's base frame (the URDF root); gravity is −9.81 m/s² along its z.
    """

    def __init__(self, config: RobotConfig) -> None:
        self.config = config
        self.joint_names: tuple[str, ...] = tuple(config.joint_names)
        self.dof = len(self.joint_names)
        base_dir = config.source.parent if config.source is not None else None
        self.urdf_path: Path = resolve_urdf(config.urdf, base_dir)
        self.model = self._build_model()
        self.data = self.model.createData()
        self.ee_frame_id = self._ee_frame()
        self.data = self.model.createData()  # again: the EE frame may have been added

    # -- construction ---------------------------------------------------------------------------
    def _build_model(self) -> pin.Model:
        try:
            full = pin.buildModelFromUrdf(str(self.urdf_path))
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"cannot parse URDF {self.urdf_path}: {exc}", field="urdf.path") from exc
        names = list(full.names)[1:]
        missing = [n for n in self.joint_names if n not in names]
        if missing:
            raise ConfigError(
                f"robot {self.config.id!r}: joints {missing} are not in {self.urdf_path.name}; "
                f"its joints are {names}",
                field="joint_names",
            )
        lock = [full.getJointId(n) for n in names if n not in self.joint_names]
        if lock:
            try:
                model = pin.buildReducedModel(full, lock, pin.neutral(full))
            except (RuntimeError, ValueError) as exc:
                raise ConfigError(f"cannot reduce the URDF model: {exc}", field="joint_names") from exc
        else:
            model = full
        order = tuple(list(model.names)[1:])
        if order != self.joint_names:
            raise ConfigError(
                f"robot {self.config.id!r}: joint_names must list the arm joints in URDF order {list(order)}",
                field="joint_names",
            )
        if model.nq != self.dof or model.nv != self.dof:
            raise ConfigError(
                f"robot {self.config.id!r}: arm joints must be 1-DoF revolute/prismatic "
                f"(nq {model.nq}, nv {model.nv}, {self.dof} joints)",
                field="joint_names",
            )
        lim = self.config.limits
        model.lowerPositionLimit = np.asarray(lim.q_min, dtype=float).copy()
        model.upperPositionLimit = np.asarray(lim.q_max, dtype=float).copy()
        model.velocityLimit = np.asarray(lim.v_max, dtype=float).copy()
        model.gravity = pin.Motion(np.array([0.0, 0.0, -9.81]), np.zeros(3))
        return model

    def _ee_frame(self) -> int:
        cfg = self.config
        if self.model.existFrame(cfg.ee_frame):
            return int(self.model.getFrameId(cfg.ee_frame))
        if cfg.ee_parent is None:
            raise ConfigError(
                f"robot {cfg.id!r}: ee_frame {cfg.ee_frame!r} is not in the URDF and no ee_parent is given",
                field="ee_frame",
            )
        if not self.model.existFrame(cfg.ee_parent):
            raise ConfigError(
                f"robot {cfg.id!r}: ee_parent {cfg.ee_parent!r} is not in the URDF", field="ee_parent"
            )
        parent = self.model.frames[self.model.getFrameId(cfg.ee_parent)]
        off = np.zeros(6) if cfg.ee_offset is None else np.asarray(cfg.ee_offset, dtype=float)
        offset = pin.SE3(rpy_to_matrix(off[3], off[4], off[5]), off[:3].copy())
        frame = pin.Frame(
            cfg.ee_frame,
            parent.parentJoint,
            self.model.getFrameId(cfg.ee_parent),
            parent.placement * offset,
            pin.FrameType.OP_FRAME,
        )
        return int(self.model.addFrame(frame))

    # -- helpers --------------------------------------------------------------------------------
    def _vec(self, x: np.ndarray, name: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.shape != (self.dof,):
            raise ValidationError(
                f"{name} must have {self.dof} entries (one per joint of {self.config.id}), "
                f"got shape {arr.shape}",
                field=name,
            )
        return arr

    # -- kinematics -----------------------------------------------------------------------------
    def fk(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) homogeneous pose of the EE frame in the base frame at joint positions ``q`` [rad]."""
        pin.forwardKinematics(self.model, self.data, self._vec(q, "q"))
        return pin.updateFramePlacement(self.model, self.data, self.ee_frame_id).homogeneous

    def fk_rp(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """EE rotation (3, 3) and position (3,) [m] at ``q`` [rad] (copies)."""
        pin.forwardKinematics(self.model, self.data, self._vec(q, "q"))
        oMf = pin.updateFramePlacement(self.model, self.data, self.ee_frame_id)
        return oMf.rotation.copy(), oMf.translation.copy()

    def fk_position(self, q: np.ndarray) -> np.ndarray:
        """(3,) EE position [m] in the base frame at ``q`` [rad]."""
        return self.fk_rp(q)[1]

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, dof) EE Jacobian, LOCAL_WORLD_ALIGNED: rows [v (m/s); ω (rad/s)] per joint rate."""
        q = self._vec(q, "q")
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee_frame_id, _LWA).copy()

    def pose_list(self, q: np.ndarray) -> list[float]:
        """EE pose at ``q`` as the contract's 6-list ``[x, y, z, roll, pitch, yaw]`` (m, rad)."""
        return pose_to_list(*self.fk_rp(q))

    # -- dynamics -------------------------------------------------------------------------------
    def rnea(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Joint torques [N·m] for ``q`` [rad], ``qd`` [rad/s], ``qdd`` [rad/s²], gravity included."""
        tau = pin.rnea(self.model, self.data, self._vec(q, "q"), self._vec(qd, "qd"), self._vec(qdd, "qdd"))
        return np.array(tau, dtype=float)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques g(q) [N·m]."""
        return np.array(pin.computeGeneralizedGravity(self.model, self.data, self._vec(q, "q")), dtype=float)

    def __repr__(self) -> str:
        return f"RobotModel({self.config.id!r}, dof={self.dof}, ee={self.config.ee_frame!r})"
