"""Helpers of the server tests: the real-server context manager, clients and trace checks."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import math
import os
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np

from wosplan.config import load_cell
from wosplan.kinematics.model import RobotModel
from wosplan.server.app import create_app
from wosplan.server.config import ServerSettings
from wosplan.server.run import serve_in_thread
from wosplan.service.cell import CellService
from wosplan.service.robot import ServiceLimits

MAX_WAYPOINTS = 200


@dataclass
class Served:
    """A running daemon: ``url`` (http://127.0.0.1:PORT), ``ws_url``, the cell and an HTTP client."""

    url: str
    ws_url: str
    cell: CellService
    client: httpx.Client
    token: str | None

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return self.client.get(path, **kw)

    def post(self, path: str, body: Any = None, **kw: Any) -> httpx.Response:
        if body is not None:
            kw["json"] = body
        return self.client.post(path, **kw)

    def ok(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        r = self.post(path, body) if method == "POST" else self.get(path)
        assert r.status_code == 200, (path, r.status_code, r.text)
        return r.json()

    def advance(self, seconds: float) -> float:
        return self.ok("POST", "/v1/sim/advance", {"seconds": seconds})["time"]

    def state(self, robot: str = "fr3") -> dict[str, Any]:
        return self.ok("GET", f"/v1/robots/{robot}/state")

    def now(self) -> float:
        return self.ok("GET", "/v1/sim")["time"]

    def trace(self, robot: str = "fr3", last: float = 60.0) -> dict[str, np.ndarray]:
        data = self.ok("GET", f"/v1/robots/{robot}/trace?last={last}")
        return {k: np.asarray(v, dtype=float) for k, v in data.items()}


@contextlib.contextmanager
def running_server(
    *,
    token: str | None = None,
    clock: str = "lockstep",
    paused: bool = True,
    max_body_bytes: int = 1_000_000,
    max_waypoints: int = MAX_WAYPOINTS,
    request_timeout: float | None = None,
    allow_origins: tuple[str, ...] | list[str] = (),
) -> Iterator[Served]:
    """Start cell + app + uvicorn on a free loopback port; stop and join everything on exit."""
    before = set(threading.enumerate())
    cell = CellService(load_cell(), clock_mode=clock, limits=ServiceLimits(max_waypoints=max_waypoints))  # type: ignore[arg-type]
    app = create_app(cell, token=token, max_body_bytes=max_body_bytes, owns_cell=True, start_paused=paused,
                     allow_origins=allow_origins)
    settings = ServerSettings(max_body_bytes=max_body_bytes, log_level="warning")
    if request_timeout is not None:
        settings = settings.model_copy(update={"request_timeout": request_timeout})
    srv = None
    try:
        with serve_in_thread(app, settings, thread_name="test-uvicorn") as srv:
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            client = httpx.Client(base_url=srv.url, headers=headers, timeout=30)
            try:
                yield Served(srv.url, srv.ws_url, cell, client, token)
            finally:
                client.close()
    finally:
        cell.stop()
        if srv is not None:
            assert not srv.thread.is_alive(), "uvicorn did not stop"
            time.sleep(0.05)
            stray = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
            assert not stray, f"threads left behind: {stray}"


# -- a cell without robots: for a Daemon and Connection on a test's own event loop -----------------------
class FakeRobot:
    """A robot whose ``state()`` counts its calls (``n``, one per state snapshot) in its time."""

    def __init__(self, rid: str) -> None:
        self.id = rid
        self.n = 0

    def state(self) -> dict[str, Any]:
        self.n += 1
        return {"time": self.n * 0.01, "q": [0.0] * 6}


class FakeCell:
    """What a :class:`~wosplan.server.daemon.Daemon` needs of a cell: ``robots`` and ``robot()``."""

    def __init__(self, robots: tuple[str, ...] = ("a", "b", "c")) -> None:
        self.robots = {r: FakeRobot(r) for r in robots}

    def robot(self, rid: str) -> FakeRobot:
        return self.robots[rid]


class ScriptedSocket:
    """The ASGI WebSocket of a :class:`~wosplan.server.ws.Connection` on a test's own event loop:
    its client sends ``frames`` (dicts as JSON; more through ``inbox``) and reads ``reads`` frames,
    whose texts are ``sent``; a send beyond them waits, as on a socket the client does not read."""

    def __init__(self, frames: list[Any] = (), reads: int = 1) -> None:  # type: ignore[assignment]
        self.inbox: asyncio.Queue[str] = asyncio.Queue()
        for f in frames:
            self.inbox.put_nowait(f if isinstance(f, str) else json.dumps(f))
        self.reads = reads
        self.sent: list[str] = []

    async def receive(self) -> dict[str, Any]:
        return {"type": "websocket.receive", "text": await self.inbox.get()}

    async def send(self, message: dict[str, Any]) -> None:
        if len(self.sent) >= self.reads:
            await asyncio.sleep(3600)
        self.sent.append(message["text"])


# -- trace checks ------------------------------------------------------------------------------------
def limits_of(cell: CellService, robot: str) -> Any:
    return cell.robot(robot).config.limits


def assert_continuous(tr: dict[str, np.ndarray], lim: Any, hz: float, slack: float = 1.05) -> None:
    """Consecutive ticks: |Δq_ref| <= v_max/f, |Δqd_ref| <= a_max/f, |Δqdd_ref| <= j_max/f (× slack)."""
    assert len(tr["t"]) > 2
    dt = np.diff(tr["t"])
    assert np.allclose(dt, 1.0 / hz, atol=1e-9), "ticks are not evenly spaced"
    for key, bound in (("q_ref", lim.v_max), ("qd_ref", lim.a_max), ("qdd_ref", lim.j_max)):
        step = np.abs(np.diff(tr[key], axis=0))
        worst = float(np.max(step / (np.asarray(bound) / hz)))
        assert worst <= slack, f"{key} jumps {worst:.3f} × its per-tick bound"


def fk_positions(cell: CellService, robot: str, Q: np.ndarray) -> np.ndarray:
    model = RobotModel(cell.robot(robot).config)
    return np.array([model.pose_list(q)[:3] for q in Q])


def rows_at(tr: dict[str, np.ndarray], times: Any) -> np.ndarray:
    """Indices of the trace rows at the given robot-clock times (each must be a tick)."""
    idx = []
    for t in np.atleast_1d(times):
        i = int(np.argmin(np.abs(tr["t"] - t)))
        assert abs(tr["t"][i] - t) < 1e-6, f"no tick at t={t}"
        idx.append(i)
    return np.array(idx)


def angle_wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def raw_ws(port: int, *, rcvbuf: int = 4096, sndbuf: int | None = None) -> socket.socket:
    """A WebSocket client on a bare socket (small buffers: back-pressure comes soon), upgraded on
    ``/v1/ws``; the tests write frames and read (or do not read) themselves."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    if sndbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, sndbuf)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET /v1/ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock
