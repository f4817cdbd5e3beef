"""Request and response models of the wire contract (pydantic lives here only, at the edge).

Every request model is strict: no str→number coercion, no bool where a number is expected,
``allow_inf_nan=False`` so ``NaN`` / ``Infinity`` (which ``json.loads`` accepts as literals) are
rejected, and unknown keys are refused. Response models exist for the OpenAPI document; the routes
return pre-built dicts (the service's wire dicts) without re-validating them on the hot path.

:func:`validation_error` turns pydantic's error list into the contract's ``invalid_request`` error
with a message that names the field and says what would be accepted.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, model_validator
from pydantic import ValidationError as PydanticValidationError

from wosplan.errors import ValidationError
from wosplan.service.linear import (
    DEFAULT_MAX_DEVIATION,
    DEFAULT_MAX_ROTATION,
    DEVIATION_RANGE,
    ROTATION_RANGE,
)

__all__ = [
    "ACCEPTED",
    "WS_TYPES",
    "AdvanceBody",
    "ErrorBody",
    "GripperBody",
    "MotionInfo",
    "MoveAnswer",
    "MoveCartesianBody",
    "MoveJointBody",
    "PathBody",
    "RobotState",
    "RobotsAnswer",
    "SimAnswer",
    "SubscribeBody",
    "UnsubscribeBody",
    "parse",
    "validation_error",
]

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Duration = Annotated[float, Field(gt=0, allow_inf_nan=False, description="seconds, > 0")]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
OnInfeasible = Literal["reject", "stretch", "tail"]

_STRICT = ConfigDict(strict=True, extra="forbid")


class PoseObject(BaseModel):
    """``{"position": [x, y, z] (m), "quaternion": [qx, qy, qz, qw]}`` in the robot's base frame."""

    model_config = _STRICT
    position: Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
    quaternion: Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]


PoseList = Annotated[
    list[FiniteFloat],
    Field(min_length=6, max_length=6, description="[x, y, z] (m), [roll, pitch, yaw] (rad)"),
]


def _pose_kind(value: Any) -> str:
    if isinstance(value, dict | PoseObject):
        return "object"
    return "list"


Pose = Annotated[
    Annotated[PoseList, Tag("list")] | Annotated[PoseObject, Tag("object")],
    Discriminator(_pose_kind),
]


class _Timed(BaseModel):
    """Exactly one of ``duration`` (contract) or ``time`` (extension) per waypoint."""

    model_config = _STRICT
    duration: Duration | None = None
    time: Annotated[
        NonNegative | None,
        Field(
            description="extension: robot-clock time [s] at which to reach the waypoint, instead of duration"
        ),
    ] = None

    @model_validator(mode="after")
    def _one_timing(self) -> _Timed:
        if (self.duration is None) == (self.time is None):
            raise ValueError("give exactly one of duration (> 0 [s]) or time (robot-clock time [s])")
        return self


class CartesianWaypoint(_Timed):
    """A pose and the time [s] to reach it from the previous waypoint (the first: from start_time)."""

    pose: Pose


class JointWaypoint(_Timed):
    """Joint positions [rad] (one per joint of the robot) and the time [s] to reach them."""

    q: Annotated[list[FiniteFloat], Field(min_length=1)]


def _times_of(waypoints: list[Any]) -> list[float] | None:
    """The waypoints' robot-clock times (timestamp form), or None (duration form)."""
    timed = [w.time is not None for w in waypoints]
    if not any(timed):
        return None
    if not all(timed):
        raise ValidationError(
            "waypoints mix duration and time; use durations for all waypoints or times for all",
            field="waypoints",
        )
    return [float(w.time) for w in waypoints]


class PathBody(BaseModel):
    """Extension: how the TCP moves between waypoints (``linear``: straight, within the bounds)."""

    model_config = _STRICT
    mode: Literal["joint", "linear"] = "joint"
    max_deviation: Annotated[
        float,
        Field(ge=DEVIATION_RANGE[0], le=DEVIATION_RANGE[1], allow_inf_nan=False, description="metres"),
    ] = DEFAULT_MAX_DEVIATION
    max_rotation: Annotated[
        float,
        Field(ge=ROTATION_RANGE[0], le=ROTATION_RANGE[1], allow_inf_nan=False, description="radians"),
    ] = DEFAULT_MAX_ROTATION


