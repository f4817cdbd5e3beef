"""Fixtures of the reliability suite: real uvicorn servers on loopback, a log guard.

The servers come from ``tests/server/server_util.py`` (imported, not copied). ``rt_server`` is one
realtime daemon shared by the WebSocket-abuse, fault and load modules; ``log_guard`` fails a test
when the daemon logged an unexpected ERROR record or a thread died of an exception.
"""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

from rel_util import LogGuard
from server_util import Served, running_server


@pytest.fixture
def log_guard() -> Iterator[LogGuard]:
    guard = LogGuard()
    root = logging.getLogger()
    root.addHandler(guard)
    old_hook = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        guard.thread_errors.append(f"thread {args.thread.name if args.thread else '?'}: {args.exc_value!r}")
        old_hook(args)

    threading.excepthook = hook
    try:
        yield guard
    finally:
        threading.excepthook = old_hook
        root.removeHandler(guard)
    bad = guard.unexpected()
    assert not bad, f"the daemon logged unexpected errors: {bad[:5]}"


@pytest.fixture(scope="session")
def rt_server() -> Iterator[Served]:
    """A realtime daemon (dispatchers at 100 Hz on the wall clock) shared by several modules."""
    with running_server(clock="realtime") as served:
        yield served
