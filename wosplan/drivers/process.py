"""The simulated cell's physics in a child process of its own (real time).

pybullet's ``stepSimulation`` holds the GIL for ~0.1 ms a step and the drivers' physics-rate hooks
are Python: at 1 kHz that is ~40 % of a core inside the daemon's interpreter, and every planning,
IK and server thread queues for the GIL behind it (docs/design/physics-process.md: a WebSocket
teleop reply took p50 5.0 / p99 166 ms with the physics thread in the daemon, 2.5 / 11 ms
without it). So in real
time the daemon runs the world the way a real arm's controller runs, outside its process:
:class:`SimProcess` starts a child that steps the same :class:`~wosplan.drivers.world.SimWorld`,
drivers and grippers on the same robot clock, and the daemon sees each arm through a
:class:`RemoteDriver` and each gripper through a :class:`RemoteGripper`.

* References and measured states cross in shared memory, one slot per robot guarded by a
  sequence counter (a seqlock: the writer makes the counter odd, writes, makes it even; a reader
  retries while it is odd or changed). A dispatcher tick only copies a few floats: no pipe, no
  lock, no wait. (x86 keeps stores, and loads, in order; that is what the seqlock relies on.)
* The child's pre-step hook hands a new reference to the pybullet driver (which extrapolates it
  at the physics rate, as in process); its post-step hook publishes the joint state, the gripper
  state and the step counters, and reports a new driver fault as a message.
* Everything else is a message on a pipe: reset, fault drills and gripper commands (those run in
  threads of their own in the child and block only the caller, a server worker). Errors come back
  as the same :mod:`wosplan.errors` class, message and details.
* The child ignores SIGINT and SIGTERM (the daemon's to handle; it stops the child) and exits when the pipe
  closes (the daemon died). If the child dies, every driver faults with that reason.

The in-process physics thread stays available (``CellRuntime(physics="thread")``): lockstep needs
it, and so does code that reaches into the pybullet world (the dynamic-grasp example).
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import logging
import mmap
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from wosplan import errors as _errors
from wosplan.config.schema import CellConfig, RobotConfig
from wosplan.dispatch.driver import Driver
from wosplan.dispatch.threads import log_uncaught
from wosplan.errors import DriverError, WosplanError

__all__ = ["PHYSICS_NICE", "RemoteDriver", "RemoteGripper", "SimProcess"]

log = logging.getLogger("wosplan.sim")

#: [s] to wait for the child to build the world (a first start imports pybullet and pinocchio)
START_TIMEOUT = 60.0
#: [s] to wait for an answer to a reset or a fault drill
CALL_TIMEOUT = 15.0
#: [s] to wait for the child to stop before it is terminated
STOP_TIMEOUT = 5.0
#: [s] of wall time without a physics step after which a RemoteDriver faults (a hung child)
STALL_TIMEOUT = 1.0
#: How many steps nicer than the daemon the child runs without ``rt_priority``. The simulated
#: arms stand in for arms with hardware of their own; on the daemon's cores the physics yields to
#: the request path when both are runnable. A delayed step is caught up (none is dropped until
#: 50 behind); a request that waits for a core shows in its reply (docs/design/physics-process.md).
PHYSICS_NICE = 10


def supported() -> bool:
    """Whether the physics can run in a child process here: POSIX (descriptor passing) on x86,
    whose memory order (stores, and loads, never reordered among themselves) the seqlocks rely
    on; elsewhere (ARM) the runtime keeps its physics thread."""
    return os.name == "posix" and platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


def _shm_dir() -> str | None:
    """Where the shared block's file lives: RAM-backed /dev/shm when there is one."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


