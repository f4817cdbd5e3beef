"""serve_in_thread: the one in-process uvicorn runner of the tests, the examples and bench e2e."""

from __future__ import annotations

import contextlib

import httpx
import pytest
from starlette.applications import Starlette
from starlette.responses import PlainTextResponse
from starlette.routing import Route

from wosplan.server.config import ServerSettings
from wosplan.server.run import ServeRefusedError, serve_in_thread


def _app(fail: bool = False) -> Starlette:
    @contextlib.asynccontextmanager
    async def lifespan(app):
        if fail:
            raise RuntimeError("start-up fails")
        yield

    return Starlette(routes=[Route("/", lambda r: PlainTextResponse("up"))], lifespan=lifespan)


def test_it_serves_on_a_free_loopback_port_and_stops_its_thread() -> None:
    settings = ServerSettings(host="0.0.0.0", port=8080, log_level="warning")  # both are replaced
    with serve_in_thread(_app(), settings, thread_name="t-uvicorn") as srv:
        assert srv.url == f"http://127.0.0.1:{srv.port}" and srv.port != 8080
        assert httpx.get(srv.url + "/").text == "up"
        assert srv.thread.name == "t-uvicorn" and srv.thread.is_alive()
    assert not srv.thread.is_alive()


def test_a_server_that_dies_during_start_up_is_a_clear_error() -> None:
    """uvicorn's sys.exit(3) on a failed start-up stays in its thread (no unhandled thread
    exception) and becomes the error, with the exit code."""
    with pytest.raises(ServeRefusedError, match=r"start-up \(exit code 3\)"), serve_in_thread(
        _app(fail=True), ServerSettings(log_level="critical")
    ):
        pass


def _ws_app() -> Starlette:
    from starlette.routing import WebSocketRoute

    async def echo(ws) -> None:
        await ws.accept()
        await ws.send_text(await ws.receive_text())
        await ws.close()

    return Starlette(routes=[WebSocketRoute("/ws", echo)])


@pytest.mark.parametrize("compression", [False, True])
def test_websocket_compression_is_offered_only_when_configured(compression: bool) -> None:
    """The client offers permessage-deflate (websockets does by default); the daemon takes it only
    with ``ws_compression`` (off by default: deflating every small frame costs latency)."""
    from websockets.sync.client import connect

    settings = ServerSettings(log_level="warning", ws_compression=compression)
    assert ServerSettings().ws_compression is False
    with serve_in_thread(_ws_app(), settings) as srv, connect(srv.ws_url.replace("/v1/ws", "/ws")) as ws:
        offered = ws.request.headers.get("Sec-WebSocket-Extensions", "")
        taken = ws.response.headers.get("Sec-WebSocket-Extensions", "")
        ws.send("ping")
        assert ws.recv() == "ping"
    assert "permessage-deflate" in offered
    assert ("permessage-deflate" in taken) is compression
