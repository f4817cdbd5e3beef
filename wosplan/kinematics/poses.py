"""End-effector poses on the wire and inside wosplan.

The contract (``docs/contract.md``) accepts a pose in two forms:

* ``[x, y, z, roll, pitch, yaw]`` with ``R = Rz(yaw) · Ry(pitch) · Rx(roll)`` (``pinocchio.rpy``);
* ``{"position": [x, y, z], "quaternion": [qx, qy, qz, qw]}`` (a non-unit quaternion is
  normalised; a zero or non-finite one is rejected).

Inside wosplan a pose is a pair ``(R, p)``: rotation matrix (3, 3) and position (3,) [m], in the
robot's base frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from numbers import Real
from typing import Any

import numpy as np
import pinocchio as pin

from wosplan.errors import ValidationError

__all__ = [
    "PoseCache",
    "homogeneous",
    "matrix_to_quaternion",
    "matrix_to_rpy",
    "parse_pose",
    "pose_to_list",
    "quaternion_to_matrix",
    "rotation_angle",
    "rpy_to_matrix",
]

_ACCEPTED = (
    "a pose is [x, y, z, roll, pitch, yaw] (6 finite numbers, m and rad) or "
    '{"position": [x, y, z], "quaternion": [qx, qy, qz, qw]} (finite, non-zero quaternion)'
)
_QUAT_MIN_NORM = 1e-9


def _fail(message: str, field: str, index: int | None, value: Any = None) -> ValidationError:
    where = f"waypoint {index}: " if index is not None else ""
    return ValidationError(f"{where}{message}; {_ACCEPTED}", field=field, waypoint=index, value=_shown(value))


def _shown(value: Any) -> Any:
    """A short JSON-able rendering of an offending value for error details."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    short = isinstance(value, list | tuple) and len(value) <= 16
    if short and all(isinstance(v, bool | int | float | str) for v in value):
        return list(value)
    text = repr(value)
    return text if len(text) <= 200 else text[:197] + "..."


def _numbers(obj: Any, n: int, field: str, index: int | None) -> np.ndarray:
    """``obj`` as ``n`` finite floats, or a ValidationError naming ``field``."""
    if isinstance(obj, np.ndarray):
        if obj.ndim != 1 or obj.size != n or not np.issubdtype(obj.dtype, np.number):
            raise _fail(f"{field} must be {n} numbers, got an array of shape {obj.shape}", field, index)
        arr = obj.astype(float)
    else:
        if isinstance(obj, str | bytes) or not isinstance(obj, Sequence):
            raise _fail(f"{field} must be a list of {n} numbers, got {type(obj).__name__}", field, index, obj)
        if len(obj) != n:
            raise _fail(f"{field} must have {n} numbers, got {len(obj)}", field, index, obj)
        for i, v in enumerate(obj):
            if isinstance(v, bool) or not isinstance(v, Real):
                raise _fail(
                    f"{field}[{i}] must be a number, got {type(v).__name__}", f"{field}[{i}]", index, v
                )
        try:
            arr = np.array(obj, dtype=float)
        except OverflowError:
            raise _fail(f"{field} has a number too large for a float", field, index, obj) from None
    bad = np.nonzero(~np.isfinite(arr))[0]
    if bad.size:
        i = int(bad[0])
        raise _fail(f"{field}[{i}] must be finite, got {arr[i]}", f"{field}[{i}]", index, float(arr[i]))
    return arr


