"""RobotService's timestamped `tail` streaming: a buffer the arm is behind drops its oldest waypoints
after quick looks; only when none works does the stretched buffer stand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wosplan.config import load_cell
from wosplan.errors import ValidationError
from wosplan.service import CellService


@pytest.fixture(scope="module")
def cell():
    c = CellService(load_cell(), clock_mode="lockstep")
    c.start(paused=True)
    yield c
    c.stop()


def _far_then_near(fr3, now):
    """A timestamped buffer the arm is behind: the first waypoint far and due soon (no plan within
    the limits meets it), the second close to it."""
    q1 = fr3.config.home + 0.4
    return q1, q1 + 0.01, [now + 0.05, now + 0.09]


def _move_recording_looks(fr3, now, monkeypatch, *, quick_looks_fail: bool = False):
    """Move fr3 through :func:`_far_then_near`'s buffer, recording the tail policy's quick-look mode
    of every planner solve (None: the full policy); ``quick_looks_fail``: every quick look finds
    nothing. Returns the move's result, the modes and the two waypoints."""
    q1, q2, times = _far_then_near(fr3, now)
    real_solve = fr3.planner.solve
    looks = []

    def solve(*args, **kwargs):
        looks.append(fr3.planner.tail.quick)
        sol = real_solve(*args, **kwargs)
        if quick_looks_fail and fr3.planner.tail.quick is not None:
            return dataclasses.replace(sol, found=False, trajectory=None)
        return sol

    monkeypatch.setattr(fr3.planner, "solve", solve)
    r = fr3.move_joint([(q1.tolist(), None), (q2.tolist(), None)], "tail", times=times)
    return r, looks, q1, q2


def test_a_buffer_the_arm_is_behind_is_met_by_dropping_with_quick_looks_only(cell, monkeypatch):
    r, looks, _, q2 = _move_recording_looks(cell.robot("fr3"), cell.now(), monkeypatch)
    assert r.solution.applied == "tail"
    assert r.extra["dropped_waypoints"] == 1
    np.testing.assert_allclose(r.joint_waypoints, [q2])
    # no search ran: the whole buffer's quick looks, then the dropped buffer's
    assert looks and None not in looks


def test_when_every_quick_look_fails_the_stretched_buffer_stands(cell, monkeypatch):
    fr3 = cell.robot("fr3")
    r, looks, q1, q2 = _move_recording_looks(fr3, cell.now(), monkeypatch, quick_looks_fail=True)
    assert looks[-1] is None and len(looks) >= 2  # the quick looks ran first, then every search
    assert r.solution.applied == "stretch"
    assert r.extra["dropped_waypoints"] == 0
    np.testing.assert_allclose(r.joint_waypoints, [q1, q2])


def test_the_qp_solver_option_reaches_every_robots_planner_and_both_settle_a_binding_move():
    """ServiceLimits.qp_solver (``wosplan serve --qp-solver``) picks the planner's QP solver; a move
    that breaks a velocity limit at its requested duration is planned by it, on every robot."""
    from wosplan.service.robot import ServiceLimits

    for solver in ("osqp", "active-set"):
        c = CellService(load_cell(), clock_mode="lockstep", limits=ServiceLimits(qp_solver=solver))
        try:
            c.start(paused=True)
            for robot in c.robots.values():
                assert robot.planner.qp_solver == solver
            fr3 = c.robot("fr3")
            home = fr3.config.home
            init = np.zeros((3, fr3.config.dof))
            init[0] = home + np.array([0.074, 0.166, 0.068, 0.25, -0.276, 0.017, -0.024])
            # a request of `wosplan bench qp`'s binding set: joint 2's equality optimum breaks a
            # limit at these durations, and the QP meets it
            W = home + np.array(
                [
                    [-0.451, 0.336, 0.491, 0.362, -0.564, 0.425, -0.013],
                    [-0.438, 0.639, 0.068, 0.745, -0.344, 0.77, -0.383],
                    [-0.075, 0.269, -0.434, 1.172, 0.089, 1.221, -0.417],
                ]
            )
            sol = fr3.planner.solve(init, W, np.array([0.515, 0.337, 0.762]), policy="reject")
            assert sol.found, sol.error
            assert sol.joint_paths[2] == solver and set(sol.joint_paths) == {"fast", solver}
        finally:
            c.stop()


def test_plan_cpu_time_counts_the_planning_thread_s_work_not_its_waits(cell, monkeypatch):
    """``plan_cpu_ms`` is the thread's CPU time within ``plan_ms``: a plan that waits 50 ms (as a
    thread preempted by another process does) shows in plan_ms only."""
    import time

    fr3 = cell.robot("fr3")
    real_plan = fr3.planner.plan

    def waiting_plan(*args, **kwargs):
        time.sleep(0.05)
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(fr3.planner, "plan", waiting_plan)
    r = fr3.move_joint([((fr3.config.home + 0.01).tolist(), 0.5)], "reject")
    assert r.plan_ms >= 50.0
    assert 0.0 < r.plan_cpu_ms < 25.0


