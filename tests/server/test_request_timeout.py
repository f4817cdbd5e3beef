"""The request deadline (wosplan.server.timeouts): a connection that does not send a whole HTTP
request within ``request_timeout`` is closed; one that did is served however long its answer
takes; a WebSocket, once open, is not cut; and /metrics counts the closed ones."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time

import httpx
import pytest
import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import PlainTextResponse
from starlette.routing import Route, WebSocketRoute
from starlette.websockets import WebSocket
from websockets.sync.client import connect

from wosplan.server.config import ServerSettings
from wosplan.server.run import serve_in_thread, uvicorn_config
from wosplan.server.timeouts import REQUEST_TIMEOUT_S, http_protocol, timed_out_connections

TIMEOUT = 0.5


async def _echo_body(request: Request) -> PlainTextResponse:
    return PlainTextResponse(str(len(await request.body())))


async def _slow(request: Request) -> PlainTextResponse:
    await asyncio.sleep(3 * TIMEOUT)
    return PlainTextResponse("late but whole")


async def _ws(ws: WebSocket) -> None:
    await ws.accept()
    async for text in ws.iter_text():
        await ws.send_text(text)


@pytest.fixture(scope="module", params=["auto", "h11"])
def srv(request):
    """The app under uvicorn with the deadline: as ``wosplan serve`` runs it (httptools), and on
    uvicorn's pure-Python protocol (h11, where httptools is not installed)."""
    app = Starlette(routes=[Route("/body", _echo_body, methods=["POST"]), Route("/slow", _slow),
                            WebSocketRoute("/ws", _ws)])  # fmt: skip
    settings = ServerSettings(log_level="warning", request_timeout=TIMEOUT)
    if request.param == "auto":
        with serve_in_thread(app, settings) as s:
            yield s
        return
    real, used = uvicorn.Config.__init__, []

    def with_h11(self, *a, **k):  # serve_in_thread's own config, on the other protocol class
        used.append(http_protocol(TIMEOUT, "h11"))
        real(self, *a, **{**k, "http": used[-1]})

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(uvicorn.Config, "__init__", with_h11)
        with serve_in_thread(app, settings) as s:
            mp.undo()
            assert [c.__mro__[1].__name__ for c in used] == ["_H11"]
            yield s


def _closed_after(sock: socket.socket, limit: float) -> float | None:
    """Seconds until the server closes ``sock`` (None: still open after ``limit``)."""
    sock.settimeout(limit)
    t0 = time.monotonic()
    try:
        while sock.recv(4096):
            pass
    except TimeoutError:
        return None
    except ConnectionResetError:
        pass
    return time.monotonic() - t0


def _connect(srv) -> socket.socket:
    return socket.create_connection(("127.0.0.1", srv.port), timeout=5)


@pytest.mark.parametrize(
    "sent",
    [
        b"",
        b"GET /slow HTTP/1.1\r\nHost: x\r\n",
        b"POST /body HTTP/1.1\r\nHost: x\r\nContent-Length: 10\r\n\r\nab",
    ],
    ids=["nothing", "half-a-head", "half-a-body"],
)
def test_a_connection_that_does_not_send_a_whole_request_is_closed(srv, sent: bytes) -> None:
    before = timed_out_connections()
    with contextlib.closing(_connect(srv)) as sock:
        sock.sendall(sent)
        took = _closed_after(sock, 10 * TIMEOUT)
    assert took is not None and took < 4 * TIMEOUT
    assert timed_out_connections() == before + 1


def test_a_request_that_arrived_in_time_is_answered_however_long_it_takes(srv) -> None:
    before = timed_out_connections()
    with httpx.Client(base_url=srv.url, timeout=10) as c:
        r = c.get("/slow")
        assert r.status_code == 200 and r.text == "late but whole"
        # the same keep-alive connection: each answer starts a new deadline for the next request
        assert c.post("/body", content=b"x" * 1000).text == "1000"
        assert c.post("/body", content=b"y" * 10).text == "10"
    assert timed_out_connections() == before


