"""InfeasibleError details and the reject / stretch / tail policies."""

from __future__ import annotations

import numpy as np
import pytest
from planning_reference import (
    build_reference,
    condition_residuals,
    limit_excess,
    solve_equality_only,
)
from planning_util import FC, make_limits

from wosplan.errors import InfeasibleError, PlanningError
from wosplan.planning.planner import Planner
from wosplan.planning.policies import FAST_LOOK


def _velocity_breach() -> tuple[Planner, np.ndarray, np.ndarray, np.ndarray]:
    """3 joints; only joint 1 moves far, in its second segment: a velocity (not acceleration) breach."""
    lim = make_limits(3, v=1.0, a=100.0)
    planner = Planner(lim, degree=5, control_hz=FC)
    init = np.zeros((3, 3))
    W = np.array([[0.01, 0.02, 0.0], [0.02, 2.0, 0.05]])
    return planner, init, W, np.array([1.0, 1.0])


def test_infeasible_error_names_joint_segment_limit_value_bound_and_min_scale() -> None:
    planner, init, W, D = _velocity_breach()
    sol = planner.solve(init, W, D, policy="reject")
    assert not sol.found and sol.trajectory is None
    err = sol.error
    assert isinstance(err, InfeasibleError) and isinstance(err, PlanningError)
    assert err.joint == 1
    assert err.details["joint_name"] == "j2"
    assert err.segment == 1
    assert err.limit == "velocity"
    assert err.bound == pytest.approx(1.0) and abs(err.value) > 1.0
    assert err.to_dict()["code"] == "infeasible"
    assert err.min_scale is not None and err.min_scale > 1.0
    assert err.details["min_scale"] == err.min_scale
    with pytest.raises(InfeasibleError) as info:
        planner.plan(init, W, D)
    assert info.value.joint == 1 and info.value.limit == "velocity"
    # scaling by min_scale works
    ok = planner.solve(init, W, D * err.min_scale)
    assert ok.found, ok.error
    assert max(limit_excess(ok.trajectory, planner.limits, FC).values()) <= 1e-5


def test_a_lower_bound_breach_is_named_by_magnitude_and_the_details_keep_the_sign() -> None:
    planner, init, W, D = _velocity_breach()
    W = -W  # joint 2 now moves the other way: the plan breaks qd >= -1
    err = planner.solve(init, W, D, policy="reject").error
    assert isinstance(err, InfeasibleError) and err.limit == "velocity"
    assert err.bound == -1.0 and err.value < -1.0  # the details as before: signed
    msg = str(err)
    assert f"|qd| reaches {-err.value:.6g} rad/s at t = " in msg and "above the limit of 1 rad/s" in msg
    assert "-1" not in msg and f"{err.value:.6g}" not in msg
    # a position bound is a place, not a magnitude: its sign stays, with the side it is on
    planner = Planner(make_limits(1, v=50.0, a=5.0), degree=5, control_hz=FC)
    err = planner.solve(np.array([[-2.95], [-2.0], [0.0]]), np.array([[-2.9]]), np.array([3.0])).error
    assert isinstance(err, InfeasibleError) and err.limit == "position" and err.bound == -3.0
    msg = str(err)
    assert f"q reaches {err.value:.6g} rad at t = " in msg and "below the lower limit of -3 rad" in msg


def test_min_scale_is_the_smallest_working_scale() -> None:
    planner, init, W, D = _velocity_breach()
    min_scale = planner.solve(init, W, D).error.min_scale
    assert planner.solve(init, W, D * min_scale).found
    assert not planner.solve(init, W, D * 0.98 * min_scale).found


def test_stretch_scales_every_duration_by_scale_and_holds_the_limits() -> None:
    planner, init, W, D = _velocity_breach()
    min_scale = planner.solve(init, W, D).error.min_scale
    sol = planner.solve(init, W, D, policy="stretch")
    assert sol.found and sol.applied == "stretch"
    assert sol.scale == pytest.approx(min_scale, rel=2e-3) and sol.scale > 1.0
    np.testing.assert_allclose(sol.durations, D * sol.scale, rtol=1e-12)
    np.testing.assert_allclose(sol.trajectory.durations, D * sol.scale, rtol=1e-12)
    np.testing.assert_array_equal(sol.requested_durations, D)
    assert max(limit_excess(sol.trajectory, planner.limits, FC).values()) <= 1e-5
    assert max(condition_residuals(sol.trajectory, init, W).values()) <= 1e-6


