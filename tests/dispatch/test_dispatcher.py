"""Dispatcher ticks with a fake driver: trace = trajectory, preemption continuity, events, faults."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from support.fake_driver import FakeDriver
from support.trajectories import min_jerk, quintic_from_state

from wosplan.dispatch.box import TrajectoryBox
from wosplan.dispatch.clock import LockstepClock, RealtimeClock
from wosplan.dispatch.dispatcher import Dispatcher
from wosplan.errors import RobotFaultError

DOF = 3
Q0 = np.array([0.1, -0.2, 0.3])
HZ = 100.0


def make(clock=None, driver=None, hz=HZ):
    clock = clock or LockstepClock(0.001)
    driver = driver or FakeDriver(DOF, Q0)
    box = TrajectoryBox(DOF, Q0)
    log: list = []
    d = Dispatcher("r", driver, hz, clock, box, on_event=lambda *e: log.append(e))
    return d, box, clock, log


def run(d: Dispatcher, clock: LockstepClock, seconds: float) -> None:
    """Tick by hand the way the lockstep runner does."""
    n = d.box.steps_per_tick
    for _ in range(round(seconds * d.control_hz)):
        d.tick(clock.now())
        clock.advance(n)


def start_motion_and_run(d: Dispatcher, clock: LockstepClock, seconds: float) -> None:
    """Start a 1 s motion "m" of +0.5 rad per joint at the next tick, then run ``seconds``."""
    r = d.box.reserve()
    assert d.box.offer(r, min_jerk(r.time, [Q0, Q0 + 0.5], [1.0]), "m")
    run(d, clock, seconds)


def test_trace_equals_the_trajectory_at_the_tick_times():
    d, box, clock, log = make()
    run(d, clock, 0.05)
    r = box.reserve()
    traj = min_jerk(r.time, [Q0, Q0 + np.array([0.4, -0.3, 0.2]), Q0], [0.4, 0.3])
    assert box.offer(r, traj, "m")
    run(d, clock, 1.0)
    tr = d.trace.arrays()
    t = tr["t"]
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-12)
    expect = traj.sample(t)
    np.testing.assert_allclose(tr["q_ref"], expect[:, 0], atol=1e-12)
    np.testing.assert_allclose(tr["qd_ref"], expect[:, 1], atol=1e-12)
    np.testing.assert_allclose(tr["qdd_ref"], expect[:, 2], atol=1e-12)
    np.testing.assert_allclose(tr["q"][1:], tr["q_ref"][:-1])  # the fake arm lags one tick
    kinds = [(k, m) for k, m, *_ in log]
    assert kinds == [("started", "m"), ("succeeded", "m")]
    started = log[0]
    assert started[2] == pytest.approx(r.time)
    assert log[1][2] == pytest.approx(traj.end_time) and log[1][3]["max_tracking_error"] > 0
    assert d.active_motion_id is None
    np.testing.assert_allclose(d.reference()[0], Q0, atol=1e-12)


@pytest.mark.parametrize("preempt_after_ticks", [7, 23, 41])
def test_preemption_at_a_tick_keeps_q_qd_qdd_continuous(preempt_after_ticks):
    d, box, clock, log = make()
    r = box.reserve()
    a = min_jerk(r.time, [Q0, Q0 + np.array([0.8, -0.5, 0.6])], [0.6])
    assert box.offer(r, a, "a")
    run(d, clock, preempt_after_ticks / HZ)
    r2 = box.reserve()
    b = quintic_from_state(r2.time, r2.state, Q0 - 0.2, 0.5)
    assert box.offer(r2, b, "b")
    run(d, clock, 1.2)
    tr = d.trace.arrays()
    times = np.linspace(0, 2, 20001)
    j_max = max(np.abs(a.sample(times)[:, 3]).max(), np.abs(b.sample(times)[:, 3]).max())
    a_max = max(np.abs(a.sample(times)[:, 2]).max(), np.abs(b.sample(times)[:, 2]).max())
    v_max = max(np.abs(a.sample(times)[:, 1]).max(), np.abs(b.sample(times)[:, 1]).max())
    assert np.abs(np.diff(tr["qdd_ref"], axis=0)).max() <= j_max / HZ * (1 + 1e-6)
    assert np.abs(np.diff(tr["qd_ref"], axis=0)).max() <= a_max / HZ * (1 + 1e-6)
    assert np.abs(np.diff(tr["q_ref"], axis=0)).max() <= v_max / HZ * (1 + 1e-6)
    kinds = [(k, m) for k, m, *_ in log]
    assert kinds == [("started", "a"), ("preempted", "a"), ("started", "b"), ("succeeded", "b")]
    assert log[1][2] == pytest.approx(r2.time)


def test_preemption_from_a_wrong_state_would_violate_the_bound():
    """Control: the continuity check can fail -- planning from rest instead of the tick's state."""
    d, box, clock, _ = make()
    r = box.reserve()
    a = min_jerk(r.time, [Q0, Q0 + np.array([0.8, -0.5, 0.6])], [0.6])
    box.offer(r, a, "a")
    run(d, clock, 0.2)
    r2 = box.reserve()
    wrong = r2.state.copy()
    wrong[1:] = 0.0
    b = quintic_from_state(r2.time, wrong, Q0 - 0.2, 0.5)
    box.offer(r2, b, "b")
    run(d, clock, 0.3)
    tr = d.trace.arrays()
    times = np.linspace(0, 2, 5001)
    a_max = max(np.abs(a.sample(times)[:, 2]).max(), np.abs(b.sample(times)[:, 2]).max())
    assert np.abs(np.diff(tr["qd_ref"], axis=0)).max() > a_max / HZ


