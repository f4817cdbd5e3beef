"""Large requests are planned in a child process, away from the dispatchers.

The daemon's dispatchers, physics link and event loop are Python threads: each needs the GIL
every few milliseconds. A request of many waypoints builds QPs of thousands of rows, and OSQP's
setup (its KKT factorisation) holds the GIL for tens of milliseconds at a time: in-process, one
1 000-waypoint request made every robot of the cell miss ticks, and a 10 000-waypoint one 140-200
each. So a request with at least ``ServiceLimits.offload_waypoints`` waypoints is planned by a
:class:`PlanWorker`: a child process (:func:`_child`) with the robot's own
:class:`~wosplan.planning.Planner`, started at the first such request and kept. The robot's
planning thread waits on a socket meanwhile (no GIL held), and the child runs as ``SCHED_IDLE``
from its first instruction (else at nice :data:`WORKER_NICE`, below the physics process): a plan
that takes seconds takes them from nobody who keeps time. The answer is the same
:class:`~wosplan.planning.Solution` (pickled; planning is deterministic), and an error the same
typed error. A child that dies is a :class:`~wosplan.errors.SolverError` for its request
(``details.exit_code``, and the last line of what it wrote in the message; the end of its output,
its traceback, is logged: it goes to a file, as a pipe nobody drains would block it); the next
request starts a new child. :meth:`PlanWorker.interrupt` (a stop for the robot) ends a plan in
progress the same way, by stopping its child.

Streams (a few waypoints each) never come here: the hand-over would cost more than their plan.
"""

from __future__ import annotations

import contextlib
import logging
import pickle
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from wosplan.errors import SolverError, WosplanError
from wosplan.planning.budget import Budget

__all__ = ["PLAN_TIMEOUT_S", "WORKER_NICE", "PlanWorker"]

#: Niceness of the planning child where SCHED_IDLE is refused: above the physics process's (10).
WORKER_NICE = 15
#: Longest wait for the child's answer [s] (its start included); past it the child is killed and
#: the request is a SolverError. The planner's own budget ends a plan within seconds; a child that
#: gets no CPU (SCHED_IDLE on cores that are busy all the time) must not hold the robot forever.
PLAN_TIMEOUT_S = 120.0
#: How much of a dead child's output is logged [bytes].
_OUTPUT_TAIL = 2000

log = logging.getLogger("wosplan.service")


