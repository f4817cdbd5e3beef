"""The box through which the planner hands trajectories to a robot's dispatcher.

The planner thread asks for a switch tick (:meth:`TrajectoryBox.reserve`), plans from the
reference state at that tick, and offers the new trajectory (:meth:`TrajectoryBox.offer`). The
dispatcher thread, at each tick, calls :meth:`TrajectoryBox.begin_tick`, which marks the tick as
executed and makes a due pending trajectory active -- all under one lock held only for a few
attribute reads and writes, so the swap is atomic at a tick.

Tick grid: tick ``k`` of a robot is due at ``k / control_hz`` on the robot clock (in lockstep, at
physics step ``k * steps_per_tick``). A tick index is *executed* once ``begin_tick`` ran for it;
ticks are executed in increasing order (a late realtime dispatcher may skip some).

Lockstep holds: in lockstep a reservation is the next not-yet-executed tick, and until it is
offered or released ``begin_tick`` for that tick blocks, so planning time never shows in the
simulated timeline and runs are deterministic.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from wosplan.dispatch.clock import Clock
from wosplan.errors import RobotFaultError, ValidationError
from wosplan.planning.trajectory import Trajectory

__all__ = ["EventFn", "Reservation", "TrajectoryBox"]

EventFn = Callable[[str, "str | None", float, dict[str, Any]], None]
"""``on_event(kind, motion_id, t, info)``: a motion event, see :mod:`wosplan.dispatch.dispatcher`."""

_EPS = 1e-9  # [s] tolerance when comparing switch and tick times


@dataclass(frozen=True)
class Reservation:
    """A promised switch tick.

    token: identifies the reservation. time: the tick's time on the robot clock [s]; the new
    trajectory must start there. state: (4, dof) q, qd, qdd, jerk [rad, /s, /s², /s³] of the
    reference that will be in effect at that tick. index: the tick index.
    """

    token: int
    time: float
    state: np.ndarray
    index: int
    epoch: int


@dataclass
class _Pending:
    time: float
    index: int
    trajectory: Trajectory
    motion_id: str | None


class TrajectoryBox:
    """Active trajectory of one robot, plus the ones waiting to take over at a tick.

    Args:
        dof: joints. initial_q: position held until something is planned [rad].
        control_hz, clock: the dispatcher's tick grid; a :class:`~wosplan.dispatch.dispatcher.Dispatcher`
            binds them at construction if not given here.

    Attributes:
        emit: event callback (set by the dispatcher) used to report pending motions that were
            replaced before they ran (``preempted``).
        fault: set by the dispatcher while the robot is faulted; reservations then raise
            :class:`~wosplan.errors.RobotFaultError`.
    """

    def __init__(
        self,
        dof: int,
        initial_q: np.ndarray,
        *,
        control_hz: float | None = None,
        clock: Clock | None = None,
    ) -> None:
        q = np.asarray(initial_q, dtype=float).reshape(-1)
        if q.size != dof:
            raise ValidationError(f"initial_q has {q.size} entries, expected dof={dof}", field="initial_q")
        self.dof = int(dof)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._active: Trajectory = Trajectory.hold(q)
        self._active_id: str | None = None
        self._pending: list[_Pending] = []
        self._last_index = -1  # highest executed tick index
        self._epoch = 0  # bumped by every change of the planned reference (offer, replace)
        self._holds: dict[int, int] = {}  # token -> tick index (lockstep)
        self._tokens = itertools.count(1)
        self._interrupted = False
        self.emit: EventFn | None = None
        self.fault: str | None = None
        self.control_hz: float | None = None
        self._clock: Clock | None = None
        self._lockstep = False
        self._steps_per_tick = 0
        if control_hz is not None and clock is not None:
            self.bind(control_hz, clock)

    # -- tick grid ------------------------------------------------------------------------------
    def bind(self, control_hz: float, clock: Clock) -> None:
        """Set the tick grid: ``control_hz`` [Hz] on ``clock``.

        Raises:
            ValidationError: in lockstep, if the control period is not a whole number of physics steps.
        """
        if not control_hz > 0:
            raise ValidationError(
                f"control_hz must be > 0, got {control_hz}", field="control_hz", value=control_hz
            )
        self.control_hz = float(control_hz)
        self._clock = clock
        self._lockstep = bool(clock.is_lockstep)
        if self._lockstep:
            dt = clock.physics_dt  # type: ignore[attr-defined]
            n = round(1.0 / (control_hz * dt))
            if n < 1 or abs(n * dt * control_hz - 1.0) > 1e-6:
                raise ValidationError(
                    f"control period 1/{control_hz} Hz must be a whole multiple of physics_dt {dt} s",
                    field="control_hz",
                    value=control_hz,
                )
            self._steps_per_tick = n

    @property
    def steps_per_tick(self) -> int:
        """Physics steps per control tick (lockstep only; 0 in real time)."""
        return self._steps_per_tick

    def tick_time(self, index: int) -> float:
        """Robot time [s] at which tick ``index`` is due."""
        if self._lockstep:
            return self._clock.time_of_step(index * self._steps_per_tick)  # type: ignore[union-attr]
        return index / self.control_hz  # type: ignore[operator]

    def tick_index(self, t: float) -> int:
        """Index of the last tick due at or before ``t`` [s]."""
        return math.floor(t * self.control_hz + 1e-6)  # type: ignore[operator]

    @property
    def last_index(self) -> int:
        """Highest executed tick index (-1 before the first)."""
        return self._last_index

    def next_tick_after(self, t: float) -> tuple[int, float]:
        """The first tick due at or after ``t`` [s] that has not been executed: ``(index, time)``."""
        self._require_bound()
        k = max(self._last_index + 1, math.ceil(t * self.control_hz - 1e-6))  # type: ignore[operator]
        return k, self.tick_time(k)

    def _require_bound(self) -> None:
        if self._clock is None:
            raise ValidationError("the box has no tick grid yet: bind(control_hz, clock) first", field="box")

    # -- planner side ---------------------------------------------------------------------------
    def reserve(self, lead: float = 0.0) -> Reservation:
        """Reserve the switch tick for a new plan and get the reference state there.

        Real time: the first not-executed tick at or after ``now + lead`` [s]. Lockstep: the next
        not-executed tick (``lead`` is ignored), held until :meth:`offer` or :meth:`release`.

        Raises:
            RobotFaultError: the robot is faulted.
        """
        self._require_bound()
        with self._lock:
            if self.fault is not None:
                raise RobotFaultError(f"robot is faulted: {self.fault}", reason=self.fault)
            if self._lockstep:
                k = self._last_index + 1
            else:
                k = max(
                    self._last_index + 1,
                    math.ceil((self._clock.now() + max(lead, 0.0)) * self.control_hz - 1e-6),  # type: ignore[union-attr, operator]
                )
            t = self.tick_time(k)
            traj = self._active
            for p in self._pending:
                if p.time <= t + _EPS:
                    traj = p.trajectory
            token = next(self._tokens)
            if self._lockstep:
                self._holds[token] = k
            epoch = self._epoch
        return Reservation(token=token, time=t, state=traj.state_at(t), index=k, epoch=epoch)

    def offer(self, reservation: Reservation, trajectory: Trajectory, motion_id: str | None) -> bool:
        """Install ``trajectory`` to take over at ``reservation.time``; releases the reservation.

        A pending trajectory that would switch at or after that tick is replaced (newest wins) and
        reported ``preempted`` without having run. Returns False -- nothing installed -- if the tick
        already ran (planning was too slow) or another plan was offered since the reservation (its
        state is stale): reserve again.

        Raises:
            ValidationError: ``trajectory`` does not start at the reservation's time or has the
                wrong dof.
            RobotFaultError: the robot faulted meanwhile.
        """
        if trajectory.dof != self.dof:
            self.release(reservation)
            raise ValidationError(
                f"trajectory has dof {trajectory.dof}, the robot has {self.dof}", field="trajectory"
            )
        if abs(trajectory.start_time - reservation.time) > 1e-9:
            self.release(reservation)
            raise ValidationError(
                f"trajectory starts at {trajectory.start_time} s, "
                f"the reserved tick is at {reservation.time} s",
                field="start_time",
                value=trajectory.start_time,
                bound=reservation.time,
            )
        replaced: list[str | None] = []
        with self._cond:
            self._holds.pop(reservation.token, None)
            self._cond.notify_all()
            if self.fault is not None:
                raise RobotFaultError(f"robot is faulted: {self.fault}", reason=self.fault)
            if reservation.index <= self._last_index or reservation.epoch != self._epoch:
                return False
            keep = [p for p in self._pending if p.index < reservation.index]
            replaced = [p.motion_id for p in self._pending if p.index >= reservation.index]
            keep.append(_Pending(reservation.time, reservation.index, trajectory, motion_id))
            self._pending = keep
            self._epoch += 1
        self._emit_dropped(replaced, "preempted", {"max_tracking_error": 0.0, "ran": False})
        return True

    def release(self, reservation: Reservation) -> None:
        """Drop a reservation without offering (the request was rejected)."""
        with self._cond:
            self._holds.pop(reservation.token, None)
            self._cond.notify_all()

    @property
    def holds(self) -> int:
        """Outstanding lockstep reservations."""
        return len(self._holds)

    # -- dispatcher side ------------------------------------------------------------------------
    def begin_tick(self, t: float, index: int) -> tuple[Trajectory, str | None, list[_Pending] | None] | None:
        """Mark tick ``index`` (time ``t`` [s]) as executed and swap in due pending trajectories.

        Returns ``(active trajectory, its motion id, pending entries that became active at this tick
        or None)`` -- when several became due at once, all but the last were superseded before
        running. In lockstep, blocks while a reservation holds this tick; returns None if
        :meth:`interrupt` was called meanwhile (the tick must not run).
        """
        with self._cond:
            if self._holds:
                while not self._interrupted and any(k <= index for k in self._holds.values()):
                    self._cond.wait(0.1)
                if self._interrupted:
                    return None
            if index > self._last_index:
                self._last_index = index
            swapped = None
            if self._pending and self._pending[0].time <= t + _EPS:
                swapped = []
                while self._pending and self._pending[0].time <= t + _EPS:
                    swapped.append(self._pending.pop(0))
                last = swapped[-1]
                self._active = last.trajectory
                self._active_id = last.motion_id
            return self._active, self._active_id, swapped

    def held(self, index: int) -> bool:
        """Whether a reservation holds tick ``index`` (lockstep)."""
        with self._lock:
            return any(k <= index for k in self._holds.values())

    def interrupt(self) -> None:
        """Make blocked and future :meth:`begin_tick` calls on held ticks return None (shutdown)."""
        with self._cond:
            self._interrupted = True
            self._cond.notify_all()

    def clear_interrupt(self) -> None:
        """Undo :meth:`interrupt` (before a restart)."""
        with self._cond:
            self._interrupted = False

    def replace_active(self, trajectory: Trajectory, motion_id: str | None = None) -> list[str | None]:
        """Make ``trajectory`` active now and drop every pending one; returns the dropped motion ids.

        Used for holds after a fault or reset; invalidates outstanding reservations.
        """
        with self._cond:
            dropped = [p.motion_id for p in self._pending]
            self._pending = []
            self._active = trajectory
            self._active_id = motion_id
            self._epoch += 1
            self._cond.notify_all()
        return dropped

    # -- readers --------------------------------------------------------------------------------
    @property
    def active(self) -> tuple[Trajectory, str | None]:
        """``(trajectory, motion_id)`` currently active."""
        with self._lock:
            return self._active, self._active_id

    @property
    def pending(self) -> list[tuple[float, str | None]]:
        """``(switch time [s], motion_id)`` of each pending trajectory, in switch order."""
        with self._lock:
            return [(p.time, p.motion_id) for p in self._pending]

    def _emit_dropped(self, ids: list[str | None], kind: str, info: dict[str, Any]) -> None:
        emit = self.emit
        if emit is None:
            return
        t = self._clock.now() if self._clock is not None else 0.0
        for mid in ids:
            if mid is not None:
                emit(kind, mid, t, dict(info))
