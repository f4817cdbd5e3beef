"""Kinematics: URDF resolution, Pinocchio robot models, pose parsing and inverse kinematics."""

from wosplan.kinematics.ik import IKSolver
from wosplan.kinematics.model import RobotModel
from wosplan.kinematics.poses import homogeneous, parse_pose, pose_to_list
from wosplan.kinematics.urdf import resolve_urdf

__all__ = ["IKSolver", "RobotModel", "homogeneous", "parse_pose", "pose_to_list", "resolve_urdf"]
