"""An in-process wosplan daemon for the examples (``--embedded``, the default).

:func:`embedded_daemon` builds the default cell as a :class:`~wosplan.service.cell.CellService`
(``lockstep`` or ``realtime`` clock), serves it with the real FastAPI app behind a real uvicorn
server on a free loopback port in a background thread, and yields an :class:`EmbeddedDaemon` with
the URL. The examples then talk to it exactly as to ``wosplan serve``: over HTTP and WebSocket
only. The handle also exposes the cell, for the one thing a wire client cannot do: put objects into
the simulated world (``daemon.cell.runtime.world``, pybullet under ``world.lock``).

A lockstep daemon starts paused at t = 0, like ``wosplan serve --clock lockstep``; clients pace
it with ``POST /v1/sim/advance``.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import uvicorn

from wosplan.config import load_cell
from wosplan.server.app import create_app
from wosplan.server.config import ServerSettings
from wosplan.server.run import uvicorn_config
from wosplan.service.cell import CellService

__all__ = ["EmbeddedDaemon", "embedded_daemon"]

Clock = Literal["lockstep", "realtime"]


@dataclass(frozen=True)
class EmbeddedDaemon:
    """A daemon running in this process: ``url`` (``http://127.0.0.1:PORT``), ``ws_url`` and the
    served :class:`CellService` (for scene set-up only; clients use the URLs)."""

    url: str
    ws_url: str
    cell: CellService
    clock: Clock


def _free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


@contextlib.contextmanager
def embedded_daemon(clock: Clock = "lockstep", *, start_timeout: float = 60.0) -> Iterator[EmbeddedDaemon]:
    """Run the default cell behind uvicorn on a free loopback port until the ``with`` block ends.

    Args:
        clock: ``lockstep`` (starts paused at t = 0; advance it over HTTP) or ``realtime``.
        start_timeout: seconds to wait for uvicorn to accept connections.

    Yields:
        The running daemon. On exit the server, the dispatchers, the physics and pybullet stop.
    """
    cell = CellService(load_cell(), clock_mode=clock)
    try:
        app = create_app(cell, owns_cell=True, start_paused=clock == "lockstep")
        sock = _free_socket()
    except BaseException:
        cell.stop()
        raise
    port = sock.getsockname()[1]
    settings = ServerSettings(host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(uvicorn_config(app, settings))
    thread = threading.Thread(
        target=server.run, kwargs={"sockets": [sock]}, name="example-uvicorn", daemon=True
    )
    thread.start()
    try:
        deadline = time.monotonic() + start_timeout
        while not server.started:
            if not thread.is_alive():
                raise RuntimeError("the embedded daemon died during start-up")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the embedded daemon did not start within {start_timeout} s")
            time.sleep(0.01)
        yield EmbeddedDaemon(f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}/v1/ws", cell, clock)
    finally:
        server.should_exit = True
        thread.join(20)
        sock.close()
        cell.stop()  # idempotent; the app's lifespan normally stopped it already
