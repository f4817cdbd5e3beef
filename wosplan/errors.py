"""The wosplan exception tree.

Every error raised by wosplan derives from :class:`WosplanError`. Each class carries a wire ``code``
(the ``error.code`` of the wire contract, docs/api.md), a human message that says what was wrong
and what would be accepted, and structured ``details`` (joint, value, bounds, waypoint index,
...)::

    WosplanError                      code
    ├── ValidationError               invalid_request   bad shapes, non-finite numbers, bad durations
    │   ├── ConfigError               invalid_request   a robot/cell config file is malformed
    │   ├── ClockModeError            invalid_request   a lockstep-only call on a realtime daemon
    │   └── PayloadTooLargeError      payload_too_large body or frame over the size cap
    ├── UnknownRobotError             unknown_robot     no robot with that id in the cell
    ├── UnknownMotionError            unknown_motion    no motion with that id (never issued, or forgotten)
    ├── KinematicsError               unreachable
    │   ├── UnreachableError          unreachable       IK did not converge (details.waypoint, residual)
    │   ├── BranchJumpError           unreachable       consecutive IK solutions jump too far
    │   └── OutOfWorkspaceError       out_of_workspace  pose outside the configured workspace box
    ├── PlanningError                 infeasible
    │   ├── InfeasibleError           infeasible        limits cannot be met (joint, segment, limit, scale)
    │   └── SolverError               solver_error      the QP solver failed for a numerical reason
    ├── RequestCancelledError         cancelled         a stop came after the request, before its motion began
    ├── RobotFaultError               robot_fault       the robot's driver is faulted
    ├── NoGripperError                no_gripper        the robot has no gripper
    ├── UnauthorizedError             unauthorized      missing or wrong token
    ├── ForbiddenError                forbidden         a browser page of another site, or a non-loopback Host
    ├── TooManyConnectionsError       too_many_connections  the WebSocket connection cap is reached
    ├── DriverError                   robot_fault       a driver failed (simulator gone, ...)
    ├── LockstepFailedError           lockstep_failed   the lockstep clock's loop ended with an error
    ├── LockstepTimeoutError          lockstep_timeout  the lockstep clock did not park in time
    └── ServeRefusedError             serve_refused     the daemon refuses to start as configured

Which HTTP status each code answers with is the server's business (:mod:`wosplan.server.errors`).
Errors of dependencies (OSQP, Pinocchio, pybullet) are re-raised as one of these, with the
original chained as ``__cause__``.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "BranchJumpError",
    "ClockModeError",
    "ConfigError",
    "DriverError",
    "ForbiddenError",
    "InfeasibleError",
    "KinematicsError",
    "LockstepFailedError",
    "LockstepTimeoutError",
    "NoGripperError",
    "OutOfWorkspaceError",
    "PayloadTooLargeError",
    "PlanningError",
    "RequestCancelledError",
    "RobotFaultError",
    "ServeRefusedError",
    "SolverError",
    "TooManyConnectionsError",
    "UnauthorizedError",
    "UnknownMotionError",
    "UnknownRobotError",
    "UnreachableError",
    "ValidationError",
    "WosplanError",
]


def _jsonable(value: Any) -> Any:
    """Turn numpy scalars/arrays and tuples into plain JSON-able Python values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and value != value:  # NaN is not JSON
        return None
    if isinstance(value, float) and value in (float("inf"), float("-inf")):
        return str(value)
    return value


class WosplanError(Exception):
    """Root of every wosplan error.

    Attributes:
        code: the wire error code of the contract.
        message: what was wrong and what would be accepted.
        details: structured data about the failure (JSON-able).
    """

    code: str = "internal"

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details: dict[str, Any] = {k: _jsonable(v) for k, v in details.items() if v is not None}

    def to_dict(self) -> dict[str, Any]:
        """The contract's error object: ``{"code", "message", "details"}``."""
        return {"code": self.code, "message": self.message, "details": dict(self.details)}


class ValidationError(WosplanError):
    """Input is malformed: wrong shape, non-finite number, non-positive duration, too many points."""

    code = "invalid_request"


