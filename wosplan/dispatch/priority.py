"""Opt-in real-time scheduling of the daemon's timing threads (Linux ``SCHED_FIFO``).

A dispatcher that sleeps until its deadline is woken by the kernel when a core is free; on a
loaded machine a normal-priority thread waits behind other processes for milliseconds. With
``SCHED_FIFO`` it preempts them. It needs ``CAP_SYS_NICE`` (or an ``rtprio`` limit): without it the
request is refused, logged once, and the thread runs at normal priority. Within the process the
GIL still orders the threads (see the runtime's switch interval).
"""

from __future__ import annotations

import logging
import os

__all__ = ["RT_PRIORITY_MAX", "RT_PRIORITY_MIN", "apply_realtime_priority"]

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
