"""Opt-in real-time scheduling of the daemon's timing threads (Linux ``SCHED_FIFO``).

A dispatcher that sleeps until its deadline is woken by the kernel when a core is free; on a
loaded machine a normal-priority thread waits behind other processes for milliseconds. With
``SCHED_FIFO`` it preempts them. It needs ``CAP_SYS_NICE`` (or an ``rtprio`` limit): without it the
request is refused, logged once, and the thread runs at normal priority. Within the process the
GIL still orders the threads (see the runtime's switch interval).

With ``--rt-priority N`` the dispatchers run at N, a family's own timing thread (the physics, the
libfranka loop) at N - 1 and the request path (the event loop and each robot's planning thread) at
:func:`request_priority` (N - 2, from N = 3): a request waits for no other process (a browser showing the
dashboard on the same cores, a build), but never delays a tick.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

__all__ = [
    "RT_PRIORITY_MAX",
    "RT_PRIORITY_MIN",
    "apply_realtime_priority",
    "caller_scheduling_kept",
    "request_priority",
]

log = logging.getLogger("wosplan.dispatch")

#: The SCHED_FIFO priority range on Linux.
RT_PRIORITY_MIN, RT_PRIORITY_MAX = 1, 99


#: How far below the dispatchers the request path runs.
REQUEST_BELOW = 2


def request_priority(rt_priority: int | None) -> int | None:
    """The request path's SCHED_FIFO priority for the cell's ``rt_priority``; None (normal) without
    one, or when there is no room below the timing threads (N < 3: at an equal FIFO priority a
    planning thread would hold its core against a waking dispatcher)."""
    if rt_priority is None or rt_priority - REQUEST_BELOW < RT_PRIORITY_MIN:
        return None
    return rt_priority - REQUEST_BELOW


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
