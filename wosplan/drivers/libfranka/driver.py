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
last reference is extrapolated for :data:`COAST` and then brought to rest by :func:`plan_stop`,
within the robot's position, velocity, acceleration and jerk limits. A stop, once begun, runs to
rest: references arriving meanwhile, and the stalled stream's (older than the stop) after it, are
discarded (``dropped_in_stop``), since joining them from the braked state would be a jump.

The loop's time is the robot's: it advances by the durations ``readOnce`` reports (a cycle the
client missed is a longer duration, which the robot bridged by extrapolating), so the commands,
differenced on the robot's clock, have exactly the planned velocity, acceleration and jerk, which
the planner kept within the robot's limits. It starts at the daemon's clock minus the delay; on a
real arm the two clocks run at the same rate. A simulator slower than real time falls behind the
daemon during a motion (``time_lag`` in the metrics; the references wait in a queue, never
dropped: beyond ``max_lag`` the driver faults) and catches up when the arm holds still:
references of a hold at the commanded pose are skipped at once.
Speeding the loop's time up instead scaled the commanded accelerations by the square of the
speed-up, and a plan at the FR3's acceleration limit then tripped libfranka's reflexes.

libfranka's own rate limiter and low-pass filter belong to its callback ``control()`` loop, which
pylibfranka does not expose for joint positions; the references are within the robot's limits by
construction (the planner's QP), so the driver neither clips nor filters them.

Measured q, dq, robot mode and ``control_command_success_rate`` are published after every cycle.
Any libfranka exception (``ControlException`` with the reflex's errors, ``NetworkException``, a
lost connection) ends the loop and faults the driver with libfranka's message; :meth:`reset`
reconnects, runs ``automatic_error_recovery`` and starts a new loop holding the measured pose. It
renews the robot's hand's connection too (``hand``, set by the family): what made the arm fault may
have dropped the hand's connection as well, and the hand reconnects before its next command.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
from collections import deque
from typing import Any

import numpy as np

from wosplan.dispatch.driver import Driver
from wosplan.dispatch.priority import apply_realtime_priority, caller_scheduling_kept
from wosplan.errors import DriverError
from wosplan.planning.limits import JointLimits

__all__ = ["COAST", "CYCLE", "DELAY", "MAX_LAG", "LibfrankaDriver", "Stop", "plan_stop", "quintic"]

CYCLE = 0.001
"""[s] libfranka's control period."""
DELAY = 0.013
"""[s] how far the commanded reference runs behind the daemon's clock: one 10 ms dispatcher period
plus 3 ms for a late tick, so the segment's end reference has normally arrived."""
COAST = 0.02
"""[s] how long the last reference is extrapolated when no new one comes, before stopping."""
MAX_LAG = 0.5
"""[s] how far the newest reference may run ahead of the loop's time. A simulator slower than real
time falls behind the dispatcher during a motion and catches up while the arm holds; beyond this
the driver faults (the references are never dropped, which would cut the path)."""


def quintic(
    p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray, v1: np.ndarray, a1: np.ndarray, T: float
) -> np.ndarray:
    """Coefficients (6, dof) of the quintic from (p0, v0, a0) to (p1, v1, a1) over ``T`` [s]."""
    T2, T3 = T * T, T * T * T
    c = np.empty((6, *np.shape(p0)))
    c[0], c[1], c[2] = p0, v0, 0.5 * a0
    d = p1 - p0 - v0 * T - 0.5 * a0 * T2
    e = v1 - v0 - a0 * T
    f = a1 - a0
    c[3] = (10 * d - 4 * e * T + 0.5 * f * T2) / T3
    c[4] = (-15 * d + 7 * e * T - f * T2) / (T3 * T)
    c[5] = (6 * d - 3 * e * T + 0.5 * f * T2) / (T3 * T2)
    return c


def _eval(c: np.ndarray, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))
    v = c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))
    a = 2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))
    return p, v, a


