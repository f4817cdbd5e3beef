"""The server's state around one cell, shared by the HTTP routes (:mod:`wosplan.server.app`) and
the WebSocket (:mod:`wosplan.server.ws`): executors, counters, the motion-event fan-out and the
operations both transports submit."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import orjson
from starlette.responses import Response

from wosplan.errors import ClockModeError, NoGripperError, ValidationError
from wosplan.runtime.heap import GcPauses
from wosplan.server.config import MAX_STATE_FRAMES, MAX_WS_CONNECTIONS
from wosplan.server.errors import JSON_TYPE
from wosplan.server.metrics import ServerCounters
from wosplan.server.wire import move_answer
from wosplan.service.cell import CellService
from wosplan.service.robot import RobotService
from wosplan.service.worker import WorkerThread

__all__ = ["Daemon", "StateTimers", "dumps", "json_response"]

access_log = logging.getLogger("wosplan.access")
log = logging.getLogger("wosplan.server.daemon")

_ORJSON_OPTS = orjson.OPT_SERIALIZE_NUMPY
#: Seconds after a move's answer reaches the event loop before its idle-time work is queued on the
#: robot's planning thread (:meth:`RobotService.idle`): the loop sends the answer meanwhile.
IDLE_AFTER_S = 0.001
#: Motion events queued for lazy listeners only before the loop is woken anyway (a bound, should
#: a batched subscription's rate be very low).
MOTION_LAZY_MAX = 256
#: Marks a robot operation's own thread while it runs (its motion events wake nobody).
_operation = threading.local()


def dumps(obj: Any) -> bytes:
    """JSON bytes (numpy values serialised natively; NaN becomes null so the output is valid JSON)."""
    return orjson.dumps(obj, option=_ORJSON_OPTS)


def json_response(obj: Any, status: int = 200) -> Response:
    """A JSON answer serialised once with orjson (no re-validation on the hot path)."""
    return Response(dumps(obj), status_code=status, media_type=JSON_TYPE)


class _Timer:
    """One rate's timer of :class:`StateTimers`: a callback rescheduled on the loop's clock."""

    __slots__ = ("deadline", "due", "handle", "loop", "period")

    def __init__(self, loop: asyncio.AbstractEventLoop, rate_hz: float) -> None:
        self.loop = loop
        self.period = 1.0 / rate_hz
        self.due: dict[Hashable, Callable[[], None]] = {}
        self.deadline = loop.time() + self.period
        self.handle = loop.call_at(self.deadline, self.tick)

    def first(self, key: Hashable) -> None:
        fn = self.due.get(key)
        if fn is not None:
            fn()

    def tick(self) -> None:
        for fn in list(self.due.values()):
            try:
                fn()
            except Exception:  # one subscriber's failure must not stop the others' frames
                log.exception("a state subscriber failed")
        self.deadline += self.period
        now = self.loop.time()
        if self.deadline < now - self.period:  # fell behind (loop busy): skip, do not burst
            self.deadline = now
        self.handle = self.loop.call_at(self.deadline, self.tick)


class StateTimers:
    """The clock of every ``state`` subscription of the daemon (event loop only): one timer per
    rate, each of whose periods calls every callback subscribed at that rate, in one loop
    wake-up (a callback only marks a frame due: the connection's writer builds it when it can
    send it). So a subscription costs one call per period, not a task and a timer of its own.

    Each callback stands for one frame per period (a plain subscription's robot, or a batch):
    :meth:`frames_hz` is what they all ask for, the figure the daemon's budget bounds.
    """

    def __init__(self) -> None:
        self._timers: dict[float, _Timer] = {}

    def add(self, rate_hz: float, key: Hashable, fn: Callable[[], None]) -> None:
        """Call ``fn()`` soon and then every period of ``rate_hz`` until :meth:`remove`."""
        timer = self._timers.get(rate_hz)
        if timer is None:
            timer = self._timers[rate_hz] = _Timer(asyncio.get_running_loop(), rate_hz)
        timer.due[key] = fn
        # the first frame at once, not up to a period later; after what the loop has queued (the
        # subscribe's reply, on a robot's lane), and only while still subscribed
        timer.loop.call_soon(timer.first, key)

    def remove(self, rate_hz: float, key: Hashable) -> None:
        timer = self._timers.get(rate_hz)
        if timer is None or timer.due.pop(key, None) is None or timer.due:
            return
        timer.handle.cancel()
        del self._timers[rate_hz]

    def frames_hz(self) -> float:
        """State frames per second all subscriptions ask for [1/s]."""
        return sum(rate * len(timer.due) for rate, timer in self._timers.items())

    def __len__(self) -> int:
        """Timers running (one per rate in use)."""
        return len(self._timers)


class Daemon:
    """The server's state around one :class:`CellService` (shared by HTTP routes and WebSockets).

    Attributes:
        cell: the cell service. token: bearer token or None. max_body_bytes: body/frame cap [bytes].
        max_ws_connections: WebSockets open at once. max_state_frames: the budget of state frames
        per second that all WebSocket ``state`` subscriptions together may ask for [1/s].
        state_timers: their clock. counters: request and WebSocket counters. loop: the event loop
        (set in the lifespan).
    """

    def __init__(
        self,
        cell: CellService,
        *,
        token: str | None,
        max_body_bytes: int,
        max_rate_hz: float,
        max_ws_connections: int = MAX_WS_CONNECTIONS,
        max_state_frames: float = MAX_STATE_FRAMES,
    ) -> None:
        self.cell = cell
        self.token = token
        self.origin_guard: Any = None  # the app's OriginGuard (wosplan.server.origin), set by create_app
        self.max_body_bytes = int(max_body_bytes)
        self.max_rate_hz = float(max_rate_hz)
        self.max_ws_connections = int(max_ws_connections)
        self.max_state_frames = float(max_state_frames)
        self.state_timers = StateTimers()
        self.counters = ServerCounters()
        self.gc_pauses = GcPauses()  # timing while the app's lifespan runs
        self.loop: asyncio.AbstractEventLoop | None = None
        self.query_executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="wosplan-query")
        self.sim_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wosplan-sim")
        self._gripper_executors: dict[str, WorkerThread] = {}
        self.paused = False
        self.motion_listeners: set[Callable[[str, bytes], None]] = set()
        # listeners that collect the queued events themselves (:meth:`publish_motion`, from a
        # batched WebSocket subscription's period): their events wake nobody
        self.motion_lazy: set[Callable[[str, bytes], None]] = set()
        self._motion_queue: deque[tuple[str, dict[str, Any]]] = deque()
        self._motion_lock = threading.Lock()
        self._motion_wake = False  # a publish_motion is scheduled on the loop
        self._state_cache: dict[str, tuple[float, bytes]] = {}
        # robots with an idle step queued: one at a time each (every move's answer queues one; a
        # step that built something queues the next), so a request waits behind one build at most
        self._idle_queued: set[str] = set()
        self._idle_lock = threading.Lock()
        self.closing = False
        self.ws_connections: set[Any] = set()  # open WebSockets (closed at shutdown)

    # -- motion events (from dispatcher / planner threads) --------------------------------------
    def on_motion_threadsafe(self, robot_id: str, event: dict[str, Any]) -> None:
        """``CellService.on_motion``: hand the event to the loop without waiting (never blocks).

        Events queue in arrival order and one loop wake-up publishes all that are queued. Events a
        robot operation emits on its own thread (the new motion's ``active`` in the middle of a
        request) wait until it returns: a loop woken then would take the GIL from the request. With
        nobody subscribed nothing is queued; with only lazy listeners (:attr:`motion_lazy`) the
        loop is not woken (unless :data:`MOTION_LAZY_MAX` wait): they publish at their own pace."""
        if self.loop is None or self.closing or not self.motion_listeners:
            return
        self._motion_queue.append((robot_id, dict(event)))
        if not getattr(_operation, "running", False) and self._wake_needed():
            self._wake_motion()

    def _wake_needed(self) -> bool:
        return not self.motion_listeners <= self.motion_lazy or len(self._motion_queue) >= MOTION_LAZY_MAX

    def _wake_motion(self) -> None:
        """Schedule one :meth:`publish_motion` on the loop unless one is pending (any thread)."""
        with self._motion_lock:
            if self._motion_wake:
                return
            self._motion_wake = True
        try:
            self.loop.call_soon_threadsafe(self.publish_motion)  # type: ignore[union-attr]
        except RuntimeError:  # the loop closed (shutdown): nobody will publish these
            with self._motion_lock:
                self._motion_wake = False
            self._motion_queue.clear()

    def publish_motion(self) -> None:
        """Publish every queued motion event (on the loop)."""
        with self._motion_lock:
            self._motion_wake = False
        queue = self._motion_queue
        while queue:
            robot_id, event = queue.popleft()
            if not self.motion_listeners:
                continue
            frame = dumps({"topic": "motion", "robot_id": robot_id, "data": event})
            for listener in list(self.motion_listeners):
                try:
                    listener(robot_id, frame)
                except Exception:  # one transport's failure must not keep events from the others
                    log.exception("a motion listener failed")

    def _run_operation(self, fn: Callable[[], Any]) -> Any:
        """Run a robot operation on its executor's thread; what it emitted goes out as it returns
        (also when nobody waits for its answer any more)."""
        _operation.running = True
        try:
            return fn()
        finally:
            _operation.running = False
            if self._motion_queue and self._wake_needed():
                self._wake_motion()

    # -- state ------------------------------------------------------------------------------------
    def state_json(self, svc: RobotService, max_age: float = 0.001) -> bytes:
        """The robot's state as JSON, shared by every caller within ``max_age`` [s] of wall time."""
        now = time.monotonic()
        hit = self._state_cache.get(svc.id)
        if hit is not None and now - hit[0] <= max_age:
            return hit[1]
        data = dumps(svc.state())
        self._state_cache[svc.id] = (now, data)
        return data

    # -- operations shared by HTTP and WebSocket ------------------------------------------------
    def gripper_executor(self, robot_id: str) -> WorkerThread:
        """The robot's gripper thread (created on first use; never the arm's planning thread)."""
        ex = self._gripper_executors.get(robot_id)
        if ex is None:
            ex = WorkerThread(f"wosplan-gripper-{robot_id}")
            self._gripper_executors[robot_id] = ex
        return ex

    def submit(self, svc: RobotService, kind: str, body: Any) -> asyncio.Future[dict[str, Any]]:
        """Start a robot operation now (arrival order) on its thread; the future is its wire dict.

        ``kind``: ``rt-move-cartesian``, ``rt-move-joint``, ``stop``, ``gripper`` or ``reset``.
        A robot without a gripper is refused here; the service validates the rest.
        """
        loop = asyncio.get_running_loop()
        fn: Callable[[], dict[str, Any]]
        executor: WorkerThread = svc.executor
        # (a move carries the stops announced so far: a later stop overtakes it, see announce_stop)
        if kind == "rt-move-cartesian":
            args = body.service_args()
            fn = functools.partial(
                _as_dict,
                svc.move_cartesian,
                args,
                body.on_infeasible,
                times=body.times(),
                path=body.path_options(),
                epoch=svc.stop_epoch,
            )
        elif kind == "rt-move-joint":
            args = body.service_args()
            fn = functools.partial(
                _as_dict, svc.move_joint, args, body.on_infeasible, times=body.times(), epoch=svc.stop_epoch
            )
        elif kind == "stop":
            svc.announce_stop()
            fn = functools.partial(_as_dict, svc.stop)
        elif kind == "reset":
            fn = svc.reset
        elif kind == "gripper":
            gripper = svc.gripper
            if gripper is None:
                raise NoGripperError(
                    f"robot {svc.id} has no gripper; only robots whose /v1/robots entry names a gripper "
                    "accept gripper commands",
                    robot_id=svc.id,
                )
            fn = functools.partial(gripper.command, body.action, body.width, body.force)
            executor = self.gripper_executor(svc.id)
        else:  # pragma: no cover - routes only pass the kinds above
            raise ValidationError(f"unknown operation {kind!r}", field="type")
        fut: asyncio.Future[dict[str, Any]] = loop.create_future()
        moves = kind in ("rt-move-cartesian", "rt-move-joint")
        idle = functools.partial(self._queue_idle, executor, svc) if moves else None
        # one queue put here and one call_soon_threadsafe back: the whole hand-over (WorkerThread)
        done = functools.partial(_hand_back, loop, functools.partial(_settle, loop, fut, idle))
        executor.post(functools.partial(self._run_operation, fn), done, fut)
        return fut

    def _queue_idle(self, executor: WorkerThread, svc: RobotService) -> None:
        """Queue one idle-time step of ``svc`` on its thread unless one is queued (loop or thread)."""
        with self._idle_lock:
            if svc.id in self._idle_queued:
                return  # the queued step reads the newest timing when it runs
            self._idle_queued.add(svc.id)
        try:
            executor.post(functools.partial(self._idle, executor, svc))
        except RuntimeError:  # the executor shut down meanwhile: nothing to prepare
            with self._idle_lock:
                self._idle_queued.discard(svc.id)

    def _idle(self, executor: WorkerThread, svc: RobotService) -> None:
        with self._idle_lock:
            self._idle_queued.discard(svc.id)
        try:
            more = svc.idle()
        except Exception:  # preparation only: a failure must not reach anyone's request
            log.exception("idle-time preparation failed for %s", svc.id)
            return
        if more:  # one build per turn: a request that arrives meanwhile waits for one build at most
            self._queue_idle(executor, svc)

    def record(
        self,
        robot_id: str | None,
        kind: str,
        transport: str,
        outcome: str,
        t0: float,
        result: dict[str, Any] | None = None,
        status: int | None = None,
        path: str | None = None,
    ) -> None:
        """Count and log one request (one structured ``key=value`` line on ``wosplan.access``).

        ``kind`` must come from a fixed set (a route's name, a message type); what a client chose
        freely goes to the log only (``path``: an HTTP path no route matched). A robot id the cell
        does not know is counted without a robot: every counter label stays within what the
        daemon serves, however many different ids or paths clients send."""
        known = robot_id if isinstance(robot_id, str) and robot_id in self.cell.robots else None
        self.counters.count(known, kind, transport, outcome)
        if not access_log.isEnabledFor(logging.INFO):
            return
        parts = [f"robot={_loggable(robot_id)}", f"type={kind}", f"transport={transport}"]
        parts.append(f"outcome={outcome}")
        if path is not None:
            parts.append(f"path={_loggable(path)}")
        if status is not None:
            parts.append(f"status={status}")
        parts.append(f"ms={(time.perf_counter() - t0) * 1e3:.3f}")
        if result is not None:
            timing = result.get("timing")
            if timing:
                parts.append(f"plan_ms={timing['plan_ms']:.3f} ik_ms={timing['ik_ms']:.3f}")
            if "motion_id" in result:
                parts.append(f"motion={result['motion_id']}")
        access_log.info(" ".join(parts))

    # -- lockstep clock ---------------------------------------------------------------------------
    def runner(self) -> Any:
        """The lockstep runner; raises ClockModeError (409) on a realtime daemon."""
        runner = self.cell.runtime.runner if self.cell.is_lockstep else None
        if runner is None:
            raise ClockModeError(
                "this daemon runs on the realtime clock; /v1/sim/advance, /pause and /resume need "
                "a lockstep daemon (wosplan serve --clock lockstep)",
                clock="realtime",
            )
        return runner

    def sim_info(self) -> dict[str, Any]:
        """``GET /v1/sim``: clock mode, robot-clock time [s], whether the lockstep clock is paused."""
        lockstep = self.cell.is_lockstep
        return {
            "clock": "lockstep" if lockstep else "realtime",
            "time": float(self.cell.now()),
            "paused": bool(lockstep and self.paused),
        }

    def close(self) -> None:
        """Shut the server's own executors down (joins their threads)."""
        for ex in (self.query_executor, self.sim_executor, *self._gripper_executors.values()):
            ex.shutdown(wait=True, cancel_futures=True)


def _loggable(value: object, cap: int = 80) -> str:
    """A client's string for one log field: ``-`` for none, else its first ``cap`` characters (a
    frame may carry a megabyte of robot id), as their repr when they are not plain text."""
    if value is None or (isinstance(value, str) and not value):
        return "-"
    if not isinstance(value, str):
        value = repr(value)[: cap + 1]
    cut, value = len(value) > cap, value[:cap]
    text = value if value.isprintable() and " " not in value else repr(value)
    return text + "..." if cut else text


def _as_dict(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> dict[str, Any]:
    return move_answer(fn(*args, **kwargs))


def _hand_back(loop: asyncio.AbstractEventLoop, settle: Callable[..., None], result: Any, exc: Any) -> None:
    """On the robot's thread, after its operation: ``settle(result, exc)`` on the loop."""
    with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: nobody waits any more
        loop.call_soon_threadsafe(settle, result, exc)


def _settle(
    loop: asyncio.AbstractEventLoop,
    fut: asyncio.Future[Any],
    idle: Callable[[], None] | None,
    result: Any,
    exc: BaseException | None,
) -> None:
    if idle is not None:
        # Idle work holds the GIL in switch-interval slices, and this loop still has to send the
        # answer (a few loop iterations): queue it a little later, not behind the move itself.
        loop.call_later(IDLE_AFTER_S, idle)
    if fut.done():  # cancelled: the client went away
        return
    if isinstance(exc, concurrent.futures.CancelledError):
        fut.cancel()
    elif exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(result)
