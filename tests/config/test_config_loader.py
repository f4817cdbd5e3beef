"""Loading the shipped configs, and clear errors for malformed ones."""

from __future__ import annotations

import importlib.resources
import math
import re
from pathlib import Path

import numpy as np
import pytest

from wosplan.config import default_cell_path, load_cell, load_robot, robots_dir
from wosplan.config.schema import MIN_FORCE
from wosplan.errors import ConfigError, ValidationError

# FACTS.md A3, rows "FR3-v1 q_min / q_max" (D1, franka_description fr3/joint_limits.yaml).
FR3_V1_Q_MIN = [-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]
FR3_V1_Q_MAX = [2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]
# FACTS.md A3, rows "FR3 dq_max", "FR3 ddq_max", "FR3 dddq_max".
FR3_DQ_MAX = [2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]
FR3_DDQ_MAX = [10.0] * 7
FR3_DDDQ_MAX = [5000.0] * 7


@pytest.fixture(scope="module")
def cell():
    return load_cell()


def test_default_cell_serves_three_robots_apart(cell):
    assert [r.id for r in cell.robots] == ["fr3", "lite6", "ur5"]
    assert [r.dof for r in cell.robots] == [7, 6, 6]
    assert all(r.control_hz == 100 for r in cell.robots)
    positions = np.array([r.base_pose[:3] for r in cell.robots])
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.linalg.norm(positions[i] - positions[j]) >= 1.4
    assert cell.physics_dt == 0.001 and cell.gravity == pytest.approx(-9.81)
    assert cell.source == default_cell_path().resolve()


def test_default_cell_comes_from_package_data():
    path = default_cell_path()
    assert path == importlib.resources.files("wosplan._configs.cells") / "default.toml"
    assert (robots_dir() / "lite6.urdf").is_file()


def test_fr3_limits_match_facts_a3(cell):
    fr3 = cell.robot("fr3")
    lim = fr3.limits
    np.testing.assert_array_equal(lim.q_min, FR3_V1_Q_MIN)
    np.testing.assert_array_equal(lim.q_max, FR3_V1_Q_MAX)
    np.testing.assert_array_equal(lim.v_max, FR3_DQ_MAX)
    np.testing.assert_array_equal(lim.a_max, FR3_DDQ_MAX)
    np.testing.assert_array_equal(lim.j_max, FR3_DDDQ_MAX)
    assert lim.names == fr3.joint_names
    assert fr3.ee_frame == "panda_hand_tcp"
    # Home = "ready" (FACTS.md A7), inside the FR3 limits (q = 0 is not: J4, J6).
    np.testing.assert_allclose(fr3.home, [0, -math.pi / 4, 0, -3 * math.pi / 4, 0, math.pi / 2, math.pi / 4])
    g = fr3.gripper
    assert g.kind == "franka_hand" and g.joint_names == ("panda_finger_joint1", "panda_finger_joint2")
    assert (g.finger_min, g.finger_max, g.speed, g.force, g.max_force) == (0.0, 0.04, 0.2, 20.0, 70.0)
    assert g.min_force == 1.0
    assert g.width_max == pytest.approx(0.08)


def test_lite6_and_ur5(cell):
    lite6, ur5 = cell.robot("lite6"), cell.robot("ur5")
    assert lite6.urdf.package is None and lite6.urdf.path == "lite6.urdf"
    np.testing.assert_allclose(lite6.limits.v_max, 3.14)
    assert lite6.limits.q_max[0] == pytest.approx(0.99 * math.pi, abs=1e-6)  # FACTS.md B4 limited
    assert lite6.limits.q_min[2] == pytest.approx(-0.061087)
    assert lite6.gripper is not None and lite6.gripper.kind == "parallel"
    assert np.array_equal(lite6.base_pose, [0.0, 1.5, 0.0, 0.0, 0.0, 0.0])
    assert ur5.driver.kind == "torque" and ur5.driver.gains is not None
    assert ur5.driver.gains.kp.shape == (6,) and np.all(ur5.driver.gains.kp > 0)
    assert ur5.ee_frame == "tool0" and ur5.gripper is None
    assert ur5.limits.j_max is None


