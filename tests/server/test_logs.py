"""The daemon's log: records queued without waiting, written by a thread of their own, dropped and
counted when the queue is full, so that no thread that logs ever waits on stderr."""

from __future__ import annotations

import io
import logging
import queue
import threading
import time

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


def test_a_blocked_stderr_holds_back_no_thread_that_logs():
    stream = _BlockedStream()
    root_before = list(logging.getLogger().handlers), logging.getLogger().level
    pipe = configure_logging("info", stream=stream, queue_size=10)
    try:
        log = logging.getLogger("wosplan.test")
        t0 = time.perf_counter()
        for i in range(100):  # the writer is stuck on the first; the queue holds 10
            log.info("line %d", i)
        assert time.perf_counter() - t0 < 1.0
        assert 80 <= dropped_records() <= 90  # (the writer took one or none off the queue)
        t0 = time.perf_counter()
        pipe.close(timeout=0.2)  # gives up on the stuck writer
        assert time.perf_counter() - t0 < 1.0
        assert (logging.getLogger().handlers, logging.getLogger().level) == root_before
    finally:
        stream.release.set()
        pipe.close()
    assert dropped_records() == 0  # nothing installed any more


def test_lines_are_written_by_the_writer_thread_and_flushed_on_close():
    stream = io.StringIO()
    pipe = configure_logging("warning", stream=stream)
    threads = []
    try:
        log = logging.getLogger("wosplan.test")
        log.info("not at this level")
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
    assert " ERROR wosplan.test failed here" in out and "ValueError: boom" in out  # the traceback too
    assert "wosplan-log" not in [t.name for t in threading.enumerate()]


def test_an_unknown_level_is_refused_before_anything_changes():
    before = list(logging.getLogger().handlers)
    with pytest.raises(ServeRefusedError, match="unknown log level 'loud'"):
        configure_logging("loud")
    assert logging.getLogger().handlers == before