# durations tried for a stop [s], shortest first, and where each is checked (fractions of it)
_STOP_T = np.geomspace(0.002, 4.0, 48)[:, None]  # 17 % apart
_STOP_S = np.linspace(0.0, 1.0, 33)[:, None, None]
_STOP_MARGIN = 0.98  # the samples' peak may sit between two of them


class Stop:
    """A stop to rest: per joint, the quintic ``coeffs[:, j]`` over ``T[j]`` [s], then holding its end.

    ``worst`` is the largest share of a velocity, acceleration or jerk limit the samples reach
    (<= 1 when ``within_limits``); ``within_limits`` also means it stays in [q_min, q_max].
    """

    def __init__(self, coeffs: np.ndarray, T: np.ndarray, worst: float, within_limits: bool) -> None:
        self.coeffs, self.T, self.worst, self.within_limits = coeffs, T, worst, within_limits

    @property
    def duration(self) -> float:
        return float(self.T.max())

    @property
    def target(self) -> np.ndarray:
        return self.sample(self.duration)[0]

    def sample(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, qd, qdd)`` at ``s`` [s] after the stop began."""
        return _eval(self.coeffs, np.minimum(max(s, 0.0), self.T))


def plan_stop(q: np.ndarray, v: np.ndarray, a: np.ndarray, limits: Any) -> Stop:
    """The shortest stop from the commanded state (q, v, a) that keeps every joint's position in
    [q_min, q_max] and its velocity, acceleration and jerk within ``limits`` (a JointLimits).

    Each joint brakes on its own (a stop after a stall need not keep the path): for each duration T
    of a grid, a quintic to rest at ``q + v T/2 + a T²/12`` (the end of a cubic velocity from (v, a)
    to rest: it goes on with the current deceleration and does not reverse), clipped to the
    position limits; the joint takes the shortest T whose samples stay within every limit. A state
    from which no such stop exists (the plan broke a limit) gets the least violating one:
    position first, then the largest share of a limit.
    """
    q, v, a = (np.asarray(x, dtype=float) for x in (q, v, a))
    T = _STOP_T  # (K, 1)
    end = np.clip(q + v * T / 2 + a * T * T / 12, limits.q_min, limits.q_max)  # (K, dof)
    z = np.zeros_like(end)
    qq, vv, aa = (np.broadcast_to(x, end.shape) for x in (q, v, a))
    c = quintic(qq, vv, aa, end, z, z, T)  # (6, K, dof)
    s = _STOP_S * T  # (N, K, 1)
    p, vs, acc = _eval(c, s)
    jerk = 6 * c[3] + s * (24 * c[4] + s * 60 * c[5])
    share = np.maximum(np.abs(vs).max(0) / limits.v_max, np.abs(acc).max(0) / limits.a_max)
    if limits.j_max is not None:
        share = np.maximum(share, np.abs(jerk).max(0) / limits.j_max)
    out = np.maximum(np.maximum(p.max(0) - limits.q_max, limits.q_min - p.min(0)), 0.0)  # (K, dof)
    # a longer cubic velocity braking at a reverses: never a candidate
    share = np.where((v * a < 0) & (T * np.abs(a) > 3 * np.abs(v)), np.inf, share)
    # the start state's own share (braking at the limit already) is no sampling error
    own = np.maximum(np.abs(v) / limits.v_max, np.abs(a) / limits.a_max)
    ok = ((share <= _STOP_MARGIN) | ((share <= own * (1 + 1e-12)) & (own <= 1.0))) & (out <= 1e-12)
    k = np.where(ok.any(0), ok.argmax(0), np.lexsort((share, out), axis=0)[0])
    cols = np.arange(q.shape[0])
    return Stop(
        c[:, k, cols], T[k, 0], float(share[k, cols].max()), bool(ok[k, cols].all())
    )


class LibfrankaDriver(Driver):
    """One Franka arm through pylibfranka.

    Args:
        robot_id: the robot's id (for messages). dof: 7. host: the robot's (or franka-sim's)
            address. realtime: ``"enforce"`` (libfranka's default: the process needs a real-time
            kernel and scheduling) or ``"ignore"``. clock: the daemon's robot clock (``now()``).
        control_hz: the dispatcher's rate [Hz]. limits: the robot's JointLimits, kept by the stop
            after a stall (:func:`plan_stop`). pf: the pylibfranka module. rt_priority: SCHED_FIFO
            priority of the loop thread (None: normal). max_lag: [s] how far the loop may fall
            behind the dispatcher before the driver faults (:data:`MAX_LAG`).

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
        limits: JointLimits,
        pf: Any,
        rt_priority: int | None = None,
        max_lag: float = MAX_LAG,
    ) -> None:
        self.robot_id = robot_id
        self.dof = int(dof)
        self.host = host
        self.realtime = realtime
        self.clock = clock
        self.control_hz = float(control_hz)
        self.period = 1.0 / self.control_hz
        self.limits = limits
        self.max_lag = float(max_lag)
        self.pf = pf
        self.rt_priority = rt_priority
        self.fault = None
        self._lock = threading.Lock()
        # references not yet reached, (t [s], q, qd, qdd), oldest first; bounded by max_lag (write)
        self._refs: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._loop_time = math.inf  # the loop's time [s] (published by the loop; inf: not started)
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
        self.max_time_lag = 0.0
        self.stops = 0  # stops planned after a stall
        self.dropped_in_stop = 0  # references that arrived while a stop ran (discarded)
        self.connects = 0
        self.hand: Any = None  # the robot's FrankaHand, renewed by reset (set by the family)
        self._connect()

    # -- connection -----------------------------------------------------------------------------
    def _connect(self) -> None:
        pf = self.pf
        rt = pf.RealtimeConfig.kEnforce if self.realtime == "enforce" else pf.RealtimeConfig.kIgnore
        try:
            with caller_scheduling_kept():
                self._robot = pf.Robot(self.host, rt)
            state = self._robot.read_once()
        except Exception as exc:
            self._robot = None
            raise DriverError(
                f"robot {self.robot_id!r}: cannot connect to the Franka arm at driver.host {self.host!r}: "
                f"{type(exc).__name__}: {exc}",
                robot_id=self.robot_id,
                field="host",
                value=self.host,
            ) from exc
        q = np.array(state.q, dtype=float)
        if q.shape != (self.dof,):
            raise DriverError(
                f"robot {self.robot_id!r}: the arm reports {q.size} joints, the config {self.dof}",
                robot_id=self.robot_id,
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
        try:  # where the arm stands now (it may have been moved by hand since the connection)
            state = self._robot.read_once()
            self._meas = (np.array(state.q, dtype=float), np.array(state.dq, dtype=float))
        except Exception as exc:
            raise DriverError(
                f"robot {self.robot_id!r}: cannot read the Franka arm at {self.host!r}: "
                f"{type(exc).__name__}: {exc}",
                robot_id=self.robot_id,
            ) from exc
        q = self._meas[0].copy()
        with self._lock:
            self._refs.clear()
        self._loop_time = math.inf
        self._thread = threading.Thread(
            target=self._run, args=(q,), name=f"wosplan-libfranka-{self.robot_id}", daemon=True
        )
        self._thread.start()

    # -- the 1 kHz loop (own thread) ------------------------------------------------------------------
    def _run(self, q0: np.ndarray) -> None:
        # the loop's priority is the cell's choice (rt_priority), else libfranka's own: the highest
        # SCHED_FIFO priority where the OS allows it, which it gives the thread that connects (the
        # loop used to inherit it from there; the connecting thread is restored, the loop keeps it)
        prio = self.rt_priority
        if prio is None:
            with contextlib.suppress(OSError, AttributeError):  # refused, or not Linux: as libfranka
                top = os.sched_get_priority_max(os.SCHED_FIFO)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(top))
        else:
            apply_realtime_priority(prio, f"libfranka loop {self.robot_id}")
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
        seg_Tj: np.ndarray | None = None  # a stop's per-joint durations [s]
        target = None  # the reference the segment ends on
        stopping = False
        stop_t0 = -math.inf  # when the running stop began [s]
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
            self.max_time_lag = max(self.max_time_lag, self.time_lag)
            prev = tau  # the time of the last command (cq, cv, ca)
            tau += d
            self._loop_time = tau
            latest = None
            with self._lock:
                at_rest = not np.any(np.abs(cv) > 1e-6) and not np.any(np.abs(ca) > 1e-4)
                # a stop runs to rest, and the stalled stream's references (older than the stop)
                # are not resumed after it: the braked arm no longer follows them, and a segment
                # back to one in the few ms left would break the acceleration and jerk limits
                while refs and stopping and (not at_rest or refs[0][0] <= stop_t0):
                    refs.popleft()
                    self.dropped_in_stop += 1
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
                seg, seg_Tj = quintic(cq, cv, ca, nxt[1], nxt[2], nxt[3], seg_T), None
                stopping = False
            elif nxt is None and latest is not None and latest is not target:
                # the dispatcher is late: aim where the latest reference goes one period on
                target = latest
                t_r, rq, rv, ra = latest
                h = prev + self.period - t_r
                seg_t0, seg_T = prev, self.period
                seg = quintic(cq, cv, ca, rq + rv * h + 0.5 * ra * h * h, rv + ra * h, ra, seg_T)
                seg_Tj = None
                stopping = False
            s = tau - seg_t0
            if s <= seg_T:
                cq, cv, ca = _eval(seg, s if seg_Tj is None else np.minimum(s, seg_Tj))
            else:
                # no new reference: coast on the last one, then come to rest
                over = s - seg_T
                p1, v1, a1 = _eval(seg, seg_T)
                if over <= COAST and not stopping:
                    cq, cv, ca = p1 + v1 * over + 0.5 * a1 * over * over, v1 + a1 * over, a1
                elif not stopping:
                    stopping = True
                    stop = plan_stop(cq, cv, ca, self.limits)
                    self.stops += 1
                    seg, seg_t0, seg_T, seg_Tj = stop.coeffs, prev, stop.duration, stop.T
                    stop_t0 = prev
                    cq, cv, ca = stop.sample(tau - prev)
                else:
                    cq, cv, ca = _eval(seg, seg_Tj)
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
                f"robot {self.robot_id!r}: the libfranka loop is not running", robot_id=self.robot_id
            )
        t = self.tick_time  # when the dispatcher evaluated it (its wake-up, not the tick's deadline)
        ref = (
            t,
            np.array(q_ref, dtype=float),
            np.array(qd_ref, dtype=float),
            np.array(qdd_ref, dtype=float),
        )
        with self._lock:
            lag = self.lag_ahead(t)
            if lag > self.max_lag:
                # dropping references would cut the path; stop instead (the loop brakes)
                self._refs.clear()
                self.fault = (
                    f"libfranka: the 1 kHz loop is {lag:.3f} s behind the dispatcher (more than "
                    f"{self.max_lag:g} s): the robot or its simulator runs slower than real time"
                )
                self.robot_mode = "faulted"
                raise DriverError(
                    f"robot {self.robot_id!r}: {self.fault}", robot_id=self.robot_id, lag=lag,
                    max_lag=self.max_lag,
                )
            self._refs.append(ref)

    def lag_ahead(self, t: float) -> float:
        """[s] how far a reference at ``t`` runs ahead of where the loop is (0 before it starts)."""
        return max(0.0, t - DELAY - self._loop_time)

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
        """Reconnect, run libfranka's ``automatic_error_recovery`` and hold the measured pose; the
        hand (if any) connects anew before its next command.

        Raises:
            DriverError: the arm is unreachable or the recovery failed (the driver stays faulted).
        """
        if self.hand is not None:
            self.hand.renew()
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
                f"robot {self.robot_id!r}: error recovery failed: {self.fault}", robot_id=self.robot_id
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
            "max_time_lag": self.max_time_lag,
            "queued": len(self._refs),
            "stops": self.stops,
            "dropped_in_stop": self.dropped_in_stop,
            "connects": self.connects,
            "host": self.host,
            "realtime": self.realtime,
        }
