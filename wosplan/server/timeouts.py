"""A deadline on each HTTP request's arrival: a connection that holds its socket without sending a
whole request is closed.

uvicorn closes an idle keep-alive connection only after a response (``timeout_keep_alive``). A
connection that never sends a request, or sends half a request head and stops, holds its socket
and its protocol object until the client goes: a few hundred such sockets from one client would
use up the daemon's file descriptors. These protocol classes are uvicorn's own, with one timer:
from the connection's start, and again after each response, the next request (its head and its
body) must arrive within ``request_timeout`` seconds once it has begun (a new connection's from
its start). A keep-alive connection that sends nothing after an answer is uvicorn's to close. A
request that arrived in time is never cut, however long its answer takes, and a WebSocket, once
upgraded, is not this protocol's any more (its pings and the frame cap govern it).
"""

from __future__ import annotations

import asyncio
import importlib.util
import threading
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["REQUEST_TIMEOUT_S", "http_protocol", "timed_out_connections"]

#: Seconds a connection may take to send a whole request unless ``--request-timeout`` says otherwise.
REQUEST_TIMEOUT_S = 10.0

_count_lock = threading.Lock()
_timed_out = 0


def timed_out_connections() -> int:
    """Connections this process closed for a request that did not arrive in time (every server
    in it: the tests' servers share one process)."""
    return _timed_out


def _count() -> None:
    global _timed_out
    with _count_lock:
        _timed_out += 1


_PIPELINED = object()  # what the deadline of a request whose head is in waits for: no head


class _RequestDeadline:
    """The timer, for one of uvicorn's HTTP protocol classes (the mixin comes first in the MRO)."""

    request_timeout: float = REQUEST_TIMEOUT_S

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)  # type: ignore[misc]
        self._deadline: asyncio.TimerHandle | None = None
        self._between = False  # an answer was sent and the next request has not begun
        self._arm()

    def data_received(self, data: bytes) -> None:
        if self._between:  # the next request's first bytes: its deadline starts now
            self._between = False
            self._arm()
        super().data_received(data)  # type: ignore[misc]

    def on_response_complete(self) -> None:
        super().on_response_complete()  # type: ignore[misc]
        cycle = self.cycle  # type: ignore[attr-defined]
        if cycle is not None and not cycle.response_complete:
            # a pipelined request, its head already in, started: its body must still come in time
            # (half a pipelined head leaves uvicorn's keep-alive timer armed, which closes it)
            self._between = False
            self._arm(_PIPELINED)
        else:
            self._disarm()  # (idle keep-alive is uvicorn's timeout_keep_alive)
            self._between = True

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)  # type: ignore[misc]

    def _arm(self, waiting_for: Any = None) -> None:
        """The deadline for the request after ``waiting_for`` (default: the current cycle, the
        last request's until a new one starts)."""
        self._disarm()
        if waiting_for is None:
            waiting_for = self.cycle  # type: ignore[attr-defined]
        self._deadline = self.loop.call_later(  # type: ignore[attr-defined]
            self.request_timeout, self._expired, waiting_for
        )

    def _disarm(self) -> None:
        if getattr(self, "_deadline", None) is not None:
            self._deadline.cancel()  # type: ignore[union-attr]
            self._deadline = None

    def _expired(self, waiting_for: Any) -> None:
        self._deadline = None
        transport = self.transport  # type: ignore[attr-defined]
        if transport.is_closing() or transport.get_protocol() is not self:
            return  # gone, or upgraded to a WebSocket
        cycle = self.cycle  # type: ignore[attr-defined]
        head_missing = cycle is waiting_for
        body_missing = not head_missing and cycle.more_body and not cycle.response_started
        if head_missing or body_missing:
            _count()
            transport.close()


class _H11(_RequestDeadline, H11Protocol):
    pass


def http_protocol(request_timeout: float = REQUEST_TIMEOUT_S, impl: str = "auto") -> type:
    """uvicorn's HTTP protocol class with the request deadline ``request_timeout`` [s]. impl:
    ``h11``, ``httptools``, or ``auto`` (httptools when installed, as uvicorn's ``auto``)."""
    if impl == "auto":
        impl = "httptools" if importlib.util.find_spec("httptools") is not None else "h11"
    base: type = _H11
    if impl == "httptools":
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

        base = type("_HttpTools", (_RequestDeadline, HttpToolsProtocol), {})
    elif impl != "h11":
        raise ValueError(f"impl must be auto, h11 or httptools, got {impl!r}")
    return type(base.__name__, (base,), {"request_timeout": float(request_timeout)})
