"""Typed errors for bad input, Trajectory evaluation, preemption continuity, a large request."""

from __future__ import annotations

import time

import numpy as np
import pytest
from planning_reference import condition_residuals, limit_excess
from planning_util import FC, make_limits

from wosplan.errors import InfeasibleError, ValidationError
from wosplan.planning.planner import Planner
from wosplan.planning.trajectory import Trajectory

INIT = np.zeros((3, 2))
W2 = np.array([[0.1, 0.2], [0.3, 0.1]])
D2 = np.array([0.5, 0.5])


def _with(arr: np.ndarray, index: tuple, value: float) -> np.ndarray:
    out = np.array(arr, dtype=float)
    out[index] = value
    return out


BAD_INPUTS = {
    "nan_waypoint": (INIT, _with(W2, (1, 0), np.nan), D2, ValidationError),
    "inf_waypoint": (INIT, _with(W2, (0, 1), np.inf), D2, ValidationError),
    "nan_initial_q": (_with(INIT, (0, 0), np.nan), W2, D2, ValidationError),
    "inf_initial_qd": (_with(INIT, (1, 1), -np.inf), W2, D2, ValidationError),
    "nan_initial_qdd": (_with(INIT, (2, 0), np.nan), W2, D2, ValidationError),
    "nan_duration": (INIT, W2, np.array([0.5, np.nan]), ValidationError),
    "inf_duration": (INIT, W2, np.array([np.inf, 0.5]), ValidationError),
    "zero_duration": (INIT, W2, np.array([0.5, 0.0]), ValidationError),
    "negative_duration": (INIT, W2, np.array([-0.5, 0.5]), ValidationError),
    "empty": (INIT, np.zeros((0, 2)), np.zeros(0), ValidationError),
    "empty_lists": (INIT, [], [], ValidationError),
    "waypoints_wrong_dof": (INIT, np.zeros((2, 3)), D2, ValidationError),
    "waypoints_wrong_count": (INIT, np.zeros((3, 2)), D2, ValidationError),
    "waypoints_1d": (INIT, np.zeros(2), D2, ValidationError),
    "initial_wrong_shape": (np.zeros((3, 3)), W2, D2, ValidationError),
    "initial_1d": (np.zeros(2), W2, D2, ValidationError),
    "durations_2d": (INIT, W2, np.full((2, 1), 0.5), ValidationError),
    "not_numeric": (INIT, [["a", "b"], ["c", "d"]], D2, ValidationError),
    "outside_position": (INIT, _with(W2, (1, 1), 3.5), D2, InfeasibleError),
}


@pytest.mark.parametrize("name", list(BAD_INPUTS))
def test_bad_input_raises_its_typed_error(name: str) -> None:
    init, W, D, exc = BAD_INPUTS[name]
    planner = Planner(make_limits(2), degree=5, control_hz=FC)
    with pytest.raises(exc) as info:
        planner.solve(init, W, D)
    assert type(info.value) is exc
    if exc is InfeasibleError:
        assert info.value.limit == "position"
        assert info.value.joint == 1 and info.value.segment == 1
        assert info.value.value == 3.5 and info.value.bound == 3.0
        assert info.value.min_scale is None


def test_too_many_waypoints_is_a_validation_error() -> None:
    planner = Planner(make_limits(2), degree=5, control_hz=FC, max_waypoints=4)
    W = np.zeros((5, 2))
    with pytest.raises(ValidationError) as info:
        planner.solve(INIT, W, np.full(5, 0.2))
    assert info.value.details["cap"] == 4
    assert planner.solve(INIT, W[:4], np.full(4, 0.2)).found  # the cap itself is allowed


@pytest.mark.parametrize("degree", [3, 2, 0, -1, 4.5, "5"])
def test_degree_below_4_or_not_an_integer_is_rejected(degree: object) -> None:
    with pytest.raises(ValidationError):
        Planner(make_limits(2), degree=degree, control_hz=FC)  # type: ignore[arg-type]


def test_degree_4_needs_two_waypoints() -> None:
    planner = Planner(make_limits(2), degree=4, control_hz=FC)
    with pytest.raises(ValidationError):
        planner.solve(INIT, W2[:1], D2[:1])
    sol = planner.solve(INIT, W2, D2)
    assert sol.found
    assert max(condition_residuals(sol.trajectory, INIT, W2).values()) <= 1e-9


def test_unknown_policy_is_rejected() -> None:
    planner = Planner(make_limits(2), degree=5, control_hz=FC)
    with pytest.raises(ValidationError) as info:
        planner.solve(INIT, W2, D2, policy="ignore")  # type: ignore[arg-type]
    assert info.value.details["field"] == "on_infeasible"


