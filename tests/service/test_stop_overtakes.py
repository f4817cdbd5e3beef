"""A stop overtakes the moves posted before it (RobotService.announce_stop): a queued one answers
``cancelled`` at its turn without planning, the one planning ends its plan early (in the child or
in the daemon), and the stop then runs: it no longer waits for a long plan."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from support.processes import gone

from wosplan.config import load_cell
from wosplan.errors import RequestCancelledError, ValidationError
from wosplan.planning import Planner
from wosplan.service import CellService
from wosplan.service.robot import ServiceLimits


def _long_move(q: np.ndarray, n: int = 3000) -> list[tuple[np.ndarray, float]]:
    """Joint waypoints 0.01 s apart a third of a radian wide: seconds of a stretch search."""
    out = []
    for k in range(1, n + 1):
        w = q.copy()
        w[0] += 1.0 * np.sin(k / 15.0)
        out.append((w, 0.01))
    return out


def _wait(cond, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.005)


@pytest.fixture
def cell_of():
    cells = []

    def make(**limits) -> CellService:
        cell = CellService(load_cell(), clock_mode="lockstep", limits=ServiceLimits(**limits))
        cell.start(paused=True)
        cells.append(cell)
        return cell

    yield make
    for cell in cells:
        cell.stop()


@pytest.mark.parametrize("offload", [True, False], ids=["in the child", "in the daemon"])
def test_a_stop_cancels_the_plan_in_progress_and_the_moves_queued_behind_it(cell_of, offload) -> None:
    cell = cell_of(offload_waypoints=500 if offload else None)
    fr3 = cell.robot("fr3")
    q = fr3.dispatcher.reference()[0].copy()
    if offload:  # (the child is up: its start is not what is measured)
        fr3.offload.plan(fr3.dispatcher.reference()[:3], q[None, :] + 0.01, np.array([0.5]))
    child = fr3.offload.pid
    ex = fr3.executor
    epoch = fr3.stop_epoch
    big = ex.submit(fr3.move_joint, _long_move(q), "stretch", epoch=epoch)
    small = ex.submit(fr3.move_joint, [(q + 0.05, 0.5)], "stretch", epoch=epoch)
    _wait(lambda: fr3.offload._busy if offload else fr3._request_epoch is not None)
    time.sleep(0.2)  # well into the plan
    t0 = time.monotonic()
    fr3.announce_stop()
    stop = ex.submit(fr3.stop)
    result = stop.result(timeout=30)
    waited = time.monotonic() - t0
    with pytest.raises(RequestCancelledError) as big_err:
        big.result(timeout=1)
    with pytest.raises(RequestCancelledError) as small_err:
        small.result(timeout=1)
    assert big_err.value.details == {"robot_id": "fr3", "stage": "planning"}
    assert small_err.value.details == {"robot_id": "fr3", "stage": "queued"}
    assert big_err.value.code == "cancelled" and fr3.errors["cancelled"] == 2
    # the plan was seconds long; the stop did not wait for it (a loose bound: any machine's)
    assert waited < 1.5, waited
    if offload:
        assert fr3.offload.pid is None and child is not None  # the child was stopped
        t0 = time.monotonic()
        fr3.idle()  # (what the daemon runs between requests) starts the next child at once
        new = fr3.offload.pid
        assert new not in (None, child) and time.monotonic() - t0 < 0.3
        fr3.idle()
        assert fr3.offload.pid == new  # once: a second idle step starts none
    # nothing moved: the robot is where it was, and the stop is the only new motion
    cell.runtime.runner.advance(0.5, timeout=30)
    assert np.allclose(fr3.dispatcher.reference()[0], q, atol=1e-12)
    assert fr3.motion(result.motion_id).status == "succeeded"
    # a move posted after the stop runs as usual (a new child where the old one was stopped)
    after = fr3.move_joint([(q + 0.05, 0.5)], "stretch", epoch=fr3.stop_epoch)
    cell.runtime.runner.advance(1.0, timeout=30)
    assert fr3.motion(after.motion_id).status == "succeeded"
    assert np.allclose(fr3.dispatcher.reference()[0], q + 0.05, atol=1e-9)


def test_a_move_without_an_epoch_is_cancelled_only_by_a_stop_while_it_runs(cell_of) -> None:
    """The embedded API's call (no epoch) belongs to the stops announced when it starts."""
    fr3 = cell_of().robot("fr3")
    q = fr3.dispatcher.reference()[0].copy()
    fr3.announce_stop()
    res = fr3.move_joint([(q + 0.02, 0.3)], "stretch")  # a stop announced earlier: not cancelled
    assert fr3.motion(res.motion_id).status == "active"
    with pytest.raises(RequestCancelledError, match="a stop arrived after this request"):
        fr3.move_joint([(q + 0.02, 0.3)], "stretch", epoch=fr3.stop_epoch - 1)
    # its own errors come first: a stop does not hide what was wrong with the request
    with pytest.raises(ValidationError, match="waypoints is empty"):
        fr3.move_joint([], "stretch", epoch=fr3.stop_epoch - 1)