def _stream_request() -> tuple[Planner, np.ndarray, np.ndarray, np.ndarray]:
    """A teleop-like buffer: 5 waypoints 0.05 s apart on a ramp at 1 rad/s, arriving at speed.

    The stop inside the last 0.05 s segment needs ~3 v / D = 60 rad/s² > a_max = 15.
    """
    lim = make_limits(2, v=3.0, a=15.0)
    planner = Planner(lim, degree=5, control_hz=FC)
    v = np.array([1.0, -0.4])
    init = np.stack([np.array([0.1, 0.2]), v, np.zeros(2)])
    D = np.full(5, 0.05)
    W = init[0] + np.cumsum(D)[:, None] * v[None, :]
    return planner, init, W, D


def _fast_path_ok(planner: Planner, init: np.ndarray, W: np.ndarray, D: np.ndarray) -> bool:
    """Whether the equality-only optimum (independent reference) meets every limit at the ticks."""
    lim = planner.limits
    for j in range(W.shape[1]):
        ref = build_reference(D, *init[:, j], W[:, j], L=planner.degree, fc=planner.control_hz)
        x = solve_equality_only(ref)
        if np.abs(ref.evaluate(x, ref.ticks, 1)).max() > lim.v_max[j] * (1 + 1e-9):
            return False
        if np.abs(ref.evaluate(x, ref.ticks, 2)).max() > lim.a_max[j] * (1 + 1e-9):
            return False
    return True


def test_tail_lengthens_only_the_last_segment_by_whole_control_periods() -> None:
    planner, init, W, D = _stream_request()
    rejected = planner.solve(init, W, D, policy="reject")
    assert not rejected.found and rejected.error.limit == "acceleration"
    sol = planner.solve(init, W, D, policy="tail")
    assert sol.found and sol.applied == "tail", sol.error
    assert sol.scale == 1.0
    np.testing.assert_array_equal(sol.durations[:-1], D[:-1])
    ext = sol.durations[-1] - D[-1]
    assert ext == pytest.approx(sol.tail_extension, abs=1e-12) and ext > 0
    k = round(ext * FC)
    assert k >= 1 and abs(ext * FC - k) < 1e-9
    assert max(limit_excess(sol.trajectory, planner.limits, FC).values()) <= 1e-5
    assert max(condition_residuals(sol.trajectory, init, W).values()) <= 1e-6
    # a power of two periods at or above the stopping bound (a stream's few tail lengths), which
    # works in the fast-path sense
    assert k & (k - 1) == 0, k
    if sol.path == "fast":
        assert _fast_path_ok(planner, init, W, sol.durations)


def test_structure_cache_is_reused_for_equal_durations() -> None:
    planner = Planner(make_limits(2, v=3.0, a=15.0), degree=5, control_hz=FC)
    init = np.zeros((3, 2))
    W = np.array([[0.1, 0.0], [0.2, 0.1], [0.25, 0.1]])
    D = np.array([0.5, 0.4, 0.6])
    assert planner.solve(init, W, D).found
    misses, hits = planner.cache_misses, planner.cache_hits
    for shift in (0.0, 0.01, -0.02):  # new waypoints, same durations
        assert planner.solve(init, W + shift, D).found
    assert planner.cache_misses == misses
    assert planner.cache_hits == hits + 3
    assert planner.solve(init, W, D * 1.1).found
    assert planner.cache_misses == misses + 1


def _catch_up_request(gap: float) -> tuple[Planner, np.ndarray, np.ndarray, np.ndarray]:
    """A stream that fell behind: the first waypoint is ``gap`` rad ahead, 0.05 s out, so segment
    0 binds (lengthening the stop cannot help) and ``tail`` must fall back to a stretch."""
    lim = make_limits(1, v=3.0, a=15.0)
    planner = Planner(lim, degree=5, control_hz=FC)
    init = np.zeros((3, 1))
    D = np.full(5, 0.05)
    W = (gap + 0.05 * np.arange(5))[:, None]
    return planner, init, W, D


