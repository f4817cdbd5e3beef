"""Requests a browser sends for another site's page are refused (wosplan.server.origin): a POST or
a WebSocket handshake with a foreign Origin, and without a token a Host that is not loopback
(DNS rebinding). Clients outside a browser (no Origin), the daemon's own pages and allowed
origins are served; a refusal changes nothing."""

from __future__ import annotations

import json
import socket

import httpx
import pytest
from server_util import running_server
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from wosplan.server.config import ServerSettings

EVIL = "http://evil.example"


@pytest.fixture(scope="module")
def guarded():
    with running_server(allow_origins=["http://localhost:3000"]) as served:
        yield served


def _move(served, **kw) -> httpx.Response:
    q = served.state("lite6")["q"]
    body = {"waypoints": [{"q": [q[0] + 0.1, *q[1:]], "duration": 0.5}]}
    return httpx.post(served.url + "/v1/robots/lite6/rt-move-joint", content=json.dumps(body), **kw)


def test_a_post_for_another_sites_page_is_refused_and_moves_nothing(guarded) -> None:
    before = guarded.state("lite6")
    for headers in ({"Origin": EVIL, "Content-Type": "text/plain"}, {"Origin": "null"}):
        r = _move(guarded, headers=headers)
        assert r.status_code == 403, r.text
        err = r.json()["error"]
        assert err["code"] == "forbidden" and err["details"]["origin"] == headers["Origin"]
        assert "--allow-origin" in err["message"]
    after = guarded.state("lite6")
    assert after["motion"] == before["motion"] and after["q_ref"] == before["q_ref"]
    # an empty POST is no exception (a cross-site page could otherwise stop or reset robots)
    r = httpx.post(guarded.url + "/v1/robots/lite6/stop", headers={"Origin": EVIL})
    assert r.status_code == 403
    metrics = guarded.get("/metrics").text
    assert 'outcome="forbidden"' in metrics


def test_clients_outside_a_browser_the_daemons_own_pages_and_allowed_origins_are_served(guarded) -> None:
    assert _move(guarded).status_code == 200  # curl, scripts: no Origin
    assert _move(guarded, headers={"Origin": guarded.url}).status_code == 200  # the dashboard
    tls = guarded.url.replace("http://", "https://")  # behind a proxy that ends TLS
    assert _move(guarded, headers={"Origin": tls}).status_code == 200
    assert _move(guarded, headers={"Origin": "http://localhost:3000/"}).status_code == 200
    # reading needs no Origin check: the browser shows another site's page no answer
    assert httpx.get(guarded.url + "/v1/robots", headers={"Origin": EVIL}).status_code == 200


def test_a_websocket_handshake_for_another_sites_page_is_refused(guarded) -> None:
    with pytest.raises(InvalidStatus) as err:
        connect(guarded.ws_url, additional_headers={"Origin": EVIL}, open_timeout=5)
    assert err.value.response.status_code == 403
    assert json.loads(err.value.response.body)["error"]["code"] == "forbidden"
    for origin in (None, guarded.url, "http://localhost:3000"):
        headers = {"Origin": origin} if origin else {}
        with connect(guarded.ws_url, additional_headers=headers, open_timeout=5) as ws:
            ws.send(json.dumps({"id": 1, "type": "get-state", "robot_id": "fr3"}))
            assert json.loads(ws.recv(timeout=5))["ok"] is True


def test_without_a_token_only_loopback_names_reach_the_api(guarded) -> None:
    """A site that points its own name at 127.0.0.1 makes its page same-origin: the Host gives it away."""
    r = httpx.get(guarded.url + "/v1/robots", headers={"Host": "evil.example:8080"})
    assert r.status_code == 403 and r.json()["error"]["details"]["host"] == "evil.example:8080"
    port = int(guarded.url.rsplit(":", 1)[1])
    with pytest.raises(InvalidStatus) as err:  # (the name only in the handshake: no DNS needed)
        sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        connect(f"ws://evil.example:{port}/v1/ws", sock=sock, open_timeout=5)
    assert err.value.response.status_code == 403
    for host in (f"localhost:{port}", f"127.0.0.1:{port}", f"[::1]:{port}", "app.localhost", "127.8.9.10"):
        assert httpx.get(guarded.url + "/v1/robots", headers={"Host": host}).status_code == 200, host
    assert httpx.get(guarded.url + "/healthz", headers={"Host": "evil.example"}).status_code == 200


def test_with_a_token_any_name_is_served_but_the_origin_still_counts() -> None:
    with running_server(token="s3cret") as served:
        auth = {"Authorization": "Bearer s3cret"}
        r = httpx.get(served.url + "/v1/robots", headers={**auth, "Host": "robots.example.org"})
        assert r.status_code == 200
        r = httpx.post(served.url + "/v1/robots/fr3/stop", headers={**auth, "Origin": EVIL})
        assert r.status_code == 403


def test_allowed_origins_must_be_origins() -> None:
    assert ServerSettings(allow_origins=["https://ui.example:8443"]).allow_origins
    for bad in ("evil.example", "ftp://x", "http://x/path", "http://"):
        with pytest.raises(ValueError, match="not a web origin"):
            ServerSettings(allow_origins=[bad])