# -- malformed files ----------------------------------------------------------------------------

FR3_TEXT = (robots_dir() / "fr3.toml").read_text()
UR5_TEXT = (robots_dir() / "ur5.toml").read_text()


def edited(text: str, pattern: str, replacement: str) -> str:
    new, n = re.subn(pattern, replacement, text, count=1, flags=re.MULTILINE)
    assert n == 1, pattern
    return new


@pytest.mark.parametrize(
    ("pattern", "replacement", "field", "words"),
    [
        (r"^v_max = .*$", "", "robots.fr3.limits.v_max", "required"),
        (r"^v_max = .*$", "v_max = [2.62, 2.62]", "robots.fr3.limits.v_max", "7 finite numbers"),
        (r"^v_max = \[2.62", "v_max = [nan", "robots.fr3.limits.v_max[0]", "finite"),
        (r"^v_max = \[2.62", 'v_max = ["fast"', "robots.fr3.limits.v_max[0]", "finite numbers"),
        (r"^v_max = \[2.62", "v_max = [-2.62", "robots.fr3.limits.v_max[0]", "> 0"),
        (r"^a_max = .*$", "a_max = 10", "robots.fr3.limits.a_max", "list of 7"),
        (r"^q_min = \[-2.7437", "q_min = [2.8", "robots.fr3.limits.q_min", "q_min 2.8 must be < q_max"),
        (r"^control_hz = 100", "control_hz = 300", "robots.fr3.control_hz", "whole number of physics steps"),
        (r"^control_hz = 100", 'control_hz = "100"', "robots.fr3.control_hz", "number"),
        (r"^control_hz = 100", "control_hz = 0", "robots.fr3.control_hz", "> 0"),
        (r"^kind = \"position\"", 'kind = "servo"', "robots.fr3.driver.kind", "position"),
        (r"^kind = \"position\"", 'kind = "torque"', "robots.fr3.driver.gains", "required"),
        (r"^model = .*$", "", "robots.fr3.model", "required"),
        (r"^model = ", 'colour = "red"\nmodel = ', "robots.fr3.colour", "unknown key"),
        (r"^speed = 0.2", "sped = 0.2", "robots.fr3.gripper.speed", "required"),
        (r"^home = .*$", "home = [0, 0, 0, 0, 0, 0, 0]", "robots.fr3.home[3]", "outside"),
        (r"^home = .*$", "home = [0, 0]", "robots.fr3.home", "7 finite numbers"),
        (r"^path = .*$", 'path = "panda_description/urdf/nope.urdf"', "robots.fr3.urdf.path", "not found"),
        (r"^package = .*$", 'package = "robot-zoo"', "robots.fr3.urdf.package", "not supported"),
        (r"^upper = \[1.0", "upper = [-1.0", "robots.fr3.workspace.lower", "must be < upper"),
        (r"^joint_names = \[\n(.*\n)*?\]", 'joint_names = ["a", "a"]', "robots.fr3.joint_names", "unique"),
        (r"^finger_max = 0.04", "finger_max = -0.04", "robots.fr3.gripper.finger_min", "finger_min <"),
        (r"^min_force = 1.0", "min_force = 0", "robots.fr3.gripper.min_force", "> 0"),
        (r"^min_force = 1.0", "min_force = 25.0", "robots.fr3.gripper.min_force", "exceeds the default"),
        (r"^max_branch_jump = 1.0", "max_branch_jump = -1.0", "robots.fr3.ik.max_branch_jump", "> 0"),
        (r"^id = .*$", "id = 3", "robots.fr3.id", "string"),
        (r"^\[limits\]", "[limits", "robots.fr3", "not valid TOML"),
    ],
)
def test_malformed_robot_file_names_the_field(tmp_path, pattern, replacement, field, words):
    path = tmp_path / "fr3.toml"
    path.write_text(edited(FR3_TEXT, pattern, replacement))
    with pytest.raises(ConfigError) as ei:
        load_robot(path)
    err = ei.value
    assert isinstance(err, ValidationError) and err.code == "invalid_request"
    assert err.details["field"] == field, err.message
    assert words in err.message, err.message
    assert field in err.message and str(path) in err.message