class MoveCartesianBody(BaseModel):
    """Body of ``rt-move-cartesian``."""

    model_config = _STRICT
    waypoints: Annotated[list[CartesianWaypoint], Field(min_length=1)]
    on_infeasible: OnInfeasible = "reject"
    path: PathBody | None = None

    def path_options(self) -> dict[str, Any] | None:
        """The ``path`` extension as :meth:`RobotService.move_cartesian` takes it (None: joint)."""
        return None if self.path is None else self.path.model_dump()

    def service_args(self) -> list[tuple[Any, float]]:
        """``[(pose, duration)]`` in the form :meth:`RobotService.move_cartesian` takes."""
        out: list[tuple[Any, float]] = []
        for w in self.waypoints:
            p = w.pose
            pose = p if isinstance(p, list) else {"position": p.position, "quaternion": p.quaternion}
            out.append((pose, w.duration))
        return out

    def times(self) -> list[float] | None:
        """Robot-clock times of the timestamp form (extension), or None."""
        return _times_of(self.waypoints)


class MoveJointBody(BaseModel):
    """Body of ``rt-move-joint``."""

    model_config = _STRICT
    waypoints: Annotated[list[JointWaypoint], Field(min_length=1)]
    on_infeasible: OnInfeasible = "reject"

    def service_args(self) -> list[tuple[Any, float]]:
        """``[(q, duration)]`` in the form :meth:`RobotService.move_joint` takes."""
        return [(w.q, w.duration) for w in self.waypoints]

    def times(self) -> list[float] | None:
        """Robot-clock times of the timestamp form (extension), or None."""
        return _times_of(self.waypoints)


class GripperBody(BaseModel):
    """Body of ``gripper``: width [m] and force [N] are optional."""

    model_config = _STRICT
    action: Literal["open", "close"]
    width: NonNegative | None = None
    force: NonNegative | None = None


class EmptyBody(BaseModel):
    """An empty payload (``stop``, ``get-state``)."""

    model_config = _STRICT


class AdvanceBody(BaseModel):
    """Body of ``POST /v1/sim/advance``: simulated seconds to run, 0 < S <= 3600."""

    model_config = _STRICT
    seconds: Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)]


#: Largest state push rate a subscription may ask [Hz].
MAX_RATE_HZ = 500.0


class SubscribeBody(BaseModel):
    """``subscribe``: ``topic`` state (``rate_hz`` required, 0 < R <= 500) or motion; ``batch``
    (state only): one frame per period with every robot's state and the motion events since."""

    model_config = _STRICT
    topic: Literal["state", "motion"]
    rate_hz: Annotated[float, Field(gt=0, le=MAX_RATE_HZ, allow_inf_nan=False)] | None = None
    batch: bool = False


class UnsubscribeBody(BaseModel):
    """``unsubscribe``: the topic to stop."""

    model_config = _STRICT
    topic: Literal["state", "motion"]


# -- answers (documentation only) ----------------------------------------------------------------
class ErrorDetail(BaseModel):
    code: str
    message: str
    details: dict[str, Any]


class ErrorBody(BaseModel):
    """Every error answer."""

    error: ErrorDetail


class RobotInfo(BaseModel):
    id: str
    model: str
    dof: int
    joint_names: list[str]
    control_hz: float
    driver: str
    ee_frame: str
    gripper: str | None = None


class RobotsAnswer(BaseModel):
    robots: list[RobotInfo]


class MotionRef(BaseModel):
    id: str
    status: Literal["active", "succeeded", "preempted", "cancelled", "aborted"]


class RobotState(BaseModel):
    """Robot state; times [s] on the robot clock, joints [rad], pose as a 6-list."""

    time: float
    q: list[float]
    qd: list[float]
    qdd: list[float]
    q_ref: list[float]
    qd_ref: list[float]
    qdd_ref: list[float]
    pose: list[float]
    motion: MotionRef | None
    fault: str | None
    gripper: dict[str, Any] | None = None


class Timing(BaseModel):
    ik_ms: float
    plan_ms: float
    plan_cpu_ms: float | None = None  # extension: the planning thread's CPU time within plan_ms


class MoveAnswer(BaseModel):
    """Answer of a move or stop; ``plan`` is an extension (see docs/api.md)."""

    motion_id: str
    start_time: float
    duration: float
    joint_waypoints: list[list[float]]
    timing: Timing
    plan: dict[str, Any] | None = None


class MotionInfo(BaseModel):
    id: str
    status: Literal["active", "succeeded", "preempted", "cancelled", "aborted"]
    start_time: float
    duration: float
    max_tracking_error: float
    reason: str | None = None


class TraceAnswer(BaseModel):
    t: list[float]
    q_ref: list[list[float]]
    qd_ref: list[list[float]]
    qdd_ref: list[list[float]]
    q: list[list[float]]


class SimAnswer(BaseModel):
    clock: Literal["lockstep", "realtime"]
    time: float
    paused: bool


