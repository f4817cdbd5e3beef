"""Pose parsing and formatting: the two wire forms and their errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wosplan.errors import ValidationError
from wosplan.kinematics import homogeneous, parse_pose, pose_to_list
from wosplan.kinematics.poses import PoseCache, matrix_to_quaternion, rotation_angle


def rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_six_list_uses_rz_ry_rx():
    R, p = parse_pose([0.1, 0.2, 0.3, 0.4, -0.5, 0.6])
    np.testing.assert_allclose(R, rz(0.6) @ ry(-0.5) @ rx(0.4), atol=1e-15)
    np.testing.assert_allclose(p, (0.1, 0.2, 0.3))


def test_quaternion_form_is_xyzw_and_normalised():
    # 90° about z: (qx, qy, qz, qw) = (0, 0, sin 45°, cos 45°); scaled by 3 (non-unit is accepted).
    s = math.sqrt(0.5) * 3
    R, p = parse_pose({"position": [1, 2, 3], "quaternion": [0, 0, s, s]})
    np.testing.assert_allclose(R, rz(math.pi / 2), atol=1e-15)
    np.testing.assert_allclose(p, (1, 2, 3))


@pytest.mark.parametrize("scale", [1e-8, 1e200, 1e308])
def test_a_quaternion_of_any_finite_scale_is_normalised(scale):
    # the norm of (0, 0, 1e200, 1e200) overflows a plain sum of squares; it is still 90° about z
    R, _ = parse_pose({"position": [0, 0, 0], "quaternion": [0, 0, scale, scale]})
    np.testing.assert_allclose(R, rz(math.pi / 2), atol=1e-15)


def test_round_trip_list_and_quaternion():
    rng = np.random.default_rng(3)
    for _ in range(50):
        pose = [*rng.uniform(-1, 1, 3), *rng.uniform(-3, 3, 3)]
        R, p = parse_pose(pose)
        R2, p2 = parse_pose(pose_to_list(R, p))
        np.testing.assert_allclose(p2, p)
        assert rotation_angle(R.T @ R2) < 1e-12
        q = matrix_to_quaternion(R)
        R3, _ = parse_pose({"position": list(p), "quaternion": list(q)})
        assert rotation_angle(R.T @ R3) < 1e-12
        T = homogeneous(R, p)
        np.testing.assert_allclose(T[:3, :3], R)
        np.testing.assert_allclose(T[3], (0, 0, 0, 1))


@pytest.mark.parametrize(
    ("pose", "field"),
    [
        ([0, 0, 0, 0, 0], "pose"),
        ([0, 0, 0, 0, 0, 0, 0], "pose"),
        ([0, 0, float("nan"), 0, 0, 0], "pose[2]"),
        ([0, 0, 0, float("inf"), 0, 0], "pose[3]"),
        ([0, 0, "1", 0, 0, 0], "pose[2]"),
        ([True, 0, 0, 0, 0, 0], "pose[0]"),
        ([0, 10**400, 0, 0, 0, 0], "pose"),
        ("0 0 0 0 0 0", "pose"),
        (None, "pose"),
        ({"position": [0, 0, 0], "quaternion": [0, 0, 0, 0]}, "pose.quaternion"),
        ({"position": [0, 0, 0], "quaternion": [0, 0, 0, float("nan")]}, "pose.quaternion[3]"),
        ({"position": [0, 0, 0], "quaternion": [0, 0, 1]}, "pose.quaternion"),
        ({"position": [0, float("nan"), 0], "quaternion": [0, 0, 0, 1]}, "pose.position[1]"),
        ({"position": [0, 0, 0]}, "pose.quaternion"),
        ({"position": [0, 0, 0], "quaternion": [0, 0, 0, 1], "frame": "x"}, "pose"),
    ],
)
def test_bad_poses_raise_validation_error_with_field_and_index(pose, field):
    with pytest.raises(ValidationError) as ei:
        parse_pose(pose, index=7)
    err = ei.value
    assert err.code == "invalid_request"
    assert err.details["field"] == field
    assert err.details["waypoint"] == 7
    assert "waypoint 7" in err.message and "[x, y, z, roll, pitch, yaw]" in err.message


@pytest.mark.parametrize(
    "pose", [[0.3, -0.1, 0.5, 3.1, 0.2, -1.0], [1, 0, 2, 0, 1, 0], [0.1, 2, 0.3, 1, 0.5, 2**52]]
)
def test_the_plain_list_form_parses_as_the_general_one(pose):
    R, p = parse_pose(pose)
    R_ref, p_ref = parse_pose(np.array(pose, dtype=float))  # an array takes the general checks
    np.testing.assert_array_equal(R, R_ref)
    np.testing.assert_array_equal(p, p_ref)
    assert p.dtype == float and R.shape == (3, 3)


def test_the_pose_cache_parses_a_repeated_pose_once_and_validates_the_rest():
    cache = PoseCache()
    a, b, c = [0.3, 0.0, 0.5, math.pi, 0.0, 0.1], [0.31, 0.0, 0.5, math.pi, 0.0, 0.1], [0.32, 0, 0.5, 3, 0, 0]
    t1, v1 = cache.parse([a, b])
    for (R, p), values, pose in zip(t1, v1, (a, b), strict=True):
        R0, p0 = parse_pose(pose)
        assert np.array_equal(R, R0) and np.array_equal(p, p0)
        assert values == (*R0.ravel().tolist(), *p0.tolist())
        assert not R.flags.writeable and not p.flags.writeable  # shared with later requests
    t2, v2 = cache.parse([list(b), c])  # the same numbers in a new list: reused
    assert t2[0][0] is t1[1][0] and v2[0] == v1[1]
    assert t2[1][0] is not t1[0][0] and np.array_equal(t2[1][1], [0.32, 0.0, 0.5])
    # numbers equal to a remembered pose's are still checked: a bool is not a number
    with pytest.raises(ValidationError) as exc:
        cache.parse([c, [0.32, False, 0.5, 3, 0, 0]])
    assert exc.value.details["waypoint"] == 1
    # the quaternion form is parsed every time, as is a pose after clear()
    q = {"position": [0.3, 0.0, 0.5], "quaternion": [1.0, 0.0, 0.0, 0.0]}
    (R1, _), (R2, _) = cache.parse([q])[0][0], cache.parse([q])[0][0]
    assert R1 is not R2 and np.array_equal(R1, R2)
    cache.parse([c])
    cache.clear()
    assert cache.parse([c])[0][0][0] is not t2[1][0]