class PlanWorker:
    """A child process that plans with ``Planner(limits, **options)`` (see the module docstring).

    Thread-safe (one request at a time); :meth:`close` stops the child. ``pid``: the child's, or
    None before the first request and after :meth:`close`. ``plans``: requests it answered.
    ``interrupted``: asked as a plan starts, True ends it before it is sent (the same check as
    the :class:`~wosplan.planning.Planner`'s ``interrupt``; None: never).
    """

    def __init__(self, limits: Any, options: dict[str, Any], name: str) -> None:
        self._init = (limits, dict(options))
        self.name = name
        self._lock = threading.Lock()
        self._proc: subprocess.Popen[bytes] | None = None
        self._stderr: Any = None  # the child's stderr: a file, never a pipe nobody drains
        self._output = ""  # the end of what the last child wrote, read when it ended
        self._conn: Connection | None = None
        self._closed = False
        self.plans = 0
        self.timeout = PLAN_TIMEOUT_S
        self.last_cpu_s = 0.0  # the child's CPU time for the last answer [s]
        self.cpu_s = 0.0  # ... for every answer [s]
        self.interrupted: Callable[[], bool] | None = None
        self._busy = False  # a plan was sent and not answered (what interrupt() may end)
        self._ended = False  # interrupt() stopped the child of the plan in progress
        self._replace = False  # interrupt() stopped a child: prestart() starts the next one

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def plan(
        self,
        initial: np.ndarray,
        waypoints: np.ndarray,
        durations: np.ndarray,
        *,
        start_time: float = 0.0,
        policy: str = "reject",
        budget: Budget | None = None,
    ) -> Any:
        """As :meth:`Planner.plan <wosplan.planning.Planner.plan>`, in the child. A ``budget``
        goes with the plan (what is left of its effort and time) and comes back charged with what
        the child spent, its ``reason`` set if it ran out there; its interruption is
        :meth:`interrupt`'s."""
        with self._lock:
            if self._closed:
                raise SolverError(f"the planning process of {self.name} is closed (the daemon is stopping)")
            conn = self._start()
            self._replace = False  # (a child is up: prestart has nothing to do)
            self._ended = False  # (before _busy: an interrupt() that sees _busy sets it for good)
            self._busy = True
            try:
                # (after _busy is set: a stop announced before it is seen here, one after it by
                # interrupt(), which reads _busy)
                if self.interrupted is not None and self.interrupted():
                    raise SolverError(f"the plan of {self.name} was interrupted before it started")
                sent = None if budget is None else (budget.limit, budget.spent, budget.seconds_left())
                conn.send(("plan", initial, waypoints, durations, start_time, policy, sent))
                if not conn.poll(self.timeout):
                    self._stop(kill=True)
                    raise SolverError(
                        f"the planning process of {self.name} gave no answer within {self.timeout:g} s; "
                        "it was stopped (the next request starts a new one)",
                        timeout=self.timeout,
                    )
                kind, value, self.last_cpu_s, spent = conn.recv()
                self.cpu_s += self.last_cpu_s
            except (EOFError, OSError) as exc:
                code = self._stop()
                said = self._output
                if self._ended:
                    raise SolverError(f"the plan of {self.name} was interrupted", interrupted=True) from exc
                if self._closed:
                    raise SolverError(
                        f"the planning process of {self.name} was closed (the daemon is stopping)"
                    ) from exc
                # the traceback goes to the log; the client gets its last line (no paths, no frames)
                log.error("the planning process of %s ended (exit code %s); its last output:\n%s",
                          self.name, code, said or "(none)")  # fmt: skip
                last = said.splitlines()[-1] if said else None
                raise SolverError(
                    f"the planning process of {self.name} ended while planning (exit code {code})"
                    + (f": {last}" if last else "")
                    + "; the next request starts a new one",
                    exit_code=code,
                ) from exc
            finally:
                self._busy = False
            self.plans += 1
        if budget is not None and spent is not None:
            budget.spent, reason = spent
            budget.reason = budget.reason or reason
        if kind == "error":
            raise value
        return value

    def interrupt(self) -> bool:
        """End the plan in progress, if one is (any thread): its child is stopped, its
        :meth:`plan` raises a :class:`SolverError` at once, and the next request starts a new
        child. Returns whether a plan was in progress."""
        proc = self._proc
        if not self._busy or proc is None or proc.poll() is not None:
            return False
        self._ended = self._replace = True
        proc.kill()  # (the waiting plan() sees its socket end)
        return True

    def prestart(self) -> bool:
        """After :meth:`interrupt` stopped a child, start the next one now (idle time on the
        planning thread: a fork and exec; its imports then run in the background), so that the
        next large request does not wait about half a second for it. Returns whether it started
        one; a failure to start is left to the next request, which reports it."""
        with self._lock:
            if not self._replace or self._closed:
                return False
            self._replace = False
            try:
                self._start()
            except SolverError:
                return False
            return True

    def close(self) -> None:
        """Stop the child (it also ends by itself when this process goes). A plan in progress is
        not waited for: it ends with a :class:`SolverError`, and no new child is started."""
        self._closed = True
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()  # (the waiting plan() sees its socket end)
        with self._lock:
            self._stop(kill=True)  # (also a child started meanwhile: not waited for)

    def _start(self) -> Connection:
        if self._conn is not None and self._proc is not None and self._proc.poll() is None:
            return self._conn
        self._stop()
        ours, theirs = socket.socketpair()
        try:
            # its output goes to a file (a child blocked on a pipe nobody drains would stop
            # planning), read when it dies
            self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (closed by _stop)
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _ENTRY, str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL, stdout=self._stderr, stderr=self._stderr,
            )  # fmt: skip
        except OSError as exc:
            ours.close()
            self._stop()  # (closes the output file)
            raise SolverError(f"cannot start the planning process of {self.name}: {exc}") from exc
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())
        try:
            self._conn.send(("init", *self._init))
        except OSError as exc:
            self._stop()
            raise SolverError(f"the planning process of {self.name} did not start: {exc}") from exc
        return self._conn

    def _said(self) -> str:
        """The end of what the child wrote (its traceback when it crashed), '' if nothing."""
        f = self._stderr
        if f is None:
            return ""
        try:
            size = f.seek(0, 2)
            f.seek(max(0, size - _OUTPUT_TAIL))
            return f.read().decode(errors="replace").strip()
        except (OSError, ValueError):
            return ""

    def _stop(self, *, kill: bool = False) -> int | None:
        conn, proc = self._conn, self._proc
        self._conn = self._proc = None
        if kill and proc is not None:
            proc.kill()
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()  # the child's recv ends: it exits
        code = None
        if proc is not None:
            try:
                code = proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
        self._output = self._said()  # (after the exit: all of it)
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None
        return code


#: The child's command: in the background before any import (loading numpy, scipy and the package
#: is half a second of CPU), then :func:`_child` (not ``-m``: the package imports this module first).
_ENTRY = f"""import contextlib, os, sys
try:  # SCHED_IDLE: a thread that keeps time preempts it at once (a niced one may run out its slice)
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
except (AttributeError, OSError):
    with contextlib.suppress(OSError):
        os.nice({WORKER_NICE})
from wosplan.service.offload import _child
_child(int(sys.argv[1]))
"""


def _child(fd: int) -> None:
    """The child: plan what comes on the socket ``fd`` until it closes."""
    from wosplan.planning import Planner, limit_blas_threads

    limit_blas_threads(1)
    conn = Connection(fd)
    _, limits, options = conn.recv()
    planner = Planner(limits, **options)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the daemon is done with us (or gone)
        _, init, W, D, start_time, policy, sent = msg
        cpu = time.thread_time()
        budget = None
        if sent is not None:  # (its deadline as the time left: this process's clock)
            budget = Budget(sent[0], sent[2], time.perf_counter())
            budget.spent = sent[1]
        try:
            plan = planner.plan(init, W, D, start_time=start_time, policy=policy, budget=budget)
            reply: tuple[str, Any] = ("ok", plan)
        except WosplanError as exc:
            reply = ("error", exc)
        except Exception as exc:  # a dependency's numerical failure, as in-process planning reports it
            reply = ("error", SolverError(f"planning failed: {type(exc).__name__}: {exc}"))
        cpu = time.thread_time() - cpu
        spent = None if budget is None else (budget.spent, budget.reason)
        try:
            conn.send((*reply, cpu, spent))  # (pickled whole before anything is written)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            failed = SolverError(f"planning failed: the answer cannot be sent back: {exc}")
            conn.send(("error", failed, cpu, spent))
