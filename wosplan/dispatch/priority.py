"""Opt-in real-time scheduling of the daemon's timing threads (Linux ``SCHED_FIFO``).

A dispatcher that sleeps until its deadline is woken by the kernel when a core is free; on a
loaded machine a normal-priority thread waits behind other processes for milliseconds. With
``SCHED_FIFO`` it preempts them. It needs ``CAP_SYS_NICE`` (or an ``rtprio`` limit): without it the
request is refused, logged once, and the thread runs at normal priority. Within the process the
GIL still orders the threads (see the runtime's switch interval).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

__all__ = ["RT_PRIORITY_MAX", "RT_PRIORITY_MIN", "apply_realtime_priority", "caller_scheduling_kept"]

log = logging.getLogger("wosplan.dispatch")

#: The SCHED_FIFO priority range on Linux.
RT_PRIORITY_MIN, RT_PRIORITY_MAX = 1, 99


def apply_realtime_priority(priority: int, what: str) -> str | None:
    """Give the calling thread ``SCHED_FIFO`` at ``priority`` (1..99).

    what: the thread's role, for the log. Returns None when applied, else why it was not (the
    thread keeps its normal priority; a warning is logged).
    """
    reason: str | None = None
    if not hasattr(os, "sched_setscheduler"):
        reason = "SCHED_FIFO is not available on this platform"
    elif not RT_PRIORITY_MIN <= priority <= RT_PRIORITY_MAX:
        reason = f"priority {priority} is outside {RT_PRIORITY_MIN}..{RT_PRIORITY_MAX}"
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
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