def test_tail_falls_back_to_the_smallest_stretch_on_its_one_percent_grid_whatever_came_before() -> None:
    planner, init, W, D = _catch_up_request(0.1)
    sol = planner.solve(init, W, D, policy="tail")
    assert sol.found and sol.applied == "stretch", sol.applied
    k = round(np.log(sol.scale) / np.log(1.01))
    assert k >= 1 and sol.scale == pytest.approx(1.01**k, rel=1e-12)
    np.testing.assert_allclose(sol.durations, D * sol.scale, rtol=1e-12)
    assert max(limit_excess(sol.trajectory, planner.limits, FC).values()) <= 1e-6
    below = planner.attempt(init, W, D * 1.01 ** (k - 1), FAST_LOOK)
    assert not below.ok  # the grid point below does not work (in the fast-path sense the grid uses)
    # a planner whose last stretch was much larger (its search starts there) answers the same
    other, *_ = _catch_up_request(0.6)
    assert other.solve(init, W * 6.0, D, policy="tail").applied == "stretch"
    assert other.tail.last_stretch_k > k + 20  # its grid search starts far from this request's answer
    again = other.solve(init, W, D, policy="tail")
    assert again.applied == "stretch" and again.scale == sol.scale


def test_a_stream_request_settles_in_one_trial_at_the_predicted_tail() -> None:
    planner, init, W, D = _stream_request()
    trials: list[np.ndarray] = []
    attempt = planner._attempt
    planner._attempt = lambda req, Dk, look: trials.append(Dk.copy()) or attempt(req, Dk, look)  # type: ignore[method-assign]
    sol = planner.solve(init, W, D, policy="tail")
    assert sol.found and sol.applied == "tail" and sol.scale == 1.0
    # the only trial was the tail itself: the request's own durations were never looked at
    assert len(trials) == 1 and trials[0].tobytes() == sol.durations.tobytes()
    k = round(sol.tail_extension * FC)
    assert k >= 1 and k & (k - 1) == 0
    assert max(limit_excess(sol.trajectory, planner.limits, FC).values()) <= 1e-5
    assert max(condition_residuals(sol.trajectory, init, W).values()) <= 1e-6


def test_the_tail_prediction_stays_out_of_the_way_when_no_tail_is_needed() -> None:
    planner, init, _, D = _stream_request()
    slow = init.copy()
    slow[1] *= 0.05
    Ws = slow[0] + np.cumsum(D * 20)[:, None] * slow[1][None, :]  # 1 s segments: nothing binds
    sol = planner.solve(slow, Ws, D * 20, policy="tail")
    assert sol.found and sol.applied == "none" and sol.tail_extension == 0.0
    np.testing.assert_array_equal(sol.durations, D * 20)


def test_warm_builds_a_structure_ahead_of_use_without_counting_a_lookup() -> None:
    planner, init, W, D = _stream_request()
    Dk = D.copy()
    Dk[-1] = D[-1] + 4 * (1.0 / FC)
    assert planner.warm(Dk) and planner.warmed == 1
    assert (planner.cache_hits, planner.cache_misses) == (0, 0)
    assert not planner.warm(Dk) and planner.warmed == 1  # cached: nothing built
    st = planner.structures.peek(Dk.tobytes())
    assert st is not None and st._fast_maps is not None  # ready for the fast path on first use
    att = planner.attempt(init, W, Dk)  # one attempt at these durations
    assert (planner.cache_hits, planner.cache_misses) == (1, 0)
    ref = Planner(planner.limits, degree=5, control_hz=FC).attempt(init, W, Dk)
    assert att.ok == ref.ok
    np.testing.assert_allclose(att.X, ref.X, atol=1e-12)


