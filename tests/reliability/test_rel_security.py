"""Security against a real daemon with a token: every ``/v1`` route of the OpenAPI document and the
WebSocket refuse a missing or wrong token with 401 and the same body (nothing to probe, no robot
state, nothing moves); without a token ``wosplan serve`` refuses a non-loopback address; the body
and waypoint caps hold behind the token. (tests/server/test_auth_http.py covers a few routes and the
in-process refusal; this module covers every route, the CLI exit code and the caps.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator

import httpx
import pytest
from server_util import MAX_WAYPOINTS, Served, running_server
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from wosplan.cli.main import main

TOKEN = "reliability-token-0123456789"
WRONG = (
    {},
    {"Authorization": "Bearer"},
    {"Authorization": "Bearer wrong"},
    {"Authorization": f"Bearer {TOKEN}x"},
    {"Authorization": f"Bearer {TOKEN[:-1]}"},
    {"Authorization": f"Basic {TOKEN}"},
    {"Authorization": TOKEN},
    {"X-Token": TOKEN},
)


@pytest.fixture(scope="module")
def secured() -> Iterator[Served]:
    with running_server(token=TOKEN) as served:
        yield served


def _concrete(path: str) -> list[str]:
    """The route with real and unknown ids filled in."""
    out = []
    for robot in ("fr3", "nope"):
        out.append(path.replace("{robot_id}", robot).replace("{motion_id}", f"{robot}-1"))
    return sorted(set(out))


def test_every_v1_route_refuses_missing_or_wrong_tokens(secured, log_guard):
    spec = httpx.get(secured.url + "/openapi.json").json()  # the document itself needs no token
    routes = [(m.upper(), p) for p, ops in spec["paths"].items() if p.startswith("/v1") for m in ops]
    assert len(routes) >= 13, routes
    st0 = secured.state("fr3")
    t_before = secured.now()
    move = {"waypoints": [{"q": [v + 0.1 for v in st0["q_ref"]], "duration": 0.5}]}
    bodies = set()
    tried = 0
    with httpx.Client(base_url=secured.url, timeout=10) as anon:
        for method, path in [*routes, ("GET", "/metrics"), ("GET", "/v1"), ("GET", "/v1/nope")]:
            for url in _concrete(path):
                for headers in WRONG:
                    body = json.dumps(move).encode() if method == "POST" else None
                    r = anon.request(method, url, headers=headers, content=body)
                    tried += 1
                    assert r.status_code == 401, (method, url, headers, r.status_code, r.text[:200])
                    assert r.headers["www-authenticate"].startswith("Bearer")
                    bodies.add(r.content)
    assert len(bodies) == 1, bodies  # one answer for all: neither the route, the robot nor the body shows
    err = json.loads(bodies.pop())["error"]
    assert err["code"] == "unauthorized" and err["details"] == {}
    for word in ("q_ref", "fr3", "lite6", "ur5", "pose", "fault"):
        assert word not in err["message"]
    # nothing moved, no clock was advanced, no motion was made by all those refused requests
    assert secured.now() == t_before
    st1 = secured.state("fr3")
    assert st1["q_ref"] == st0["q_ref"] and st1["motion"] == st0["motion"]
    print(f"\n{tried} unauthorised requests on {len(routes) + 3} routes: all 401, one body")


def test_websocket_refuses_missing_or_wrong_tokens(secured):
    base = secured.ws_url
    attempts = [
        (base, {}),
        (base + "?token=", {}),
        (base + "?token=wrong", {}),
        (base + f"?token={TOKEN}x", {}),
        (base + f"?tok={TOKEN}", {}),
        (base, {"Authorization": "Bearer wrong"}),
        (base, {"Authorization": f"Basic {TOKEN}"}),
    ]
    for url, headers in attempts:
        with pytest.raises(InvalidStatus) as info:
            connect(url, additional_headers=headers, open_timeout=10)
        resp = info.value.response
        assert resp.status_code == 401, (url, headers)
        assert json.loads(resp.body)["error"]["code"] == "unauthorized"
        assert b"q_ref" not in resp.body and b"fr3" not in resp.body
    with connect(base, additional_headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
        ws.send(json.dumps({"id": 1, "robot_id": "fr3", "type": "get-state"}))
        assert json.loads(ws.recv(timeout=10))["ok"]


def test_caps_hold_behind_the_token(secured):
    st = secured.state("fr3")
    wp = {"q": st["q_ref"], "duration": 0.1}
    r = secured.post("/v1/robots/fr3/rt-move-joint", {"waypoints": [wp] * (MAX_WAYPOINTS + 1)})
    assert r.status_code == 422 and r.json()["error"]["details"]["cap"] == MAX_WAYPOINTS
    big = b'{"waypoints": [' + b" " * 1_000_001 + b"]}"
    r = secured.post("/v1/robots/fr3/rt-move-joint", content=big)
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
    with httpx.Client(base_url=secured.url, timeout=10) as anon:  # no token: 401 before the size
        r = anon.post("/v1/robots/fr3/rt-move-joint", content=big)
        assert r.status_code == 401
    with connect(secured.ws_url + f"?token={TOKEN}", max_size=None) as ws:
        ws.send(
            json.dumps(
                {
                    "id": 7,
                    "robot_id": "fr3",
                    "type": "rt-move-joint",
                    "payload": {"waypoints": [wp] * (MAX_WAYPOINTS + 1)},
                }
            )
        )
        reply = json.loads(ws.recv(timeout=10))
        assert reply["id"] == 7 and not reply["ok"] and reply["error"]["details"]["cap"] == MAX_WAYPOINTS
        ws.send("x" * 1_000_001)
        reply = json.loads(ws.recv(timeout=10))
        assert reply["id"] is None and reply["error"]["code"] == "payload_too_large"


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.1"])
def test_serve_refuses_a_non_loopback_address_without_a_token(host, capsys, monkeypatch):
    monkeypatch.delenv("WOSPLAN_TOKEN", raising=False)
    assert main(["serve", "--host", host, "--port", "1"]) == 2
    assert "token" in capsys.readouterr().err
    monkeypatch.setenv("WOSPLAN_HOST", host)  # the environment variable is held to the same rule
    assert main(["serve", "--port", "1"]) == 2
    assert "token" in capsys.readouterr().err


def test_the_refusal_comes_from_the_real_command_before_the_cell_is_built():
    env = {k: v for k, v in os.environ.items() if k != "WOSPLAN_TOKEN"}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "wosplan.cli.main", "serve", "--host", "0.0.0.0", "--port", "1"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-500:])
    assert "token" in proc.stderr
    assert "serving robots" not in proc.stderr  # refused before building the cell
    assert time.monotonic() - t0 < 30
