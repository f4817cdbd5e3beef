"""IKSolver: accuracy, joint limits, branch continuity, typed errors and the pose cache."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from kin_util import random_reachable

from wosplan.errors import BranchJumpError, OutOfWorkspaceError, UnreachableError, ValidationError
from wosplan.kinematics import RobotModel, parse_pose
from wosplan.kinematics.ik import IKSolver
from wosplan.kinematics.poses import rotation_angle

POS_TOL = 1e-6  # [m], the required tolerance
ROT_TOL = 1e-5  # [rad]


def with_ik(model: RobotModel, **changes) -> IKSolver:
    cfg = dataclasses.replace(model.config, ik=dataclasses.replace(model.config.ik, **changes))
    return IKSolver(RobotModel(cfg))


def test_500_random_configurations_from_nearby_seeds(model, solver):
    rng = np.random.default_rng(42)
    lim = model.config.limits
    for q in random_reachable(model, rng, 500):
        R, p = model.fk_rp(q)
        seed = np.clip(q + rng.normal(0.0, 0.05, model.dof), lim.q_min, lim.q_max)
        sol = solver.solve(R, p, seed)
        R2, p2 = model.fk_rp(sol)
        assert np.linalg.norm(p2 - p) <= POS_TOL
        assert rotation_angle(R.T @ R2) <= ROT_TOL
        assert np.all(sol >= lim.q_min) and np.all(sol <= lim.q_max)
        assert np.max(np.abs(sol - seed)) < 0.5  # stays on the seed's branch
    assert solver.cache_misses == 500 and solver.cache_hits == 0


def test_line_of_100_poses_has_no_branch_jump(model, solver):
    home = model.config.home
    R0, p0 = model.fk_rp(home)
    direction = np.array([0.0, 1.0, -0.5]) / np.linalg.norm([0.0, 1.0, -0.5])
    targets = [(R0, p0 + s * direction) for s in np.linspace(0.0, 0.2, 100)]
    Q = solver.solve_path(targets, home)
    assert Q.shape == (100, model.dof)
    steps = np.abs(np.diff(np.vstack([home, Q]), axis=0))
    assert steps.max() < 0.1  # 2 mm apart: far below max_branch_jump (1 rad)
    for (R, p), q in zip(targets, Q, strict=True):
        R2, p2 = model.fk_rp(q)
        assert np.linalg.norm(p2 - p) <= POS_TOL and rotation_angle(R.T @ R2) <= ROT_TOL


def test_branch_jump_is_an_error(models):
    m = models["fr3"]
    solver = with_ik(m, max_branch_jump=0.05)
    home = m.config.home
    q_far = home.copy()
    q_far[0] += 0.3
    targets = [m.fk_rp(home + 0.01), m.fk_rp(home + 0.02), m.fk_rp(q_far)]
    with pytest.raises(BranchJumpError) as ei:
        solver.solve_path(targets, home)
    d = ei.value.details
    assert d["waypoint"] == 2 and d["threshold"] == 0.05 and d["jump"] > 0.05
    assert d["joint_name"] == m.joint_names[d["joint"]]
    # The jump from the start configuration to the first waypoint counts too.
    with pytest.raises(BranchJumpError) as ei:
        solver.solve_path([m.fk_rp(q_far)], home)
    assert ei.value.details["waypoint"] == 0


def test_unreachable_pose_gives_index_and_residual(model, solver):
    ws = model.config.workspace
    p = np.array([ws.upper[0] - 0.01, 0.0, 0.2])  # inside the box, beyond every arm's reach
    with pytest.raises(UnreachableError) as ei:
        solver.solve(np.eye(3), p, model.config.home, index=3)
    d = ei.value.details
    assert ei.value.code == "unreachable"
    assert d["waypoint"] == 3 and d["residual_pos"] > 0.05


def test_unreachable_in_path_names_its_waypoint(models):
    m = models["lite6"]
    solver = IKSolver(m)
    R0, p0 = m.fk_rp(m.config.home)
    targets = [(R0, p0), (R0, p0 + np.array([0.0, 0.0, 0.01])), (R0, np.array([0.68, 0.0, 0.0]))]
    with pytest.raises(UnreachableError) as ei:
        solver.solve_path(targets, m.config.home)
    assert ei.value.details["waypoint"] == 2


def test_out_of_workspace(model, solver):
    p = model.config.workspace.upper + np.array([0.0, 0.0, 0.05])
    with pytest.raises(OutOfWorkspaceError) as ei:
        solver.solve(np.eye(3), p, model.config.home, index=5)
    d = ei.value.details
    assert ei.value.code == "out_of_workspace"
    assert d["waypoint"] == 5 and d["position"] == pytest.approx(list(p))
    assert d["upper"] == pytest.approx(list(model.config.workspace.upper))


def test_nan_and_zero_quaternion_poses_are_validation_errors(models):
    m = models["fr3"]
    solver = IKSolver(m)
    with pytest.raises(ValidationError):
        parse_pose([0.3, 0.0, float("nan"), 3.14, 0.0, 0.0], index=0)
    with pytest.raises(ValidationError) as ei:
        parse_pose({"position": [0.3, 0.0, 0.5], "quaternion": [0.0, 0.0, 0.0, 0.0]}, index=1)
    assert ei.value.details["waypoint"] == 1
    R = np.eye(3)
    with pytest.raises(ValidationError):
        solver.solve(R, np.array([0.3, np.nan, 0.5]), m.config.home)
    with pytest.raises(ValidationError):
        solver.solve(2.0 * R, np.array([0.3, 0.0, 0.5]), m.config.home)  # not a rotation
    with pytest.raises(ValidationError):
        solver.solve(R, np.array([0.3, 0.0, 0.5]), m.config.home[:6])  # wrong seed length


def test_cache_hits_return_copies_and_respect_the_seed(models):
    m = models["fr3"]
    solver = IKSolver(m)
    home = m.config.home
    R, p = m.fk_rp(home + 0.05)
    a = solver.solve(R, p, home)
    b = solver.solve(R, p, home)
    assert (solver.cache_hits, solver.cache_misses) == (1, 1)
    np.testing.assert_array_equal(a, b)
    b[:] = 0.0
    np.testing.assert_array_equal(solver.solve(R, p, home), a)  # the cache kept its own copy
    far = home.copy()
    far[0] += 1.5  # cached solution is more than max_branch_jump away: solve again
    solver.solve(R, p, far)
    assert solver.cache_misses == 2


def test_cache_is_lru_bounded(models):
    m = models["lite6"]
    solver = with_ik(m, cache_size=2)
    home = m.config.home
    poses = [m.fk_rp(home + d) for d in (0.01, 0.02, 0.03)]
    for R, p in poses:
        solver.solve(R, p, home)
    solver.solve(*poses[0], home)  # evicted: miss
    solver.solve(*poses[2], home)  # kept: hit
    assert (solver.cache_hits, solver.cache_misses) == (1, 4)


def test_teleop_sliding_buffer_hits_the_cache(models):
    m = models["fr3"]
    solver = IKSolver(m)
    R0, p0 = m.fk_rp(m.config.home)
    poses = [(R0, p0 + np.array([0.0, 0.002 * k, 0.0])) for k in range(20)]
    seed = m.config.home
    for start in range(16):  # each request resends 4 of the previous 5 poses
        seed = solver.solve_path(poses[start : start + 5], seed)[0]
    assert solver.cache_misses == 20 and solver.cache_hits == 16 * 5 - 20


def test_solve_path_hits_are_copies_and_bad_targets_name_their_waypoint(models):
    m = models["fr3"]
    solver = IKSolver(m)
    home = m.config.home
    poses = [m.fk_rp(home + d) for d in (0.01, 0.02, 0.03)]
    first = solver.solve_path(poses, home)
    again = solver.solve_path(poses, home)
    assert solver.cache_hits == 3
    np.testing.assert_array_equal(first, again)
    again[:] = 0.0
    np.testing.assert_array_equal(solver.solve_path(poses, home), first)  # the cache kept its own
    R, p = poses[1]
    for bad in ((R, np.array([0.3, np.nan, 0.5])), (R[:2], p), (R, p[:2])):
        with pytest.raises(ValidationError) as ei:
            solver.solve_path([poses[0], bad, poses[2]], home)
        assert ei.value.details["waypoint"] == 1


def test_multi_turn_joint_returns_solution_nearest_the_seed(models):
    m = models["ur5"]
    solver = IKSolver(m)
    q = m.config.home.copy()
    q[5] = -0.5
    R, p = m.fk_rp(q)
    seed = q.copy()
    seed[5] = -0.5 + 2 * np.pi - 0.02  # the same wrist angle one turn up
    sol = solver.solve(R, p, seed)
    assert sol[5] == pytest.approx(-0.5 + 2 * np.pi, abs=1e-6)


def test_whole_turn_shift_is_the_in_range_equivalent_nearest_the_seed(models):
    """The closed-form shift against a brute-force search over whole turns, seeds inside and
    beyond the range (then the nearest equivalent sits a turn back inside)."""
    m = models["ur5"]
    solver = IKSolver(m)
    lim = m.config.limits
    rng = np.random.default_rng(7)
    wrap = [j for j in range(m.dof) if lim.q_max[j] - lim.q_min[j] > 2 * np.pi]
    assert wrap
    for _ in range(300):
        q = rng.uniform(lim.q_min, lim.q_max)
        seed = rng.uniform(lim.q_min - 3.0, lim.q_max + 3.0)
        got = solver._nearest_turn(q, seed)
        for j in range(m.dof):
            if j not in wrap:
                assert got[j] == q[j]
                continue
            turns = q[j] + 2 * np.pi * np.arange(-4, 5)
            turns = turns[(turns >= lim.q_min[j]) & (turns <= lim.q_max[j])]
            best = turns[np.argmin(np.abs(turns - seed[j]))]
            assert abs(got[j] - seed[j]) == pytest.approx(abs(best - seed[j]), abs=1e-12)
            assert lim.q_min[j] <= got[j] <= lim.q_max[j]


def test_dls_step_falls_back_when_the_system_is_singular():
    """A zero Jacobian with no damping makes J J^T + λI singular: Cholesky fails, and the
    least-squares fallback answers with no motion instead of NaN."""
    from wosplan.kinematics.ik import _dls_step

    dq = _dls_step(np.zeros((6, 7)), np.ones(6), 0.0, None)
    assert dq.shape == (7,) and np.all(dq == 0.0)
    J = np.random.default_rng(1).normal(size=(6, 7))
    e = np.arange(6.0) * 1e-3
    expected = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), e)
    assert np.allclose(_dls_step(J, e, 1e-4, None), expected, atol=1e-14)


def test_joint_limits_hold_when_the_seed_sits_on_a_limit(models):
    m = models["fr3"]
    solver = IKSolver(m)
    lim = m.config.limits
    q = m.config.home.copy()
    q[3] = lim.q_max[3] - 0.01  # J4 near its upper limit (−0.1518)
    R, p = m.fk_rp(q)
    seed = q.copy()
    seed[3] = lim.q_max[3]
    sol = solver.solve(R, p, seed)
    assert np.all(sol <= lim.q_max) and np.all(sol >= lim.q_min)
    assert np.linalg.norm(m.fk_position(sol) - p) <= POS_TOL


def test_fr3_null_space_keeps_the_elbow_near_the_seed(models):
    m = models["fr3"]
    solver = IKSolver(m)
    home = m.config.home
    R, p = m.fk_rp(home)
    # Target = the seed's own pose after a 5 cm move: the redundant joint stays near the seed.
    sol = solver.solve(R, p + np.array([0.05, 0.0, 0.0]), home)
    assert np.max(np.abs(sol - home)) < 0.3
