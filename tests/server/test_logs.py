"""The daemon's log: records queued without waiting, written by a thread of their own, dropped and
counted when the queue is full, so that no thread that logs ever waits on stderr."""

from __future__ import annotations

import io
import logging
import queue
import threading
import time
import warnings

import pytest

from wosplan.errors import ServeRefusedError
from wosplan.server.logs import DroppingQueueHandler, configure_logging, dropped_records


def _record(msg: str) -> logging.LogRecord:
    return logging.LogRecord("wosplan.test", logging.INFO, __file__, 1, msg, None, None)


def test_a_full_queue_drops_and_counts_without_waiting():
    h = DroppingQueueHandler(queue.Queue(2))
    t0 = time.perf_counter()
    for i in range(5):
        h.handle(_record(f"line {i}"))
    assert time.perf_counter() - t0 < 0.5
    assert h.dropped == 3 and h.queue.qsize() == 2
    assert h.queue.get_nowait().getMessage() == "line 0"  # the oldest kept, the newest dropped


class _BlockedStream(io.StringIO):
    """A stderr nobody drains: every write waits until ``release`` is set."""

    def __init__(self) -> None:
        super().__init__()
        self.release = threading.Event()
        self.writes = 0

    def write(self, s: str) -> int:
        self.writes += 1
        self.release.wait()
        return super().write(s)


def _wait_for(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_a_blocked_stderr_holds_back_no_thread_that_logs():
    stream = _BlockedStream()
    root = logging.getLogger()
    before = (list(root.handlers), root.level, logging.getLogger("wosplan").level)
    pipe = configure_logging("info", stream=stream, queue_size=10)
    try:
        log = logging.getLogger("wosplan.test")
        log.info("first")
        _wait_for(lambda: stream.writes == 1)  # the writer is stuck on it now
        t0 = time.perf_counter()
        for i in range(100):
            log.info("line %d", i)
        assert time.perf_counter() - t0 < 1.0
        assert dropped_records() == 90  # 10 wait on the queue
        t0 = time.perf_counter()
        pipe.close(timeout=0.2)  # gives up on the stuck writer
        assert time.perf_counter() - t0 < 1.0
        assert (list(root.handlers), root.level, logging.getLogger("wosplan").level) == before
        assert pipe.writer.is_alive()
    finally:
        stream.release.set()
    # unblocked, the writer writes what waited and ends: the stop needed no room on the queue
    pipe.writer.join(10)
    assert not pipe.writer.is_alive()
    assert stream.getvalue().count("\n") == 11 and "line 9\n" in stream.getvalue()
    assert dropped_records() == 0  # nothing installed any more


def test_lines_are_written_by_the_writer_thread_and_flushed_on_close():
    stream = io.StringIO()
    pipe = configure_logging("warning", stream=stream)
    threads = []
    try:
        log = logging.getLogger("wosplan.test")
        log.info("not at this level")
        warnings.warn("through the queue", UserWarning, stacklevel=1)
        try:
            raise ValueError("boom")
        except ValueError:
            log.exception("failed %s", "here")
        threads = [t.name for t in threading.enumerate()]
    finally:
        pipe.close()
    out = stream.getvalue()
    assert "wosplan-log" in threads
    assert "not at this level" not in out
    assert "UserWarning: through the queue" in out  # Python's warnings as log records
    assert " ERROR wosplan.test failed here" in out and "ValueError: boom" in out  # the traceback too
    assert "wosplan-log" not in [t.name for t in threading.enumerate()]


def test_an_unknown_level_is_refused_before_anything_changes():
    before = list(logging.getLogger().handlers)
    with pytest.raises(ServeRefusedError, match="unknown log level 'loud'"):
        configure_logging("loud")
    assert logging.getLogger().handlers == before


def test_an_exception_that_ends_a_thread_is_logged_not_printed(capfd):
    """While the pipe is installed, a thread's uncaught exception goes through the queue like any
    record (the default hook would print it to stderr from that thread); close restores the hook."""
    stream = io.StringIO()
    hook = threading.excepthook
    pipe = configure_logging("warning", stream=stream)
    try:

        def fail() -> None:
            raise RuntimeError("thread boom")

        t = threading.Thread(target=fail, name="wosplan-test-thread")
        t.start()
        t.join()
        quiet = threading.Thread(target=lambda: (_ for _ in ()).throw(SystemExit(3)))
        quiet.start()
        quiet.join()
    finally:
        pipe.close()
    out = stream.getvalue()
    assert " CRITICAL wosplan uncaught exception in thread wosplan-test-thread" in out
    assert "RuntimeError: thread boom" in out and "Traceback" in out
    assert "SystemExit" not in out  # as the default hook: a thread's SystemExit is silent
    assert "thread boom" not in capfd.readouterr().err
    assert threading.excepthook is hook


def test_the_log_writers_own_death_goes_to_the_hook_found_before():
    """The writer thread's exception cannot wait on the queue it drains: the hook that was
    installed before the pipe gets it."""
    seen = []
    before = threading.excepthook
    threading.excepthook = seen.append
    try:
        pipe = configure_logging("warning", stream=io.StringIO())
        try:
            exc = RuntimeError("writer boom")
            threading.excepthook(threading.ExceptHookArgs((RuntimeError, exc, None, pipe.writer)))
            other = threading.Thread(target=lambda: None)
            threading.excepthook(threading.ExceptHookArgs((RuntimeError, exc, None, other)))
        finally:
            pipe.close()
    finally:
        threading.excepthook = before
    assert [a.thread for a in seen] == [pipe.writer]  # the other thread's went to the log
