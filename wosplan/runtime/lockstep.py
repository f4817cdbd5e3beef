"""Lockstep execution: the simulation advances tick by tick on a simulated clock.

One thread, ``wosplan-lockstep``, owns the whole timeline: for each physics step ``i`` it runs the
tick of every dispatcher whose control period ends on that step (``i % steps_per_tick == 0``), then
one physics step of every driver group (a simulated world runs its step hooks and steps), then
advances the clock. There are no per-robot threads and no physics thread. A tick held by a
planner's reservation blocks the runner (see :class:`~wosplan.dispatch.box.TrajectoryBox`), so
planning time never shows in simulated time.

Pacing: free-running by default (as fast as the CPU allows); :meth:`LockstepRunner.pause`,
:meth:`~LockstepRunner.resume`, :meth:`~LockstepRunner.advance` and :meth:`~LockstepRunner.run_until`
let a test or example pace it deterministically.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable, Sequence

from wosplan.dispatch.clock import LockstepClock
from wosplan.dispatch.dispatcher import Dispatcher
from wosplan.dispatch.threads import join_thread
from wosplan.errors import DriverError, LockstepFailedError, LockstepTimeoutError, ValidationError

__all__ = ["LockstepRunner", "chain_steps"]

StepFn = Callable[[], None]


def _no_physics() -> None:
    pass


def chain_steps(steps: Sequence[StepFn]) -> StepFn:
    """One physics step of every group: the one step itself when there is one (no extra frame on
    the runner's path), else each in turn, re-raising the last DriverError after all ran."""
    steps = list(steps)
    if not steps:
        return _no_physics
    if len(steps) == 1:
        return steps[0]

    def step_all() -> None:
        failed: DriverError | None = None
        for fn in steps:
            try:
                fn()
            except DriverError as exc:
                failed = exc
        if failed is not None:
            raise failed

    return step_all


class LockstepRunner:
    """Ticks ``dispatchers`` and runs ``step`` (one physics step) on ``clock``'s simulated time.

    Args:
        step: called once per physics step after the ticks due on it (a world's ``step``, or
            :func:`chain_steps` of several); None: no physics. dispatchers: on ``clock``.
        clock: a :class:`~wosplan.dispatch.clock.LockstepClock`.

    Attributes:
        error: an unexpected exception that stopped the runner thread, if any.
        step_errors: physics steps that failed (simulator gone); time keeps advancing.

    ``pause``, ``advance`` and ``run_until`` raise :class:`~wosplan.errors.LockstepFailedError` once
    the loop has failed and :class:`~wosplan.errors.LockstepTimeoutError` when it does not park in
    time, so that the daemon answers them like any other error.
    """

    def __init__(self, step: StepFn | None, dispatchers: Iterable[Dispatcher], clock: LockstepClock) -> None:
        if not clock.is_lockstep:
            raise ValidationError("LockstepRunner needs a LockstepClock", field="clock")
        self.step = step if step is not None else _no_physics
        self.clock = clock
        self.dispatchers = list(dispatchers)
        for d in self.dispatchers:
            if d.clock is not clock:
                raise ValidationError(f"dispatcher {d.robot_id!r} runs on another clock", field="clock")
        self._schedule = [(d, d.box.steps_per_tick) for d in self.dispatchers]
        self._cond = threading.Condition()
        self._paused = False
        self._target: int | None = None
        self._stopping = False
        self._parked = False
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.step_errors = 0

    # -- control --------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, paused: bool = False) -> None:
        """Start the runner thread, free-running or (``paused``) parked at the current step."""
        if self.running:
            return
        for d in self.dispatchers:
            d.box.clear_interrupt()
        with self._cond:
            self._stopping = False
            self._paused = paused
            self._target = None
        self._thread = threading.Thread(target=self._run, name="wosplan-lockstep", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop promptly (a tick blocked on a reservation is abandoned); True if the thread ended."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for d in self.dispatchers:
            d.box.interrupt()
        if not join_thread(self._thread, timeout):
            return False
        self._thread = None
        return True

    def pause(self, timeout: float | None = 10.0) -> float:
        """Stop at the next step boundary and return the simulated time there [s].

        Blocks until the runner is parked (not while it waits on a reservation you hold: release or
        offer it first).
        """
        with self._cond:
            self._paused = True
            self._cond.notify_all()
            self._wait_parked(timeout)
        return self.clock.now()

    def resume(self) -> None:
        """Free-run again (as fast as the CPU allows)."""
        with self._cond:
            self._paused = False
            self._target = None
            self._cond.notify_all()

    def advance(self, seconds: float, timeout: float | None = None) -> float:
        """Run exactly ``seconds`` [s] of simulated time (rounded to whole physics steps) from where
        the runner is parked (pausing it first if it runs), then stay paused. Returns the time [s]."""
        self.pause(timeout)
        steps = round(seconds / self.clock.physics_dt)
        return self._run_to(self.clock.step_index + max(steps, 0), timeout)

    def run_until(self, t: float, timeout: float | None = None) -> float:
        """Run until simulated time ``t`` [s] (the first physics step at or after it), then pause."""
        self.pause(timeout)
        step = math.ceil(t / self.clock.physics_dt - 1e-9)
        return self._run_to(max(step, self.clock.step_index), timeout)

    def _run_to(self, step: int, timeout: float | None) -> float:
        with self._cond:
            self._target = step
            self._paused = False
            self._parked = False
            self._cond.notify_all()
            self._wait_parked(timeout)
            self._paused = True
            self._target = None
        return self.clock.now()

    def _wait_parked(self, timeout: float | None) -> None:
        ok = self._cond.wait_for(lambda: self._parked or self._stopping or not self.running, timeout)
        if self.error is not None:
            raise LockstepFailedError(
                f"the lockstep clock stopped: its loop failed ({self.error!r}); restart the daemon",
                error=repr(self.error),
            ) from self.error
        if not ok:
            raise LockstepTimeoutError(
                f"the lockstep clock did not park within {timeout} s (a tick waits on a held reservation?)",
                timeout=timeout,
            )

    # -- the loop -------------------------------------------------------------------------------
    def _must_park(self) -> bool:
        return self._paused or (self._target is not None and self.clock.step_index >= self._target)

    def _run(self) -> None:
        clock = self.clock
        step = self.step
        schedule = self._schedule
        cond = self._cond
        try:
            while True:
                with cond:
                    if self._stopping:
                        break
                    if self._must_park():
                        while not self._stopping and self._must_park():
                            self._parked = True
                            cond.notify_all()
                            cond.wait()
                        self._parked = False
                        if self._stopping:
                            break
                i = clock.step_index
                t = clock.now()
                for d, n in schedule:
                    if i % n == 0 and not d.tick(t, i // n):
                        return  # interrupted while held: shutting down
                try:
                    step()
                except DriverError:
                    self.step_errors += 1
                clock.advance()
        except BaseException as exc:  # record and end: advance()/pause() re-raise it
            self.error = exc
        finally:
            with cond:
                self._parked = True
                cond.notify_all()
