"""The Franka Hand through ``pylibfranka.Gripper``, behind the ``/gripper`` contract.

``open`` is ``Gripper.move(width, speed)``; ``close`` is ``Gripper.grasp(width, speed, force)``,
which answers whether an object is held (the hand's own grasp check: the fingers stopped between
``width - epsilon_inner`` and ``width + epsilon_outer``). A close to the smallest width (the default)
accepts any object: its outer tolerance is the hand's whole stroke. The check alone would also call
fingers that closed on each other a grasp (a close to the smallest width, or to one within
``epsilon_inner`` of it), so a close that ends within :data:`EMPTY_WIDTH` of the smallest width
holds nothing. Commands block the calling
thread (the robot's gripper worker) while the hand moves, at most the contract's ``timeout``;
:meth:`state` returns what the last command and read left, without a network call.

The connection lives in a child process of its own: pylibfranka's ``Gripper`` calls hold Python's
GIL while they wait for the hand, so a hand that stops answering would freeze every thread of the
daemon (dispatchers included), and no thread could time it out. The parent waits on a pipe instead
and, on a timeout or :meth:`close`, stops that process by its pid; the next command starts a new one.

A command is never sent twice: after a network error the hand may have moved, so the error is the
answer. The connection is renewed *before* a command is sent instead, when the hand closed it (a
restarted robot or franka-sim: the hand sends nothing unasked, so an idle connection with something
to read is closed) or when the arm's reset asked for it (:meth:`renew`: a robot that lost power
drops the connection without closing it).

After a failed command the state is what is known: the hand's own width and grasp flag, re-read when
it still answers (a command it refused), else the last width and no object held.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
import threading
import time
from typing import Any

from wosplan.config.schema import RobotConfig
from wosplan.drivers.gripper import SimGripper
from wosplan.drivers.libfranka.simulator import GRIPPER_PORT
from wosplan.errors import DriverError, NoGripperError

__all__ = ["EMPTY_WIDTH", "EPSILON", "FrankaHand"]

EPSILON = 0.005
"""[m] libfranka's default grasp tolerance (inner, and outer for a close to a given width)."""
EMPTY_WIDTH = 0.001
"""[m] a close that ends this near the smallest width met no object (franka-sim's empty hand ends
at 0.0; an object thinner than this is not told from none)."""
CONNECT_TIMEOUT = 60.0
"""[s] for the hand's process to start and connect (a cold start imports pylibfranka)."""
_POLL = 0.05  # [s] how often a waiting command looks whether the hand was closed


def _link() -> int | None:
    """The descriptor of libfranka's TCP connection to the hand in this process (its only one to
    the gripper port), or None where ``/proc`` does not list it."""
    try:
        fds = [int(n) for n in os.listdir("/proc/self/fd")]
    except OSError:
        return None
    for fd in fds:
        try:
            s = socket.socket(fileno=fd)
        except OSError:  # not a socket, or the listing's own descriptor
            continue
        try:
            tcp = s.type == socket.SOCK_STREAM and s.family in (socket.AF_INET, socket.AF_INET6)
            if tcp and s.getpeername()[1] == GRIPPER_PORT:
                return fd
        except OSError:
            pass
        finally:
            s.detach()  # libfranka's descriptor stays open
    return None


def _open(fd: int | None) -> bool:
    """Whether the idle connection ``fd`` is still open (True when it is unknown): the hand sends
    nothing unasked, so anything to read (an end of file, a reset, stray bytes) means it is not."""
    if fd is None:
        return True
    s = socket.socket(fileno=fd)
    try:
        s.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        s.detach()
    return False


def _serve(conn: Any, host: str) -> None:
    """The hand's process: one ``pylibfranka.Gripper``, one command at a time from ``conn``.

    A command is ``(op, args, renew)``; the connection is made anew before it is sent when
    ``renew`` is set or the hand closed it. The answer is ``("ok", (grasped, width))`` or
    ``("error", (message, known))``, ``known`` the hand's ``(is_grasped, width)`` re-read after the
    failure, or None when it does not answer.
    """
    hand: Any = None
    link: int | None = None

    def connect() -> None:
        nonlocal hand, link
        hand = link = None  # the old connection closes first: franka-sim serves one at a time
        hand = pylibfranka.Gripper(host)
        link = _link()

    def known() -> tuple[bool, float] | None:
        if hand is None or not _open(link):
            return None
        try:
            st = hand.read_once()
        except Exception:
            return None
        return bool(st.is_grasped), float(st.width)

    try:
        import pylibfranka

        connect()
        st = hand.read_once()  # (what the hand holds already: a daemon restarted mid-grasp)
        conn.send(("ok", (bool(st.is_grasped), float(st.width))))
    except Exception as exc:
        conn.send(("error", (f"{type(exc).__name__}: {exc}", None)))
        return
    while True:
        try:
            op, args, renew = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if renew or not _open(link):  # nothing was sent on the old connection
                connect()
            grasped = bool(hand.grasp(*args)) if op == "grasp" else (hand.move(*args) and False)
            conn.send(("ok", (grasped, float(hand.read_once().width))))
        except Exception as exc:
            conn.send(("error", (f"{type(exc).__name__}: {exc}", known())))