def test_no_motion_holds_the_last_reference_at_rest():
    d, _box, clock, log = make()
    run(d, clock, 0.3)
    tr = d.trace.arrays()
    np.testing.assert_allclose(tr["q_ref"], np.tile(Q0, (30, 1)))
    assert np.all(tr["qd_ref"] == 0) and np.all(tr["qdd_ref"] == 0) and log == []


def test_driver_fault_aborts_the_motion_and_keeps_recording():
    d, box, clock, log = make()
    start_motion_and_run(d, clock, 0.3)
    d.driver.inject_fault("encoder lost")
    writes = d.driver.writes
    run(d, clock, 0.2)
    assert d.fault is not None and "encoder lost" in d.fault
    assert [(k, m) for k, m, *_ in log] == [("started", "m"), ("aborted", "m"), ("fault", None)]
    assert "encoder lost" in log[1][3]["reason"]
    assert d.driver.writes == writes  # stopped commanding
    assert d.trace.total == 50  # but still ticking and recording
    assert d.active_motion_id is None
    with pytest.raises(RobotFaultError):
        box.reserve()


def test_reset_after_fault_holds_the_measured_position():
    d, box, clock, _log = make()
    start_motion_and_run(d, clock, 0.3)
    d.driver.inject_fault("drill")
    run(d, clock, 0.05)
    q_meas, _, _ = d.measured()
    d.reset()
    assert d.fault is None and d.driver.resets == 1
    run(d, clock, 0.1)
    tr = d.trace.arrays(0.05)
    np.testing.assert_allclose(tr["q_ref"], np.tile(q_meas, (len(tr["t"]), 1)))
    assert np.all(tr["qd_ref"] == 0)
    r = box.reserve()  # accepts motions again
    assert box.offer(r, min_jerk(r.time, [q_meas, Q0], [0.5]), "n")


def test_reset_of_a_robot_that_is_not_faulted_leaves_its_motion_running():
    """Holding would stop the moving arm within one tick, far beyond its limits."""
    d, box, clock, log = make()
    start_motion_and_run(d, clock, 0.3)
    r = box.reserve()
    assert box.offer(r, min_jerk(r.time, [r.state[0], Q0], [1.0]), "later")  # pending: no tick yet
    assert d.reset() is False
    assert d.driver.resets == 0 and d.active_motion_id == "m"
    run(d, clock, 1.5)
    tr = d.trace.arrays()
    np.testing.assert_allclose(tr["q_ref"][-1], Q0, atol=1e-9)  # the pending motion ran too
    assert [(k, m) for k, m, *_ in log] == [("started", "m"), ("preempted", "m"), ("started", "later"),
                                            ("succeeded", "later")]  # fmt: skip


def test_reset_of_a_fault_the_loop_has_not_seen_ends_the_motions_aborted():
    d, box, clock, log = make()
    start_motion_and_run(d, clock, 0.3)
    r = box.reserve()
    assert box.offer(r, min_jerk(r.time, [r.state[0], Q0], [1.0]), "later")
    d.driver.inject_fault("drill")  # no tick since: the dispatcher has not seen it
    assert d.reset() is True
    assert d.driver.resets == 1 and d.active_motion_id is None
    assert [(k, m, i.get("reason")) for k, m, _, i in log[1:]] == [("aborted", "m", "reset"),
                                                                   ("aborted", "later", "reset")]  # fmt: skip
    run(d, clock, 0.1)
    assert np.all(d.trace.arrays(0.05)["qd_ref"] == 0)


