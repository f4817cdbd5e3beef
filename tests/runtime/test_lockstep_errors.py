"""The lockstep runner's failures are in the error tree: a loop that raised, and a runner that
does not park in time, reach ``/v1/sim/advance`` as their own codes, not as an unexpected 500."""

from __future__ import annotations

import threading

import pytest

from wosplan.dispatch.clock import LockstepClock
from wosplan.errors import LockstepFailedError, LockstepTimeoutError, WosplanError
from wosplan.runtime import LockstepRunner


def test_a_failed_loop_is_a_lockstep_failed_error_with_its_cause() -> None:
    boom = ValueError("boom")

    def step() -> None:
        raise boom

    runner = LockstepRunner(step, [], LockstepClock())
    runner.start(paused=True)
    try:
        with pytest.raises(LockstepFailedError) as exc:
            runner.advance(0.01)
        assert exc.value.__cause__ is boom and "boom" in exc.value.details["error"]
        assert isinstance(exc.value, WosplanError) and exc.value.code == "lockstep_failed"
        with pytest.raises(LockstepFailedError):  # it stays failed
            runner.pause()
    finally:
        assert runner.stop()


def test_a_runner_that_does_not_park_in_time_is_a_lockstep_timeout_error() -> None:
    gate = threading.Event()
    runner = LockstepRunner(lambda: gate.wait(), [], LockstepClock())  # the first step blocks
    runner.start(paused=True)
    try:
        with pytest.raises(LockstepTimeoutError) as exc:
            runner.advance(0.01, timeout=0.05)
        assert exc.value.code == "lockstep_timeout" and exc.value.details == {"timeout": 0.05}
    finally:
        gate.set()
        assert runner.stop()
    assert runner.error is None
