"""Opt-in SCHED_FIFO for the dispatcher thread: applied where the OS allows it, refused cleanly
(normal priority, a reason) where it does not; the settings and the CLI carry it."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from support.fake_driver import FakeDriver

from wosplan.dispatch.box import TrajectoryBox
from wosplan.dispatch.clock import RealtimeClock
from wosplan.dispatch.dispatcher import Dispatcher
from wosplan.dispatch.priority import apply_realtime_priority
from wosplan.server.config import ServerSettings

Q0 = np.zeros(2)


def _in_thread(fn):
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


def test_an_out_of_range_priority_is_refused_with_a_reason_and_changes_nothing():
    def run():
        before = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
        why = apply_realtime_priority(0, "test thread")
        after = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
        return why, before, after

    why, before, after = _in_thread(run)
    assert why is not None and ("outside" in why or "not available" in why)
    assert before == after


def test_the_dispatcher_thread_reports_the_scheduling_it_got():
    d = Dispatcher("r", FakeDriver(2, Q0), 100.0, RealtimeClock(), TrajectoryBox(2, Q0), rt_priority=5)
    assert d.scheduling == "normal" and d.metrics()["rt_priority"] == 0
    d.start()
    time.sleep(0.1)
    assert d.stop(1.0)
    assert d.ticks >= 5
    if d.scheduling.startswith("SCHED_FIFO"):
        assert d.scheduling == "SCHED_FIFO 5" and d.metrics()["rt_priority"] == 5
    else:  # refused by the OS (no CAP_SYS_NICE): it still ran, at normal priority, and says why
        assert d.scheduling.startswith("normal (") and d.metrics()["rt_priority"] == 0


def test_the_main_thread_keeps_normal_scheduling():
    d = Dispatcher("r", FakeDriver(2, Q0), 100.0, RealtimeClock(), TrajectoryBox(2, Q0), rt_priority=5)
    d.start()
    time.sleep(0.05)
    d.stop(1.0)
    if hasattr(os, "sched_getscheduler"):
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only the dispatcher's own thread changed


@pytest.mark.parametrize("bad", [0, 100, -3])
def test_settings_refuse_a_priority_outside_1_to_99(bad: int) -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        ServerSettings(rt_priority=bad)
    assert ServerSettings(rt_priority=20).rt_priority == 20
    assert ServerSettings().rt_priority is None
