"""The motion service: one :class:`RobotService` per robot inside a :class:`CellService`."""

from wosplan.service.cell import CellService
from wosplan.service.robot import MotionRecord, MoveResult, RobotService, ServiceLimits

__all__ = ["CellService", "MotionRecord", "MoveResult", "RobotService", "ServiceLimits"]
