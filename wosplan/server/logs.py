"""The daemon's log: a thread that logs only queues the record; one thread of its own writes it.

A thread that writes its own log line blocks when stderr does. A pipe nobody drains (a
supervisor's log reader that stopped, a pager left open) fills at 64 KiB, about 500 access-log
lines, and the event loop that wrote the next line would then answer no client again, a stop
included. So ``wosplan serve`` logs through a :class:`DroppingQueueHandler`: the calling thread
formats the record and puts it on a bounded queue without waiting; when the queue is full the
record is dropped and counted (``wosplan_log_records_dropped_total`` on ``/metrics``). A
:class:`logging.handlers.QueueListener` thread takes the records off and writes them to stderr,
and waits there when stderr does.
"""

from __future__ import annotations

import contextlib
import logging
import logging.handlers
import queue
import sys
import threading

from wosplan.errors import ServeRefusedError

__all__ = ["LOG_QUEUE_SIZE", "DroppingQueueHandler", "LogPipe", "configure_logging", "dropped_records"]

#: Records waiting for the writer thread at most (a few MB of lines); beyond, they are dropped.
LOG_QUEUE_SIZE = 10_000
#: The log line's layout.
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s %(message)s"


class DroppingQueueHandler(logging.handlers.QueueHandler):
    """A :class:`~logging.handlers.QueueHandler` that never waits: a record that finds the queue
    full is dropped and counted in :attr:`dropped`."""

    def __init__(self, q: queue.Queue) -> None:  # type: ignore[type-arg]
        super().__init__(q)
        self.dropped = 0
        self._lock = threading.Lock()  # (only taken on a drop)

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            with self._lock:
                self.dropped += 1


class LogPipe:
    """The installed handler and its writer thread; :meth:`close` writes what is queued (waiting at
    most ``timeout`` for a blocked stderr) and restores the root logger's previous handlers."""

    def __init__(self, handler: DroppingQueueHandler, listener: logging.handlers.QueueListener,
                 previous: list[logging.Handler], previous_level: int) -> None:  # fmt: skip
        self.handler = handler
        self.listener = listener
        self._previous = previous
        self._previous_level = previous_level

    def close(self, timeout: float = 2.0) -> None:
        global _installed
        root = logging.getLogger()
        if self.handler in root.handlers:
            root.removeHandler(self.handler)
            for h in self._previous:
                root.addHandler(h)
            root.setLevel(self._previous_level)
        thread = self.listener._thread  # (QueueListener.stop joins without a timeout)
        if thread is not None:
            # (a full queue: the writer is stuck on stderr; it is a daemon thread, left to the exit)
            with contextlib.suppress(queue.Full):
                self.listener.queue.put_nowait(self.listener._sentinel)
            thread.join(timeout)
            if not thread.is_alive():  # (else a later close waits for it again)
                self.listener._thread = None
        if _installed is self.handler:
            _installed = None


_installed: DroppingQueueHandler | None = None


def dropped_records() -> int:
    """Records the installed handler dropped (0 without one: an embedded daemon logs as its host
    process configured)."""
    h = _installed
    return 0 if h is None else h.dropped


def configure_logging(level: str, stream=None, queue_size: int = LOG_QUEUE_SIZE) -> LogPipe:  # type: ignore[no-untyped-def]
    """Log at ``level`` (a name like ``info`` or ``debug``) for wosplan and uvicorn, through the
    queue to ``stream`` (stderr). The root logger's handlers and level are replaced until
    :meth:`LogPipe.close`.

    Raises :class:`ServeRefusedError` for an unknown level name."""
    global _installed
    numeric = logging.getLevelName(level.upper())
    if not isinstance(numeric, int):
        raise ServeRefusedError(f"unknown log level {level!r}; use debug, info, warning, error or critical")
    writer = logging.StreamHandler(sys.stderr if stream is None else stream)
    writer.setFormatter(logging.Formatter(LOG_FORMAT))
    q: queue.Queue = queue.Queue(queue_size)  # type: ignore[type-arg]
    handler = DroppingQueueHandler(q)
    listener = logging.handlers.QueueListener(q, writer)
    root = logging.getLogger()
    previous, previous_level = list(root.handlers), root.level
    for h in previous:
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(numeric)
    logging.getLogger("wosplan").setLevel(numeric)
    listener.start()
    listener._thread.name = "wosplan-log"  # type: ignore[union-attr]
    _installed = handler
    return LogPipe(handler, listener, previous, previous_level)