class _Layout:
    """Where each robot's slots sit in the shared float block, and its three sequence counters
    (reference, measured state, gripper state). The block ends with two globals: physics steps
    taken and steps dropped."""

    def __init__(self, cell: CellConfig) -> None:
        self.ref_seq: dict[str, int] = {}  # the index of each slot's sequence counter
        self.meas_seq: dict[str, int] = {}
        self.grip_seq: dict[str, int] = {}
        self.ref: dict[str, slice] = {}
        self.meas: dict[str, slice] = {}
        self.grip: dict[str, slice] = {}
        off = 0
        for i, cfg in enumerate(cell.robots):
            d = cfg.dof
            self.ref_seq[cfg.id], self.meas_seq[cfg.id], self.grip_seq[cfg.id] = 3 * i, 3 * i + 1, 3 * i + 2
            self.ref[cfg.id] = slice(off, off + 3 * d)
            off += 3 * d
            self.meas[cfg.id] = slice(off, off + 2 * d)
            off += 2 * d
            self.grip[cfg.id] = slice(off, off + 3)  # width [m], grasped, moving
            off += 3
        self.steps = off
        self.missed = off + 1
        self.n_floats = off + 2
        self.n_seqs = 3 * len(cell.robots)
        self.nbytes = 8 * (self.n_floats + self.n_seqs)

    def views(self, buf) -> tuple[np.ndarray, np.ndarray]:
        """(floats, sequence counters) over a shared buffer of :attr:`nbytes`."""
        floats = np.frombuffer(buf, dtype=np.float64, count=self.n_floats)
        seqs = np.frombuffer(buf, dtype=np.int64, count=self.n_seqs, offset=8 * self.n_floats)
        return floats, seqs


def _seq_write(seq: np.ndarray, i: int, view: np.ndarray, values: Any) -> None:
    s = int(seq[i])
    seq[i] = s + 1
    view[...] = values
    seq[i] = s + 2


def _seq_read(seq: np.ndarray, i: int, view: np.ndarray, out: np.ndarray, scratch: np.ndarray) -> int:
    """Copy a consistent ``view`` into ``out`` (through ``scratch``, same shape); returns its
    counter, or -1 when no consistent copy was made in 1000 tries (the writer stopped mid-write):
    ``out`` then keeps its last consistent value. Never a torn mix."""
    for _ in range(1000):
        s1 = int(seq[i])
        if s1 & 1:
            continue
        np.copyto(scratch, view)
        if int(seq[i]) == s1:
            np.copyto(out, scratch)
            return s1
    return -1


def _error_payload(exc: BaseException) -> tuple[str, str, dict[str, Any]]:
    if isinstance(exc, WosplanError):
        return type(exc).__name__, exc.message, dict(exc.details)
    return "DriverError", f"{type(exc).__name__}: {exc}", {}


def _rebuild_error(name: str, message: str, details: dict[str, Any]) -> WosplanError:
    cls = getattr(_errors, name, None)
    if not (isinstance(cls, type) and issubclass(cls, WosplanError)):
        cls = DriverError
    try:
        return cls(message, **details)
    except TypeError:  # a class with a different signature: keep the message
        return DriverError(message, **details)


