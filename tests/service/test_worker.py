"""WorkerThread: a robot's planning thread runs posted calls in order, hands each outcome to its
``done`` callback, skips cancelled calls and never leaves a waiter hanging at shutdown."""

import os
import threading
from concurrent.futures import CancelledError, Future

import pytest

from wosplan.dispatch import priority
from wosplan.dispatch.priority import realtime_allowed, request_priorities, timing_priority
from wosplan.service.worker import WorkerThread


def _queue_idle():
    """A daemon's ``_queue_idle`` (it reads nothing of the cell)."""
    from wosplan.server.daemon import Daemon

    return Daemon(None, token=None, max_body_bytes=1 << 20, max_rate_hz=100.0)._queue_idle  # type: ignore[arg-type]


def _gate(worker: WorkerThread) -> threading.Event:
    """Block the worker until the returned event is set (so that later posts queue up)."""
    release, started = threading.Event(), threading.Event()

    def hold() -> None:
        started.set()
        release.wait(10)

    worker.post(hold)
    assert started.wait(10)
    return release


def test_calls_run_in_order_on_one_named_thread_and_report_to_done():
    w = WorkerThread("wosplan-plan-test")
    seen: list[tuple[int, str]] = []
    outcomes: list[tuple[object, BaseException | None]] = []
    finished = threading.Event()
    for i in range(20):
        w.post(lambda i=i: seen.append((i, threading.current_thread().name)) or i * i,
               lambda r, e: outcomes.append((r, e)))  # fmt: skip
    w.post(finished.set)
    assert finished.wait(10)
    assert [i for i, _ in seen] == list(range(20))
    assert {name for _, name in seen} == {"wosplan-plan-test"}
    assert outcomes == [(i * i, None) for i in range(20)]
    w.shutdown()


def test_an_exception_goes_to_done_and_the_thread_goes_on():
    w = WorkerThread("w")
    got: list[tuple[object, BaseException | None]] = []
    w.post(lambda: 1 / 0, lambda r, e: got.append((r, e)))
    assert w.submit(lambda: "still running").result(10) == "still running"
    assert got[0][0] is None and isinstance(got[0][1], ZeroDivisionError)
    fut = w.submit(lambda: [][1])
    with pytest.raises(IndexError):
        fut.result(10)
    w.shutdown()


def test_a_failing_done_callback_does_not_stop_the_thread():
    w = WorkerThread("w")

    def bad_done(_r: object, _e: BaseException | None) -> None:
        raise RuntimeError("callback bug")

    w.post(lambda: 1, bad_done)
    assert w.submit(lambda: 2).result(10) == 2
    w.shutdown()


def test_a_call_whose_token_is_cancelled_before_its_turn_is_skipped():
    w = WorkerThread("w")
    release = _gate(w)
    ran: list[str] = []
    done: list[object] = []
    token: Future[None] = Future()
    w.post(lambda: ran.append("cancelled one"), lambda r, e: done.append(r), token)
    w.post(lambda: ran.append("next"))
    assert token.cancel()
    release.set()
    assert w.submit(lambda: None).result(10) is None
    assert ran == ["next"] and done == []
    w.shutdown()


def test_a_cancelled_submit_future_does_not_run():
    w = WorkerThread("w")
    release = _gate(w)
    ran: list[int] = []
    fut = w.submit(ran.append, 1)
    assert fut.cancel()
    release.set()
    w.submit(lambda: None).result(10)
    assert ran == []
    w.shutdown()


def test_shutdown_with_cancel_tells_every_waiter_and_joins():
    w = WorkerThread("w")
    release = _gate(w)
    told: list[BaseException | None] = []
    w.post(lambda: "never", lambda r, e: told.append(e))
    fut = w.submit(lambda: "never either")
    stopper = threading.Thread(target=w.shutdown, kwargs={"wait": True, "cancel_futures": True})
    stopper.start()
    # the queued calls are dropped while the running one still holds the thread
    for _ in range(1000):
        if told:
            break
        threading.Event().wait(0.005)
    release.set()
    stopper.join(10)
    assert not stopper.is_alive()
    assert len(told) == 1 and isinstance(told[0], CancelledError)
    assert fut.cancelled()
    with pytest.raises(RuntimeError, match="shut down"):
        w.post(lambda: None)
    w.shutdown(cancel_futures=True)  # idempotent


def test_a_worker_never_used_shuts_down_without_a_thread():
    w = WorkerThread("w")
    w.shutdown()
    with pytest.raises(RuntimeError, match="shut down"):
        w.submit(lambda: None)


def test_idle_work_is_queued_again_behind_requests_until_it_is_done():
    """The daemon's idle-time chain (``_queue_idle``): while ``RobotService.idle()`` says it built
    one and may build more, it is queued again, behind whatever was posted meanwhile, so a request
    waits for one build at most and the rest is built in the same gap."""
    queue_idle = _queue_idle()
    w = WorkerThread("w")
    events: list[str] = []
    request_posted = threading.Event()

    class Svc:
        id = "fake"
        left = 3

        def idle(self) -> bool:
            events.append("build")
            if len(events) == 1:  # a request arrives while the first build runs
                w.post(lambda: events.append("request"))
                request_posted.set()
            self.left -= 1
            return self.left > 0

    queue_idle(w, Svc())
    assert request_posted.wait(10)
    for _ in range(1000):
        if events.count("build") == 3:
            break
        threading.Event().wait(0.005)
    w.submit(lambda: None).result(10)
    assert events == ["build", "request", "build", "build"]
    w.shutdown()


