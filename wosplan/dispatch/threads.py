"""Thread helpers shared by the dispatcher, the physics thread and the lockstep runner."""

from __future__ import annotations

import threading

__all__ = ["join_thread"]


def join_thread(thread: threading.Thread | None, timeout: float) -> bool:
    """Join ``thread`` for at most ``timeout`` [s]; True if it is gone (or was None)."""
    if thread is None:
        return True
    thread.join(timeout)
    return not thread.is_alive()
