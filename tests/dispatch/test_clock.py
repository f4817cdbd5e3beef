"""Clocks: lockstep integer time, real-time sleep-then-spin, adaptive spin margin."""

from __future__ import annotations

import threading

import pytest

from wosplan.dispatch.clock import AdaptiveSpin, LockstepClock, RealtimeClock


def test_lockstep_time_is_integer_steps_without_drift():
    c = LockstepClock(0.001)
    for _ in range(123_457):
        c.advance()
    assert c.step_index == 123_457
    assert c.now() == 123_457 * 0.001 == c.time_of_step(123_457)


def test_lockstep_sleep_until_waits_for_the_runner():
    c = LockstepClock(0.001)
    assert not c.sleep_until(0.005, timeout=0.05)
    th = threading.Thread(target=lambda: [c.advance() for _ in range(5)])
    th.start()
    assert c.sleep_until(0.005, timeout=2.0)
    th.join()


def test_realtime_sleep_until_never_returns_early_and_stops_on_event():
    c = RealtimeClock()
    for margin in (0.002, AdaptiveSpin(high=0.001)):
        t = c.now() + 0.01
        assert c.sleep_until(t, margin)
        assert c.now() >= t
    stop = threading.Event()
    stop.set()
    assert c.sleep_until(c.now() + 10.0, None, stop) is False


def test_adaptive_spin_follows_the_oversleep():
    s = AdaptiveSpin(high=0.002, low=1e-4, decay=0.9)
    assert s.margin == 0.002
    for _ in range(200):
        s.observe(2e-5)
    assert s.margin == pytest.approx(1e-4)  # 2·20 µs + 50 µs, clamped up to low
    s.observe(0.0004)  # a late wake-up widens the margin at once
    assert s.margin == pytest.approx(2 * 0.0004 + 5e-5)
    s.observe(0.01)
    assert s.margin == 0.002  # capped