# -- Trajectory ------------------------------------------------------------------------------------


def test_trajectory_holds_before_start_rests_after_end_and_three_evaluators_agree(
    rng: np.random.Generator,
) -> None:
    planner = Planner(make_limits(3), degree=5, control_hz=FC)
    init = np.array([[0.1, -0.2, 0.3], [0.2, 0.0, -0.1], [0.5, -0.3, 0.0]])
    W = np.array([[0.2, -0.1, 0.25], [0.3, 0.1, 0.2], [0.35, 0.1, 0.1]])
    traj = planner.plan(init, W, np.array([0.4, 0.3, 0.5]), start_time=10.0).trajectory
    assert traj.start_time == 10.0 and traj.end_time == pytest.approx(11.2)
    before = traj.state_at(9.5)
    np.testing.assert_array_equal(before[:3], init)
    after = traj.state_at(12.0)
    np.testing.assert_allclose(after[0], W[-1], atol=1e-12)
    np.testing.assert_array_equal(after[1:], 0.0)
    np.testing.assert_allclose(traj.state_at(traj.end_time)[0], W[-1], atol=1e-12)
    times = np.concatenate(([9.0, 10.0, 10.4, 10.7, 11.2, 13.0], rng.uniform(9.9, 11.3, 40)))
    batch = traj.sample(times)
    out = np.empty((4, 3))
    for i, t in enumerate(times):
        one = traj.state_at(float(t))
        np.testing.assert_allclose(traj.evaluate_into(float(t), out), one, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(batch[i], one, rtol=1e-12, atol=1e-12)


def test_hold_trajectory_rests_everywhere() -> None:
    q = np.array([0.3, -0.4])
    traj = Trajectory.hold(q, start_time=5.0)
    for t in (0.0, 5.0, 5.5, 100.0):
        st = traj.state_at(t)
        np.testing.assert_allclose(st[0], q)
        np.testing.assert_allclose(st[1:], 0.0)


# -- preemption --------------------------------------------------------------------------------


def test_preempting_from_the_evaluated_state_is_c2_continuous(rng: np.random.Generator) -> None:
    """A stream of 8 requests, each planned from the previous trajectory's state at a tick."""
    j_max = 400.0
    lim = make_limits(6, v=2.0, a=10.0, j=j_max)
    planner = Planner(lim, degree=5, control_hz=FC)
    dt = 1.0 / FC
    t_now = 3.0
    init = np.zeros((3, 6))
    init[0] = rng.uniform(-0.5, 0.5, 6)
    first = init[0] + rng.uniform(-0.1, 0.1, (1, 6))
    traj = planner.plan(init, first, np.array([0.6]), start_time=t_now).trajectory
    target = init[0].copy()
    for _ in range(8):
        t_switch = traj.start_time + int(rng.integers(3, 9)) * dt  # a tick of the running plan
        state = traj.state_at(t_switch)
        target = target + rng.uniform(-0.05, 0.05, 6)
        W = target + np.outer(np.arange(1, 6) * 0.01, rng.uniform(-1, 1, 6))
        sol = planner.plan(state[:3], W, np.full(5, 0.1), start_time=t_switch, policy="tail")
        new = sol.trajectory
        got = new.state_at(t_switch)
        np.testing.assert_allclose(got[:3], state[:3], rtol=0, atol=1e-9)
        # both sides of the switch, a microsecond apart: q, qd, qdd continuous, jerk bounded
        eps = 1e-6
        left, right = traj.state_at(t_switch - eps), new.state_at(t_switch + eps)
        np.testing.assert_allclose(right[:3], left[:3], rtol=0, atol=2 * eps * (j_max + 10.0 + 2.0))
        ticks = t_switch + np.arange(1, int(new.duration * FC) + 1) * dt
        jerk = np.abs(new.sample(ticks)[:, 3])
        assert np.isfinite(jerk).all() and jerk.max() <= j_max * (1 + 1e-5)
        assert max(limit_excess(new, lim, FC).values()) <= 1e-5
        traj = new


# -- a large request ---------------------------------------------------------------------------


def _long_request(N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """N waypoints 0.05 s apart on slow sines (<= 0.25 rad/s), with a 1 s last segment to stop."""
    D = np.full(N, 0.05)
    D[-1] = 1.0
    t = np.cumsum(D)
    W = 0.5 * np.sin(0.5 * t[:, None] + np.arange(6)[None, :])
    init = np.zeros((3, 6))
    init[0] = 0.5 * np.sin(np.arange(6))
    init[1] = 0.25 * np.cos(np.arange(6))
    init[2] = -0.125 * np.sin(np.arange(6))
    return init, W, D


def test_long_requests_take_the_sparse_path_and_meet_every_condition() -> None:
    lim = make_limits(6, v=2.0, a=10.0)
    planner = Planner(lim, degree=5, control_hz=FC)
    init, W, D = _long_request(400)
    sol = planner.plan(init, W, D)
    assert not planner.structure(D).dense
    assert sol.path == "fast"
    assert sol.waypoint_error <= 1e-8
    assert max(condition_residuals(sol.trajectory, init, W).values()) <= 1e-8
    assert max(limit_excess(sol.trajectory, lim, FC).values()) <= 1e-9


def test_two_thousand_waypoints_solve_within_a_few_seconds() -> None:
    lim = make_limits(6, v=2.0, a=10.0)
    planner = Planner(lim, degree=5, control_hz=FC)
    init, W, D = _long_request(2000)
    t0 = time.perf_counter()
    sol = planner.plan(init, W, D)
    elapsed = time.perf_counter() - t0
    assert sol.waypoint_error <= 1e-8
    assert max(condition_residuals(sol.trajectory, init, W).values()) <= 1e-8
    assert elapsed < 5.0, elapsed


def test_the_structure_cache_stays_within_its_byte_budget(rng: np.random.Generator) -> None:
    """Structures grow as they are used; the cache re-measures them and evicts the oldest."""
    lim = make_limits(6, v=2.0, a=10.0)
    budget = 2 * 2**20
    planner = Planner(lim, control_hz=FC, cache_bytes=budget)
    init = np.zeros((3, 6))
    for _ in range(40):  # stretch searches build several structures per request
        D = rng.uniform(0.1, 1.0, 5)
        W = np.cumsum(rng.uniform(-0.3, 0.3, (5, 6)), axis=0)
        planner.solve(init, W, D, policy="stretch")
        assert planner.structures.nbytes <= budget or len(planner.structures) == 1
    assert planner.structures.nbytes == sum(st.nbytes() for st in planner.structures.values())
    assert planner.cache_misses > len(planner.structures)  # something was evicted


def test_the_shared_core_cache_is_bounded_by_bytes(rng: np.random.Generator, monkeypatch) -> None:
    """Cores (equality rows, cost, solution map) are shared by duration ratios across planners and
    evicted by their own byte budget, which the structure caches do not count."""
    from wosplan.planning import qp

    monkeypatch.setattr(qp.CORES, "budget", 1 * 2**20)
    lim = make_limits(2, v=2.0, a=10.0)
    planner = Planner(lim, control_hz=FC)
    for _ in range(40):
        D = rng.uniform(0.1, 0.5, 30)  # new ratios every time: a new core each
        planner.solve(np.zeros((3, 2)), np.cumsum(rng.uniform(-0.05, 0.05, (30, 2)), axis=0), D)
    assert qp.CORES.nbytes <= 1 * 2**20 or len(qp.CORES) == 1
    assert qp.CORES.nbytes == sum(qp.CORES.sizes())  # the running total is exact
    assert len(qp.CORES) < 40  # some were evicted: each of these cores is ~0.6 MB


@pytest.mark.parametrize("n", [3, 100])  # the few-segment (Python) and the many-segment (numpy) paths
def test_trajectory_refuses_non_positive_durations_and_places_its_breaks(n: int) -> None:
    coeffs = np.zeros((n, 6, 2))
    coeffs[:, 0, :] = np.arange(n)[:, None]
    coeffs[:, 1, :] = 1.0  # q(s) = k + s on segment k: continuous, ends at n
    D = np.linspace(0.1, 0.3, n)
    traj = Trajectory(2.0, D, coeffs)
    np.testing.assert_allclose(traj.end_time, 2.0 + D.sum())
    t_mid = 2.0 + np.cumsum(D) - D / 2  # middle of each segment
    np.testing.assert_allclose(traj.sample(t_mid)[:, 0, 0], np.arange(n) + 0.5, atol=1e-12)
    np.testing.assert_allclose(traj.state_at(traj.end_time + 1.0)[0], [n, n], atol=1e-12)  # final q
    for bad in (0.0, -0.1, np.nan):
        D_bad = D.copy()
        D_bad[n // 2] = bad
        with pytest.raises(ValueError, match="positive"):
            Trajectory(0.0, D_bad, coeffs)


def test_an_unknown_planner_option_is_a_validation_error_naming_it():
    lim = make_limits(2)
    with pytest.raises(ValidationError) as exc:
        Planner(lim, cache_size=16)
    assert exc.value.details["field"] == "cache_size"
    assert "cache_bytes" in exc.value.message
    with pytest.raises(ValidationError) as exc:
        Planner(lim, degre=5)
    assert exc.value.details["field"] == "degre" and "degree" in exc.value.message