class ConfigError(ValidationError):
    """A robot or cell configuration is malformed; ``details.field`` names the field."""


class ClockModeError(ValidationError):
    """A lockstep-only call (``/v1/sim/advance``, pause, resume) on a realtime daemon."""


class PayloadTooLargeError(ValidationError):
    """A request body or WebSocket frame is larger than the configured cap."""

    code = "payload_too_large"


class UnknownRobotError(WosplanError):
    """No robot with that id is served by this daemon."""

    code = "unknown_robot"


class UnknownMotionError(WosplanError):
    """No motion with that id: never issued, or forgotten (only the latest finished ones are kept)."""

    code = "unknown_motion"


class KinematicsError(WosplanError):
    """Base of inverse-kinematics failures."""

    code = "unreachable"


class UnreachableError(KinematicsError):
    """IK found no joint configuration within tolerance; details carry ``waypoint`` and ``residual``."""


class BranchJumpError(KinematicsError):
    """Consecutive waypoints' IK solutions differ by more than the configured jump threshold."""


class OutOfWorkspaceError(KinematicsError):
    """A pose lies outside the robot's configured Cartesian workspace box."""

    code = "out_of_workspace"


class PlanningError(WosplanError):
    """Base of trajectory-planning failures."""

    code = "infeasible"


class InfeasibleError(PlanningError):
    """The durations cannot be met within the limits.

    ``details``: ``joint`` (index), ``joint_name``, ``segment`` (index), ``limit`` (one of
    ``velocity``, ``acceleration``, ``jerk``, ``position``), ``value``, ``bound`` and
    ``min_scale``, the smallest uniform duration scale found to work (``None`` if none was found).
    """

    def __init__(
        self,
        message: str,
        *,
        joint: int | None = None,
        segment: int | None = None,
        limit: str | None = None,
        value: float | None = None,
        bound: float | None = None,
        min_scale: float | None = None,
        **details: Any,
    ) -> None:
        super().__init__(
            message,
            joint=joint,
            segment=segment,
            limit=limit,
            value=value,
            bound=bound,
            min_scale=min_scale,
            **details,
        )
        self.joint = joint
        self.segment = segment
        self.limit = limit
        self.value = value
        self.bound = bound
        self.min_scale = min_scale


class SolverError(PlanningError):
    """The QP solver failed for a numerical reason (not infeasibility)."""

    code = "solver_error"


class RequestCancelledError(WosplanError):
    """A stop for the robot arrived after this move request and before its motion began: the stop
    goes first, and the move neither waited for its plan nor moved the robot (``details.robot_id``,
    ``details.stage``: ``queued`` or ``planning``)."""

    code = "cancelled"


class RobotFaultError(WosplanError):
    """The robot is faulted and accepts no motion until it is reset."""

    code = "robot_fault"


class NoGripperError(WosplanError):
    """The robot has no gripper configured."""

    code = "no_gripper"


class UnauthorizedError(WosplanError):
    """A token is configured and the request carried none or a wrong one."""

    code = "unauthorized"


class ForbiddenError(WosplanError):
    """A browser sent the request for a page of another site (``details.origin``), or a daemon
    without a token was addressed by a name that is not loopback (``details.host``)."""

    code = "forbidden"


class TooManyConnectionsError(WosplanError):
    """The daemon holds as many WebSocket connections as it takes (``details.cap``); close one or
    try again later."""

    code = "too_many_connections"


class DriverError(WosplanError):
    """A driver failed to read or command its robot (for example the simulator disconnected)."""

    code = "robot_fault"


class LockstepFailedError(WosplanError):
    """The lockstep runner's loop ended with an error (chained as ``__cause__``; ``details.error``):
    the simulated clock no longer runs, every later ``advance`` or ``pause`` fails the same way."""

    code = "lockstep_failed"


class LockstepTimeoutError(WosplanError):
    """The lockstep runner did not park within the timeout [s] (``details.timeout``), typically
    because a tick waits on a reservation someone holds; the clock is left as it was."""

    code = "lockstep_timeout"


class ServeRefusedError(WosplanError):
    """The daemon refuses to start as configured (for example: off-loopback without a token)."""

    code = "serve_refused"