class FrankaHand:
    """The Franka Hand of robot ``cfg.id`` at ``host`` (connects at construction).

    Raises:
        NoGripperError: the robot file has no ``[gripper]``.
        DriverError: the hand is unreachable (``details["field"] == "host"``).
    """

    validate = SimGripper.validate  # the same checks and messages as the simulated hand

    def __init__(self, cfg: RobotConfig, host: str, pf: Any) -> None:
        if cfg.gripper is None:
            raise NoGripperError(f"robot {cfg.id!r} has no gripper", robot_id=cfg.id)
        self.robot_id = cfg.id
        self.gc = cfg.gripper
        self.host = host
        self.pf = pf
        self._lock = threading.Lock()  # one command at a time on the connection
        self._closed = False
        # renewals asked for (by the arm's reset) and the last one a command carried; a count, so a
        # renewal asked for while a command is being sent is not lost
        self._renewals = self._renewed = 0
        self._grasped = False
        self._moving = False
        self._proc: Any = None
        self._conn: Any = None
        self._width = 0.0
        self._connect()

    def _connect(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a threaded daemon
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, self.host), name=f"wosplan-franka-hand-{self.robot_id}", daemon=True
        )
        self._proc.start()
        child.close()
        self._conn = parent
        try:
            grasped, self._width = self._answer("connect", CONNECT_TIMEOUT)
        except DriverError as exc:
            raise DriverError(
                f"robot {self.robot_id!r}: cannot reach the Franka Hand at driver.host {self.host!r}: "
                f"{exc.details.get('reason', exc)}",
                robot_id=self.robot_id,
                field="host",
                value=self.host,
            ) from exc
        self._grasped = self._held(grasped, self._width)

    def _drop(self) -> None:
        """Stop the hand's process by its pid (a hung call cannot be interrupted otherwise)."""
        proc, conn, self._proc, self._conn = self._proc, self._conn, None, None
        if conn is not None:
            conn.close()
        if proc is not None and proc.is_alive():
            proc.kill()
            proc.join(5.0)

    def _held(self, grasped: bool, width: float) -> bool:
        """The hand's grasp check, less fingers that met each other (see the module docstring)."""
        return grasped and width > self.gc.width_min + EMPTY_WIDTH

    def _failed(self, known: tuple[bool, float] | None) -> None:
        """The state after a failed command: the hand's own, re-read, else no object held."""
        if known is None:
            self._grasped = False
        else:
            self._grasped, self._width = self._held(*known), known[1]

    def _answer(self, action: str, timeout: float) -> tuple[bool, float]:
        deadline = time.monotonic() + max(float(timeout), 0.0)
        conn = self._conn
        try:
            while not conn.poll(min(_POLL, max(deadline - time.monotonic(), 0.0))):
                if self._closed or time.monotonic() >= deadline:
                    self._drop()
                    self._failed(None)
                    if self._closed:
                        raise DriverError(
                            f"robot {self.robot_id!r} gripper was shut down during the command",
                            robot_id=self.robot_id,
                        )
                    raise DriverError(
                        f"robot {self.robot_id!r} gripper {action} did not finish within {timeout:g} s "
                        f"of wall time (the Franka Hand at {self.host!r} did not answer)",
                        robot_id=self.robot_id, action=action, timeout=timeout, width=self._width,
                        reason="timeout",
                    )
            status, value = conn.recv()
        except (EOFError, OSError) as exc:
            self._drop()
            status, value = "error", (f"the hand's process ended ({type(exc).__name__})", None)
        if status != "ok":
            self._drop()  # reconnect on the next command
            reason, known = value
            self._failed(known)
            raise DriverError(
                f"robot {self.robot_id!r} gripper {action} failed: libfranka: {reason}",
                robot_id=self.robot_id, action=action, reason=reason,
            )
        return value

    def command(
        self, action: str, width: float | None = None, force: float | None = None, *, timeout: float = 10.0
    ) -> dict[str, Any]:
        """Open or close; see :meth:`SimGripper.command` for the contract. Waits at most
        ``timeout`` s of wall time for the hand (DriverError with ``details["timeout"]``; the
        hand's process is stopped and the next command reconnects); :meth:`close` ends the wait."""
        action, w, f = self.validate(action, width, force)
        with self._lock:
            if self._closed:
                raise DriverError(f"robot {self.robot_id!r} gripper is shut down", robot_id=self.robot_id)
            self._moving = True
            if action == "open":
                self._grasped = False
            try:
                renewals = self._renewals
                if self._conn is None:
                    self._connect()
                    self._renewed = renewals
                if action == "open":
                    msg = ("move", (w, self.gc.speed))
                else:
                    to_min = w <= self.gc.width_min + 1e-9  # (a close to the smallest width)
                    outer = self.gc.width_max if to_min else EPSILON
                    msg = ("grasp", (w, self.gc.speed, f, EPSILON, outer))
                try:
                    self._conn.send((*msg, renewals != self._renewed))
                    self._renewed = renewals
                except OSError as exc:
                    self._drop()
                    self._failed(None)
                    raise DriverError(
                        f"robot {self.robot_id!r} gripper {action} failed: the hand's process ended "
                        f"({type(exc).__name__})",
                        robot_id=self.robot_id, action=action,
                    ) from exc
                grasped, self._width = self._answer(action, timeout)
                grasped = self._held(grasped, self._width)  # (a close to within EPSILON of the smallest too)
            finally:
                self._moving = False
            self._grasped = grasped
            return {"action": action, "width": self._width, "grasped": grasped}

    def state(self) -> dict[str, Any]:
        return {"width": self._width, "grasped": self._grasped, "moving": self._moving}

    def renew(self) -> None:
        """Connect to the hand anew before its next command, never during a running one (the arm's
        reset calls it)."""
        self._renewals += 1

    def close(self) -> None:
        """Refuse new commands, end a waiting one with a DriverError and stop the hand's process."""
        self._closed = True
        if not self._lock.locked():
            self._drop()
