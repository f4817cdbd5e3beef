"""Large requests planned in a child process (wosplan.service.offload): the same answers and typed
errors as in-process planning, a child that dies replaced at the next request, none left behind."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
from support.processes import gone

from wosplan.config import load_cell
from wosplan.errors import InfeasibleError, SolverError
from wosplan.planning import Planner
from wosplan.planning.budget import Budget
from wosplan.service import CellService
from wosplan.service.offload import PlanWorker
from wosplan.service.robot import ServiceLimits


@pytest.fixture(scope="module")
def fr3_config():
    return load_cell().robot("fr3")


def _request(cfg, n: int, d: float = 0.05, amp: float = 0.3):
    q = np.asarray(cfg.home, dtype=float)
    W = np.tile(q, (n, 1))
    W[:, 0] += amp * np.sin(np.arange(1, n + 1) / 15.0)
    init = np.zeros((3, cfg.dof))
    init[0] = q
    return init, W, np.full(n, d)


def test_the_child_answers_as_the_planner_in_process_and_raises_its_errors(fr3_config) -> None:
    options = {"degree": fr3_config.degree, "control_hz": fr3_config.control_hz}
    here = Planner(fr3_config.limits, **options)
    worker = PlanWorker(fr3_config.limits, options, "robot fr3")
    try:
        init, W, D = _request(fr3_config, 120, amp=0.1)
        for policy in ("stretch", "reject"):
            a = here.plan(init, W, D, start_time=1.0, policy=policy)
            b = worker.plan(init, W, D, start_time=1.0, policy=policy)
            assert b.found and b.applied == a.applied and np.array_equal(b.durations, a.durations)
            t = np.linspace(1.0, 1.0 + float(a.durations.sum()), 400)
            assert np.array_equal(b.trajectory.sample(t), a.trajectory.sample(t))
        fast = _request(fr3_config, 120, d=0.01, amp=1.0)
        with pytest.raises(InfeasibleError) as here_err:
            here.plan(*fast, policy="reject")
        with pytest.raises(InfeasibleError) as child_err:
            worker.plan(*fast, policy="reject")
        assert child_err.value.details == here_err.value.details
        assert child_err.value.min_scale == here_err.value.min_scale is not None
        assert worker.plans == 3
    finally:
        worker.close()


def test_a_budget_goes_to_the_child_and_comes_back_charged(fr3_config) -> None:
    """What a caller's budget allows holds in the child, and what the child spent is charged to it
    (linear mode's rounds share one budget, some of them planned in the child)."""
    options = {"degree": fr3_config.degree, "control_hz": fr3_config.control_hz}
    here = Planner(fr3_config.limits, **options)
    worker = PlanWorker(fr3_config.limits, options, "robot fr3")
    fast = _request(fr3_config, 30, d=0.01, amp=1.0)  # a stretch search: millions of row-iterations
    try:
        # (200 000: the refinement's share cuts the search; 2 000: less than its first QP attempt)
        for limit, spent in ((10**9, 0), (10**9, 1234), (200_000, 0), (2_000, 0)):
            ours, theirs = Budget(limit, None, time.perf_counter()), Budget(limit, None, time.perf_counter())
            ours.spent = theirs.spent = spent
            a = here.solve(*fast, policy="stretch", budget=ours)
            if a.found:
                b = worker.plan(*fast, policy="stretch", budget=theirs)
                assert np.array_equal(b.durations, a.durations)
            else:
                with pytest.raises(InfeasibleError) as err:
                    worker.plan(*fast, policy="stretch", budget=theirs)
                assert err.value.details["budget"] == a.error.details["budget"]
            assert theirs.spent == ours.spent > spent and theirs.reason == ours.reason
        assert ours.reason == "effort"  # (the last one ran out)
        late = Budget(10**9, 0.0, time.perf_counter())  # its deadline passed before it was sent
        with pytest.raises(InfeasibleError):
            worker.plan(*fast, policy="stretch", budget=late)
        assert late.reason == "deadline"
    finally:
        worker.close()


def test_a_child_that_died_is_replaced_and_close_leaves_none(fr3_config) -> None:
    worker = PlanWorker(fr3_config.limits, {"degree": fr3_config.degree}, "robot fr3")
    init, W, D = _request(fr3_config, 30)
    worker.plan(init, W, D, policy="stretch")
    first = worker.pid
    os.kill(first, signal.SIGKILL)
    worker._proc.wait(10)  # (reaped, as it would be by the time a next request came)
    assert worker.plan(init, W, D, policy="stretch").found  # a new child
    second = worker.pid
    assert second not in (None, first)
    worker.close()
    assert worker.pid is None and gone(second)
    with pytest.raises(SolverError, match="closed"):  # and no new child after close
        worker.plan(init, W, D, policy="stretch")
    assert worker.pid is None


def test_close_ends_a_plan_in_progress_at_once(fr3_config) -> None:
    worker = PlanWorker(fr3_config.limits, {"degree": fr3_config.degree}, "robot fr3")
    long = _request(fr3_config, 3000, d=0.01, amp=1.0)  # seconds of planning
    worker.plan(*_request(fr3_config, 10), policy="stretch")  # (the child is up)
    errors = []

    def plan() -> None:
        try:
            worker.plan(*long, policy="stretch")
        except SolverError as exc:
            errors.append(exc)

    th = threading.Thread(target=plan)
    th.start()
    time.sleep(0.3)
    t0 = time.monotonic()
    worker.close()
    th.join(10)
    assert not th.is_alive() and time.monotonic() - t0 < 5
    assert len(errors) == 1 and "was closed" in errors[0].message


def test_the_service_sends_only_large_requests_to_the_child_and_stops_it() -> None:
    cell = CellService(load_cell(), clock_mode="lockstep", limits=ServiceLimits(offload_waypoints=50))
    cell.start(paused=True)
    fr3 = cell.robot("fr3")
    try:
        q = fr3.dispatcher.reference()[0]
        small = [(q + np.r_[0.01 * k, np.zeros(6)], 0.05) for k in range(1, 11)]
        fr3.move_joint(small, "stretch")
        assert fr3.offload.plans == 0 and fr3.offload.pid is None
        large = [(q + np.r_[0.1 + 0.02 * np.sin(k / 9), np.zeros(6)], 0.05) for k in range(60)]
        res = fr3.move_joint(large, "stretch")
        assert fr3.offload.plans == 1 and fr3.motion(res.motion_id).status == "active"
        pid = fr3.offload.pid
        cell.runtime.runner.advance(res.duration + 0.5, timeout=30)
        assert fr3.motion(res.motion_id).status == "succeeded"
        assert np.allclose(fr3.dispatcher.reference()[0], large[-1][0], atol=1e-9)
    finally:
        cell.stop()
    assert fr3.offload.pid is None and gone(pid)


def test_a_plan_that_takes_too_long_is_ended_and_its_child_stopped(fr3_config) -> None:
    worker = PlanWorker(fr3_config.limits, {"degree": fr3_config.degree}, "robot fr3")
    try:
        worker.plan(*_request(fr3_config, 10), policy="stretch")
        pid = worker.pid
        worker.timeout = 0.3
        t0 = time.monotonic()
        with pytest.raises(SolverError, match=r"no answer within 0\.3 s") as err:
            worker.plan(*_request(fr3_config, 3000, d=0.01, amp=1.0), policy="stretch")
        assert time.monotonic() - t0 < 5 and err.value.details["timeout"] == 0.3
        assert worker.pid is None and gone(pid)
        worker.timeout = 60.0
        assert worker.plan(*_request(fr3_config, 10), policy="stretch").found  # a new child
        assert worker.last_cpu_s > 0
    finally:
        worker.close()


def test_a_child_that_crashes_leaves_its_last_output_in_the_error(fr3_config, caplog) -> None:
    # the child's Planner refuses its options: it exits with a traceback
    worker = PlanWorker(fr3_config.limits, {"qp_solver": "nope"}, "robot fr3")
    try:
        with pytest.raises(SolverError, match=r"ended while planning \(exit code 1\)") as err:
            worker.plan(*_request(fr3_config, 10), policy="stretch")
        assert err.value.details == {"exit_code": 1}  # (no traceback for the client)
        assert "ValidationError: qp_solver must be" in err.value.message  # its last line
        logged = [r.getMessage() for r in caplog.records]
        assert any("its last output" in m and "Traceback" in m and "qp_solver" in m for m in logged)
    finally:
        worker.close()