def test_one_idle_step_is_queued_at_a_time():
    """Every move's answer queues an idle step; while one is queued, another is not (it reads the
    newest timing when it runs), so requests never wait behind a pile of them."""
    queue_idle = _queue_idle()
    w = WorkerThread("w")
    release = _gate(w)
    calls: list[str] = []

    class Svc:
        def __init__(self, rid: str) -> None:
            self.id = rid

        def idle(self) -> bool:
            calls.append(self.id)
            return False

    svc, other = Svc("fake"), Svc("other")
    for _ in range(5):
        queue_idle(w, svc)
    queue_idle(w, other)  # another robot's step is its own
    release.set()
    w.submit(lambda: None).result(10)
    assert calls == ["fake", "other"]
    queue_idle(w, svc)  # the step ran: the next answer queues a new one
    w.submit(lambda: None).result(10)
    assert calls == ["fake", "other", "fake"]
    w.shutdown()
    queue_idle(w, svc)  # a thread that shut down takes none, and the robot is not left marked
    assert calls == ["fake", "other", "fake"] and queue_idle.__self__._idle_queued == set()


def test_idle_looks_at_each_neighbour_once_per_timing_even_if_builds_are_evicted():
    """A structure cache that evicts what idle time built (warm() always builds) must not keep
    the planning thread building forever: a timing's neighbours are each built once."""
    from types import SimpleNamespace

    import numpy as np

    from wosplan.service.robot import RobotService
    from wosplan.service.stream import neighbours

    built: list[bytes] = []
    hz = 100.0
    D = np.array([4, 4, 4, 4, 8]) / hz
    svc = SimpleNamespace(
        _warm_seed=(D, 4 / hz), _warm_done=set(), _warm_next=(b"", 0), config=SimpleNamespace(control_hz=hz),
        planner=SimpleNamespace(warm=lambda d: built.append(d.tobytes()) or True),
        offload=SimpleNamespace(prestart=lambda: False),
    )  # fmt: skip
    steps = 0
    while RobotService.idle(svc):  # type: ignore[arg-type]
        steps += 1
        assert steps < 50
    assert built == [d.tobytes() for d in neighbours(D, 4 / hz, hz)]
    svc._warm_seed = (D, 4 / hz)  # the same timing again: nothing left to build
    assert RobotService.idle(svc) is False  # type: ignore[arg-type]
    assert len(built) == steps


def _scheduling() -> tuple[int, int]:
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling")
def test_a_worker_with_a_priority_runs_fifo_and_what_it_starts_runs_normally() -> None:
    w = WorkerThread("prio-test", rt_priority=3)
    try:
        policy, prio = w.submit(_scheduling).result(timeout=5)

        def child() -> tuple[int, int]:
            out: list[tuple[int, int]] = []
            t = threading.Thread(target=lambda: out.append(_scheduling()))
            t.start()
            t.join()
            return out[0]

        child_policy, child_prio = w.submit(child).result(timeout=5)
    finally:
        w.shutdown()
    if realtime_allowed(3):
        assert (policy & ~os.SCHED_RESET_ON_FORK, prio) == (os.SCHED_FIFO, 3)
        assert policy & os.SCHED_RESET_ON_FORK
        assert (child_policy, child_prio) == (os.SCHED_OTHER, 0)
    else:  # refused by the OS (no CAP_SYS_NICE): normal, as every thread
        assert (policy, prio) == (os.SCHED_OTHER, 0)
    assert _scheduling() == (os.SCHED_OTHER, 0)  # the caller's own thread is untouched


def test_the_event_loop_runs_two_and_planning_three_below_the_dispatchers(monkeypatch) -> None:
    monkeypatch.setattr(priority, "realtime_allowed", lambda p: True)
    got = [request_priorities(p) for p in (None, 1, 2, 3, 4, 50)]
    assert got == [(None, None), (None, None), (None, None), (1, None), (2, 1), (48, 47)]
    # an OS that refuses the dispatchers' own priority: nothing of the request path above them
    monkeypatch.setattr(priority, "realtime_allowed", lambda p: False)
    assert request_priorities(50) == (None, None)
    assert WorkerThread("normal").rt_priority is None


def test_a_family_timing_thread_runs_one_below_the_dispatchers_and_never_normal() -> None:
    assert [timing_priority(p) for p in (None, 1, 2, 50)] == [None, 1, 1, 49]


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling")
def test_the_probe_changes_no_thread() -> None:
    before = _scheduling()
    realtime_allowed(5)
    assert _scheduling() == before
    assert realtime_allowed(0) is False and realtime_allowed(100) is False