def test_driver_bug_faults_only_its_robot():
    class Buggy(FakeDriver):
        def write(self, q_ref, qd_ref, qdd_ref):
            if self.writes >= 5:
                raise RuntimeError("bug")
            super().write(q_ref, qd_ref, qdd_ref)

    clock = LockstepClock(0.001)
    bad, _, _, _bad_log = make(clock, Buggy(DOF, Q0))
    good, gbox, _, good_log = make(clock)
    r = gbox.reserve()
    gbox.offer(r, min_jerk(r.time, [Q0, Q0 + 0.2], [0.3]), "g")
    for _ in range(50):
        bad.tick(clock.now())
        good.tick(clock.now())
        clock.advance(10)
    assert bad.fault is not None and "RuntimeError" in bad.fault
    assert good.fault is None and good.driver.writes == 50
    assert [k for k, *_ in good_log] == ["started", "succeeded"]


def test_callback_exceptions_are_counted_not_raised():
    d, box, clock, _ = make()

    def boom(*_):
        raise ValueError("callback bug")

    d.on_event = boom
    r = box.reserve()
    box.offer(r, min_jerk(r.time, [Q0, Q0 + 0.1], [0.1]), "m")
    run(d, clock, 0.3)
    assert d.callback_errors == 2 and d.ticks == 30


def test_realtime_thread_ticks_starts_and_stops_without_leaking():
    before = set(threading.enumerate())
    d, box, _clock, log = make(clock=RealtimeClock())
    d.start()
    assert any(t.name == "wosplan-dispatch-r" for t in threading.enumerate())
    r = box.reserve(lead=0.02)
    assert box.offer(r, min_jerk(r.time, [Q0, Q0 + 0.1], [0.1]), "m")
    time.sleep(0.3)
    assert d.stop(1.0)
    assert set(threading.enumerate()) == before
    assert d.ticks >= 10
    assert [k for k, *_ in log] == ["started", "succeeded"]
    tr = d.trace.arrays()
    lateness = tr["t"] - np.floor(tr["t"] * HZ + 1e-6) / HZ
    assert np.all(lateness >= 0) and np.all(lateness < 1 / HZ)  # evaluated at the actual tick time
    m = d.metrics()
    assert m["ticks"] == d.ticks and m["lateness"]["count"] == d.ticks


def test_realtime_spin_never_exceeds_its_ceiling():
    """The adaptive spin before each deadline stays within DISPATCH_SPIN_CEILING however late the
    sleeps wake (spinning longer on a loaded machine only takes the GIL from the other threads)."""
    from wosplan.dispatch.dispatcher import DISPATCH_SPIN_CEILING

    d, _, _, _ = make(clock=RealtimeClock())
    d.start()
    try:
        time.sleep(0.15)
        spin = d.spin
        assert spin.high <= DISPATCH_SPIN_CEILING
        for late in (0.0, 0.004, 0.05):  # however late a sleep woke up
            spin.observe(late)
            assert spin.margin <= DISPATCH_SPIN_CEILING
    finally:
        assert d.stop(1.0)


def test_catch_up_skips_to_the_latest_due_deadline():
    """The shared rule (dispatcher and machine-floor loop): under a period late runs the deadline;
    a period or more skips to the latest due one and counts the skipped ticks."""
    from wosplan.dispatch.dispatcher import catch_up

    hz, period = 100.0, 0.01
    assert catch_up(0.5004, 50, hz, period) == (50, pytest.approx(0.0004), 0)
    k, late, skip = catch_up(0.5352, 50, hz, period)  # 35.2 ms late: deadlines 50..52 passed
    assert (k, skip) == (53, 3) and late == pytest.approx(0.0052)
    k, late, skip = catch_up(0.51, 50, hz, period)  # exactly a period late
    assert (k, skip) == (51, 1) and late == pytest.approx(0.0, abs=1e-12)


def test_realtime_spin_is_capped_by_clock_ceiling_and_half_period():
    from wosplan.dispatch.dispatcher import DISPATCH_SPIN_CEILING, realtime_spin

    assert realtime_spin(RealtimeClock(), 0.01).high == DISPATCH_SPIN_CEILING
    assert realtime_spin(RealtimeClock(spin_margin=0.0002), 0.01).high == 0.0002
    assert realtime_spin(RealtimeClock(), 0.0006).high == 0.0003  # half of a 0.6 ms period


def test_realtime_slow_driver_counts_missed_ticks():
    class Slow(FakeDriver):
        def write(self, q_ref, qd_ref, qdd_ref):
            super().write(q_ref, qd_ref, qdd_ref)
            if self.writes == 3:
                time.sleep(0.055)  # five and a half periods

    d, _, _, _ = make(clock=RealtimeClock(), driver=Slow(DOF, Q0))
    d.start()
    time.sleep(0.25)
    d.stop()
    assert d.missed_ticks >= 4