# -- the child ----------------------------------------------------------------------------------
class _ChildBridge:
    """The child's side: step hooks between the shared block and the drivers (physics thread)."""

    def __init__(self, layout, floats, seqs, drivers, grippers, world, send) -> None:
        self.layout, self.f, self.seq = layout, floats, seqs
        self.drivers, self.grippers, self.world, self.send = drivers, grippers, world, send
        self.ids = list(drivers)
        self.last_ref = {rid: 0 for rid in self.ids}
        self.reported: dict[str, str | None] = {rid: None for rid in self.ids}
        self.buf = {rid: np.zeros(3 * drivers[rid].dof) for rid in self.ids}
        self.scratch = {rid: np.zeros(3 * drivers[rid].dof) for rid in self.ids}

    def pull(self) -> None:
        """Before each step: hand every new reference to its driver."""
        lay = self.layout
        for rid in self.ids:
            i = lay.ref_seq[rid]
            s = int(self.seq[i])
            if s == self.last_ref[rid] or s & 1:
                continue
            buf = self.buf[rid]
            got = _seq_read(self.seq, i, self.f[lay.ref[rid]], buf, self.scratch[rid])
            if got < 0:
                continue
            self.last_ref[rid] = got
            d = self.drivers[rid].dof
            with contextlib.suppress(DriverError):  # faulted: the daemon knows (a fault message)
                self.drivers[rid].write(buf[:d], buf[d : 2 * d], buf[2 * d :])

    def push(self) -> None:
        """After each step: publish states and counters; report new faults."""
        lay = self.layout
        for rid in self.ids:
            drv = self.drivers[rid]
            q, qd = drv._meas
            _seq_write(self.seq, lay.meas_seq[rid], self.f[lay.meas[rid]], np.concatenate((q, qd)))
            g = self.grippers.get(rid)
            if g is not None:
                st = g.state()
                _seq_write(self.seq, lay.grip_seq[rid], self.f[lay.grip[rid]],
                           (st["width"], float(st["grasped"]), float(st["moving"])))
            fault = drv.fault
            if fault != self.reported[rid]:
                self.reported[rid] = fault
                if fault is not None:
                    self.send(("fault", rid, fault))
        self.f[lay.steps] = float(self.world.steps)
        self.f[lay.missed] = float(self.world.missed_steps)


def _child_entry(sock_fd: int, shm_fd: int) -> None:
    """``python -m wosplan.drivers.process SOCK_FD SHM_FD``: the physics process. Its first message
    on the socket says what to build: the cell, the clock origin, the priority; ``SHM_FD`` is the
    shared block (an already unlinked file)."""
    # Ctrl-C and a service manager's SIGTERM to the whole group are the daemon's to handle: it
    # stops us (and if it dies, our socket closes and we exit)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn = Connection(sock_fd)
    _, cell, origin, rt_priority = conn.recv()
    if rt_priority is None:
        _yield_cores(PHYSICS_NICE)
    buf = mmap.mmap(shm_fd, _Layout(cell).nbytes)
    os.close(shm_fd)
    _child_main(cell, origin, buf, conn, rt_priority)


def _yield_cores(nice: int) -> None:
    """This process's threads ``nice`` steps nicer: the calling one (the physics thread it starts
    inherits that) and, on Linux, those already running (a BLAS pool started at import)."""
    with contextlib.suppress(OSError):
        os.nice(nice)
    me = threading.get_native_id()
    with contextlib.suppress(OSError):
        for entry in os.listdir("/proc/self/task"):
            tid = int(entry)
            if tid != me:
                with contextlib.suppress(OSError):
                    os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))


