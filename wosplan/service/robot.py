"""One robot's motion service: validation, IK, planning, preemption and motion bookkeeping.

It sits between the server (which only parses and serialises) and the dispatch layer (which only
samples and sends). Every public method is synchronous and blocking; the server calls the
planning ones on :attr:`RobotService.executor`, a single worker thread per robot
(:class:`~wosplan.service.worker.WorkerThread`), so requests for
one robot are planned one at a time in arrival order and never on the event loop.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wosplan.config.schema import RobotConfig
from wosplan.dispatch.box import Reservation, TrajectoryBox
from wosplan.dispatch.dispatcher import Dispatcher
from wosplan.dispatch.metrics import LatencyHistogram
from wosplan.errors import (
    InfeasibleError,
    RequestCancelledError,
    RobotFaultError,
    SolverError,
    ValidationError,
    WosplanError,
)
from wosplan.kinematics.ik import IKSolver
from wosplan.kinematics.model import RobotModel
from wosplan.kinematics.poses import PoseCache
from wosplan.planning import out_of_reach
from wosplan.planning.inputs import shortest_duration
from wosplan.planning.planner import DEFAULT_QP_SOLVER, Planner, QPSolver, Solution
from wosplan.service.linear import LinearPaths, PathOptions
from wosplan.service.offload import PlanWorker
from wosplan.service.stream import SLOW, StreamClock, StreamTiming, neighbours, tick_count
from wosplan.service.worker import WorkerThread

__all__ = [
    "MOTION_STATUSES",
    "MotionRecord",
    "MoveResult",
    "RobotService",
    "ServiceLimits",
    "retry_lead",
    "stop_target",
    "switch_lead",
]

log = logging.getLogger("wosplan.service")

MOTION_STATUSES = ("active", "succeeded", "preempted", "cancelled", "aborted")
_TERMINAL = frozenset(MOTION_STATUSES[1:])

# -- the switch lead: how far ahead of now a request reserves its switch tick ---------------------
# A plan must be offered before its reserved tick passes (else it is planned again, later). The
# lead covers SWITCH_LEAD_PLANS times a high quantile (SWITCH_LEAD_QUANTILE) of the last
# SWITCH_LEAD_WINDOW plan times, plus SWITCH_LEAD_MARGIN, within [SWITCH_LEAD_MIN, SWITCH_LEAD_MAX]:
# a quantile rather than an average, so that one stalled plan (a CPU hiccup) does not push the
# switch ticks of the next requests far ahead, which would make their first segments short and
# their plans hard. A plan that missed its tick is retried with a longer lead (retry_lead), at
# most OFFER_ATTEMPTS times. In lockstep the tick is held while planning, so the lead never
# matters.
SWITCH_LEAD_INITIAL = 0.003
"""[s] lead of the first request."""
SWITCH_LEAD_MIN = 0.002
"""[s] smallest lead (one control period at 500 Hz)."""
SWITCH_LEAD_MAX = 0.05
"""[s] largest lead, so that a motion never starts much later than its request."""
SWITCH_LEAD_PLANS = 3.0
"""Plan times the lead covers (a plan up to this much slower than the quantile still makes its tick)."""
SWITCH_LEAD_MARGIN = 0.001
"""[s] added to the plan times."""
SWITCH_LEAD_WINDOW = 16
"""Recent plan times the lead is taken from."""
SWITCH_LEAD_QUANTILE = 0.85
"""Quantile of those plan times the lead covers (of 16: the third largest)."""
LATE_RETRY_MARGIN = 0.002
"""[s] added to twice the plan time for the lead of a retry after a missed tick."""
OFFER_ATTEMPTS = 6
"""Plans tried before a request fails with SolverError (the daemon is overloaded)."""

WARM_DONE_MAX = 256
"""Stream timings remembered as having every neighbour built (:meth:`RobotService.idle`)."""


def stop_target(
    q: np.ndarray, v: np.ndarray, a: np.ndarray, lim: Any, control_hz: float
) -> tuple[float, np.ndarray]:
    """The duration [s] and the rest position [rad] a stop from ``(q, v, a)`` aims at (the planner
    then stretches it if some limit needs more time).

    The guess is the velocity that falls from ``v`` (slope ``a``) to rest along a cubic: its
    steepest deceleration is 1.5 |v| / T with ``a`` = 0, so T = 3 |v| / a_max keeps it near half
    the limit, and unwinding an acceleration in progress takes about |a| / j_max more where a jerk
    limit is set. The cubic covers v T / 2 + a T² / 12. At least 0.1 s, on whole ticks, the target
    clipped to the position limits."""
    a_max = np.asarray(lim.a_max, dtype=float)
    T = max(0.1, float(np.max(3.0 * np.abs(v) / a_max)))
    if lim.j_max is not None:
        T += float(np.max(np.abs(a) / np.asarray(lim.j_max, dtype=float)))
    T = math.ceil(T * control_hz - 1e-9) / control_hz
    return T, np.clip(q + 0.5 * v * T + a * (T * T / 12.0), lim.q_min, lim.q_max)


def _all_late(exc: InfeasibleError, T: np.ndarray, t_switch: float) -> InfeasibleError:
    """The error of a timestamped request whose every time had passed at its switch tick: its last
    waypoint was asked for one tick later, which broke a limit. A duration scale means nothing
    for times, so none is offered; the lateness is what the client can fix."""
    n, last = T.size, float(T[-1])
    why = exc.message.split(";")[0]
    details = {k: v for k, v in exc.details.items() if k != "min_scale"}
    return InfeasibleError(
        f"waypoints[{n - 1}].time {last:.6g} s is {t_switch - last:.3f} s before the switch tick at "
        f"{t_switch:.3f} s: every waypoint's time had passed, so the last was planned one control "
        f"period after the switch, and {why}. Send times after the robot's time (the state's time) "
        "by at least the planning lead",
        **details,
        field=f"waypoints[{n - 1}].time",
        late=t_switch - last,
        switch_time=t_switch,
    )


def switch_lead(plan_times: Sequence[float]) -> float:
    """The switch lead [s] for recent plan times [s] (newest last; see the constants above)."""
    recent = sorted(list(plan_times)[-SWITCH_LEAD_WINDOW:])
    if not recent:
        return SWITCH_LEAD_INITIAL
    high = recent[int(SWITCH_LEAD_QUANTILE * (len(recent) - 1))]
    return min(SWITCH_LEAD_MAX, max(SWITCH_LEAD_MIN, SWITCH_LEAD_PLANS * high + SWITCH_LEAD_MARGIN))


def retry_lead(lead: float, plan_time: float) -> float:
    """The lead [s] of a retry after a plan of ``plan_time`` [s] missed the tick ``lead`` [s]
    ahead: never shorter than ``lead``, doubled up to SWITCH_LEAD_MAX, and at least twice the plan
    time plus LATE_RETRY_MARGIN (the replan and the offer must both fit; that need has no cap)."""
    need = 2.0 * plan_time + LATE_RETRY_MARGIN
    return max(lead, min(2.0 * lead, SWITCH_LEAD_MAX), need)


#: Histogram buckets for IK and planning times [s].
_TIME_BUCKETS = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 0.1, 0.2, 0.5, 1.0, 5.0)


@dataclass(frozen=True)
class ServiceLimits:
    """Caps on what one request may ask, and how it is planned.

    max_waypoints: waypoints per request. max_duration: largest single duration [s].
    max_total_duration: largest total motion time [s]. motions_kept: finished motion records kept.
    qp_solver: what solves a joint whose plan would break a limit (:class:`Planner`): ``osqp``
    (default) or ``active-set``.
    stream_timing: ``grid`` (default): waypoint times on control ticks, and a request that
    continues the previous one keeps its schedule (:mod:`wosplan.service.stream`); ``paper``: the
    paper's form (durations count from each request's switch tick), the benchmarks' baseline.
    offload_waypoints: a request with at least this many waypoints is planned in a child process
    (:mod:`wosplan.service.offload`); None: every request in the daemon.
    """

    max_waypoints: int = 10_000
    max_duration: float = 3600.0
    max_total_duration: float = 24 * 3600.0
    motions_kept: int = 1000
    qp_solver: QPSolver = DEFAULT_QP_SOLVER
    stream_timing: str = "grid"
    offload_waypoints: int | None = 500

    def __post_init__(self) -> None:
        if self.stream_timing not in ("grid", "paper"):
            raise ValidationError(
                f"stream_timing must be 'grid' or 'paper', got {self.stream_timing!r}",
                field="stream_timing",
                value=self.stream_timing,
            )


@dataclass
class MotionRecord:
    """A motion's bookkeeping: id, status and timing on the robot clock [s] (its wire form is the
    server's, :func:`wosplan.server.wire.motion_answer`).

    max_tracking_error: the largest |q - q_ref| [rad] seen so far. reason: why it was aborted.
    """

    id: str
    kind: str
    status: str
    start_time: float
    duration: float
    max_tracking_error: float = 0.0
    reason: str | None = None


@dataclass
class MoveResult:
    """What a move (or stop) answers (its wire form is :func:`wosplan.server.wire.move_answer`).

    joint_waypoints: the waypoints planned through [rad], IK's answer for a Cartesian move.
    ik_ms, plan_ms: time spent in IK and in planning [ms]. plan_cpu_ms: the planning thread's CPU
    time while planning [ms] (plan_ms minus it: the thread waited for a CPU). solution: the
    planner's answer. extra: extension fields of the answer (``dropped_waypoints`` of a timed request).
    """

    motion_id: str
    start_time: float
    duration: float
    joint_waypoints: list[list[float]]
    ik_ms: float
    plan_ms: float
    solution: Solution
    extra: dict[str, Any] = field(default_factory=dict)
    plan_cpu_ms: float = 0.0


MotionEventFn = Callable[[str, dict[str, Any]], None]
"""``fn(robot_id, {"id", "status"})`` on every motion status change (called from any thread)."""


class RobotService:
    """The motion service of one robot.

    Args:
        config: the robot's config. dispatcher, box: its dispatch pair (from the runtime).
        limits: request caps. on_motion: status-change callback (the server's ``motion`` topic).
        gripper: the robot's gripper controller, or None. rt_priority: SCHED_FIFO priority of its
        planning thread (None: normal; :func:`~wosplan.dispatch.priority.request_priorities`).
    """

    def __init__(
        self,
        config: RobotConfig,
        dispatcher: Dispatcher,
        box: TrajectoryBox,
        *,
        limits: ServiceLimits | None = None,
        on_motion: MotionEventFn | None = None,
        gripper: Any = None,
        rt_priority: int | None = None,
    ) -> None:
        self.config = config
        self.id = config.id
        self.dispatcher = dispatcher
        self.box = box
        self.limits = limits or ServiceLimits()
        self.on_motion = on_motion
        self.gripper = gripper
        self.model = RobotModel(config)
        self._state_model = RobotModel(config)  # FK for state queries, never shared with IK
        self._state_lock = threading.Lock()
        self.ik = IKSolver(self.model)
        self.poses = PoseCache()  # a stream's repeated poses are parsed once
        options = dict(
            degree=config.degree,
            control_hz=config.control_hz,
            max_waypoints=self.limits.max_waypoints,
            qp_solver=self.limits.qp_solver,
        )
        self.planner = Planner(config.limits, **options)
        # large requests: the same planner in a child process, off the dispatchers' GIL
        self.offload = PlanWorker(config.limits, options, f"robot {config.id}")
        # a stop overtakes the moves posted before it (announce_stop): they see it here
        self._stop_epoch = 0
        self._epoch_lock = threading.Lock()
        self._request_epoch: int | None = None  # the running move's stop epoch (None: a stop's)
        self.planner.interrupt = self.offload.interrupted = self._interrupted
        self.ik.interrupt = functools.partial(self._check_interrupt, "planning")
        self.linear = LinearPaths(
            self.model, self.ik, self.planner, self.limits.max_waypoints, self._planner_for
        )
        self.stream = StreamClock(config.control_hz, grid=self.limits.stream_timing == "grid")
        self._slow_v = (SLOW * np.asarray(config.limits.v_max, dtype=float)).tolist()  # below: slow
        self.executor = WorkerThread(f"wosplan-plan-{config.id}", rt_priority)
        self._ids = itertools.count(1)
        self._motions: OrderedDict[str, MotionRecord] = OrderedDict()
        self._motions_lock = threading.Lock()
        self._cancel_ids: set[str] = set()
        self._latest: str | None = None
        self._warm_seed: tuple[np.ndarray, float] | None = None  # the last stream request's timing
        self._warm_done: set[bytes] = set()  # durations whose neighbours are all built
        self._warm_next: tuple[bytes, int] = (b"", 0)  # the timing idle() builds for, its next neighbour
        # recent plan times [s]: the realtime switch lead follows them (switch_lead)
        self._plan_times: deque[float] = deque(maxlen=SWITCH_LEAD_WINDOW)
        # metrics
        self.requests: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.ik_time = LatencyHistogram(_TIME_BUCKETS)
        self.plan_time = LatencyHistogram(_TIME_BUCKETS)
        self.late_offers = 0
        self._catching_up = False  # the last stream request dropped 2+ waypoints (_plan_timed_tail)

    # -- description ---------------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        """The ``/v1/robots`` entry."""
        c = self.config
        return {
            "id": c.id,
            "model": c.model,
            "dof": c.dof,
            "joint_names": list(c.joint_names),
            "control_hz": c.control_hz,
            "driver": c.driver.kind,
            "ee_frame": c.ee_frame,
            "gripper": None if c.gripper is None else c.gripper.kind,
        }

    # -- moves ------------------------------------------------------------------------------------
    def move_cartesian(
        self,
        waypoints: Sequence[tuple[Any, float | None]],
        on_infeasible: str = "reject",
        *,
        times: Sequence[float] | None = None,
        path: PathOptions | dict[str, Any] | None = None,
        epoch: int | None = None,
    ) -> MoveResult:
        """Move the end effector through ``(pose, duration [s])`` waypoints (poses in the base frame).

        times: the timestamp form (extension): robot-clock times [s] at which to reach each waypoint,
            instead of durations (which are then ignored). Waypoints whose time is not after the
            switch tick (a late request) are dropped; the first kept one absorbs the difference.
        path: extension: :class:`~wosplan.service.linear.PathOptions` (or its dict); ``linear``
            mode keeps the TCP within a bound of the straight segments (:mod:`wosplan.service.linear`).
        epoch: :attr:`stop_epoch` when the request was posted (None: now). A stop announced after
            it (:meth:`announce_stop`) cancels the request until its motion is offered.

        Raises ValidationError, UnreachableError / OutOfWorkspaceError / BranchJumpError,
        InfeasibleError, RobotFaultError, RequestCancelledError. A raised error leaves the active
        motion untouched.
        """
        args = (waypoints, on_infeasible, times, path)
        return self._move("rt-move-cartesian", self._move_cartesian, epoch, *args)

    def move_joint(
        self,
        waypoints: Sequence[tuple[Any, float | None]],
        on_infeasible: str = "reject",
        *,
        times: Sequence[float] | None = None,
        epoch: int | None = None,
    ) -> MoveResult:
        """Move through ``(q [rad] list, duration [s])`` joint waypoints (``times`` and ``epoch``
        as above)."""
        return self._move("rt-move-joint", self._move_joint, epoch, waypoints, on_infeasible, times)

    def stop(self) -> MoveResult:
        """Bring the robot smoothly to rest within its limits; cancels the active motion."""
        return self._counted("stop", self._stop)

    @property
    def stop_epoch(self) -> int:
        """How many stops were announced (:meth:`announce_stop`); a move posted with this number
        (``epoch``) is cancelled by any later one."""
        return self._stop_epoch

    def announce_stop(self) -> None:
        """A stop for this robot was submitted (any thread, before the stop is posted to the
        planning thread): the moves posted before it give up so that it runs next. One not yet
        started answers :class:`RequestCancelledError` at its turn; the one planning ends its plan
        early (a plan in the child: the child is stopped) and answers the same."""
        with self._epoch_lock:
            self._stop_epoch += 1
        self.offload.interrupt()

    def _interrupted(self) -> bool:
        epoch = self._request_epoch
        return epoch is not None and epoch != self._stop_epoch

    def _check_interrupt(self, stage: str) -> None:
        if self._interrupted():
            raise RequestCancelledError(
                f"robot {self.id}: a stop arrived after this request, before its plan was installed, "
                f"and took over; the request was {'not started' if stage == 'queued' else 'not finished'} "
                "and did not move the robot (send it again to move)",
                robot_id=self.id,
                stage=stage,
            )

    def _move(self, kind: str, fn: Callable[..., MoveResult], epoch: int | None, *args: Any) -> MoveResult:
        self._request_epoch = self._stop_epoch if epoch is None else epoch
        try:
            return self._counted(kind, fn, *args)
        finally:
            self._request_epoch = None

    def _counted(self, kind: str, fn: Callable[..., MoveResult], *args: Any) -> MoveResult:
        self.requests[kind] = self.requests.get(kind, 0) + 1
        try:
            return fn(*args)
        except WosplanError as exc:
            self.errors[exc.code] = self.errors.get(exc.code, 0) + 1
            raise

    def _check_count(self, waypoints: Sequence[Any]) -> None:
        n = len(waypoints)
        if n == 0:
            raise ValidationError(
                "waypoints is empty; send at least one waypoint", field="waypoints", count=0
            )
        if n > self.limits.max_waypoints:
            raise ValidationError(
                f"{n} waypoints is more than the cap of {self.limits.max_waypoints}; send at most "
                f"{self.limits.max_waypoints} per request",
                field="waypoints",
                count=n,
                cap=self.limits.max_waypoints,
            )

    def _times(self, times: Sequence[float], n: int) -> np.ndarray:
        if len(times) != n:
            raise ValidationError(f"times has {len(times)} entries for {n} waypoints", field="times")
        T = np.empty(n)
        for i, t in enumerate(times):
            if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) or t < 0:
                raise ValidationError(
                    f"waypoints[{i}].time is {t!r}; it must be a finite robot-clock time >= 0 [s]",
                    field=f"waypoints[{i}].time",
                    waypoint=i,
                )
            if i and t <= T[i - 1]:
                raise ValidationError(
                    f"waypoints[{i}].time {t} is not after waypoints[{i - 1}].time {T[i - 1]}; "
                    "times must increase strictly",
                    field=f"waypoints[{i}].time",
                    waypoint=i,
                )
            T[i] = t
        box = self.dispatcher.box
        horizon = box.tick_time(max(box.last_index, 0)) + self.limits.max_total_duration
        if T[-1] > horizon:
            raise ValidationError(
                f"waypoints[{n - 1}].time {T[-1]} s is more than {self.limits.max_total_duration} s ahead",
                field=f"waypoints[{n - 1}].time",
            )
        return T

    def _durations(self, waypoints: Sequence[tuple[Any, float]]) -> np.ndarray:
        D = np.empty(len(waypoints))
        hz = self.config.control_hz
        d_lo = shortest_duration(hz)
        for i, (_, d) in enumerate(waypoints):
            if isinstance(d, bool) or not isinstance(d, int | float) or not math.isfinite(d) or d <= 0:
                raise ValidationError(
                    f"waypoints[{i}].duration is {d!r}; it must be a finite number > 0 [s]",
                    field=f"waypoints[{i}].duration",
                    waypoint=i,
                )
            if d > self.limits.max_duration:
                raise ValidationError(
                    f"waypoints[{i}].duration {d} s is above the cap of {self.limits.max_duration} s",
                    field=f"waypoints[{i}].duration",
                    waypoint=i,
                )
            if d < d_lo:  # (the planner's own rule, named as the client sent it)
                raise ValidationError(
                    f"waypoints[{i}].duration {d:.6g} s is shorter than one control period of {self.id} "
                    f"({1.0 / hz:.6g} s at {hz:g} Hz); waypoints must be at least one "
                    "dispatcher tick apart",
                    field=f"waypoints[{i}].duration",
                    waypoint=i,
                    value=float(d),
                    bound=1.0 / hz,
                )
            D[i] = d
        if D.sum() > self.limits.max_total_duration:
            raise ValidationError(
                f"total duration {D.sum():.6g} s is above the cap of {self.limits.max_total_duration} s",
                field="waypoints",
            )
        return D

    def _check_fault(self) -> None:
        fault = self.dispatcher.fault
        if fault is not None:
            raise RobotFaultError(
                f"robot {self.id} is faulted ({fault}); POST /v1/robots/{self.id}/reset to recover",
                reason=fault,
            )

    def _move_cartesian(self, waypoints, on_infeasible: str, times, path=None) -> MoveResult:
        self._check_count(waypoints)
        D = self._times(times, len(waypoints)) if times is not None else self._durations(waypoints)
        targets, keys = self.poses.parse([pose for pose, _ in waypoints])
        options = PathOptions.parse(path)
        self._check_fault()
        # (after the request's own errors and the fault: a stop that found the robot faulted
        # took nothing over)
        self._check_interrupt("queued")
        if options.mode == "linear":
            return self._move_linear(targets, D, on_infeasible, options, timed=times is not None)
        t0 = time.perf_counter()
        seed = self.dispatcher.reference()[0]
        W = self.ik.solve_path(targets, seed)
        ik_s = time.perf_counter() - t0
        self.ik_time.observe(ik_s)
        self._check_interrupt("planning")
        # the poses' numbers (R row by row, then p) identify a waypoint across requests: a stream's
        # continuation
        return self._plan_and_offer(
            W, D, on_infeasible, "cartesian", ik_s * 1e3, timed=times is not None, keys=keys
        )

    def _move_linear(
        self, targets, D: np.ndarray, policy: str, options: PathOptions, *, timed: bool
    ) -> MoveResult:
        """Straight segments: the IK march runs here from the reference now and again at the
        reserved tick only if the start there differs (the arm was moving); then plan and check."""
        box = self.dispatcher.box
        self.linear.check_length(float(D[-1] - box.tick_time(max(box.last_index, 0)) if timed else D.sum()))
        t0 = time.perf_counter()
        ref = self.dispatcher.reference()[:3]
        prep = self.linear.prepare(targets, ref, options)
        ik_s = time.perf_counter() - t0
        self.ik_time.observe(ik_s)

        def plan(res: Reservation, kept: np.ndarray, Dp: np.ndarray):
            nonlocal prep
            mine = [targets[int(i)] for i in kept[:, 0]]
            if len(mine) != len(targets) or not np.array_equal(res.state[:3], ref):
                prep = self.linear.prepare(mine, res.state[:3], options)
            return self.linear.plan(prep, res.state[:3], Dp, start_time=res.time, policy=policy)

        index = np.arange(len(targets), dtype=float)[:, None]  # the waypoints a timed request keeps
        return self._plan_and_offer(index, D, policy, "cartesian", ik_s * 1e3, timed=timed, plan=plan)

    def _move_joint(self, waypoints, on_infeasible: str, times) -> MoveResult:
        self._check_count(waypoints)
        D = self._times(times, len(waypoints)) if times is not None else self._durations(waypoints)
        dof = self.config.dof
        W = np.empty((len(waypoints), dof))
        for i, (q, _) in enumerate(waypoints):
            ok = isinstance(q, list | tuple | np.ndarray) and len(q) == dof
            if ok:
                try:
                    row = np.array(
                        [float(v) if not isinstance(v, bool) else float("nan") for v in q], dtype=float
                    )
                except (TypeError, ValueError):
                    ok = False
            if not ok or not np.all(np.isfinite(row)):
                raise ValidationError(
                    f"waypoints[{i}].q must be a list of {dof} finite numbers [rad]",
                    field=f"waypoints[{i}].q",
                    waypoint=i,
                )
            W[i] = row
        self._check_fault()
        self._check_interrupt("queued")
        return self._plan_and_offer(W, D, on_infeasible, "joint", 0.0, timed=times is not None, keys=W)

    def _stop(self) -> MoveResult:
        self._check_fault()
        lim = self.config.limits
        ref = self.dispatcher.reference()
        q, v, a = ref[0], ref[1], ref[2]
        T, target = stop_target(q, v, a, lim, self.config.control_hz)
        with self._motions_lock:
            self._cancel_ids.update(m.id for m in self._motions.values() if m.status == "active")
        return self._plan_and_offer(target[None, :], np.array([T]), "stretch", "stop", 0.0)

    # -- the core: reserve a switch tick, plan from the reference there, offer ------------------
    def _plan_and_offer(
        self,
        W: np.ndarray,
        D: np.ndarray,
        policy: str,
        kind: str,
        ik_ms: float,
        *,
        timed: bool = False,
        plan: Callable[..., tuple[np.ndarray, Solution, dict[str, Any]]] | None = None,
        keys: Sequence[Sequence[float]] | np.ndarray | None = None,
    ) -> MoveResult:
        """Reserve a switch tick, plan from the reference there, offer; retry if the tick passed.

        W: (N, dof) joint waypoints [rad]. D: durations [s], or with ``timed`` the waypoints'
        robot-clock times [s], turned into durations from the reserved tick. keys: the client's
        values of each waypoint (N sequences of numbers), with which a request continues the
        previous one (:class:`~wosplan.service.stream.StreamClock`); None (a stop, a linear
        path): no continuation.
        plan: instead of the planner, ``plan(reservation, W, durations) -> (W, solution, path)``
        (``linear`` mode; its ``path`` report joins the answer).
        """
        t_plan = cpu_plan = 0.0
        lead = switch_lead(self._plan_times)
        W_all = W
        dropped = 0
        path_info = None
        timing: StreamTiming | None = None
        motion_id = ""  # taken at the first offer, kept by its retries: ids count the moves made
        for _attempt in range(OFFER_ATTEMPTS):
            res: Reservation = self.box.reserve(lead)
            try:  # from here on, a failure releases the reserved tick
                if timed:
                    timing = self.stream.times(D, res.index, res.time)
                elif keys is not None:
                    v = res.state[1].tolist()
                    slow = all(abs(x) <= s for x, s in zip(v, self._slow_v, strict=True))
                    timing = self.stream.durations(keys, D, res.index, self._active_latest(), slow=slow)
                if timing is not None:
                    W, Dp, dropped = W_all[timing.keep], timing.durations, timing.dropped
                else:
                    W, Dp = W_all, D
                tp, cp, child_cp = time.perf_counter(), time.thread_time(), self.offload.cpu_s
                if plan is not None:
                    W, sol, path_info = plan(res, W, Dp)
                # a stream is timed like timestamps: when behind, drop its oldest first
                elif policy == "tail" and (timed or (timing is not None and timing.follows)):
                    W, Dp, sol, extra_drop = self._plan_timed_tail(res, W, Dp)
                    dropped += extra_drop
                else:
                    planner = self._planner_for(len(W))
                    sol = planner.plan(res.state[:3], W, Dp, start_time=res.time, policy=policy)
                cpu_plan += self.offload.cpu_s - child_cp  # (the child's: this thread only waited)
            except WosplanError as exc:
                self.box.release(res)
                self._check_interrupt("planning")  # (what a stop's interruption made of the plan)
                if timed and isinstance(exc, InfeasibleError) and float(D[-1]) <= res.time + 1e-9:
                    raise _all_late(exc, D, res.time) from exc
                raise
            except Exception as exc:  # a dependency's numerical failure
                self.box.release(res)
                raise SolverError(f"planning failed: {exc}") from exc
            if self._interrupted():  # planned, but a stop came meanwhile: it goes first
                self.box.release(res)
                self._check_interrupt("planning")
            cpu_plan += time.thread_time() - cp  # read first: the CPU span lies within the wall span
            dt = time.perf_counter() - tp
            t_plan += dt
            motion_id = motion_id or f"{self.id}-{next(self._ids)}"
            record = MotionRecord(motion_id, kind, "active", res.time, float(sol.durations.sum()))
            with self._motions_lock:
                self._motions[motion_id] = record
                self._trim()
            if self.box.offer(res, sol.trajectory, motion_id):
                break
            # too late for the reserved tick (realtime): forget the record, retry with more lead
            with self._motions_lock:
                self._motions.pop(motion_id, None)
            self.late_offers += 1
            lead = retry_lead(lead, dt)
        else:
            raise SolverError("could not install the plan before its switch tick; the daemon is overloaded")
        if timing is not None and keys is not None:
            self.stream.commit(keys, timing, res.index, motion_id)
        else:
            self.stream.forget()
            self._catching_up = False
        # a steady stream's next request will likely differ by a tick of phase or a tail step:
        # idle() builds those structures between requests (not while it catches up: too varied)
        on_grid = timing is not None and timing.ticks is not None
        live = policy == "tail" and on_grid and sol.applied != "stretch"
        self._warm_seed = (sol.durations, sol.tail_extension) if live else None
        self._plan_times.append(dt)
        self.plan_time.observe(t_plan)
        self._latest = motion_id
        self._emit(motion_id, "active")
        extra: dict[str, Any] = {"dropped_waypoints": dropped} if timed else {}
        if path_info is not None:
            extra["path"] = path_info
        return MoveResult(
            motion_id=motion_id,
            start_time=res.time,
            duration=float(sol.durations.sum()),
            joint_waypoints=(W if timed or plan is not None else W_all).tolist(),
            ik_ms=ik_ms,
            plan_ms=t_plan * 1e3,
            plan_cpu_ms=cpu_plan * 1e3,
            solution=sol,
            extra=extra,
        )

    def _planner_for(self, n: int) -> Planner | PlanWorker:
        """What plans ``n`` waypoints: the planning child from ``offload_waypoints`` on, else the
        robot's planner (both take ``plan(initial, waypoints, durations, ...)``)."""
        cap = self.limits.offload_waypoints
        return self.offload if cap is not None and n >= cap else self.planner

    def _plan_timed_tail(self, res: Reservation, W: np.ndarray, D: np.ndarray):
        """The ``tail`` policy for timestamped waypoints (a teleop buffer) and streams (a request
        that follows the running one), a service policy on top of the planner's: rather than
        stretching the whole buffer when the arm is behind it, drop the oldest waypoints, one at a
        time (history the arm can no longer meet on time; the first kept segment gets their time).

        The candidates get the planner's quick looks only (``TailPolicy.looks``): the whole buffer
        its fast-path tails from the stopping bound and one QP at that tail (the buffer as sent
        comes first, exactly on time where it can be); then the buffer without its oldest one, two,
        ... waypoints the fast-path tails, and then their QP looks. The first that solves stands.
        While the stream is well behind (its last request dropped two or more), the whole buffer's
        QP look comes after the fast-path tails of the others: a QP that cannot meet the buffer
        costs more than every other look. A candidate that no plan within the limits can meet
        (:func:`~wosplan.planning.out_of_reach`) gets no look; the whole buffer is tested so only
        while the stream is well behind (a steady stream's request pays nothing for it). Only
        when none solves is the whole buffer planned with every search. A stream that fell behind
        so catches up by dropping at a few fast-path trials, mostly cached products, rather than
        with a stretch search that leaves it further behind.

        Returns ``(W, D, solution, dropped)``.
        """
        init = res.state[:3]
        n = W.shape[0]
        behind, self._catching_up = self._catching_up, False
        order = (
            [("fast", range(n)), ("qp", range(n))]
            if behind
            else [("qp", (0,)), ("fast", range(1, n)), ("qp", range(1, n))]
        )
        sure = self.planner.between_ticks  # (the reach test assumes limits between ticks too)
        cands: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
        for quick, drops in order:
            for drop in drops:
                if drop not in cands:
                    c = (W, D) if drop == 0 else (W[drop:], self._merged(D, drop))
                    test = sure and (drop > 0 or behind)
                    cands[drop] = None if test and out_of_reach(self.planner.limits, init, *c) else c
                if cands[drop] is None:
                    continue
                Wd, Dd = cands[drop]
                with self.planner.tail.looks(quick):
                    sol = self.planner.solve(init, Wd, Dd, start_time=res.time, policy="tail")
                if sol.found:
                    self._catching_up = drop >= 2
                    return Wd, Dd, sol, drop
        return W, D, self.planner.plan(init, W, D, start_time=res.time, policy="tail"), 0

    def _merged(self, D: np.ndarray, drop: int) -> np.ndarray:
        """Durations without the first ``drop`` waypoints: the first kept one gets their time."""
        Dd = D[drop:].copy()
        Dd[0] = D[: drop + 1].sum()
        hz = self.config.control_hz
        ticks = tick_count(float(Dd[0]), hz)
        if ticks is not None:
            Dd[0] = ticks * (1.0 / hz)  # on the grid: the cache's bytes
        return Dd

    def idle(self) -> bool:
        """Idle-time work on the planning thread (the daemon queues it after every move's answer): build
        one QP structure that a live stream's next request will likely need
        (:func:`~wosplan.service.stream.neighbours`, :meth:`Planner.warm`), so that it finds it
        cached. Returns whether it built one (the daemon then queues it again, behind any request).
        First, a planning child that a stop ended is replaced (:meth:`PlanWorker.prestart`)."""
        self.offload.prestart()
        seed = self._warm_seed
        self._warm_seed = None
        if seed is None:
            return False
        key = seed[0].tobytes()
        if key in self._warm_done:
            return False  # (a steady stream: answered here without touching numpy)
        # each neighbour is looked at once per timing, so an evicted one is not rebuilt endlessly
        start = self._warm_next[1] if self._warm_next[0] == key else 0
        near = neighbours(seed[0], seed[1], self.config.control_hz)
        for i in range(start, len(near)):
            if self.planner.warm(near[i]):
                self._warm_seed, self._warm_next = seed, (key, i + 1)  # the rest next time
                return True
        if len(self._warm_done) >= WARM_DONE_MAX:
            self._warm_done.clear()  # (structures may have been evicted since)
        self._warm_done.add(key)
        return False

    def _active_latest(self) -> str | None:
        """The newest motion's id while it is active (a stream's previous request), else None."""
        mid = self._latest
        if mid is None:
            return None
        with self._motions_lock:
            rec = self._motions.get(mid)
            return mid if rec is not None and rec.status == "active" else None

    def _trim(self) -> None:
        """Forget the oldest finished records beyond ``motions_kept`` (under the motions lock)."""
        excess = len(self._motions) - self.limits.motions_kept
        if excess > 0:
            # oldest first, and the scan stops at the excess: a stream past the cap would otherwise
            # walk every kept record on each request
            done = (mid for mid, m in self._motions.items() if m.status in _TERMINAL)
            for mid in list(itertools.islice(done, excess)):
                del self._motions[mid]

    # -- dispatcher events ---------------------------------------------------------------------
    def handle_event(self, kind: str, motion_id: str | None, t: float, info: dict[str, Any]) -> None:
        """Dispatcher event callback (dispatcher or planner thread): update and publish statuses."""
        if motion_id is None:
            return
        status = {"preempted": "preempted", "succeeded": "succeeded", "aborted": "aborted"}.get(kind)
        if status is None:
            return
        with self._motions_lock:
            rec = self._motions.get(motion_id)
            if rec is None or rec.status in _TERMINAL:
                return
            if status == "preempted" and motion_id in self._cancel_ids:
                status = "cancelled"
            self._cancel_ids.discard(motion_id)
            rec.status = status
            rec.max_tracking_error = float(info.get("max_tracking_error", rec.max_tracking_error) or 0.0)
            if "reason" in info:
                rec.reason = str(info["reason"])
        self._emit(motion_id, status)

    def _emit(self, motion_id: str, status: str) -> None:
        fn = self.on_motion
        if fn is not None:
            try:
                fn(self.id, {"id": motion_id, "status": status})
            except Exception:  # never let a subscriber break planning or dispatch
                log.exception("motion event callback failed")

    # -- queries ---------------------------------------------------------------------------------
    def motion(self, motion_id: str) -> MotionRecord | None:
        """A copy of a motion's record (an active one with its tracking error so far), or None if
        unknown (or forgotten)."""
        with self._motions_lock:
            rec = self._motions.get(motion_id)
            if rec is None:
                return None
            out = dataclasses.replace(rec)
        if out.status == "active" and self.dispatcher.active_motion_id == motion_id:
            out.max_tracking_error = max(out.max_tracking_error, self.dispatcher.active_tracking_error)
        return out

    def latest_motion(self) -> dict[str, Any] | None:
        """``{"id", "status"}`` of the newest motion, or None."""
        mid = self._latest
        if mid is None:
            return None
        with self._motions_lock:
            rec = self._motions.get(mid)
            return None if rec is None else {"id": rec.id, "status": rec.status}

    def state(self) -> dict[str, Any]:
        """The ``/state`` answer: time, measured and reference state, pose, motion, fault."""
        d = self.dispatcher
        q, qd, qdd = d.measured()
        ref = d.reference()
        with self._state_lock:
            pose = self._state_model.pose_list(q)
        t = d.last_tick_time
        out: dict[str, Any] = {
            "time": float(t) if math.isfinite(t) else 0.0,
            "q": q.tolist(),
            "qd": qd.tolist(),
            "qdd": qdd.tolist(),
            "q_ref": ref[0].tolist(),
            "qd_ref": ref[1].tolist(),
            "qdd_ref": ref[2].tolist(),
            "pose": pose,
            "motion": self.latest_motion(),
            "fault": d.fault,
        }
        if self.gripper is not None:
            out["gripper"] = self.gripper.state()
        return out

    def trace(self, last: float = 10.0) -> dict[str, Any]:
        """The ``/trace`` answer for the last ``last`` seconds."""
        return self.dispatcher.trace.last(last)

    def reset(self) -> dict[str, Any]:
        """Clear a fault: re-initialise the driver and hold the measured position at rest. A robot
        that is not faulted is left as it is, its motion included."""
        if self.dispatcher.reset():
            self.stream.forget()
        return {"robot_id": self.id, "fault": self.dispatcher.fault}

    def metrics(self) -> dict[str, Any]:
        """Counters and histograms for ``/metrics``."""
        return {
            "requests": dict(self.requests),
            "errors": dict(self.errors),
            "ik_time": self.ik_time.snapshot(),
            "plan_time": self.plan_time.snapshot(),
            "late_offers": self.late_offers,
            "ik_cache_hits": self.ik.cache_hits,
            "ik_cache_misses": self.ik.cache_misses,
            "plan_cache_hits": self.planner.cache_hits,
            "plan_cache_misses": self.planner.cache_misses,
            "plan_cache_warmed": self.planner.warmed,
            "stream_continued": self.stream.continued,
            "dispatcher": self.dispatcher.metrics(),
        }

    def close(self) -> None:
        self.offload.close()  # first: a large plan in progress ends now, not after its seconds
        self.executor.shutdown(wait=True, cancel_futures=True)
