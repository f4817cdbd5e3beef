"""Robot and cell configuration: the dataclasses and the TOML loader."""

from wosplan.config.loader import default_cell_path, load_cell, load_robot, robots_dir
from wosplan.config.schema import (
    CellConfig,
    DriverConfig,
    GripperConfig,
    IKConfig,
    PIDGains,
    RobotConfig,
    UrdfSource,
    Workspace,
)

__all__ = [
    "CellConfig",
    "DriverConfig",
    "GripperConfig",
    "IKConfig",
    "PIDGains",
    "RobotConfig",
    "UrdfSource",
    "Workspace",
    "default_cell_path",
    "load_cell",
    "load_robot",
    "robots_dir",
]
