"""The libfranka arm driver: a 1 kHz ``readOnce``/``writeOnce`` joint-position loop over pylibfranka.

The dispatcher writes one reference (q, qd, qdd) per tick (100 Hz for the FR3); libfranka needs a
joint position every millisecond, continuous in position, velocity and acceleration, or the robot
stops with a discontinuity reflex. The driver's own thread runs that loop
(``Robot.start_joint_position_control(JointImpedance)``) and commands, at every cycle, a quintic
segment from the state it last commanded to the newest reference, so the command is C2 where a
new reference arrives: each reference is reached at its tick time plus :data:`DELAY`, a little more
than one dispatcher period, so a segment always ends on a reference that has already arrived.
Between references the segment is a quintic Hermite curve through two samples of the planned
(quintic) trajectory, which reproduces it. When no reference comes (the dispatcher stalled), the
last reference is extrapolated for :data:`COAST` and then brought to rest.

The loop's time is the robot's: it advances by the durations ``readOnce`` reports (a cycle the
client missed is a longer duration, which the robot bridged by extrapolating), so the commands,
differenced on the robot's clock, have exactly the planned velocity, acceleration and jerk, which
the planner kept within the robot's limits. It starts at the daemon's clock minus the delay; on a
real arm the two clocks run at the same rate. A simulator slower than real time falls behind the
daemon during a motion (``time_lag`` in the metrics; the references wait in a queue) and catches
up when the arm holds still: references of a hold at the commanded pose are skipped at once.
Speeding the loop's time up instead scaled the commanded accelerations by the square of the
speed-up, and a plan at the FR3's acceleration limit then tripped libfranka's reflexes.

libfranka's own rate limiter and low-pass filter belong to its callback ``control()`` loop, which
pylibfranka does not expose for joint positions; the references are within the robot's limits by
construction (the planner's QP), so the driver neither clips nor filters them.

Measured q, dq, robot mode and ``control_command_success_rate`` are published after every cycle.
Any libfranka exception (``ControlException`` with the reflex's errors, ``NetworkException``, a
lost connection) ends the loop and faults the driver with libfranka's message; :meth:`reset`
reconnects, runs ``automatic_error_recovery`` and starts a new loop holding the measured pose.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Any

import numpy as np

from wosplan.dispatch.driver import Driver
from wosplan.errors import DriverError

__all__ = ["COAST", "CYCLE", "DELAY", "MAX_QUEUED", "LibfrankaDriver", "quintic"]

CYCLE = 0.001
"""[s] libfranka's control period."""
DELAY = 0.013
"""[s] how far the commanded reference runs behind the daemon's clock: one 10 ms dispatcher period
plus 3 ms for a late tick, so the segment's end reference has normally arrived."""
COAST = 0.02
"""[s] how long the last reference is extrapolated when no new one comes, before stopping."""
MAX_QUEUED = 3000
"""References kept for the loop (30 s at 100 Hz): a simulator slower than real time falls behind
the dispatcher during a motion and catches up while the arm holds."""


def quintic(
    p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray, v1: np.ndarray, a1: np.ndarray, T: float
) -> np.ndarray:
    """Coefficients (6, dof) of the quintic from (p0, v0, a0) to (p1, v1, a1) over ``T`` [s]."""
    T2, T3 = T * T, T * T * T
    c = np.empty((6, p0.shape[0]))
    c[0], c[1], c[2] = p0, v0, 0.5 * a0
    d = p1 - p0 - v0 * T - 0.5 * a0 * T2
    e = v1 - v0 - a0 * T
    f = a1 - a0
    c[3] = (10 * d - 4 * e * T + 0.5 * f * T2) / T3
    c[4] = (-15 * d + 7 * e * T - f * T2) / (T3 * T)
    c[5] = (6 * d - 3 * e * T + 0.5 * f * T2) / (T3 * T2)
    return c


def _eval(c: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))
    v = c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))
    a = 2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))
    return p, v, a


