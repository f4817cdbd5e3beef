"""Thread helpers shared by the dispatcher, the physics thread and the lockstep runner."""

from __future__ import annotations

import logging
import threading

__all__ = ["join_thread", "log_uncaught"]


def log_uncaught(logger: logging.Logger, args: threading.ExceptHookArgs) -> None:
    """What a :data:`threading.excepthook` does with a thread that died: one CRITICAL record with
    the traceback on ``logger`` (the default hook prints it whatever the log level; a thread of the
    daemon that dies stops what it ran). A thread's SystemExit is silent, as with the default."""
    if args.exc_type is SystemExit:
        return
    name = args.thread.name if args.thread is not None else "?"
    exc_info = (args.exc_type, args.exc_value, args.exc_traceback)
    logger.critical("uncaught exception in thread %s", name, exc_info=exc_info)


def join_thread(thread: threading.Thread | None, timeout: float) -> bool:
    """Join ``thread`` for at most ``timeout`` [s]; True if it is gone (or was None)."""
    if thread is None:
        return True
    thread.join(timeout)
    return not thread.is_alive()
