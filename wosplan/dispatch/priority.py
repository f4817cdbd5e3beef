"""Opt-in real-time scheduling of the daemon's timing threads (Linux ``SCHED_FIFO``).

A dispatcher that sleeps until its deadline is woken by the kernel when a core is free; on a
loaded machine a normal-priority thread waits behind other processes for milliseconds. With
``SCHED_FIFO`` it preempts them. It needs ``CAP_SYS_NICE`` (or an ``rtprio`` limit): without it the
request is refused, logged once, and the thread runs at normal priority. Within the process the
GIL still orders the threads (see the runtime's switch interval).

With ``--rt-priority N`` the dispatchers run at N, a family's own timing thread (the physics, the
libfranka loop) at N - 1, the event loop at N - 2 and each robot's planning thread at N - 3
(:func:`request_priorities`): a request's work gets a CPU before any normal process (a browser
showing the dashboard on the same cores, a build) and after every timing thread. The event loop
is above the planning threads because FIFO threads of one priority never take turns on a core:
a long plan would hold the loop off the core until it ends.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Iterator

__all__ = [
    "RT_PRIORITY_MAX",
    "RT_PRIORITY_MIN",
    "apply_realtime_priority",
    "caller_scheduling_kept",
    "realtime_allowed",
    "request_priorities",
    "timing_priority",
]

log = logging.getLogger("wosplan.dispatch")

#: The SCHED_FIFO priority range on Linux.
RT_PRIORITY_MIN, RT_PRIORITY_MAX = 1, 99


#: How far below the dispatchers the event loop and the planning threads run.
LOOP_BELOW, PLANNING_BELOW = 2, 3


def realtime_allowed(priority: int) -> bool:
    """Whether this process may take ``SCHED_FIFO`` at ``priority`` (tried on a thread of its own,
    which then ends: nothing else changes)."""
    if not hasattr(os, "sched_setscheduler") or not RT_PRIORITY_MIN <= priority <= RT_PRIORITY_MAX:
        return False
    granted: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:
            granted.append(False)
        else:
            granted.append(True)

    t = threading.Thread(target=probe, name="wosplan-rt-probe")
    t.start()
    t.join()
    return granted[0]


def timing_priority(rt_priority: int | None) -> int | None:
    """A driver family's own timing thread (the physics, the libfranka loop) for the cell's
    ``rt_priority``: N - 1, but never below 1, so with N = 1 it shares the dispatchers' level
    rather than drop to normal (a 1 kHz loop at normal priority misses its cycles under load)."""
    return None if rt_priority is None else max(RT_PRIORITY_MIN, rt_priority - 1)


def request_priorities(rt_priority: int | None) -> tuple[int | None, int | None]:
    """``(event loop, planning threads)`` SCHED_FIFO priorities for the cell's ``rt_priority``:
    N - 2 and N - 3, each None (normal) below 1. Both None without ``rt_priority``, or when the
    OS would refuse N itself (an ``rtprio`` limit below N): the timing threads then run at normal
    priority, and the request path must not run above them."""
    if rt_priority is None or not realtime_allowed(rt_priority):
        return None, None
    loop, planning = rt_priority - LOOP_BELOW, rt_priority - PLANNING_BELOW
    return (loop if loop >= RT_PRIORITY_MIN else None), (planning if planning >= RT_PRIORITY_MIN else None)


def apply_realtime_priority(priority: int, what: str, *, reset_on_fork: bool = False) -> str | None:
    """Give the calling thread ``SCHED_FIFO`` at ``priority`` (1..99).

    what: the thread's role, for the log. reset_on_fork: threads and processes the thread starts
    later begin at normal priority (``SCHED_RESET_ON_FORK``), for a thread that starts helpers
    that must not inherit it. Returns None when applied, else why it was not (the thread keeps its
    normal priority; a warning is logged).
    """
    reason: str | None = None
    if not hasattr(os, "sched_setscheduler"):
        reason = "SCHED_FIFO is not available on this platform"
    elif not RT_PRIORITY_MIN <= priority <= RT_PRIORITY_MAX:
        reason = f"priority {priority} is outside {RT_PRIORITY_MIN}..{RT_PRIORITY_MAX}"
    else:
        try:
            flags = os.SCHED_RESET_ON_FORK if reset_on_fork else 0
            os.sched_setscheduler(0, os.SCHED_FIFO | flags, os.sched_param(priority))
        except PermissionError:
            reason = "permission denied (needs CAP_SYS_NICE or an rtprio limit)"
        except OSError as exc:
            reason = str(exc)
    if reason is not None:
        log.warning("%s keeps normal priority: SCHED_FIFO %d refused: %s", what, priority, reason)
    return reason


@contextlib.contextmanager
def caller_scheduling_kept() -> Iterator[None]:
    """Restore the calling thread's scheduling policy and priority afterwards, for a library call
    that changes them on its own: libfranka's ``Robot`` constructor gives its caller the highest
    ``SCHED_FIFO`` priority whenever the OS allows it, with ``RealtimeConfig.kIgnore`` too. The
    caller is a daemon thread (the one building the cell, or a reset's), and every thread and
    process it started later would inherit SCHED_FIFO 99. Lowering one's own priority is always
    allowed."""
    get = getattr(os, "sched_getscheduler", None)
    if get is None:  # not Linux
        yield
        return
    policy, param = get(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, policy, param)
