"""The shared pybullet world: loading, collision shapes, model agreement with Pinocchio, shutdown."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from wosplan.drivers.world import SimWorld, rewrite_urdf_meshes
from wosplan.kinematics.poses import rpy_to_matrix
from wosplan.kinematics.urdf import package_share_dir


@pytest.fixture(scope="module")
def world(default_cell):
    w = SimWorld(default_cell)
    yield w
    w.close()


def test_urdf_rewrite_makes_mesh_paths_absolute(tmp_path, world):
    src = world.models["ur5"].urdf_path
    assert "package://example-robot-data" in src.read_text()
    out = rewrite_urdf_meshes(src, tmp_path, "ur5")
    text = out.read_text()
    assert "package://" not in text
    assert str(package_share_dir() / "ur_description/meshes/ur5/collision/shoulder.stl") in text


def test_every_robot_is_loaded_at_home_with_collision_geometry(world, default_cell):
    cid = world.client_id
    for cfg in default_cell.robots:
        body = world.body_of(cfg.id)
        idx = world.joint_indices(cfg.id)
        q = [s[0] for s in p.getJointStates(body, idx, physicsClientId=cid)]
        np.testing.assert_allclose(q, cfg.home, atol=1e-12)
        # the EE link sits where base pose ∘ Pinocchio FK puts it
        links = {
            p.getJointInfo(body, j, physicsClientId=cid)[12].decode(): j
            for j in range(p.getNumJoints(body, physicsClientId=cid))
        }
        ls = p.getLinkState(body, links[cfg.ee_frame], computeForwardKinematics=True, physicsClientId=cid)
        T = world.models[cfg.id].fk(cfg.home)
        R_base = rpy_to_matrix(*cfg.base_pose[3:])
        np.testing.assert_allclose(ls[4], cfg.base_pose[:3] + R_base @ T[:3, 3], atol=1e-6)
        # each moving arm link has a collision shape (meshes resolved, not dropped)
        for j in idx:
            assert p.getCollisionShapeData(body, j, physicsClientId=cid), (cfg.id, j)


@pytest.mark.parametrize("robot_id", ["fr3", "lite6", "ur5"])
def test_pybullet_and_pinocchio_inverse_dynamics_agree(world, default_cell, robot_id):
    cfg = default_cell.robot(robot_id)
    cid = world.client_id
    body = world.body_of(robot_id)
    movable = [
        j for j in range(p.getNumJoints(body, physicsClientId=cid))
        if p.getJointInfo(body, j, physicsClientId=cid)[2] != p.JOINT_FIXED
    ]
    arm = [movable.index(j) for j in world.joint_indices(robot_id)]
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = cfg.home + rng.normal(0, 0.4, cfg.dof)
        qd, qdd = rng.normal(0, 1, cfg.dof), rng.normal(0, 3, cfg.dof)
        full = [np.zeros(len(movable)) for _ in range(3)]
        for f, x in zip(full, (q, qd, qdd), strict=True):
            f[arm] = x
        tau_pb = np.array(p.calculateInverseDynamics(body, *(f.tolist() for f in full), physicsClientId=cid))
        tau_pin = world.models[robot_id].rnea(q, qd, qdd)
        np.testing.assert_allclose(tau_pb[arm], tau_pin, atol=1e-6 * max(1.0, np.abs(tau_pin).max()))


def test_step_runs_hooks_then_physics(world):
    calls = []
    hook = lambda: calls.append(world.steps)  # noqa: E731
    world.add_step_hook(hook)
    n = world.steps
    world.step()
    world.step()
    world.remove_step_hook(hook)
    world.step()
    assert calls == [n, n + 1] and world.steps == n + 3


def test_close_is_idempotent_and_cleans_up(default_cell, cell_of):
    w = SimWorld(cell_of(default_cell, "lite6"))
    tmp = w._tmp
    assert tmp.exists() and w.connected
    w.close()
    w.close()
    assert not tmp.exists() and not w.connected