def test_a_failure_in_the_stream_timing_releases_the_reserved_tick(cell, monkeypatch):
    """The stream timing runs after the switch tick is reserved: its failure must release it, or
    the next request (and in lockstep the clock) would wait on a reservation nobody offers."""
    from wosplan.errors import SolverError

    fr3 = cell.robot("fr3")
    target = [((fr3.config.home + 0.01).tolist(), 0.5)]

    def broken(*args, **kwargs):
        raise RuntimeError("broken timing")

    with monkeypatch.context() as m:
        m.setattr(fr3.stream, "durations", broken)
        with pytest.raises(SolverError, match="broken timing"):
            fr3.move_joint(target, "reject")
    cell.runtime.runner.advance(0.05, timeout=10)  # the clock is not held
    assert fr3.move_joint(target, "reject").motion_id


@pytest.mark.parametrize(
    ("durations", "culprit", "words"),
    [
        ([0.1, 0.2, True], 2, "finite number > 0"),
        ([0.1, float("nan"), 0.2], 1, "finite number > 0"),
        ([0.1, 0.2, float("inf")], 2, "finite number > 0"),
        ([0.1, -0.1, 0.2], 1, "finite number > 0"),
        ([0.0, 0.1, 0.2], 0, "finite number > 0"),
        ([0.1, "0.2", 0.2], 1, "finite number > 0"),
        ([0.1, 0.2, 1e9], 2, "above the cap"),
    ],
)
def test_bad_durations_name_the_first_culprit_and_change_nothing(cell, durations, culprit, words):
    fr3 = cell.robot("fr3")
    before = fr3.latest_motion()
    q = fr3.config.home
    wps = [(list(q + 0.01 * (i + 1)), d) for i, d in enumerate(durations)]
    with pytest.raises(ValidationError) as ei:
        fr3.move_joint(wps, "reject")
    assert ei.value.details["field"] == f"waypoints[{culprit}].duration" and words in str(ei.value)
    assert fr3.latest_motion() == before


def test_durations_as_ints_or_numpy_floats_are_accepted(cell):
    fr3 = cell.robot("fr3")
    q = fr3.config.home
    r = fr3.move_joint([(list(q + 0.01), 1), (list(q + 0.02), np.float64(0.5))], "stretch")
    assert r.solution.durations.sum() >= 1.5 - 1e-9


@pytest.mark.parametrize(
    ("offsets", "culprit", "words"),
    [
        ([0.5, 0.5, 0.9], 1, "increase strictly"),
        ([0.5, 0.4, 0.9], 1, "increase strictly"),
        ([0.5, float("nan"), 0.9], 1, "finite robot-clock time"),
        ([0.5, 0.7, False], 2, "finite robot-clock time"),
    ],
)
def test_bad_times_name_the_first_culprit_and_change_nothing(cell, offsets, culprit, words):
    fr3 = cell.robot("fr3")
    before = fr3.latest_motion()
    now = cell.now()
    q = fr3.config.home
    times = [t if isinstance(t, bool) else now + t for t in offsets]
    wps = [(list(q + 0.01 * (i + 1)), 0.1) for i in range(len(times))]
    with pytest.raises(ValidationError) as ei:
        fr3.move_joint(wps, "reject", times=times)
    assert ei.value.details["field"] == f"waypoints[{culprit}].time" and words in str(ei.value)
    assert fr3.latest_motion() == before


def test_finished_motion_records_beyond_the_cap_are_forgotten_oldest_first():
    """``ServiceLimits.motions_kept``: past the cap, each new motion forgets the oldest finished
    record; the active motion is never forgotten, and the newest records stay queryable."""
    from wosplan.service.robot import ServiceLimits

    c = CellService(load_cell(), clock_mode="lockstep", limits=ServiceLimits(motions_kept=4))
    try:
        c.start(paused=True)
        fr3 = c.robot("fr3")
        home = np.asarray(fr3.config.home)
        ids = []
        for k in range(7):  # each preempts the one before (the clock is paused: none finishes)
            q = (home + 0.01 * (k + 1)).tolist()
            ids.append(fr3.move_joint([(q, 0.5)], "stretch").motion_id)
        assert [fr3.motion(m) is None for m in ids] == [True] * 3 + [False] * 4
        assert fr3.motion(ids[-1]).status == "active"
        assert all(fr3.motion(m).status == "preempted" for m in ids[3:-1])
        with fr3._motions_lock:
            fr3._motions[ids[3]].status = "active"  # (a record not finished yet is kept)
        ids.append(fr3.move_joint([(home.tolist(), 0.5)], "stretch").motion_id)
        assert fr3.motion(ids[3]) is not None and fr3.motion(ids[4]) is None
    finally:
        c.stop()


def test_a_plan_offered_again_after_a_late_offer_keeps_its_motion_id(cell, monkeypatch):
    """A late offer is retried with more lead; the retry is the same move, so ids count moves and
    the first move after a late offer is not a number that never existed."""
    fr3 = cell.robot("fr3")
    q = fr3.dispatcher.reference()[0]
    first = fr3.move_joint([(q + 0.01, 0.3)]).motion_id
    real_offer = fr3.box.offer
    calls = []

    def late_once(res, traj, motion_id):
        calls.append(motion_id)
        if len(calls) == 1:
            fr3.box.release(res)  # as the box does when the reserved tick has passed
            return False
        return real_offer(res, traj, motion_id)

    monkeypatch.setattr(fr3.box, "offer", late_once)
    late = fr3.late_offers
    second = fr3.move_joint([(q, 0.3)]).motion_id
    assert fr3.late_offers == late + 1 and calls == [second, second]
    assert int(second.rsplit("-", 1)[1]) == int(first.rsplit("-", 1)[1]) + 1
    assert fr3.motion(second) is not None