def test_after_an_answer_the_next_request_gets_the_same_deadline(srv) -> None:
    with contextlib.closing(_connect(srv)) as sock:
        sock.sendall(b"POST /body HTTP/1.1\r\nHost: x\r\nContent-Length: 3\r\n\r\nabc")
        assert sock.recv(4096).startswith(b"HTTP/1.1 200")
        sock.sendall(b"GET /body HTTP/1.1\r\n")  # and then nothing
        took = _closed_after(sock, 10 * TIMEOUT)
    assert took is not None and took < 4 * TIMEOUT


def test_an_idle_keep_alive_connection_is_left_to_uvicorns_keep_alive_timeout(srv) -> None:
    before = timed_out_connections()
    with contextlib.closing(_connect(srv)) as sock:
        sock.sendall(b"POST /body HTTP/1.1\r\nHost: x\r\nContent-Length: 3\r\n\r\nabc")
        assert sock.recv(4096).startswith(b"HTTP/1.1 200")
        assert _closed_after(sock, 3 * TIMEOUT) is None  # (uvicorn closes it after 5 s)
        sock.sendall(b"POST /body HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\nab")
        assert sock.recv(4096).endswith(b"\r\n\r\n2")
    assert timed_out_connections() == before


def _answers(sock: socket.socket, n: int, limit: float) -> tuple[int, bool]:
    """(status lines read, whether the server closed) once ``n`` answers came, it closed, or
    ``limit`` [s] passed."""
    sock.settimeout(0.2)
    got, end = b"", time.monotonic() + limit
    while got.count(b"HTTP/1.1 200") < n and time.monotonic() < end:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except ConnectionResetError:
            chunk = b""
        if not chunk:
            return got.count(b"HTTP/1.1 200"), True
        got += chunk
    return got.count(b"HTTP/1.1 200"), False


POST3 = b"POST /body HTTP/1.1\r\nHost: x\r\nContent-Length: 3\r\n\r\nabc"


def test_a_pipelined_request_whose_body_stalls_is_closed(srv) -> None:
    before = timed_out_connections()
    with contextlib.closing(_connect(srv)) as sock:
        sock.sendall(POST3 + b"POST /body HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\nab")
        assert _answers(sock, 1, 5)[0] == 1
        took = _closed_after(sock, 10 * TIMEOUT)
    assert took is not None and took < 4 * TIMEOUT
    assert timed_out_connections() == before + 1


def test_pipelined_requests_are_answered_however_long_each_takes(srv) -> None:
    before = timed_out_connections()
    with contextlib.closing(_connect(srv)) as sock:
        sock.sendall(POST3 + b"GET /slow HTTP/1.1\r\nHost: x\r\n\r\n")  # the second takes 3 x the timeout
        time.sleep(TIMEOUT)
        sock.sendall(POST3)  # sent while the slow one runs
        assert _answers(sock, 3, 15 * TIMEOUT) == (3, False)
    assert timed_out_connections() == before


def test_an_open_websocket_is_not_cut_by_the_deadline(srv) -> None:
    before = timed_out_connections()
    with connect(f"ws://127.0.0.1:{srv.port}/ws", open_timeout=5) as ws:
        time.sleep(3 * TIMEOUT)
        ws.send("still here")
        assert ws.recv(timeout=5) == "still here"
    assert timed_out_connections() == before


def test_the_daemons_metrics_count_the_closed_connections() -> None:
    from server_util import running_server

    def counted(served) -> int:
        line = next(ln for ln in served.get("/metrics").text.splitlines()
                    if ln.startswith("wosplan_http_connections_timed_out_total "))  # fmt: skip
        return int(line.split()[1])

    with running_server(request_timeout=TIMEOUT) as served:
        before = counted(served)
        port = int(served.url.rsplit(":", 1)[1])
        with contextlib.closing(socket.create_connection(("127.0.0.1", port), timeout=5)) as sock:
            assert _closed_after(sock, 10 * TIMEOUT) is not None
        assert counted(served) == before + 1
        assert served.state()["q"]  # the daemon serves on


def test_the_default_and_the_settings_reach_uvicorn() -> None:
    assert ServerSettings().request_timeout == REQUEST_TIMEOUT_S
    cfg = uvicorn_config(Starlette(), ServerSettings(request_timeout=2.5))
    cfg.load()
    assert cfg.http_protocol_class.request_timeout == 2.5
    with pytest.raises(ValueError):
        ServerSettings(request_timeout=0)
    with pytest.raises(ValueError, match="impl must be"):
        http_protocol(1.0, "h2")
