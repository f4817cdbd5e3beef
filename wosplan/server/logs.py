"""The daemon's log: a thread that logs only queues the record; one thread of its own writes it.

A thread that writes its own log line blocks when stderr does. A pipe nobody drains (a
supervisor's log reader that stopped, a pager left open) fills at 64 KiB, about 500 access-log
lines, and the event loop that wrote the next line would then answer no client again, a stop
included. So ``wosplan serve`` logs through a :class:`DroppingQueueHandler`: the calling thread
formats the record and puts it on a bounded queue without waiting; when the queue is full the
record is dropped and counted (``wosplan_log_records_dropped_total`` on ``/metrics``). One writer
thread takes the records off and writes them to stderr, and waits there when stderr does.
Python's warnings go the same way (:func:`logging.captureWarnings`), and so does an exception
that ends a thread (:data:`threading.excepthook`, which would otherwise print it to stderr from
that thread).
"""

from __future__ import annotations

import logging
import logging.handlers
import queue
import sys
import threading
from collections.abc import Callable
from typing import TextIO

from wosplan.dispatch.threads import log_uncaught
from wosplan.errors import ServeRefusedError

__all__ = [
    "LOG_FORMAT",
    "LOG_QUEUE_SIZE",
    "DroppingQueueHandler",
    "LogPipe",
    "configure_logging",
    "dropped_records",
]

#: Records waiting for the writer thread at most (a few MB of lines); beyond, they are dropped.
LOG_QUEUE_SIZE = 10_000
#: The log line's layout.
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s %(message)s"
#: How often an idle writer looks whether it was asked to stop [s].
_POLL_S = 0.1


class DroppingQueueHandler(logging.handlers.QueueHandler):
    """A :class:`~logging.handlers.QueueHandler` that never waits: a record that finds the queue
    full is dropped and counted in :attr:`dropped` (``Handler.handle`` holds the handler's lock
    around this, so the count is exact)."""

    def __init__(self, q: queue.Queue) -> None:  # type: ignore[type-arg]
        super().__init__(q)
        self.dropped = 0

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            self.dropped += 1


class _Writer(threading.Thread):
    """Takes records off the queue and hands them to ``handler`` until asked to stop and the queue
    is empty. It polls for the request, so a stop needs no room on a full queue."""

    def __init__(self, q: queue.Queue, handler: logging.Handler) -> None:  # type: ignore[type-arg]
        super().__init__(name="wosplan-log", daemon=True)  # (one stuck on stderr must not hold the exit)
        self.q = q
        self.handler = handler
        self.stopping = threading.Event()

    def run(self) -> None:
        while True:
            try:
                record = self.q.get(timeout=_POLL_S)
            except queue.Empty:
                if self.stopping.is_set():
                    return
                continue
            self.handler.handle(record)


def _log_thread_exception(args: threading.ExceptHookArgs) -> None:
    """The installed :data:`threading.excepthook`: the thread's death as a log record, except for
    the writer thread's own (its record would wait on the queue it no longer drains), which goes
    to the hook found at installation."""
    pipe = _pipe
    if pipe is not None and args.thread is pipe.writer:
        pipe.hook_before(args)
        return
    log_uncaught(logging.getLogger("wosplan"), args)


class LogPipe:
    """The installed handler and its writer thread. :meth:`close` waits at most ``timeout`` for the
    writer to write what is queued (a stderr that stays blocked keeps it stuck: it is a daemon
    thread) and restores the loggers' previous handlers and levels, the warnings' capture and
    the thread exception hook."""

    def __init__(self, handler: DroppingQueueHandler, writer: _Writer, restore: tuple) -> None:  # type: ignore[type-arg]
        self.handler = handler
        self.writer = writer
        self._restore = restore
        #: the thread exception hook found at installation
        self.hook_before: Callable[[threading.ExceptHookArgs], object] = restore[3]

    def close(self, timeout: float = 2.0) -> None:
        global _pipe
        root = logging.getLogger()
        if self.handler in root.handlers:
            handlers, root_level, wosplan_level, _ = self._restore
            logging.captureWarnings(False)
            if threading.excepthook is _log_thread_exception:
                threading.excepthook = self.hook_before
            root.removeHandler(self.handler)
            for h in handlers:
                root.addHandler(h)
            root.setLevel(root_level)
            logging.getLogger("wosplan").setLevel(wosplan_level)
        self.writer.stopping.set()
        self.writer.join(timeout)
        if _pipe is self:
            _pipe = None


_pipe: LogPipe | None = None  # the installed one


def dropped_records() -> int:
    """Records the installed handler dropped (0 without one: an embedded daemon logs as its host
    process configured)."""
    pipe = _pipe
    return 0 if pipe is None else pipe.handler.dropped


def configure_logging(level: str, stream: TextIO | None = None, queue_size: int = LOG_QUEUE_SIZE) -> LogPipe:
    """Log at ``level`` (a name like ``info`` or ``debug``) for wosplan and uvicorn, through the
    queue to ``stream`` (stderr). The root logger's handlers and level are replaced until
    :meth:`LogPipe.close`.

    Raises :class:`ServeRefusedError` for an unknown level name."""
    global _pipe
    numeric = logging.getLevelName(level.upper())
    if not isinstance(numeric, int):
        raise ServeRefusedError(f"unknown log level {level!r}; use debug, info, warning, error or critical")
    out = logging.StreamHandler(sys.stderr if stream is None else stream)
    out.setFormatter(logging.Formatter(LOG_FORMAT))
    q: queue.Queue = queue.Queue(queue_size)  # type: ignore[type-arg]
    handler = DroppingQueueHandler(q)
    writer = _Writer(q, out)
    root, wosplan_log = logging.getLogger(), logging.getLogger("wosplan")
    restore = (list(root.handlers), root.level, wosplan_log.level, threading.excepthook)
    for h in restore[0]:
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(numeric)
    wosplan_log.setLevel(numeric)
    logging.captureWarnings(True)
    _pipe = LogPipe(handler, writer, restore)
    threading.excepthook = _log_thread_exception
    writer.start()
    return _pipe
