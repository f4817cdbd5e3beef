"""TrajectoryBox semantics: reserve, offer, late offer, newest wins, release, lockstep holds."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from support.trajectories import min_jerk, quintic_from_state

from wosplan.dispatch.box import TrajectoryBox
from wosplan.dispatch.clock import LockstepClock
from wosplan.errors import RobotFaultError, ValidationError

DOF = 3
Q0 = np.array([0.1, -0.2, 0.3])


def _events(box):
    log = []
    box.emit = lambda kind, mid, t, info: log.append((kind, mid, info))
    return log


def test_reserve_realtime_picks_first_unexecuted_tick_after_lead(manual_clock):
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    manual_clock.t = 1.0031
    r = box.reserve(lead=0.02)
    assert r.index == 103 and r.time == pytest.approx(1.03)
    np.testing.assert_allclose(r.state[0], Q0)
    np.testing.assert_allclose(r.state[1:], 0.0)
    # ticks up to 110 ran: the reservation must move past them
    box.begin_tick(1.10, 110)
    r2 = box.reserve(lead=0.0)
    assert r2.index == 111


def test_offer_then_swap_at_the_reserved_tick(manual_clock):
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    r = box.reserve(lead=0.05)
    traj = min_jerk(r.time, [Q0, Q0 + 0.1], [0.5])
    assert box.offer(r, traj, "m1")
    assert box.pending == [(r.time, "m1")]
    got = box.begin_tick(r.time - 0.01, r.index - 1)
    assert got[1] is None and got[2] is None  # not yet
    traj_now, mid, swapped = box.begin_tick(r.time, r.index)
    assert traj_now is traj and mid == "m1" and [p.motion_id for p in swapped] == ["m1"]
    assert box.pending == []


def test_late_offer_is_refused(manual_clock):
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    r = box.reserve(lead=0.01)
    box.begin_tick(r.time, r.index)  # the dispatcher already ran that tick
    assert box.offer(r, min_jerk(r.time, [Q0, Q0 + 0.1], [0.5]), "late") is False
    assert box.pending == [] and box.active[1] is None


def test_newest_pending_wins_and_the_replaced_one_is_reported(manual_clock):
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    log = _events(box)
    r1 = box.reserve(lead=0.05)
    assert box.offer(r1, min_jerk(r1.time, [Q0, Q0 + 0.1], [0.5]), "a")
    r2 = box.reserve(lead=0.05)  # same tick: state of "a" there = its start state
    assert r2.index == r1.index
    assert box.offer(r2, min_jerk(r2.time, [Q0, Q0 - 0.1], [0.5]), "b")
    assert box.pending == [(r2.time, "b")]
    assert log == [("preempted", "a", {"max_tracking_error": 0.0, "ran": False})]


def test_pending_before_a_later_switch_still_runs(manual_clock):
    """A later reservation plans from the earlier pending motion, which must then run first."""
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    r1 = box.reserve(lead=0.02)
    a = min_jerk(r1.time, [Q0, Q0 + 0.3], [0.5])
    assert box.offer(r1, a, "a")
    r2 = box.reserve(lead=0.2)
    np.testing.assert_allclose(r2.state, a.state_at(r2.time))  # the state of "a", not of the hold
    assert box.offer(r2, quintic_from_state(r2.time, r2.state, Q0, 0.5), "b")
    assert [mid for _, mid in box.pending] == ["a", "b"]
    assert box.begin_tick(r1.time, r1.index)[1] == "a"
    assert box.begin_tick(r2.time, r2.index)[1] == "b"


def test_stale_reservation_is_refused(manual_clock):
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    r1 = box.reserve(lead=0.05)
    r2 = box.reserve(lead=0.10)
    assert box.offer(r1, min_jerk(r1.time, [Q0, Q0 + 0.1], [0.5]), "a")
    assert box.offer(r2, min_jerk(r2.time, [Q0, Q0 + 0.1], [0.5]), "b") is False  # planned from stale state


def test_offer_validates_start_time_and_dof(manual_clock):
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    r = box.reserve(lead=0.05)
    with pytest.raises(ValidationError):
        box.offer(r, min_jerk(r.time + 0.01, [Q0, Q0], [0.5]), "x")
    r = box.reserve(lead=0.05)
    with pytest.raises(ValidationError):
        box.offer(r, min_jerk(r.time, [np.zeros(2), np.ones(2)], [0.5]), "x")


def test_faulted_box_refuses_reservations(manual_clock):
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=manual_clock)
    r = box.reserve(0.05)
    box.fault = "boom"
    with pytest.raises(RobotFaultError):
        box.reserve(0.05)
    with pytest.raises(RobotFaultError):
        box.offer(r, min_jerk(r.time, [Q0, Q0], [0.5]), "x")


def test_lockstep_reservation_is_next_tick_and_holds_it():
    clock = LockstepClock(0.001)
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=clock)
    box.begin_tick(0.0, 0)
    r = box.reserve(lead=5.0)  # lead is ignored in lockstep
    assert r.index == 1 and r.time == pytest.approx(0.01)
    assert box.held(1) and box.holds == 1
    ran = threading.Event()

    def tick():
        box.begin_tick(0.01, 1)
        ran.set()

    th = threading.Thread(target=tick)
    th.start()
    assert not ran.wait(0.2)  # the held tick must not run
    box.release(r)
    assert ran.wait(2.0)
    th.join()
    assert not box.held(2) and box.last_index == 1


def test_lockstep_interrupt_unblocks_a_held_tick():
    clock = LockstepClock(0.001)
    box = TrajectoryBox(DOF, Q0, control_hz=100.0, clock=clock)
    box.reserve()
    out = []
    th = threading.Thread(target=lambda: out.append(box.begin_tick(0.0, 0)))
    th.start()
    box.interrupt()
    th.join(2.0)
    assert out == [None]


def test_lockstep_grid_must_be_whole_physics_steps():
    with pytest.raises(ValidationError):
        TrajectoryBox(DOF, Q0, control_hz=300.0, clock=LockstepClock(0.001))
