"""RobotModel: FK against FACTS.md reference vectors, Jacobian, dynamics, model reduction."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from wosplan.errors import ValidationError
from wosplan.kinematics import RobotModel, parse_pose

READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])


def frame_position(m: RobotModel, frame: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    data = m.model.createData()
    pin.framesForwardKinematics(m.model, data, q)
    oMf = data.oMf[m.model.getFrameId(frame)]
    return oMf.translation.copy(), oMf.rotation.copy()


# FACTS.md A7 (FK test vectors computed from the A1 DH table), positions in m, 5 decimals given.
@pytest.mark.parametrize(
    ("q", "flange", "tcp"),
    [
        (np.zeros(7), (0.088, 0.0, 0.926), (0.088, 0.0, 0.8226)),
        (READY, (0.30689, 0.0, 0.59028), (0.30689, 0.0, 0.48688)),
    ],
    ids=["zero", "ready"],
)
def test_fr3_fk_matches_facts_a7(models, q, flange, tcp):
    m = models["fr3"]
    p_flange, _ = frame_position(m, "panda_link8", q)
    np.testing.assert_allclose(p_flange, flange, atol=1e-5)
    np.testing.assert_allclose(m.fk_position(q), tcp, atol=1e-5)
    np.testing.assert_allclose(m.fk(q)[:3, 3], tcp, atol=1e-5)


def test_fr3_tcp_is_flange_rz_minus_45_plus_0_1034(models):
    # FACTS.md A2: F_T_EE column-major [0.7071,-0.7071,0,0, 0.7071,0.7071,0,0, 0,0,1,0, 0,0,0.1034,1].
    m = models["fr3"]
    F_T_EE = np.array([0.7071068, -0.7071068, 0, 0, 0.7071068, 0.7071068, 0, 0, 0, 0, 1, 0, 0, 0, 0.1034, 1])
    F_T_EE = F_T_EE.reshape(4, 4).T
    q = np.array([0.0167305, -0.762614, -0.0207622, -2.34352, -0.0305686, 1.53975, 0.753872])
    p_f, R_f = frame_position(m, "panda_link8", q)
    T_flange = np.eye(4)
    T_flange[:3, :3], T_flange[:3, 3] = R_f, p_f
    np.testing.assert_allclose(m.fk(q), T_flange @ F_T_EE, atol=1e-6)
    # FACTS.md A2 "FK check": GS example O_T_EE position.
    np.testing.assert_allclose(m.fk_position(q), (0.305468, -0.008141, 0.483198), atol=2e-6)


def test_lite6_flange_at_zero_matches_facts_b7(models):
    m = models["lite6"]
    p, R = frame_position(m, "link_eef", np.zeros(6))
    np.testing.assert_allclose(p, (0.087, 0.0, 0.1536), atol=1e-4)  # FACTS.md B7, URDF (B3) row
    np.testing.assert_allclose(R, np.diag([1.0, -1.0, -1.0]), atol=1e-4)
    # link_tcp is 0.0836 m along the flange z (FACTS.md B7), which points down at q = 0.
    np.testing.assert_allclose(m.fk_position(np.zeros(6)), (0.087, 0.0, 0.1536 - 0.0836), atol=1e-4)


def test_reduced_models_have_only_arm_joints(models):
    assert models["fr3"].dof == 7 and models["fr3"].model.nq == 7
    assert "panda_finger_joint1" not in list(models["fr3"].model.names)
    assert models["lite6"].dof == 6 and models["lite6"].model.nq == 6
    assert models["ur5"].dof == 6
    assert models["fr3"].urdf_path.name == "panda.urdf"
    assert models["lite6"].urdf_path.is_file()
    assert "gripper_left_finger_joint" in models["lite6"].urdf_path.read_text()


def test_home_points_tool_down_inside_workspace(model):
    R, p = model.fk_rp(model.config.home)
    assert R[2, 2] < -0.99, f"{model.config.id} home tool z axis is {R[:, 2]}"
    assert model.config.workspace.contains(p)


def test_jacobian_matches_finite_differences(model):
    rng = np.random.default_rng(1)
    lim = model.config.limits
    q = rng.uniform(lim.q_min * 0.8, lim.q_max * 0.8)
    J = model.jacobian(q)
    assert J.shape == (6, model.dof)
    R0, p0 = model.fk_rp(q)
    h = 1e-7
    for j in range(model.dof):
        dq = np.zeros(model.dof)
        dq[j] = h
        R1, p1 = model.fk_rp(q + dq)
        np.testing.assert_allclose((p1 - p0) / h, J[:3, j], atol=1e-5)
        np.testing.assert_allclose(pin.log3(R1 @ R0.T) / h, J[3:, j], atol=1e-5)


def test_rnea_is_mass_matrix_plus_gravity(model):
    rng = np.random.default_rng(2)
    q = model.config.home + rng.normal(0, 0.1, model.dof)
    qdd = rng.normal(0, 1.0, model.dof)
    zero = np.zeros(model.dof)
    g = model.gravity(q)
    np.testing.assert_allclose(model.rnea(q, zero, zero), g, atol=1e-9)
    M = pin.crba(model.model, model.model.createData(), q)
    M = np.triu(M) + np.triu(M, 1).T
    np.testing.assert_allclose(model.rnea(q, zero, qdd), M @ qdd + g, atol=1e-8)
    assert np.linalg.norm(g) > 1.0  # gravity is on


def test_gravity_is_minus_z_and_the_gradient_of_potential_energy(model):
    np.testing.assert_allclose(model.model.gravity.linear, (0.0, 0.0, -9.81))
    q = model.config.home + 0.2
    data = model.model.createData()

    def energy(x: np.ndarray) -> float:
        return float(pin.computePotentialEnergy(model.model, data, x))

    h = 1e-6
    grad = np.array([(energy(q + h * e) - energy(q - h * e)) / (2 * h) for e in np.eye(model.dof)])
    np.testing.assert_allclose(model.gravity(q), grad, atol=1e-5)
    # Raising the centre of mass costs energy: U = m·9.81·z_com.
    com = pin.centerOfMass(model.model, data, q)
    mass = sum(inertia.mass for inertia in model.model.inertias[1:])  # [0] is the fixed base
    assert energy(q) == pytest.approx(mass * 9.81 * com[2], rel=1e-9)


def test_instances_are_independent(robot_configs):
    a, b = RobotModel(robot_configs["fr3"]), RobotModel(robot_configs["fr3"])
    assert a.data is not b.data
    pa = a.fk(READY)
    b.fk(np.zeros(7))
    np.testing.assert_allclose(a.fk(READY), pa)


def test_pose_list_round_trips_through_parse_pose(model):
    q = model.config.home + 0.1
    T = model.fk(q)
    R, p = parse_pose(model.pose_list(q))
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(p, T[:3, 3], atol=1e-12)


def test_fk_rejects_wrong_length(models):
    with pytest.raises(ValidationError) as ei:
        models["fr3"].fk(np.zeros(6))
    assert ei.value.details["field"] == "q"
