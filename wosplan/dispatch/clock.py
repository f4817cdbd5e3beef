"""Robot clocks: real time for the daemon, lockstep (simulated) time for fast deterministic runs.

Both clocks count seconds on the robot clock of the wire contract: seconds since the clock was
created (real time) or since simulated step 0 (lockstep). Neither reads the wall clock.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

__all__ = ["DEFAULT_SPIN_MARGIN", "Clock", "LockstepClock", "RealtimeClock"]

DEFAULT_SPIN_MARGIN = 0.002
"""Seconds before a deadline at which :meth:`RealtimeClock.sleep_until` stops sleeping and spins.

``time.sleep`` alone overshoots by milliseconds under load (measured p99 period 12 ms at 100 Hz);
sleeping to 2 ms before the deadline and spinning the rest is accurate to microseconds.
"""


class Clock(Protocol):
    """What dispatchers and runners need of a clock."""

    is_lockstep: bool

    def now(self) -> float:
        """Current robot-clock time [s]."""
        ...

    def sleep_until(self, t: float) -> None:
        """Block until the robot clock reads at least ``t`` [s]."""
        ...


class RealtimeClock:
    """Monotonic real time: seconds since construction, on :func:`time.perf_counter`.

    Args:
        spin_margin: default seconds before a deadline at which :meth:`sleep_until` switches from
            sleeping to spinning.
    """

    is_lockstep = False

    def __init__(self, spin_margin: float = DEFAULT_SPIN_MARGIN) -> None:
        self._t0 = time.perf_counter()
        self.spin_margin = float(spin_margin)

    def now(self) -> float:
        """Seconds since this clock was created."""
        return time.perf_counter() - self._t0

    def to_perf_counter(self, t: float) -> float:
        """The :func:`time.perf_counter` reading that corresponds to robot time ``t``."""
        return t + self._t0

    def sleep_until(
        self, t: float, spin_margin: float | None = None, stop: threading.Event | None = None
    ) -> bool:
        """Sleep until ``spin_margin`` [s] before ``t`` [s], then spin (yielding the GIL) until ``t``.

        The spin calls ``time.sleep(0)``, which releases the GIL, so that other Python threads
        (another robot's dispatcher waking up) are not kept waiting by the spinner. With ``stop``,
        the sleep part waits on that event instead; returns False at once if it is set.
        """
        margin = self.spin_margin if spin_margin is None else spin_margin
        target = t + self._t0
        pc = time.perf_counter
        remaining = target - pc() - margin
        if remaining > 0.0:
            if stop is None:
                time.sleep(remaining)
            elif stop.wait(remaining):
                return False
        sleep = time.sleep
        while pc() < target:
            sleep(0)
        return True


class LockstepClock:
    """Simulated time that advances only when the lockstep runner steps the world.

    Time is ``step_index * physics_dt`` (integer step counting: no accumulated float drift).

    Args:
        physics_dt: simulated seconds per physics step [s].
    """

    is_lockstep = True

    def __init__(self, physics_dt: float = 0.001) -> None:
        if not physics_dt > 0.0:
            raise ValueError(f"physics_dt must be > 0, got {physics_dt}")
        self.physics_dt = float(physics_dt)
        self._step = 0
        self._cond = threading.Condition()

    @property
    def step_index(self) -> int:
        """Number of physics steps taken so far."""
        return self._step

    def time_of_step(self, i: int) -> float:
        """Robot time [s] of physics step ``i``."""
        return i * self.physics_dt

    def now(self) -> float:
        """Simulated time [s]."""
        return self._step * self.physics_dt

    def advance(self, steps: int = 1) -> None:
        """Advance simulated time by ``steps`` physics steps (only the lockstep runner calls this)."""
        with self._cond:
            self._step += steps
            self._cond.notify_all()

    def sleep_until(self, t: float, timeout: float | None = None) -> bool:
        """Block until simulated time reaches ``t`` [s].

        timeout: real seconds to wait at most (``None``: forever; the runner must be running).
        Returns whether ``t`` was reached.
        """
        with self._cond:
            return self._cond.wait_for(lambda: self.now() >= t - 1e-12, timeout=timeout)