def _random_requests(seed: int, n: int, hz: float = FC):
    """Random start states, waypoints and grid durations, from easy to far beyond the limits: a
    ramp at the start's velocity, off it by noise of a random size, with a last segment long
    enough to stop in or not."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        N = int(rng.integers(1, 6))
        init = np.zeros((3, 6))
        init[0] = rng.uniform(-1.0, 1.0, 6)
        init[1] = rng.uniform(-1.0, 1.0, 6)
        init[2] = rng.uniform(-3.0, 3.0, 6)
        D = rng.integers(3, 10, N) * (FC / hz) * (1.0 / FC)
        D[-1] = int(rng.choice([4, 40, 80])) / FC
        ramp = init[0] + np.cumsum(D)[:, None] * init[1][None, :]
        W = ramp + rng.normal(0.0, rng.choice([0.0005, 0.005, 0.05]), (N, 6))
        yield init, W, D


def test_the_waypoint_test_of_a_bare_trial_never_fails_what_the_sample_rows_pass() -> None:
    """A bare fast-path trial at new durations may fail at the waypoints' speeds without sample rows
    (QPStructure.breach); its verdict is the rows' verdict, every time."""
    from wosplan.planning.planner import _Request
    from wosplan.planning.policies import FAST_TRIAL, Look

    limits = make_limits()
    seen = {True: 0, False: 0, "no rows": 0}
    # at 1 kHz, segments of a few ms: the rows' absolute slack is a larger share of a limit there
    for hz, init, W, D in [(f, *r) for f in (FC, 1000.0) for r in _random_requests(7, 150, f)]:
        bare, rows = Planner(limits, degree=5, control_hz=hz), Planner(limits, degree=5, control_hz=hz)
        a = bare._attempt(_Request(init, W, {"build_ms": 0.0, "solve_ms": 0.0}), D, FAST_TRIAL)
        # the same trial, described: it always checks the rows
        b = rows._attempt(_Request(init, W, {"build_ms": 0.0, "solve_ms": 0.0}), D, Look(qp=False))
        assert a.ok == b.ok, (init, W, D)
        seen[a.ok] += 1
        seen["no rows"] += "rows" not in bare.structure(D).__dict__  # settled at the waypoints
    assert min(seen.values()) > 10, seen  # both verdicts, and the waypoint test, were exercised


def test_out_of_reach_never_refuses_what_the_planner_plans_and_catches_a_buffer_far_behind() -> None:
    from wosplan.planning.limits import out_of_reach

    limits = make_limits()
    planner = Planner(limits, degree=5, control_hz=FC)
    found = refused = 0
    for init, W, D in _random_requests(11, 200):
        with planner.tail.looks("qp"):  # what the test gates: the quick looks
            sol = planner.solve(init, W, D, policy="tail")
        if sol.found and sol.applied != "stretch":  # as asked, or only the last segment lengthened
            found += 1
            assert not out_of_reach(limits, init, W, D), (init, W, D)
        refused += out_of_reach(limits, init, W, D)
    assert found > 10 and refused > 10
    init = np.zeros((3, 6))
    near = np.array([[0.004] * 6, [0.01] * 6])  # within a_max D^2 / 2 = 0.008 of the start
    assert not out_of_reach(limits, init, near, np.array([0.04, 0.04]))
    assert out_of_reach(limits, init, near + 0.005, np.array([0.04, 0.04]))
    # the last segment alone: the tail can always lengthen it
    assert not out_of_reach(limits, init, np.full((1, 6), 2.0), np.array([0.01]))


def test_quick_looks_end_before_any_search() -> None:
    planner, init, W, D = _stream_request()
    W = W.copy()
    W[0] += 0.3  # the first waypoint cannot be met: only a stretch would
    for quick, most in (("fast", 5), ("qp", 6)):
        trials: list[object] = []
        attempt = planner._attempt
        planner._attempt = lambda req, Dk, look, a=attempt, t=trials: t.append(look) or a(req, Dk, look)  # type: ignore[method-assign]
        try:
            with planner.tail.looks(quick):
                sol = planner.solve(init, W, D, policy="tail")
        finally:
            del planner._attempt
        assert not sol.found and sol.applied == "none" and sol.tail_extension == 0.0
        assert np.array_equal(sol.durations, D)  # a failed look reports the request's durations
        assert len(trials) <= most
        assert any(look.qp for look in trials) == (quick == "qp")
    assert planner.tail.quick is None
    assert planner.solve(init, W, D, policy="tail").applied == "stretch"  # without: the searches
