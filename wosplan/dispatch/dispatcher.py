"""The fixed-rate dispatcher: one loop per robot that samples the active trajectory and sends it.

Per tick the dispatcher only reads the box, evaluates the active trajectory at the tick's time into
a preallocated buffer, writes the reference to the driver, reads the measured state and records
both. It never plans, never waits on an event loop and allocates no large arrays.

Events, ``on_event(kind, motion_id, t, info)``, called from the dispatcher or the planner thread
(must be cheap and non-blocking; exceptions are caught and counted):

* ``started``: a pending motion became active at tick time ``t`` (``info.start_time``).
* ``preempted``: an active or pending motion was replaced (``info.max_tracking_error`` [rad]).
* ``succeeded``: the active motion reached its end (``info.max_tracking_error`` [rad]).
* ``aborted``: the driver faulted during the motion (``info.reason``).
* ``fault``: the robot faulted (``motion_id`` None, ``info.reason``).
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np

from wosplan.dispatch.box import EventFn, TrajectoryBox, _Pending
from wosplan.dispatch.clock import DEFAULT_SPIN_MARGIN, AdaptiveSpin, Clock
from wosplan.dispatch.driver import Driver
from wosplan.dispatch.metrics import LatencyHistogram
from wosplan.dispatch.priority import apply_realtime_priority
from wosplan.dispatch.threads import join_thread
from wosplan.dispatch.trace import TraceBuffer
from wosplan.errors import DriverError, ValidationError
from wosplan.planning.trajectory import Trajectory

__all__ = ["Dispatcher"]

#: [s] the most a dispatcher spins before a deadline. The adaptive margin follows the sleep
#: overshoot, which on a loaded machine is milliseconds: with three dispatchers spinning up to 2 ms
#: each per 10 ms tick, the daemon used 27 % of a core against 18 % without spinning, its teleop
#: replies were ~0.5 ms slower (every ``sleep(0)`` is a GIL hand-off), and it missed no fewer
#: ticks (docs/design/dispatch.md). On a quiet machine the margin settles near 0.15 ms, below this ceiling.
DISPATCH_SPIN_CEILING = 0.0005


def realtime_spin(clock: Clock, period: float) -> AdaptiveSpin:
    """The adaptive spin a real-time dispatcher waits with at ``period`` [s]: up to the clock's margin,
    :data:`DISPATCH_SPIN_CEILING` and half a period (also the machine-floor loop's, bench/floor.py)."""
    ceiling = min(getattr(clock, "spin_margin", DEFAULT_SPIN_MARGIN), DISPATCH_SPIN_CEILING)
    return AdaptiveSpin(high=min(ceiling, 0.5 * period))


def catch_up(t: float, k: int, hz: float, period: float) -> tuple[int, float, int]:
    """The tick to run when woken at ``t`` [s] for deadline ``k / hz``: ``(k, lateness [s], skipped)``.

    A wake-up a period or more late skips to the latest due deadline, and the skipped deadlines
    count as missed ticks (the dispatcher's rule, shared with the machine-floor loop).
    """
    late = t - k / hz
    if late < period:
        return k, late, 0
    skip = int(late * hz)
    k += skip
    return k, t - k / hz, skip


class Dispatcher:
    """Fixed-rate reference dispatcher of one robot.

    Args:
        robot_id: the robot's id. driver: its driver. control_hz: tick rate f_c [Hz].
        clock: the robot clock (realtime or lockstep). box: the robot's trajectory box (bound to
            this dispatcher's tick grid here).
        trace_seconds: history kept by :attr:`trace` [s]. on_event: event callback (also settable
            as the :attr:`on_event` attribute). spin_margin: seconds spun before each deadline in
            real time; default: adaptive (:class:`~wosplan.dispatch.clock.AdaptiveSpin`, at most
            the clock's margin, :data:`DISPATCH_SPIN_CEILING` and half a period). rt_priority:
            opt-in ``SCHED_FIFO`` priority (1..99) of the real-time thread
            (:mod:`wosplan.dispatch.priority`); None: normal.

    Attributes:
        fault: ``None``, or why the robot is faulted. trace: the tick ring buffer.
        lateness: histogram of tick lateness [s] (real-time thread only). ticks, missed_ticks:
            counters. last_tick_time: robot time of the last tick [s] (nan before the first).
    """

    def __init__(
        self,
        robot_id: str,
        driver: Driver,
        control_hz: float,
        clock: Clock,
        box: TrajectoryBox,
        *,
        trace_seconds: float = 60.0,
        on_event: EventFn | None = None,
        spin_margin: float | None = None,
        rt_priority: int | None = None,
    ) -> None:
        if not (0.0 < control_hz <= 1000.0 + 1e-9):
            raise ValidationError(
                f"control_hz must be in (0, 1000] Hz, got {control_hz}", field="control_hz", value=control_hz
            )
        if box.dof != driver.dof:
            raise ValidationError(f"box dof {box.dof} != driver dof {driver.dof}", field="dof")
        self.robot_id = robot_id
        self.driver = driver
        self.control_hz = float(control_hz)
        self.period = 1.0 / self.control_hz
        self.clock = clock
        self.box = box
        box.bind(control_hz, clock)
        box.emit = self._emit
        self.on_event = on_event
        self.spin_margin = spin_margin
        self.spin: float | AdaptiveSpin | None = None  # set when the real-time thread starts
        self.rt_priority = rt_priority
        #: ``SCHED_FIFO <n>`` once the thread runs with it, ``normal`` otherwise (or why not)
        self.scheduling = "normal"
        dof = driver.dof
        self.dof = dof
        self.trace = TraceBuffer(dof, control_hz, trace_seconds)
        self.lateness = LatencyHistogram()
        self.ticks = 0
        self.missed_ticks = 0
        self.callback_errors = 0
        self.fault: str | None = None
        self.last_tick_time = math.nan
        active, _ = box.active
        self._ref = np.zeros((4, dof))
        self._ref[0] = active.state_at(0.0)[0]
        self._meas_q = self._ref[0].copy()
        self._meas_qd = np.zeros(dof)
        self._meas_qdd = np.zeros(dof)
        self._err = np.zeros(dof)
        self._seq = 0  # even: published state consistent; odd: a tick is writing it
        self._tick_lock = threading.Lock()
        # active motion bookkeeping (dispatcher thread)
        self._motion_id: str | None = None
        self._motion_done = True
        self._motion_err = 0.0
        self._motion_end = math.inf
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- one tick -------------------------------------------------------------------------------
    def tick(self, t: float, index: int | None = None) -> bool:
        """Run one tick at robot time ``t`` [s] (tick ``index``; default: the tick due at ``t``).

        Swaps in a due pending trajectory, evaluates the active one at ``t``, commands the driver,
        reads the measured state and records the tick. Returns False if the tick did not run (a
        lockstep hold was interrupted by shutdown).
        """
        box = self.box
        if index is None:
            index = box.tick_index(t)
        with self._tick_lock:
            got = box.begin_tick(t, index)
            if got is None:
                return False
            traj, _mid, swapped = got
            self._seq += 1
            if swapped is not None:
                self._on_swap(t, swapped)
            ref = traj.evaluate_into(t, self._ref)
            if self.fault is None:
                try:
                    self.driver.tick_time = t
                    self.driver.write(ref[0], ref[1], ref[2])
                    q, qd = self.driver.read()
                except DriverError as exc:
                    self._on_fault(t, str(exc))
                except Exception as exc:  # a driver bug must fault the robot, not kill the loop
                    self._on_fault(t, f"{type(exc).__name__}: {exc}")
                else:
                    last = self.last_tick_time
                    if last == last and t > last:
                        np.subtract(qd, self._meas_qd, out=self._meas_qdd)
                        self._meas_qdd *= 1.0 / (t - last)
                    self._meas_q[:] = q
                    self._meas_qd[:] = qd
                    if not self._motion_done:
                        np.subtract(q, ref[0], out=self._err)
                        np.abs(self._err, out=self._err)
                        e = float(self._err.max())
                        if e > self._motion_err:
                            self._motion_err = e
            self.trace.record(t, ref, self._meas_q)
            self.last_tick_time = t
            self.ticks += 1
            self._seq += 1
            if not self._motion_done and t >= self._motion_end - 1e-9:
                self._motion_done = True
                self._emit("succeeded", self._motion_id, t, {"max_tracking_error": self._motion_err})
        return True

    def _on_swap(self, t: float, swapped: list[_Pending]) -> None:
        if not self._motion_done:
            self._emit("preempted", self._motion_id, t, {"max_tracking_error": self._motion_err, "ran": True})
        for p in swapped[:-1]:  # became due together with a newer one: superseded before running
            self._emit("preempted", p.motion_id, t, {"max_tracking_error": 0.0, "ran": False})
        new = swapped[-1]
        self._motion_id = new.motion_id
        self._motion_err = 0.0
        self._motion_end = new.trajectory.end_time
        self._motion_done = new.motion_id is None
        if new.motion_id is not None:
            self._emit("started", new.motion_id, t, {"start_time": new.time, "end_time": self._motion_end})

    def _on_fault(self, t: float, reason: str) -> None:
        self.fault = reason
        self.box.fault = reason
        if not self._motion_done:
            self._motion_done = True
            info = {"reason": reason, "max_tracking_error": self._motion_err}
            self._emit("aborted", self._motion_id, t, info)
        self._motion_id = None
        dropped = self.box.replace_active(Trajectory.hold(self._ref[0].copy(), t))
        for mid in dropped:
            if mid is not None:
                self._emit("aborted", mid, t, {"reason": reason, "max_tracking_error": 0.0})
        self._emit("fault", None, t, {"reason": reason})

    def _emit(self, kind: str, motion_id: str | None, t: float, info: dict[str, Any]) -> None:
        fn = self.on_event
        if fn is None:
            return
        try:
            fn(kind, motion_id, t, info)
        except Exception:  # the callback must never kill the loop
            self.callback_errors += 1

    # -- fault recovery -------------------------------------------------------------------------
    def reset(self) -> bool:
        """Clear a fault: re-initialise the driver and hold the measured position at rest. A robot
        that is not faulted is left as it is: holding would stop a moving arm within one tick, far
        beyond its acceleration limits. Returns whether there was a fault to clear.

        Raises:
            DriverError: the driver could not be re-initialised (the robot stays faulted).
        """
        if self.fault is None and self.driver.fault is None:
            return False
        self.driver.reset()
        q, qd = self.driver.read()
        t = self.clock.now()
        with self._tick_lock:
            # (a fault the loop has not seen yet: what ran or waited ends aborted, as at a fault)
            reason = {"reason": "reset", "max_tracking_error": 0.0}
            if not self._motion_done:
                self._emit("aborted", self._motion_id, t, {**reason, "max_tracking_error": self._motion_err})
            for mid in self.box.replace_active(Trajectory.hold(q, t)):
                if mid is not None:
                    self._emit("aborted", mid, t, reason)
            self._meas_q[:] = q
            self._meas_qd[:] = qd
            self._meas_qdd[:] = 0.0
            self._motion_id = None
            self._motion_done = True
            self.box.fault = None
            self.fault = None
        return True

    # -- real-time thread -----------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def hold_at(self, q: np.ndarray) -> bool:
        """Before :meth:`start`: hold at ``q`` [rad] instead (a real arm moved since the build).

        Only while nothing was offered (the box holds its start pose with no motion pending);
        returns whether it did."""
        if self.running or self.ticks:
            return False
        motion_id = self.box.active[1]
        if motion_id is not None or self.box.pending:
            return False
        q = np.array(q, dtype=float)
        self.box.replace_active(Trajectory.hold(q))
        self._ref[:] = 0.0
        self._ref[0] = q
        self._meas_q = q.copy()
        return True

    def start(self) -> None:
        """Start the real-time thread ``wosplan-dispatch-<robot_id>``.

        Raises:
            ValidationError: the clock is a lockstep clock (the lockstep runner ticks instead).
        """
        if self.clock.is_lockstep:
            raise ValidationError(
                "a lockstep dispatcher is ticked by the LockstepRunner, not a thread", field="clock"
            )
        if self.running:
            return
        self._stop.clear()
        name = f"wosplan-dispatch-{self.robot_id}"
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> bool:
        """Stop the real-time thread; returns whether it ended within ``timeout`` [s]."""
        self._stop.set()
        if not join_thread(self._thread, timeout):
            return False
        self._thread = None
        return True

    def _run(self) -> None:
        if self.rt_priority is not None:
            why = apply_realtime_priority(self.rt_priority, f"dispatcher {self.robot_id}")
            self.scheduling = f"SCHED_FIFO {self.rt_priority}" if why is None else f"normal ({why})"
        clock = self.clock
        f = self.control_hz
        period = self.period
        stop = self._stop
        if self.spin_margin is not None:
            margin: float | AdaptiveSpin = self.spin_margin
        else:
            margin = realtime_spin(clock, period)
        self.spin = margin  # the margin in use (an AdaptiveSpin adapts it), for inspection
        hist = self.lateness
        k = math.ceil(clock.now() * f)
        while not stop.is_set():
            deadline = k / f
            if not clock.sleep_until(deadline, margin, stop):  # type: ignore[call-arg]
                break
            t = clock.now()
            k, late, skip = catch_up(t, k, f, period)
            self.missed_ticks += skip
            hist.observe(late)
            self.tick(t, k)
            k += 1

    # -- accessors (any thread) -----------------------------------------------------------------
    def _consistent(self, fn: Any) -> Any:
        for _ in range(100):
            s1 = self._seq
            if s1 & 1:
                continue
            out = fn()
            if self._seq == s1:
                return out
        return fn()

    def reference(self) -> np.ndarray:
        """Copy of the last sent reference, (4, dof): q, qd, qdd, jerk [rad, /s, /s², /s³]."""
        return self._consistent(self._ref.copy)

    def measured(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of the last measured q [rad], qd [rad/s] and a finite-difference qdd estimate [rad/s²]."""
        return self._consistent(lambda: (self._meas_q.copy(), self._meas_qd.copy(), self._meas_qdd.copy()))

    @property
    def active_motion_id(self) -> str | None:
        """Id of the motion being executed (None when holding, after success or abort)."""
        return None if self._motion_done else self._motion_id

    @property
    def active_tracking_error(self) -> float:
        """Max abs joint tracking error [rad] of the current (or last) motion so far."""
        return self._motion_err

    def next_tick_after(self, t: float) -> float:
        """Time [s] of the first not-yet-executed tick due at or after ``t`` [s]."""
        return self.box.next_tick_after(t)[1]

    def metrics(self) -> dict[str, Any]:
        """Snapshot: ``ticks``, ``missed_ticks``, ``lateness`` (histogram: ``buckets`` [s],
        cumulative ``counts``, ``sum`` [s], ``count``, ``max``), ``lateness_p50`` / ``lateness_p99``
        / ``lateness_max`` [s], ``callback_errors``, ``fault``, ``control_hz``, ``rt_priority`` (the
        SCHED_FIFO priority the thread runs with, 0 for normal scheduling)."""
        snap = self.lateness.snapshot()
        return {
            "robot_id": self.robot_id,
            "control_hz": self.control_hz,
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "lateness": snap,
            "lateness_p50": snap["p50"],
            "lateness_p99": snap["p99"],
            "lateness_max": snap["max"],
            "callback_errors": self.callback_errors,
            "fault": self.fault,
            "rt_priority": self.rt_priority if self.scheduling.startswith("SCHED_FIFO") else 0,
            # a driver with a loop of its own (libfranka's 1 kHz) reports it: cycles, missed_cycles...
            "driver": self.driver.metrics() if hasattr(self.driver, "metrics") else {},
        }
