"""A robot's planning thread: posted calls run one at a time, in the order they were posted.

:class:`concurrent.futures.ThreadPoolExecutor` with one worker does the same, but every call pays
for a ``Future``, the executor's locks and, from asyncio, ``run_in_executor``'s chaining of two
futures: on a VM that has idled between teleop requests (20-40 ms), handing one request over cost
about 0.1 ms of cold code on the event loop. :meth:`WorkerThread.post` is a queue put; the caller's
``done`` callback runs on the worker and hands the outcome back its own way (the server with one
``call_soon_threadsafe``). :meth:`WorkerThread.submit` keeps the executor's ``Future`` interface for
everything else.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from concurrent.futures import CancelledError, Future
from typing import Any, Protocol

from wosplan.dispatch.priority import apply_realtime_priority

__all__ = ["DoneFn", "WorkerThread"]

log = logging.getLogger("wosplan.service")

#: ``done(result, exc)``: called on the worker after a posted call, ``exc`` None unless it raised.
DoneFn = Callable[[Any, BaseException | None], None]


class _Token(Protocol):
    def cancelled(self) -> bool: ...


class _Item:
    __slots__ = ("done", "fn", "token")

    def __init__(self, fn: Callable[[], Any], done: DoneFn | None, token: _Token | None) -> None:
        self.fn, self.done, self.token = fn, done, token


class WorkerThread:
    """One thread (started on the first call) running posted calls in order.

    name: the thread's name. rt_priority: its SCHED_FIFO priority (None: normal;
    :mod:`wosplan.dispatch.priority`), taken when it starts. A call whose ``token`` is cancelled
    when its turn comes is skipped, as an executor skips a cancelled future (a client that left
    before its request started). The thread is a daemon thread: :meth:`shutdown`
    (``RobotService.close()``) ends it after the calls already posted; at interpreter exit without
    it, calls not yet run are abandoned.
    """

    def __init__(self, name: str, rt_priority: int | None = None) -> None:
        self.name = name
        self.rt_priority = rt_priority
        self._queue: queue.SimpleQueue[_Item | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._shutdown = False

    def post(self, fn: Callable[[], Any], done: DoneFn | None = None, token: _Token | None = None) -> None:
        """Run ``fn()`` on the thread after every call posted before it, then ``done(result, exc)``
        there (exceptions of ``fn`` go to ``done``, never up the thread). Raises RuntimeError after
        :meth:`shutdown`."""
        with self._lock:  # (so that no call lands behind the stop mark, where nothing runs it)
            if self._shutdown:
                raise RuntimeError(f"{self.name} was shut down")
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()
            self._queue.put(_Item(fn, done, token))

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        """``fn(*args, **kwargs)`` on the thread, as :meth:`ThreadPoolExecutor.submit` runs it."""
        fut: Future[Any] = Future()

        def call() -> None:
            if not fut.set_running_or_notify_cancel():
                return
            try:
                result = fn(*args, **kwargs)
            except BaseException as exc:
                fut.set_exception(exc)
            else:
                fut.set_result(result)

        self.post(call, lambda _r, exc: fut.cancel() if isinstance(exc, CancelledError) else None)
        return fut

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        """Stop taking calls; ``cancel_futures``: drop the ones not started (each one's ``done`` gets
        a CancelledError: a ``submit`` future is cancelled); ``wait``: join the thread. Idempotent."""
        with self._lock:
            first = not self._shutdown
            self._shutdown = True
            thread = self._thread
        if cancel_futures:
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    first = True  # (a second call drained the stop mark: put it back)
                elif item.done is not None:
                    item.done(None, CancelledError())  # its waiter is told, not left hanging
        if first and thread is not None:
            self._queue.put(None)
        if wait and thread is not None and thread is not threading.current_thread():
            thread.join()

    # -- internals --------------------------------------------------------------------------------
    def _run(self) -> None:
        if self.rt_priority is not None:
            apply_realtime_priority(self.rt_priority, self.name, reset_on_fork=True)
        get = self._queue.get
        while (item := get()) is not None:
            self._call(item)
            del item

    def _call(self, item: _Item) -> None:
        token = item.token
        if token is not None and token.cancelled():
            return
        try:
            result, exc = item.fn(), None
        except BaseException as e:
            result, exc = None, e
        if item.done is None:
            if exc is not None:  # nobody else will see it
                log.error("%s: a posted call raised", self.name, exc_info=exc)
            return
        try:
            item.done(result, exc)
        except Exception:
            log.exception("%s: a done callback failed", self.name)
