"""Robot clocks: real time for the daemon, lockstep (simulated) time for fast deterministic runs.

Both clocks count seconds on the robot clock of the wire contract: seconds since the clock was
created (real time) or since simulated step 0 (lockstep). Neither reads the wall clock.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

__all__ = ["DEFAULT_SPIN_MARGIN", "AdaptiveSpin", "Clock", "LockstepClock", "RealtimeClock"]

DEFAULT_SPIN_MARGIN = 0.002
"""Seconds before a deadline at which :meth:`RealtimeClock.sleep_until` stops sleeping and spins.

``time.sleep`` alone overshoots by milliseconds under load (measured p99 period 12 ms at 100 Hz);
sleeping to 2 ms before the deadline and spinning the rest is accurate to microseconds.
"""


class AdaptiveSpin:
    """A spin margin that follows the sleep overshoot actually observed.

    ``margin = clamp(2 × m + 50 µs, low, high)`` where ``m`` is a slowly decaying maximum of the
    oversleep of ``time.sleep`` [s]. On a quiet machine the kernel wakes a sleeper ~0.1 ms late, so
    spinning 2 ms before every deadline would only burn CPU (at 1 kHz, all of it); under load the
    margin grows back towards ``high``.

    Args:
        high: largest margin [s] (also the initial one). low: smallest margin [s].
        decay: per-observation decay factor of the oversleep maximum.
    """

    def __init__(self, high: float = DEFAULT_SPIN_MARGIN, low: float = 1e-4, decay: float = 0.995) -> None:
        self.high = float(high)
        self.low = min(float(low), self.high)
        self.decay = float(decay)
        self.margin = self.high
        self._over = self.high / 2.0

    def observe(self, oversleep: float) -> None:
        """Record how late [s] a sleep woke up."""
        o = self._over * self.decay
        self._over = oversleep if oversleep > o else o
        m = 2.0 * self._over + 5e-5
        self.margin = self.high if m > self.high else (self.low if m < self.low else m)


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
        origin: the :func:`time.perf_counter` reading of robot time 0 (default: now), to share
            one robot clock between processes.
    """

    is_lockstep = False

    def __init__(self, spin_margin: float = DEFAULT_SPIN_MARGIN, origin: float | None = None) -> None:
        self._t0 = time.perf_counter() if origin is None else float(origin)
        self.spin_margin = float(spin_margin)

    @property
    def origin(self) -> float:
        """The :func:`time.perf_counter` reading at robot time 0 (system-wide on Linux, macOS and
        Windows: another process's clock built with this ``origin`` reads the same robot time)."""
        return self._t0

    def now(self) -> float:
        """Seconds since this clock was created."""
        return time.perf_counter() - self._t0

    def to_perf_counter(self, t: float) -> float:
        """The :func:`time.perf_counter` reading that corresponds to robot time ``t``."""
        return t + self._t0

    def sleep_until(
        self,
        t: float,
        spin_margin: float | AdaptiveSpin | None = None,
        stop: threading.Event | None = None,
    ) -> bool:
        """Sleep until ``spin_margin`` [s] before ``t`` [s], then spin (yielding the GIL) until ``t``.

        spin_margin: seconds, an :class:`AdaptiveSpin` (its margin, updated with the oversleep seen
            here) or None (the clock's). The spin calls ``time.sleep(0)``, which releases the GIL,
            so other Python threads (another robot's dispatcher waking up) are not kept waiting.
        stop: if given, the sleep waits on this event instead; returns False at once if it is set.
        """
        tuner = spin_margin if isinstance(spin_margin, AdaptiveSpin) else None
        if tuner is not None:
            margin = tuner.margin
        else:
            margin = self.spin_margin if spin_margin is None else float(spin_margin)  # type: ignore[arg-type]
        target = t + self._t0
        pc = time.perf_counter
        wake = target - margin
        remaining = wake - pc()
        if remaining > 0.0:
            if stop is None:
                time.sleep(remaining)
            elif stop.wait(remaining):
                return False
            if tuner is not None:
                tuner.observe(pc() - wake)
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