# -- validation -----------------------------------------------------------------------------------
#: What is accepted, by the last named part of a field path (used in error messages).
ACCEPTED: dict[str, str] = {
    "waypoints": "a non-empty list of waypoints",
    "pose": "[x, y, z, roll, pitch, yaw] (6 finite numbers, m and rad) or "
    '{"position": [x, y, z], "quaternion": [qx, qy, qz, qw]} (finite numbers, no other keys)',
    "position": "3 finite numbers [m]",
    "quaternion": "4 finite numbers [qx, qy, qz, qw]",
    "duration": "a finite number > 0 [s]",
    "time": "a finite robot-clock time >= 0 [s], instead of duration",
    "waypoint": 'an object with "pose" (or "q" for rt-move-joint) and exactly one of "duration" or "time"',
    "q": "a list of finite numbers [rad], one per joint",
    "on_infeasible": "'reject', 'stretch' or 'tail'",
    "action": "'open' or 'close'",
    "width": "a finite number >= 0 [m], or omitted",
    "force": "a finite number >= 0 [N], or omitted",
    "seconds": "a finite number, 0 < seconds <= 3600",
    "topic": "'state' or 'motion'",
    "rate_hz": f"a finite number, 0 < rate_hz <= {MAX_RATE_HZ:g} [Hz]",
    "last": "a finite number > 0 [s]",
    "path": '{"mode": "joint" or "linear", "max_deviation": m, "max_rotation": rad}',
    "mode": "'joint' (default) or 'linear'",
    "max_deviation": f"a finite number in [{DEVIATION_RANGE[0]:g}, {DEVIATION_RANGE[1]:g}] [m]",
    "max_rotation": f"a finite number in [{ROTATION_RANGE[0]:g}, {ROTATION_RANGE[1]:g}] [rad]",
}


def _field_path(loc: tuple[Any, ...]) -> str:
    """``("body", "waypoints", 0, "pose", "list", 5)`` → ``waypoints[0].pose[5]`` (tags dropped)."""
    out = ""
    for part in loc:
        # (no route has a path parameter that can fail, so "path" is the body's field)
        if part in ("body", "query", "list", "object", "function-after"):
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "body"


def _accepted_for(path: str, err_type: str) -> str:
    if re.fullmatch(r"waypoints\[\d+\]", path):  # the waypoint object itself (its model's own check)
        return ACCEPTED["waypoint"]
    names = [p.split("[")[0] for p in path.split(".") if p]
    if err_type == "extra_forbidden":
        parent = names[-2] if len(names) >= 2 else None
        if parent in ACCEPTED:
            return f"{parent}: {ACCEPTED[parent]}"
        return "only the documented keys"
    for name in reversed(names):
        if name in ACCEPTED:
            # the pose's numbers are described by the pose form
            return (
                ACCEPTED["pose"]
                if "pose" in names and name != "pose" and name not in ("position", "quaternion")
                else ACCEPTED[name]
            )
    return "see docs/api.md"


def validation_error(errors: list[dict[str, Any]], what: str = "request") -> ValidationError:
    """The ``invalid_request`` error for pydantic's ``errors()`` list (of a body or a payload).

    The message names the first offending field, what was wrong, and what would be accepted;
    ``details.field`` is that field and ``details.errors`` lists up to 10 ``{field, type, msg}``.
    """
    items = []
    for e in errors[:10]:
        path = _field_path(tuple(e.get("loc", ())))
        items.append({"field": path, "type": e.get("type", ""), "msg": e.get("msg", "")})
    if not items:
        return ValidationError(f"the {what} is invalid", field="body")
    first = items[0]
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "missing"
    elif first["type"] == "union_tag_invalid":
        msg = "is neither a 6-list nor a pose object"
    message = f"{first['field']}: {msg}; accepted: {_accepted_for(first['field'], first['type'])}"
    more = len(errors) - 1
    if more > 0:
        message += f" (and {more} more error{'s' if more > 1 else ''})"
    return ValidationError(message, field=first["field"], errors=items)


M = TypeVar("M", bound=BaseModel)
#: The JSON names of what ``json.loads`` makes (what a client sent, in its words).
_JSON_TYPES = {list: "an array", str: "a string", bool: "a boolean", int: "a number", float: "a number"}


def parse(model: type[M], data: Any, what: str = "payload") -> M:
    """Validate ``data`` (parsed JSON) as ``model``; raises the contract's ValidationError."""
    if data is None and model is EmptyBody:
        data = {}
    if not isinstance(data, dict):
        got = "none (missing or null)" if data is None else _JSON_TYPES.get(type(data), type(data).__name__)
        raise ValidationError(f"the {what} must be a JSON object, got {got}", field=what)
    try:
        return model.model_validate(data)
    except PydanticValidationError as exc:
        raise validation_error(exc.errors(include_input=False), what) from None


WS_TYPES = ("rt-move-cartesian", "rt-move-joint", "stop", "gripper", "get-state", "subscribe", "unsubscribe")
"""The WebSocket request types of the contract."""
