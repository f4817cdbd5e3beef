"""wosplan: one real-time motion interface for collaborative robot arms.

Send end-effector (or joint) waypoints with durations; wosplan solves IK, plans a minimum-jerk,
C2-continuous joint trajectory through them on time within the joint limits, and streams joint
references to the arm at its control rate, preemptible at any tick.

Public names are importable from here; everything else lives in private-by-convention modules
(``wosplan.planning.qp``, ``wosplan.dispatch.box``, ...) whose layout may change. Names are loaded
lazily so that ``import wosplan`` (and the CLI's ``--help``) stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # planning
    "JointLimits": "wosplan.planning",
    "Planner": "wosplan.planning",
    "Solution": "wosplan.planning",
    "Trajectory": "wosplan.planning",
    # kinematics
    "IKSolver": "wosplan.kinematics",
    "RobotModel": "wosplan.kinematics",
    "parse_pose": "wosplan.kinematics",
    # configuration
    "CellConfig": "wosplan.config",
    "RobotConfig": "wosplan.config",
    "load_cell": "wosplan.config",
    "load_robot": "wosplan.config",
    # running a cell
    "CellService": "wosplan.service",
    "RobotService": "wosplan.service",
    # errors
    "BranchJumpError": "wosplan.errors",
    "ConfigError": "wosplan.errors",
    "DriverError": "wosplan.errors",
    "InfeasibleError": "wosplan.errors",
    "KinematicsError": "wosplan.errors",
    "NoGripperError": "wosplan.errors",
    "OutOfWorkspaceError": "wosplan.errors",
    "PayloadTooLargeError": "wosplan.errors",
    "PlanningError": "wosplan.errors",
    "RobotFaultError": "wosplan.errors",
    "SolverError": "wosplan.errors",
    "UnauthorizedError": "wosplan.errors",
    "UnknownRobotError": "wosplan.errors",
    "UnreachableError": "wosplan.errors",
    "ValidationError": "wosplan.errors",
    "WosplanError": "wosplan.errors",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'wosplan' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