class LibfrankaDriver(Driver):
    """One Franka arm through pylibfranka.

    Args:
        robot_id: the robot's id (for messages). dof: 7. host: the robot's (or franka-sim's)
            address. realtime: ``"enforce"`` (libfranka's default: the process needs a real-time
            kernel and scheduling) or ``"ignore"``. clock: the daemon's robot clock (``now()``).
        control_hz: the dispatcher's rate [Hz]. a_max: per-joint acceleration limit [rad/s²] for
            the stop after a stall. pf: the pylibfranka module. rt_priority: SCHED_FIFO priority of
            the loop thread (None: normal).

    Raises:
        DriverError: the connection failed (``details["field"] == "host"``).
    """

    def __init__(
        self,
        robot_id: str,
        dof: int,
        host: str,
        realtime: str,
        clock: Any,
        control_hz: float,
        a_max: np.ndarray,
        pf: Any,
        rt_priority: int | None = None,
    ) -> None:
        self.robot_id = robot_id
        self.dof = int(dof)
        self.host = host
        self.realtime = realtime
        self.clock = clock
        self.control_hz = float(control_hz)
        self.period = 1.0 / self.control_hz
        self.a_max = np.asarray(a_max, dtype=float)
        self.pf = pf
        self.rt_priority = rt_priority
        self.fault = None
        self._lock = threading.Lock()
        # references not yet reached, (t [s], q, qd, qdd), oldest first; bounded
        self._refs: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=MAX_QUEUED)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._robot: Any = None
        # published by the loop (tuple swaps)
        self._meas: tuple[np.ndarray, np.ndarray] = (np.zeros(self.dof), np.zeros(self.dof))
        self.robot_mode = "unknown"
        self.control_command_success_rate = 0.0
        self.cycles = 0
        self.missed_cycles = 0
        self.time_lag = 0.0  # [s] daemon clock - DELAY - loop time
        self.connects = 0
        self._connect()

    # -- connection -----------------------------------------------------------------------------
    def _connect(self) -> None:
        pf = self.pf
        rt = pf.RealtimeConfig.kEnforce if self.realtime == "enforce" else pf.RealtimeConfig.kIgnore
        try:
            self._robot = pf.Robot(self.host, rt)
            state = self._robot.read_once()
        except Exception as exc:
            self._robot = None
            raise DriverError(
                f"robot {self.robot_id!r}: cannot connect to the Franka arm at driver.host {self.host!r}: "
                f"{type(exc).__name__}: {exc}",
                robot=self.robot_id,
                field="host",
                value=self.host,
            ) from exc
        q = np.array(state.q, dtype=float)
        if q.shape != (self.dof,):
            raise DriverError(
                f"robot {self.robot_id!r}: the arm reports {q.size} joints, the config {self.dof}",
                robot=self.robot_id,
                field="joint_names",
            )
        self._meas = (q, np.array(state.dq, dtype=float))
        self.robot_mode = str(state.robot_mode.name)
        self.connects += 1

    def start(self) -> None:
        """Start the 1 kHz loop, holding the measured pose (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        q = self._meas[0].copy()
        with self._lock:
            self._refs.clear()
        self._thread = threading.Thread(
            target=self._run, args=(q,), name=f"wosplan-libfranka-{self.robot_id}", daemon=True
        )
        self._thread.start()

    # -- the 1 kHz loop (own thread) ------------------------------------------------------------------
    def _run(self, q0: np.ndarray) -> None:
        if self.rt_priority is not None:
            from wosplan.dispatch.priority import apply_realtime_priority

            apply_realtime_priority(self.rt_priority, f"libfranka loop {self.robot_id}")
        try:
            self._loop(q0)
        except Exception as exc:
            if not self._stop.is_set():
                self.fault = f"libfranka: {type(exc).__name__}: {exc}"
                self.robot_mode = "faulted"

    def _loop(self, q0: np.ndarray) -> None:
        pf = self.pf
        zero = np.zeros(self.dof)
        refs = self._refs
        ctl = self._robot.start_joint_position_control(pf.ControllerMode.JointImpedance)
        state, _ = ctl.readOnce()
        q0 = np.array(state.q, dtype=float)
        tau = self.clock.now() - DELAY  # the loop's time, on the daemon's clock
        cq, cv, ca = q0, zero, zero  # the last command (at time prev)
        seg = quintic(q0, zero, zero, q0, zero, zero, 1.0)  # holds q0
        seg_t0, seg_T = tau, math.inf
        target = None  # the reference the segment ends on
        stopping = False
        while True:
            state, dur = ctl.readOnce()
            d = max(dur.to_sec(), 0.0)
            self._meas = (np.array(state.q, dtype=float), np.array(state.dq, dtype=float))
            self.control_command_success_rate = float(state.control_command_success_rate)
            self.robot_mode = str(state.robot_mode.name)
            self.cycles += 1
            k = round(d / CYCLE)
            if k > 1:
                self.missed_cycles += k - 1
            now = self.clock.now() - DELAY  # where the loop's time should be
            self.time_lag = now - tau
            prev = tau  # the time of the last command (cq, cv, ca)
            tau += d
            latest = None
            with self._lock:
                at_rest = not np.any(np.abs(cv) > 1e-6) and not np.any(np.abs(ca) > 1e-4)
                # references of a hold at the commanded pose: nothing to move, skip their time
                while (
                    refs
                    and at_rest
                    and refs[0][0] <= now
                    and not refs[0][2].any()
                    and np.allclose(refs[0][1], cq, 0.0, 1e-9)
                ):
                    tau = max(tau, refs[0][0])
                    prev = max(prev, refs[0][0] - d)
                    latest = refs.popleft()
                while refs and refs[0][0] - prev < 2 * CYCLE:  # due already: the next one is the target
                    latest = refs.popleft()
                nxt = refs[0] if refs else None
            if nxt is not None and nxt is not target:
                target = nxt
                seg_t0, seg_T = prev, nxt[0] - prev
                seg = quintic(cq, cv, ca, nxt[1], nxt[2], nxt[3], seg_T)
                stopping = False
            elif nxt is None and latest is not None and latest is not target:
                # the dispatcher is late: aim where the latest reference goes one period on
                target = latest
                t_r, rq, rv, ra = latest
                h = prev + self.period - t_r
                seg_t0, seg_T = prev, self.period
                seg = quintic(cq, cv, ca, rq + rv * h + 0.5 * ra * h * h, rv + ra * h, ra, seg_T)
                stopping = False
            s = tau - seg_t0
            if s <= seg_T:
                cq, cv, ca = _eval(seg, s)
            else:
                # no new reference: coast on the last one, then come to rest
                over = s - seg_T
                p1, v1, a1 = _eval(seg, seg_T)
                if over <= COAST and not stopping:
                    cq, cv, ca = p1 + v1 * over + 0.5 * a1 * over * over, v1 + a1 * over, a1
                elif not stopping:
                    stopping = True
                    Ts = max(0.2, float(np.max(3.0 * np.abs(cv) / self.a_max)))
                    seg = quintic(cq, cv, ca, cq + 0.5 * cv * Ts, zero, zero, Ts)
                    seg_t0, seg_T = prev, Ts
                    cq, cv, ca = _eval(seg, tau - prev)
                else:
                    cq, cv, ca = _eval(seg, seg_T)
            cmd = pf.JointPositions(cq.tolist())
            if self._stop.is_set():
                cmd.motion_finished = True
            ctl.writeOnce(cmd)
            if self._stop.is_set():
                return

    # -- Driver interface (dispatcher thread) -----------------------------------------------------------
    def write(self, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> None:
        self._check()
        if self._thread is None or not self._thread.is_alive():
            raise DriverError(
                f"robot {self.robot_id!r}: the libfranka loop is not running", robot=self.robot_id
            )
        t = self.tick_time  # when the dispatcher evaluated it (its wake-up, not the tick's deadline)
        ref = (
            t,
            np.array(q_ref, dtype=float),
            np.array(qd_ref, dtype=float),
            np.array(qdd_ref, dtype=float),
        )
        with self._lock:
            self._refs.append(ref)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        self._check()
        q, qd = self._meas
        return q.copy(), qd.copy()

    # -- lifecycle --------------------------------------------------------------------------------------
    def _join(self, timeout: float) -> None:
        self._stop.set()
        th = self._thread
        if th is not None:
            th.join(timeout)
        self._thread = None

    def reset(self) -> None:
        """Reconnect, run libfranka's ``automatic_error_recovery`` and hold the measured pose.

        Raises:
            DriverError: the arm is unreachable or the recovery failed (the driver stays faulted).
        """
        self._join(2.0)
        self._robot = None
        try:
            self._connect()
            self._robot.automatic_error_recovery()
            state = self._robot.read_once()
        except DriverError as exc:
            self.fault = exc.message if hasattr(exc, "message") else str(exc)
            raise
        except Exception as exc:
            self.fault = f"libfranka: {type(exc).__name__}: {exc}"
            raise DriverError(
                f"robot {self.robot_id!r}: error recovery failed: {self.fault}", robot=self.robot_id
            ) from exc
        self._meas = (np.array(state.q, dtype=float), np.array(state.dq, dtype=float))
        self.fault = None
        self.start()

    def inject_fault(self, reason: str = "injected fault") -> None:
        """Fault drill: stop the loop (the arm holds), read/write raise until :meth:`reset`."""
        self.fault = reason
        self._join(2.0)

    def close(self) -> None:
        self._join(2.0)
        self._robot = None

    def metrics(self) -> dict[str, Any]:
        """The loop's counters: cycles, missed_cycles (counted from libfranka's durations),
        missed_share, control_command_success_rate, robot_mode, time_lag [s], connects."""
        c, m = self.cycles, self.missed_cycles
        return {
            "cycles": c,
            "missed_cycles": m,
            "missed_share": m / (c + m) if c + m else 0.0,
            "control_command_success_rate": self.control_command_success_rate,
            "robot_mode": self.robot_mode,
            "time_lag": self.time_lag,
            "connects": self.connects,
            "host": self.host,
            "realtime": self.realtime,
        }