class _ToDaemon(logging.Handler):
    """The child's log records, as ``("log", level, text)`` messages to the daemon."""

    def __init__(self, send: Any) -> None:
        super().__init__()
        self._send = send
        self.setFormatter(logging.Formatter("%(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
        except Exception:
            self.handleError(record)
            return
        self._send(("log", record.levelno, text))


def _child_main(cell: CellConfig, origin: float, buf, conn, rt_priority: int | None) -> None:
    """Build the world, then serve commands until ``stop`` or until the daemon is gone."""
    send_lock = threading.Lock()

    def send(msg: tuple) -> None:
        with send_lock, contextlib.suppress(OSError, EOFError, BrokenPipeError):
            conn.send(msg)

    # the child's log records (a refused priority, a thread that died) go to the daemon's log with
    # their level, over the socket; anything else it prints goes through its output pipe
    logging.getLogger().addHandler(_ToDaemon(send))
    threading.excepthook = functools.partial(log_uncaught, log)
    world = None
    try:
        from wosplan.dispatch.clock import RealtimeClock
        from wosplan.planning.blas import limit_blas_threads

        limit_blas_threads(1)  # the torque PID's RNEA and the drivers' small arrays
        from wosplan.drivers.factory import create_sim_driver
        from wosplan.drivers.gripper import SimGripper
        from wosplan.drivers.world import SimWorld

        layout = _Layout(cell)
        floats, seqs = layout.views(buf)
        world = SimWorld(cell, clock=RealtimeClock(origin=origin))
        world.rt_priority = rt_priority
        drivers = {cfg.id: create_sim_driver(world, cfg) for cfg in cell.robots}
        grippers = {cfg.id: SimGripper(world, cfg) for cfg in cell.robots if cfg.gripper is not None}
        bridge = _ChildBridge(layout, floats, seqs, drivers, grippers, world, send)
        world.add_step_hook(bridge.pull, first=True)
        world.add_post_step_hook(bridge.push)
        with world.lock:
            bridge.push()  # the initial state, before anyone reads it
    except BaseException as exc:
        send(("failed", *_error_payload(exc)))
        if world is not None:
            world.close()
        return
    send(("ready",))

    def run(req_id: int, fn, *args) -> None:
        try:
            send(("reply", req_id, True, fn(*args)))
        except BaseException as exc:  # to the caller, including a KeyError for an unknown robot
            send(("reply", req_id, False, _error_payload(exc)))

    def reset(rid: str) -> None:
        drivers[rid].reset()
        with world.lock:
            bridge.push()  # the state the reset holds, before the daemon's first read after it

    def fault(rid: str, why: str) -> None:
        drivers[rid].inject_fault(why)

    def gripper(rid: str, action, width, force, timeout: float) -> dict[str, Any]:
        return grippers[rid].command(action, width, force, timeout=timeout)

    calls = {"reset": reset, "fault": fault, "gripper": gripper}  # (op, request id, robot id, args)

    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break  # the daemon is gone
            op = msg[0]
            if op == "stop":
                break
            if op == "start":
                world.start()
                continue
            req_id, rid, args = msg[1:]
            fn = calls.get(op)
            if fn is None:
                send(("reply", req_id, False, ("DriverError", f"unknown operation {op!r}", {})))
            elif op == "gripper":  # blocks until the fingers stop: a thread of its own
                threading.Thread(
                    target=run, args=(req_id, fn, rid, *args), daemon=True, name=f"wosplan-gripper-{rid}"
                ).start()
            else:
                run(req_id, fn, rid, *args)
    finally:
        world.stop()
        for g in grippers.values():
            g.close()
        for drv in drivers.values():
            drv.close()
        world.close()
        send(("bye",))
        with contextlib.suppress(OSError):
            conn.close()


# -- the daemon's side --------------------------------------------------------------------------
#: The longest line of the child's output logged as one record [bytes]; a longer one is split.
OUTPUT_LINE_BYTES = 16384


def _forward_output(stream: Any, pid: int) -> None:
    """The child's output, a log record per line (pybullet's start-up banner at INFO, the rest at
    WARNING: the child prints nothing else unless something went wrong), until the pipe ends."""
    with stream:
        for raw in iter(lambda: stream.readline(OUTPUT_LINE_BYTES), b""):
            line = raw.decode(errors="replace").rstrip()
            if line:
                level = logging.INFO if line.startswith("pybullet build time") else logging.WARNING
                log.log(level, "physics process %d: %s", pid, line)


class SimProcess:
    """The physics of ``cell`` in a child process (module docstring).

    Args:
        cell: the cell. clock: the daemon's robot clock (its origin is shared with the child).
        rt_priority: opt-in SCHED_FIFO priority of the child's physics thread.
        start_timeout: seconds to wait for the child to build the world.

    Attributes:
        drivers: a :class:`RemoteDriver` per robot id. grippers: a :class:`RemoteGripper` per robot
            with a gripper. pid: the child's process id.

    Raises:
        DriverError (or the child's own error class): the child could not build the world.
    """

    def __init__(self, cell: CellConfig, clock: Any, *, rt_priority: int | None = None,
                 start_timeout: float = START_TIMEOUT) -> None:
        if not supported():
            raise DriverError("the physics process needs POSIX on x86; use physics='thread'",
                              platform=sys.platform, machine=platform.machine())
        self.cell = cell
        self.layout = layout = _Layout(cell)
        self._send_lock = threading.Lock()
        self._pending: dict[int, list] = {}
        self._pending_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._closed = False
        self.started = False
        self.exit_reason: str | None = None
        # the shared block: a RAM-backed file, unlinked at once (nothing to leak), mapped here and
        # inherited by the child as an open descriptor
        fd, path = tempfile.mkstemp(prefix="wosplan-sim-", dir=_shm_dir())
        os.unlink(path)
        ours, theirs = socket.socketpair()
        try:
            os.ftruncate(fd, layout.nbytes)
            self._mm = mmap.mmap(fd, layout.nbytes)
            self.floats, self.seqs = layout.views(self._mm)
            # its stdout and stderr (pybullet's prints, a traceback if it dies) come to a pipe this
            # process drains into its log: a child blocked on a full stderr would stop stepping
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "wosplan.drivers.process", str(theirs.fileno()), str(fd)],
                pass_fds=(theirs.fileno(), fd), stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            )
        except OSError as exc:
            ours.close()
            raise DriverError(f"cannot start the physics process: {exc}") from exc
        finally:
            theirs.close()
            os.close(fd)
        self.pid = self._proc.pid
        self._conn = Connection(ours.detach())
        self._output = threading.Thread(target=_forward_output, args=(self._proc.stdout, self.pid),
                                        name="wosplan-sim-output", daemon=True)
        try:
            self._output.start()
            self._conn.send(("init", cell, clock.origin, rt_priority))
            self._await_ready(start_timeout)
        except (EOFError, OSError) as exc:
            self._abort()
            code = self._proc.poll()
            raise DriverError(f"the physics process exited during start-up (code {code})") from exc
        except BaseException:
            self._abort()
            raise
        self.drivers: dict[str, RemoteDriver] = {cfg.id: RemoteDriver(self, cfg) for cfg in cell.robots}
        self.grippers: dict[str, RemoteGripper] = {
            cfg.id: RemoteGripper(self, cfg) for cfg in cell.robots if cfg.gripper is not None
        }
        self._reader = threading.Thread(target=self._read_loop, name="wosplan-sim-link", daemon=True)
        self._reader.start()

    def _await_ready(self, timeout: float) -> None:
        """The child's answer to ``init``: ready, or its error (its log records meanwhile logged)."""
        deadline = time.monotonic() + timeout
        while True:
            if not self._conn.poll(max(0.0, deadline - time.monotonic())):
                raise DriverError(f"the physics process did not start within {timeout:g} s", timeout=timeout)
            msg = self._conn.recv()
            if msg[0] == "log":
                self._child_log(msg)
                continue
            if msg[0] == "failed":
                raise _rebuild_error(*msg[1:])
            if msg[0] != "ready":
                raise DriverError(f"the physics process sent {msg[0]!r} instead of 'ready'")
            return

    def _abort(self) -> None:
        """A failed start: stop the child, log what it printed, close the socket."""
        self._kill()
        with contextlib.suppress(OSError):
            self._conn.close()

    def _child_log(self, msg: tuple) -> None:
        log.log(int(msg[1]), "physics process %d: %s", self.pid, msg[2])

    # -- messages -------------------------------------------------------------------------------
    def _send(self, msg: tuple) -> None:
        with self._send_lock:
            try:
                self._conn.send(msg)
            except (OSError, EOFError, BrokenPipeError) as exc:
                raise DriverError(f"the physics process is gone: {self.exit_reason or exc}") from exc

    def call(self, op: str, robot_id: str, *args: Any, timeout: float = CALL_TIMEOUT,
             on_ok: Any = None) -> Any:
        """Run ``op`` for a robot in the child and wait for its answer (re-raising its error).

        on_ok: run by the link thread when the answer is a success, before the caller wakes, so
        that it is ordered with the child's other messages (a reset clears the fault this way).
        """
        if self._closed:
            raise DriverError("the physics process was stopped", robot_id=robot_id)
        req_id = next(self._ids)
        slot: list = [threading.Event(), None, on_ok]
        with self._pending_lock:
            self._pending[req_id] = slot
        try:
            self._send((op, req_id, robot_id, args))
            if not slot[0].wait(timeout):
                raise DriverError(f"the physics process did not answer {op} for {robot_id!r} within "
                                  f"{timeout:g} s", robot_id=robot_id, timeout=timeout)
        finally:
            with self._pending_lock:
                self._pending.pop(req_id, None)
        ok, payload = slot[1]
        if not ok:
            raise _rebuild_error(*payload)
        return payload

    def _read_loop(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "reply":
                with self._pending_lock:
                    slot = self._pending.get(msg[1])
                if slot is not None:
                    if msg[2] and slot[2] is not None:
                        slot[2]()
                    slot[1] = (msg[2], msg[3])
                    slot[0].set()
            elif kind == "fault":
                drv = self.drivers.get(msg[1])
                if drv is not None and drv.fault != msg[2]:  # (a drill set it here already)
                    drv.fault = msg[2]
                    log.error("simulated robot %s faulted: %s", msg[1], msg[2])
            elif kind == "log":
                self._child_log(msg)
            elif kind == "bye":
                break
        # the child is gone (stopped, or died): nothing will answer or step any more
        if not self._closed:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(1.0)  # reap it, for its exit code
            code = self._proc.poll()
            self.exit_reason = f"the physics process exited (code {code})"
            log.error("%s; every simulated robot is faulted", self.exit_reason)
            for drv in self.drivers.values():
                drv.fault = drv.fault or self.exit_reason
        with self._pending_lock:
            for slot in self._pending.values():
                slot[1] = (False, ("DriverError", self.exit_reason or "the physics process was stopped", {}))
                slot[0].set()

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Start stepping physics in the child."""
        self._send(("start",))
        self.started = True

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    @property
    def steps(self) -> int:
        """Physics steps the child has taken."""
        return int(self.floats[self.layout.steps])

    @property
    def missed_steps(self) -> int:
        """Real-time physics steps the child dropped (too far behind)."""
        return int(self.floats[self.layout.missed])

    def close(self, timeout: float = STOP_TIMEOUT) -> None:
        """Stop the child (it closes pybullet) and join it and the link thread (idempotent)."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(DriverError):
            self._send(("stop",))
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(timeout)
        self._kill()
        if self._reader.is_alive():
            self._reader.join(timeout)
        with contextlib.suppress(OSError):
            self._conn.close()

    def _kill(self) -> None:
        """Stop the child if it still runs, then log the rest of its output."""
        for stop in (self._proc.terminate, self._proc.kill):
            if self._proc.poll() is not None:
                break
            stop()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(2.0)
        if self._output.ident is not None:
            self._output.join(2.0)  # its pipe ends with it (a grandchild holding it: not waited for)
        else:  # (the thread could not start: nobody reads the pipe)
            self._proc.stdout.close()


class RemoteDriver(Driver):
    """A robot of a :class:`SimProcess`: read and write go through shared memory (module docstring),
    reset and fault drills are messages to the child."""

    def __init__(self, sim: SimProcess, config: RobotConfig) -> None:
        self.sim = sim
        self.config = config
        self.robot_id = config.id
        self.dof = config.dof
        self.fault = None
        lay = sim.layout
        self._ref_seq, self._meas_seq = lay.ref_seq[config.id], lay.meas_seq[config.id]
        self._ref_view = sim.floats[lay.ref[config.id]]
        self._meas_view = sim.floats[lay.meas[config.id]]
        self._meas = np.zeros(2 * self.dof)
        self._scratch = np.zeros(2 * self.dof)
        self._ref = np.zeros(3 * self.dof)
        self._steps_idx = lay.steps
        self._last_steps = -1.0
        self._steps_seen_at = time.monotonic()
        _seq_read(sim.seqs, self._meas_seq, self._meas_view, self._meas, self._scratch)  # initial

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint state after the child's latest physics step (copies).

        Raises DriverError when faulted, and faults the driver when the child has taken no physics
        step for :data:`STALL_TIMEOUT` s of wall time since it was started (stopped or hung: its
        state would be frozen)."""
        self._check()
        steps = self.sim.floats[self._steps_idx]
        now = time.monotonic()
        if steps != self._last_steps:
            self._last_steps, self._steps_seen_at = steps, now
        elif self.sim.started and now - self._steps_seen_at > STALL_TIMEOUT:
            self.fault = f"the physics process took no step for {now - self._steps_seen_at:.1f} s"
            self._check()
        _seq_read(self.sim.seqs, self._meas_seq, self._meas_view, self._meas, self._scratch)
        d = self.dof
        return self._meas[:d].copy(), self._meas[d:].copy()

    def write(self, q_ref: np.ndarray, qd_ref: np.ndarray, qdd_ref: np.ndarray) -> None:
        self._check()
        d = self.dof
        ref = self._ref
        ref[:d] = q_ref
        ref[d : 2 * d] = qd_ref
        ref[2 * d :] = qdd_ref
        _seq_write(self.sim.seqs, self._ref_seq, self._ref_view, ref)

    def reset(self) -> None:
        """Clear the fault: the child holds the current position and re-initialises the motors."""
        if not self.sim.alive:
            raise DriverError(f"cannot reset: {self.sim.exit_reason or 'the physics process is gone'}",
                              robot_id=self.robot_id)
        self.sim.call("reset", self.robot_id, on_ok=self._clear_fault)
        self._steps_seen_at = time.monotonic()

    def _clear_fault(self) -> None:  # link thread, ordered with the child's fault messages
        self.fault = None

    def inject_fault(self, reason: str = "injected fault") -> None:
        """Fault drill: read/write raise DriverError until reset; the child's brakes hold the joints."""
        self.fault = reason
        with contextlib.suppress(DriverError):
            self.sim.call("fault", self.robot_id, reason)


class RemoteGripper:
    """A robot's :class:`~wosplan.drivers.gripper.SimGripper`, running in the physics process.

    ``command`` blocks its caller until the child's gripper reports the stop (or raises the
    child's ValidationError / DriverError); ``state`` reads the shared block (no message).
    """

    def __init__(self, sim: SimProcess, config: RobotConfig) -> None:
        self.sim = sim
        self.robot_id = config.id
        self.config = config
        lay = sim.layout
        self._seq = lay.grip_seq[config.id]
        self._view = sim.floats[lay.grip[config.id]]
        self._buf = np.zeros(3)
        self._scratch = np.zeros(3)
        self._closed = False

    def command(self, action: str, width: float | None = None, force: float | None = None, *,
                timeout: float = 10.0) -> dict[str, Any]:
        """Open or close the fingers and block until they stop (see SimGripper.command)."""
        if self._closed:
            raise DriverError(f"robot {self.robot_id!r} gripper was shut down", robot_id=self.robot_id)
        return self.sim.call("gripper", self.robot_id, action, width, force, timeout, timeout=timeout + 5.0)

    def state(self) -> dict[str, Any]:
        """``{"width" [m], "grasped", "moving"}`` as of the child's latest step."""
        _seq_read(self.sim.seqs, self._seq, self._view, self._buf, self._scratch)
        return {"width": float(self._buf[0]), "grasped": bool(self._buf[1]), "moving": bool(self._buf[2])}

    def close(self) -> None:
        self._closed = True


if __name__ == "__main__":
    _child_entry(int(sys.argv[1]), int(sys.argv[2]))
