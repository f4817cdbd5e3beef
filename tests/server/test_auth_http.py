"""Auth (token rule, loopback-only without a token), the daemon routes and extensions, metrics, logs."""

from __future__ import annotations

import json
import logging
import time

import httpx
import pytest
from server_util import running_server
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from wosplan.server.config import ServerSettings
from wosplan.server.run import ServeRefusedError, check_bind, serve

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def secured():
    with running_server(token=TOKEN) as served:
        yield served


def test_token_rule(secured):
    anon = httpx.Client(base_url=secured.url)
    assert anon.get("/healthz").json() == {"status": "ok"}  # never needs a token
    for path in ("/v1/robots", "/v1/robots/fr3/state", "/v1/robots/nope/state", "/metrics", "/v1/sim"):
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"}):
            r = anon.get(path, headers=headers)
            assert r.status_code == 401, (path, headers)
            assert r.json()["error"]["code"] == "unauthorized" and "q" not in r.text  # reveals no state
            assert "missing or wrong" in r.json()["error"]["message"]  # (one text for both: nothing to probe)
    r = anon.post("/v1/robots/fr3/rt-move-cartesian", content=b"{broken")  # auth before parsing
    assert r.status_code == 401
    assert secured.get("/v1/robots").status_code == 200 and secured.get("/metrics").status_code == 200
    anon.close()


def test_websocket_token(secured):
    with pytest.raises(InvalidStatus) as info:
        connect(secured.ws_url)
    assert info.value.response.status_code == 401
    assert json.loads(info.value.response.body)["error"]["code"] == "unauthorized"
    assert info.value.response.headers["www-authenticate"] == 'Bearer realm="wosplan"'
    with pytest.raises(InvalidStatus):
        connect(secured.ws_url + "?token=wrong")
    for ws in (
        connect(secured.ws_url + f"?token={TOKEN}"),
        connect(secured.ws_url, additional_headers={"Authorization": f"Bearer {TOKEN}"}),
    ):
        with ws:
            ws.send(json.dumps({"id": 1, "robot_id": "fr3", "type": "get-state"}))
            assert json.loads(ws.recv(timeout=10))["ok"]


def test_refuses_off_loopback_without_a_token():
    for host in ("0.0.0.0", "::", "192.168.1.10"):
        with pytest.raises(ServeRefusedError, match="token"):
            check_bind(ServerSettings(host=host))
        with pytest.raises(ServeRefusedError):
            serve(ServerSettings(host=host))  # refuses before building anything
    check_bind(ServerSettings(host="0.0.0.0", token="t"))
    check_bind(ServerSettings(host="127.0.0.1"))
    check_bind(ServerSettings(host="::1"))


def test_sim_routes_openapi_metrics_and_access_log(secured, caplog):
    info = secured.ok("GET", "/v1/sim")
    assert info["clock"] == "lockstep" and info["paused"] is True
    t = secured.advance(0.25)
    assert abs(t - info["time"] - 0.25) < 1e-9
    assert secured.ok("POST", "/v1/sim/resume")["paused"] is False
    assert secured.ok("POST", "/v1/sim/pause")["paused"] is True
    assert secured.post("/v1/sim/advance", {"seconds": 0}).json()["error"]["code"] == "invalid_request"
    spec = secured.ok("GET", "/openapi.json")
    paths = set(spec["paths"])
    for p in (
        "/healthz",
        "/metrics",
        "/v1/robots",
        "/v1/robots/{robot_id}/state",
        "/v1/robots/{robot_id}/rt-move-cartesian",
        "/v1/robots/{robot_id}/rt-move-joint",
        "/v1/robots/{robot_id}/motions/{motion_id}",
        "/v1/robots/{robot_id}/stop",
        "/v1/robots/{robot_id}/gripper",
        "/v1/robots/{robot_id}/trace",
        "/v1/robots/{robot_id}/reset",
        "/v1/sim",
        "/v1/sim/advance",
        "/v1/sim/pause",
        "/v1/sim/resume",
    ):
        assert p in paths, p
    assert secured.ok("POST", "/v1/robots/ur5/reset") == {"robot_id": "ur5", "fault": None}
    r = secured.post("/v1/robots/ur5/gripper", {"action": "open"})
    assert r.status_code == 409 and r.json()["error"]["code"] == "no_gripper"
    st = secured.state("fr3")
    with caplog.at_level(logging.INFO, logger="wosplan.access"):
        ans = secured.ok(
            "POST",
            "/v1/robots/fr3/rt-move-cartesian",
            {
                "waypoints": [
                    {
                        "pose": [st["pose"][0], st["pose"][1], st["pose"][2] - 0.01, *st["pose"][3:]],
                        "duration": 0.3,
                    }
                ]
            },
        )
        secured.post("/v1/robots/fr3/rt-move-cartesian", {"waypoints": []})
        time.sleep(0.2)  # the line is written just after the answer is sent
    lines = [r.getMessage() for r in caplog.records if r.name == "wosplan.access"]
    assert any(
        "robot=fr3 type=rt-move-cartesian" in ln
        and "outcome=ok" in ln
        and "plan_ms=" in ln
        and "ik_ms=" in ln
        for ln in lines
    ), lines
    assert any("outcome=invalid_request" in ln for ln in lines), lines
    stop = secured.ok("POST", "/v1/robots/fr3/stop")
    assert {"motion_id", "start_time", "duration", "joint_waypoints", "timing"} <= set(stop)
    secured.advance(0.5)
    assert secured.ok("GET", f"/v1/robots/fr3/motions/{ans['motion_id']}")["status"] == "cancelled"
    assert max(abs(v) for v in secured.state("fr3")["qd_ref"]) < 1e-9
    text = secured.get("/metrics").text
    for name in (
        'wosplan_plan_seconds_bucket{robot="fr3",le=',
        'wosplan_ik_seconds_count{robot="fr3"}',
        "wosplan_tick_lateness_seconds_bucket",
        'wosplan_missed_ticks_total{robot="fr3"}',
        'wosplan_requests_total{robot="fr3",type="rt-move-cartesian",transport="http",outcome="ok"}',
        'wosplan_errors_total{robot="ur5",code="no_gripper"} 1',
        'wosplan_dispatcher_rt_priority{robot="fr3"} 0',  # lockstep: no dispatcher thread of its own
    ):
        assert name in text, name
    assert secured.get("/metrics").headers["content-type"].startswith("text/plain")


def test_sim_routes_refused_on_a_realtime_daemon():
    with running_server(clock="realtime") as rt:
        assert rt.ok("GET", "/v1/sim")["clock"] == "realtime"
        for path, body in (
            ("/v1/sim/advance", {"seconds": 1}),
            ("/v1/sim/pause", None),
            ("/v1/sim/resume", None),
        ):
            r = rt.post(path, body)
            assert r.status_code == 409 and r.json()["error"]["code"] == "invalid_request"
            assert "lockstep" in r.json()["error"]["message"]