def test_gripper_min_force_defaults_when_omitted(tmp_path):
    path = tmp_path / "fr3.toml"
    path.write_text(edited(FR3_TEXT, r"^min_force = 1.0", ""))
    assert load_robot(path).gripper.min_force == MIN_FORCE


def test_torque_driver_gain_length_is_checked(tmp_path):
    path = tmp_path / "ur5.toml"
    path.write_text(edited(UR5_TEXT, r"^kd = \[.*\]", "kd = [40.0, 40.0]"))
    with pytest.raises(ConfigError) as ei:
        load_robot(path)
    assert ei.value.details["field"] == "robots.ur5.driver.gains.kd"
    assert "6 finite numbers" in ei.value.message


def test_control_rates_that_divide_the_physics_step_load(tmp_path):
    for hz in (100, 200, 250, 500, 1000):
        path = tmp_path / f"fr3_{hz}.toml"
        path.write_text(edited(FR3_TEXT, r"^control_hz = 100", f"control_hz = {hz}"))
        assert load_robot(path).control_hz == hz


def write_cell(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "cell.toml"
    path.write_text(body)
    return path


def test_cell_resolves_shipped_robot_files_and_places_them(tmp_path):
    path = write_cell(tmp_path, '[[robots]]\nfile = "ur5.toml"\nbase_pose = [1, 2, 0, 0, 0, 1.57]\n')
    cell = load_cell(path)
    assert [r.id for r in cell.robots] == ["ur5"]
    np.testing.assert_array_equal(cell.robots[0].base_pose, [1, 2, 0, 0, 0, 1.57])


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        ('[[robots]]\nfile = "nope.toml"\nbase_pose = [0, 0, 0, 0, 0, 0]\n', "robots.nope", "not found"),
        ('[[robots]]\nfile = "fr3.toml"\nbase_pose = [0, 0, 0]\n', "robots[0].base_pose", "6 finite numbers"),
        ('[[robots]]\nfile = "fr3.toml"\n', "robots[0].base_pose", "required"),
        ("physics_dt = 0.001\n", "robots", "required"),
        ("robots = []\n", "robots", "non-empty"),
        (
            '[[robots]]\nfile = "fr3.toml"\nbase_pose = [0, 0, 0, 0, 0, 0]\n'
            '[[robots]]\nfile = "fr3.toml"\nbase_pose = [0, 1, 0, 0, 0, 0]\n',
            "robots[1].file",
            "twice",
        ),
        (
            'physics_dt = 0.01\n[[robots]]\nfile = "fr3.toml"\nbase_pose = [0, 0, 0, 0, 0, 0]\n',
            "physics_dt",
            "1 ms",
        ),
    ],
)
def test_malformed_cell_names_the_field(tmp_path, body, field, words):
    with pytest.raises(ConfigError) as ei:
        load_cell(write_cell(tmp_path, body))
    assert ei.value.details["field"] == field, ei.value.message
    assert words in ei.value.message, ei.value.message


def test_robot_error_inside_a_cell_names_robot_and_field(tmp_path):
    (tmp_path / "fr3.toml").write_text(edited(FR3_TEXT, r"^v_max = .*$", "v_max = [1, 2, 3]"))
    path = write_cell(tmp_path, '[[robots]]\nfile = "fr3.toml"\nbase_pose = [0, 0, 0, 0, 0, 0]\n')
    with pytest.raises(ConfigError) as ei:
        load_cell(path)
    assert ei.value.details["field"] == "robots.fr3.limits.v_max"
    assert "expected a list of 7 finite numbers" in ei.value.message