def _plain(v: Any) -> bool:
    """A float, or an int a float holds exactly (never a bool)."""
    return type(v) is float or (type(v) is int and abs(v) < 2**53)


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """``Rz(yaw) · Ry(pitch) · Rx(roll)`` as a (3, 3) array (angles in rad)."""
    return np.asarray(pin.rpy.rpyToMatrix(float(roll), float(pitch), float(yaw)))


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix`: (3,) ``[roll, pitch, yaw]`` [rad], pitch in [−π/2, π/2]."""
    return np.asarray(pin.rpy.matrixToRpy(np.asarray(R, dtype=float)))


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``[qx, qy, qz, qw]``."""
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``[qx, qy, qz, qw]`` of a rotation matrix, with ``qw >= 0``."""
    quat = pin.Quaternion(np.asarray(R, dtype=float))
    out = np.array([quat.x, quat.y, quat.z, quat.w])
    return -out if out[3] < 0 else out


def parse_pose(obj: Any, index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Parse a wire pose into ``(R (3, 3), p (3,) [m])``.

    Args:
        obj: ``[x, y, z, roll, pitch, yaw]`` or ``{"position": [...], "quaternion": [qx, qy, qz, qw]}``.
        index: the waypoint index, put into error messages and ``details.waypoint``.

    Raises:
        ValidationError: wrong type or length, non-finite number, zero-norm quaternion, unknown key;
            ``details.field`` names the offending part.
    """
    # the wire's common form, all plain numbers: checked in Python (numpy's per-call cost is most
    # of a pose's parse on the streaming path); anything else takes the checks below
    if type(obj) is list and len(obj) == 6 and all(_plain(v) for v in obj):
        x, y, z, roll, pitch, yaw = (float(v) for v in obj)
        if math.isfinite(x + y + z + roll + pitch + yaw):
            return rpy_to_matrix(roll, pitch, yaw), np.array((x, y, z))
    if isinstance(obj, Mapping):
        keys = set(obj)
        missing = {"position", "quaternion"} - keys
        if missing:
            raise _fail(f"pose object is missing {sorted(missing)}", f"pose.{sorted(missing)[0]}", index)
        extra = keys - {"position", "quaternion"}
        if extra:
            raise _fail(f"pose object has unknown keys {sorted(map(str, extra))}", "pose", index)
        p = _numbers(obj["position"], 3, "pose.position", index)
        quat = _numbers(obj["quaternion"], 4, "pose.quaternion", index)
        norm = math.hypot(*quat.tolist())  # without overflow: [1e200, 0, 0, 1e200] is a rotation too
        if norm < _QUAT_MIN_NORM:
            raise _fail(
                f"pose.quaternion has norm {norm:.3g}, it must be non-zero", "pose.quaternion", index,
                quat.tolist(),
            )
        return quaternion_to_matrix(quat / norm), p
    v = _numbers(obj, 6, "pose", index)
    return rpy_to_matrix(v[3], v[4], v[5]), v[:3].copy()


class PoseCache:
    """Parses a request's wire poses, reusing the previous request's parses of the same numbers.

    A teleoperation buffer repeats 4 of its 5 poses from one request to the next; a repeat costs a
    dict lookup instead of a rotation matrix and two arrays. Only the plain 6-number form is
    remembered (by its numbers, after the checks :func:`parse_pose` makes on it; -0.0 and 0.0 count
    as equal, as they are), and only from the last request that parsed in full. The arrays it hands
    out are read-only: they are shared. One per robot, used from its planning thread.
    """

    def __init__(self) -> None:
        self._last: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray, tuple[float, ...]]] = {}

    def parse(
        self, poses: Sequence[Any]
    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[tuple[float, ...]]]:
        """``(targets, values)``: each pose as ``(R, p)`` (:func:`parse_pose`, errors naming the
        waypoint), and its 12 numbers (``R`` row by row, then ``p``) as a tuple."""
        last, kept = self._last, {}
        targets, values = [], []
        for i, obj in enumerate(poses):
            raw = tuple(obj) if type(obj) is list and len(obj) == 6 and all(map(_plain, obj)) else None
            entry = last.get(raw) if raw is not None else None
            if entry is None:
                R, p = parse_pose(obj, i)
                R.flags.writeable = p.flags.writeable = False
                entry = (R, p, (*R.ravel().tolist(), *p.tolist()))
            if raw is not None:
                kept[raw] = entry
            targets.append(entry[:2])
            values.append(entry[2])
        self._last = kept
        return targets, values

    def clear(self) -> None:
        """Forget the previous request's poses."""
        self._last = {}


def pose_to_list(R: np.ndarray, p: np.ndarray) -> list[float]:
    """``[x, y, z, roll, pitch, yaw]`` (m, rad) of a pose, the contract's 6-list form."""
    rpy = matrix_to_rpy(R)
    return [float(p[0]), float(p[1]), float(p[2]), float(rpy[0]), float(rpy[1]), float(rpy[2])]


def homogeneous(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The (4, 4) homogeneous transform of rotation ``R`` and translation ``p`` [m]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of the rotation ``R`` (for residuals: ``rotation_angle(R_a.T @ R_b)``)."""
    return float(np.linalg.norm(pin.log3(np.asarray(R, dtype=float))))
