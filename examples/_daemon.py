"""An in-process wosplan daemon for the examples (``--embedded``, the default).

:func:`embedded_daemon` builds the default cell as a :class:`~wosplan.service.cell.CellService`
(``lockstep`` or ``realtime`` clock), serves it with the real FastAPI app behind a real uvicorn
server on a free loopback port in a background thread, and yields an :class:`EmbeddedDaemon` with
the URL. The examples then talk to it exactly as to ``wosplan serve``: over HTTP and WebSocket
only. The handle also exposes the cell, for the one thing a wire client cannot do: put objects into
the simulated world (``daemon.cell.runtime.world``, pybullet under ``world.lock``; in real time
only with ``needs_world=True``, since the daemon's physics otherwise runs in a child process).

A lockstep daemon starts paused at t = 0, like ``wosplan serve --clock lockstep``; clients pace
it with ``POST /v1/sim/advance``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

from wosplan.config import load_cell
from wosplan.server.app import create_app
from wosplan.server.config import ServerSettings
from wosplan.server.run import serve_in_thread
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


@contextlib.contextmanager
def embedded_daemon(
    clock: Clock = "lockstep", *, start_timeout: float = 60.0, needs_world: bool = False
) -> Iterator[EmbeddedDaemon]:
    """Run the default cell behind uvicorn on a free loopback port until the ``with`` block ends.

    Args:
        clock: ``lockstep`` (starts paused at t = 0; advance it over HTTP) or ``realtime``.
        start_timeout: seconds to wait for uvicorn to accept connections.
        needs_world: the example sets up the scene in the pybullet world itself
            (``cell.runtime.world``), so in real time the physics runs in this process
            (``physics="thread"``) instead of the daemon's default physics process.

    Yields:
        The running daemon. On exit the server, the dispatchers, the physics and pybullet stop.
    """
    cell = CellService(load_cell(), clock_mode=clock, physics="thread" if needs_world else None)
    try:
        app = create_app(cell, owns_cell=True, start_paused=clock == "lockstep")
        settings = ServerSettings(log_level="warning")
        with serve_in_thread(
            app, settings, start_timeout=start_timeout, thread_name="example-uvicorn"
        ) as srv:
            yield EmbeddedDaemon(srv.url, srv.ws_url, cell, clock)
    finally:
        cell.stop()  # idempotent; the app's lifespan normally stopped it already