def test_an_interrupted_planner_starts_no_qp_work() -> None:
    """The planner's interrupt ends its searches' QP work as a spent budget does (fast-path trials,
    a product each, still run: the service decides what an interrupted plan is worth)."""
    cfg = load_cell().robot("fr3")
    planner = Planner(cfg.limits, degree=cfg.degree, control_hz=cfg.control_hz)
    q = np.asarray(cfg.home, dtype=float)
    W = np.tile(q, (40, 1))
    W[:, 0] += np.sin(np.arange(1, 41) / 3.0)
    init = np.zeros((3, cfg.dof))
    init[0] = q
    D = np.full(40, 0.02)  # far too fast: the searches need QPs
    asked = threading.Event()

    def interrupt() -> bool:
        asked.set()
        return True

    for policy in ("stretch", "reject"):
        planner.interrupt = None
        free = planner.solve(init, W, D, policy=policy)
        assert free.work > 0 and free.budget_out is None
        planner.interrupt = interrupt
        cut = planner.solve(init, W, D, policy=policy)
        assert asked.is_set() and cut.work == 0 and cut.budget_out == "interrupted"
        assert cut.searches < free.searches and cut.found == free.found
        if not cut.found:
            assert "planning stopped early: it was interrupted" in cut.error.message


def test_a_stop_ends_the_ik_of_a_large_cartesian_request(cell_of) -> None:
    fr3 = cell_of().robot("fr3")
    p0 = fr3.state()["pose"]
    poses = [[p0[0] + 0.1 * np.sin(k / 50), p0[1] + 0.1 * np.sin(k / 80), *p0[2:]] for k in range(4000)]
    calls = []

    def solve(R, p, seed, index):  # the IK of one pose, counted: the stop comes at the 200th
        calls.append(index)
        if len(calls) == 200:
            fr3.announce_stop()
        return real(R, p, seed, index)

    real, fr3.ik._solve_new = fr3.ik._solve_new, solve
    with pytest.raises(RequestCancelledError) as err:
        fr3.move_cartesian([(p, 0.01) for p in poses], "stretch", epoch=fr3.stop_epoch)
    assert err.value.details == {"robot_id": "fr3", "stage": "planning"}
    assert len(calls) == 256  # ended at the first check after the stop, not after 4 000 poses


def _lines(fr3, n: int) -> list[tuple[list[float], float]]:
    """n straight lines 0.4 m long, back and forth along y through the TCP, 2 s each."""
    p0 = fr3.state()["pose"]
    return [([p0[0], p0[1] + (0.2 if k % 2 == 0 else -0.2), *p0[2:]], 2.0) for k in range(n)]


def test_a_stop_ends_the_ik_march_of_a_linear_request(cell_of) -> None:
    """At a 10 µm bound the march of 140 lines runs into the pose cap after some 10 000 IK solves,
    about a second; a stop ends it at the next of its checks, one per 128 solves."""
    fr3 = cell_of().robot("fr3")
    calls = []

    def solve(R, p, seed, index):  # one pose's IK, counted: the stop comes at the 300th
        calls.append(index)
        if len(calls) == 300:
            fr3.announce_stop()
        return real(R, p, seed, index=index)

    real, fr3.ik.solve = fr3.ik.solve, solve
    path = {"mode": "linear", "max_deviation": 1e-5}
    with pytest.raises(RequestCancelledError) as err:  # (not the cap's ValidationError at its end)
        fr3.move_cartesian(_lines(fr3, 140), "stretch", path=path, epoch=fr3.stop_epoch)
    assert err.value.details == {"robot_id": "fr3", "stage": "planning"}
    assert len(calls) == 383  # the first check after the stop (before the 384th solve)
    fr3.ik.solve = real
    assert fr3.motion(fr3.stop().motion_id).status == "active"


def test_a_linear_request_of_many_poses_is_planned_in_the_child_and_a_stop_ends_it(cell_of) -> None:
    """At a 50 µm bound, 60 lines need some 3 800 poses: each round (thousands of rows, one OSQP
    solve over a second) goes to the planning child, which a stop ends at once."""
    fr3 = cell_of().robot("fr3")
    ex = fr3.executor
    path = {"mode": "linear", "max_deviation": 5e-5}
    move = ex.submit(fr3.move_cartesian, _lines(fr3, 60), "stretch", path=path, epoch=fr3.stop_epoch)
    _wait(lambda: fr3.offload._busy, timeout=30)  # a round was sent to the child
    child = fr3.offload.pid
    t0 = time.monotonic()
    fr3.announce_stop()
    ex.submit(fr3.stop).result(timeout=30)
    waited = time.monotonic() - t0
    with pytest.raises(RequestCancelledError) as err:
        move.result(timeout=1)
    assert err.value.details == {"robot_id": "fr3", "stage": "planning"}
    assert waited < 1.5 and fr3.offload.pid is None and gone(child), waited


def test_a_linear_request_planned_in_the_child_answers_as_in_the_daemon(cell_of) -> None:
    answers = []
    for cap in (None, 50):
        fr3 = cell_of(offload_waypoints=cap).robot("fr3")
        p0 = fr3.state()["pose"]
        wps = [([p0[0], p0[1] + 0.15, p0[2] - 0.1, *p0[3:]], 1.5), ([p0[0] + 0.1, *p0[1:]], 1.5)]
        res = fr3.move_cartesian(wps, "stretch", path={"mode": "linear", "max_deviation": 1e-4})
        assert fr3.offload.plans == (0 if cap is None else 1) and res.plan_cpu_ms > 0
        answers.append(res)
    here, child = answers
    assert here.extra["path"] == child.extra["path"] and here.extra["path"]["inserted_waypoints"] >= 50
    assert here.joint_waypoints == child.joint_waypoints
    assert np.array_equal(here.solution.durations, child.solution.durations)
    t = np.linspace(here.start_time, here.start_time + here.duration, 300)
    assert np.array_equal(here.solution.trajectory.sample(t), child.solution.trajectory.sample(t))
