"""Bad input: every case gets the contract's error code and a message that says what is accepted,
changes nothing (the active motion's trace is identical to a run without the bad requests) and
leaves the server healthy."""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np
from server_util import MAX_WAYPOINTS
from websockets.sync.client import connect

URL = "/v1/robots/fr3/rt-move-cartesian"


def _pose(server) -> list[float]:
    return server.state("fr3")["pose"]


def _wp(pose: list[float], d: Any = 0.5) -> dict[str, Any]:
    return {"waypoints": [{"pose": pose, "duration": d}]}


def _shift(p: list[float], dx=0.0, dy=0.0, dz=0.0) -> list[float]:
    return [p[0] + dx, p[1] + dy, p[2] + dz, *p[3:]]


# (name, how to send it, expected status, code, words the message must contain)
def _cases(server) -> list[tuple[str, dict[str, Any], int, str, tuple[str, ...]]]:
    p = _pose(server)
    big = {"waypoints": [{"pose": p, "duration": 0.5}] * 30000}
    return [
        (
            "malformed json",
            {"content": b'{"waypoints": [{"pose": [0.3, 0'},
            400,
            "invalid_request",
            ("JSON",),
        ),
        ("not an object", {"content": b"[1, 2]"}, 422, "invalid_request", ("body",)),
        # valid JSON past the parser's limits: said so, not called unreadable text
        (
            "nested 100 000 deep",
            {"content": b"[" * 100_000 + b"]" * 100_000},
            400,
            "invalid_request",
            ("nests arrays or objects too deeply", "levels"),
        ),
        (
            "a 5000-digit integer",
            {"content": b'{"waypoints": [{"q": [' + b"9" * 5000 + b'], "duration": 1}]}'},
            400,
            "invalid_request",
            (f"a number in the body has more than {sys.get_int_max_str_digits()} digits",),
        ),
        (
            "duration as string",
            {"json": _wp(p, "0.5")},
            422,
            "invalid_request",
            ("waypoints[0].duration", "finite number > 0"),
        ),
        (
            "pose number as string",
            {"json": _wp([*p[:5], "0"])},
            422,
            "invalid_request",
            ("waypoints[0].pose[5]", "roll, pitch, yaw"),
        ),
        ("bool duration", {"json": _wp(p, True)}, 422, "invalid_request", ("waypoints[0].duration",)),
        (
            "NaN literal",
            {"content": json.dumps(_wp(p)).replace("0.5", "NaN").encode()},
            422,
            "invalid_request",
            ("finite",),
        ),
        (
            "Infinity literal",
            {
                "content": json.dumps(_wp(_shift(p, dx=0.01)))
                .replace('"duration": 0.5', '"duration": Infinity')
                .encode()
            },
            422,
            "invalid_request",
            ("finite",),
        ),
        (
            "1e999 overflows to inf",
            {"content": json.dumps(_wp(p)).replace("0.5", "1e999").encode()},
            422,
            "invalid_request",
            ("finite",),
        ),
        ("zero duration", {"json": _wp(p, 0)}, 422, "invalid_request", ("greater than 0",)),
        ("negative duration", {"json": _wp(p, -0.1)}, 422, "invalid_request", ("greater than 0",)),
        ("empty list", {"json": {"waypoints": []}}, 422, "invalid_request", ("non-empty",)),
        ("missing waypoints", {"json": {}}, 422, "invalid_request", ("waypoints", "missing")),
        (
            "too many waypoints",
            {"json": {"waypoints": [{"pose": p, "duration": 0.5}] * (MAX_WAYPOINTS + 1)}},
            422,
            "invalid_request",
            (f"cap of {MAX_WAYPOINTS}",),
        ),
        ("pose with 5 numbers", {"json": _wp(p[:5])}, 422, "invalid_request", ("pose",)),
        (
            "pose object with extra key",
            {"json": _wp({"position": p[:3], "quaternion": [1, 0, 0, 0], "frame": "x"})},
            422,
            "invalid_request",
            ("unknown key",),
        ),
        (
            "zero quaternion",
            {"json": _wp({"position": p[:3], "quaternion": [0, 0, 0, 0]})},
            422,
            "invalid_request",
            ("quaternion",),
        ),
        ("unknown top-level key", {"json": {**_wp(p), "speed": 1}}, 422, "invalid_request", ("speed",)),
        (
            "a key in a stop's body",
            {"url": "/v1/robots/fr3/stop", "json": {"x": 1}},
            422,
            "invalid_request",
            ("x: unknown key",),
        ),
        (
            "negative time",
            {"json": {"waypoints": [{"pose": p, "time": -5}]}},
            422,
            "invalid_request",
            ("waypoints[0].time", "robot-clock time >= 0"),
        ),
        (
            "both duration and time",
            {"json": {"waypoints": [{"pose": p, "time": 1.0, "duration": 1.0}]}},
            422,
            "invalid_request",
            ("exactly one of", 'accepted: an object with "pose"'),
        ),
        (
            "bad on_infeasible",
            {"json": {**_wp(p), "on_infeasible": "maybe"}},
            422,
            "invalid_request",
            ("'reject', 'stretch' or 'tail'",),
        ),
        ("over-sized body", {"json": big}, 413, "payload_too_large", ("cap of",)),
        (
            "over-sized chunked body",
            {"content": iter([json.dumps(big).encode()[i : i + 65536] for i in range(0, 1_400_000, 65536)])},
            413,
            "payload_too_large",
            ("cap of",),
        ),
        (
            "unknown robot",
            {"url": "/v1/robots/fr9/rt-move-cartesian", "json": _wp(p)},
            404,
            "unknown_robot",
            ("fr3", "lite6", "ur5"),
        ),
        ("out of workspace", {"json": _wp(_shift(p, dx=2.0))}, 422, "out_of_workspace", ("workspace",)),
        ("unreachable pose", {"json": _wp(_shift(p, dx=0.5, dy=0.3))}, 422, "unreachable", ("waypoint 0",)),
        ("infeasible timing", {"json": _wp(_shift(p, dy=0.04), 0.02)}, 422, "infeasible", ()),
        (
            "joint move with wrong dof",
            {
                "url": "/v1/robots/fr3/rt-move-joint",
                "json": {"waypoints": [{"q": [0.0] * 6, "duration": 1.0}]},
            },
            422,
            "invalid_request",
            ("7",),
        ),
    ]


def _send(server, case: dict[str, Any]):
    kw = {k: v for k, v in case.items() if k != "url"}
    return server.client.post(case.get("url", URL), **kw)


def test_each_bad_request_gets_its_code_and_a_clear_message(server):
    for name, case, status, code, words in _cases(server):
        r = _send(server, case)
        assert r.status_code == status, (name, r.status_code, r.text[:300])
        body = r.json()
        assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "details"}, name
        assert body["error"]["code"] == code, (name, body)
        for w in words:
            assert w in body["error"]["message"], (name, w, body["error"]["message"])
        assert "Traceback" not in r.text
    assert server.ok("GET", "/healthz") == {"status": "ok"}


def test_error_details(server):
    p = _pose(server)
    r = server.post(
        URL,
        {
            "waypoints": [
                {"pose": _shift(p, dz=0.01), "duration": 0.5},
                {"pose": _shift(p, dx=0.5, dy=0.3), "duration": 0.5},
            ]
        },
    )
    assert r.json()["error"]["details"]["waypoint"] == 1
    d = server.post(URL, _wp(_shift(p, dy=0.04), 0.02)).json()["error"]["details"]
    assert {"joint", "segment", "limit", "min_scale"} <= set(d) and d["min_scale"] > 1
    # shorter than a control period (FR3: 100 Hz): named as the request spells it
    q = server.ok("GET", "/v1/robots/fr3/state")["q"]
    r = server.post("/v1/robots/fr3/rt-move-joint", {"waypoints": [{"q": q, "duration": 0.005}]})
    err = r.json()["error"]
    assert r.status_code == 422 and err["code"] == "invalid_request", err
    assert err["details"]["field"] == "waypoints[0].duration" and err["details"]["bound"] == 0.01, err
    assert "0.005 s is shorter than one control period of fr3 (0.01 s at 100 Hz)" in err["message"]


def test_unknown_routes_and_methods_have_the_error_shape(server):
    r = server.get("/v1/nothing")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = server.get(URL)
    assert r.status_code == 405 and r.json()["error"]["code"] == "method_not_allowed"
    r = server.get("/v1/robots/fr3/motions/fr3-999999")
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_motion"
    r = server.get("/v1/robots/fr3/trace?last=-1")
    assert r.status_code == 422 and "last" in r.json()["error"]["message"]


WS_BAD: list[tuple[str, Any, Any, str, str]] = [
    # (name, frame, expected reply id, code, a word of the message)
    ("not JSON", "{nope", None, "invalid_request", "JSON"),
    (
        "NaN in frame",
        '{"id": 1, "robot_id": "fr3", "type": "get-state", "payload": {"x": NaN}}',
        None,
        "invalid_request",
        "NaN",
    ),
    ("not an object", "[1]", None, "invalid_request", "object"),
    (
        "unknown type",
        {"id": 2, "robot_id": "fr3", "type": "teleport", "payload": {}},
        2,
        "invalid_request",
        "rt-move-cartesian",
    ),
    ("missing robot", {"id": 3, "type": "stop"}, 3, "invalid_request", "robot_id"),
    ("missing type", {"id": 11, "robot_id": "fr3"}, 11, "invalid_request", "type is missing"),
    (
        "missing payload",
        {"id": 12, "robot_id": "fr3", "type": "rt-move-joint"},
        12,
        "invalid_request",
        "must be a JSON object, got none (missing or null)",
    ),
    (
        "payload not an object",
        {"id": 13, "robot_id": "fr3", "type": "gripper", "payload": [1]},
        13,
        "invalid_request",
        "must be a JSON object, got an array",
    ),
    ("unknown robot", {"id": 4, "robot_id": "fr9", "type": "stop"}, 4, "unknown_robot", "fr3"),
    (
        "extra envelope key",
        {"id": 5, "robot_id": "fr3", "type": "stop", "foo": 1},
        5,
        "invalid_request",
        "foo",
    ),
    (
        "bad payload",
        {
            "id": "x",
            "robot_id": "fr3",
            "type": "rt-move-cartesian",
            "payload": {"waypoints": [{"pose": [0, 0, 0, 0, 0, 0], "duration": -1}]},
        },
        "x",
        "invalid_request",
        "duration",
    ),
    (
        "subscribe without rate",
        {"id": 6, "robot_id": "fr3", "type": "subscribe", "payload": {"topic": "state"}},
        6,
        "invalid_request",
        "rate_hz",
    ),
    (
        "subscribe too fast",
        {"id": 7, "robot_id": "fr3", "type": "subscribe", "payload": {"topic": "state", "rate_hz": 5000}},
        7,
        "invalid_request",
        "500",
    ),
    (
        "unknown topic",
        {"id": 8, "type": "subscribe", "payload": {"topic": "joints", "rate_hz": 1}},
        8,
        "invalid_request",
        "'state' or 'motion'",
    ),
]


def _ws_bad_exchange(ws) -> None:
    for name, frame, rid, code, word in WS_BAD:
        ws.send(frame if isinstance(frame, str) else json.dumps(frame))
        reply = json.loads(ws.recv(timeout=10))
        assert reply["ok"] is False and reply["id"] == rid, (name, reply)
        assert reply["error"]["code"] == code and word in reply["error"]["message"], (name, reply)
    ws.send(b"\x00\x01binary")
    reply = json.loads(ws.recv(timeout=10))
    assert reply["id"] is None and reply["error"]["code"] == "invalid_request"
    assert "text frame" in reply["error"]["message"]
    ws.send(b"\xff\xfe not utf-8")
    assert json.loads(ws.recv(timeout=10))["error"]["code"] == "invalid_request"
    ws.send(
        json.dumps({"id": 9, "robot_id": "fr3", "type": "get-state", "payload": {"pad": "x" * 1_100_000}})
    )
    reply = json.loads(ws.recv(timeout=10))
    assert reply["id"] is None and reply["error"]["code"] == "payload_too_large"


def test_websocket_bad_frames_get_error_replies_and_the_connection_stays_open(server):
    with connect(server.ws_url, max_size=None) as ws:
        _ws_bad_exchange(ws)
        ws.send(json.dumps({"id": 10, "robot_id": "fr3", "type": "get-state"}))
        reply = json.loads(ws.recv(timeout=10))
        assert reply["id"] == 10 and reply["ok"] and len(reply["result"]["q"]) == 7


def _run_motion(server, q_from: list[float], q_to: list[float], bad: bool) -> tuple[dict, np.ndarray]:
    """A 1 s joint move from rest; optionally every bad request 0.3 s in. Returns (answer, q_ref rows)."""
    ans = server.ok("POST", "/v1/robots/fr3/rt-move-joint", {"waypoints": [{"q": q_to, "duration": 1.0}]})
    server.advance(0.3)
    if bad:
        for name, case, status, _code, _w in _cases(server):
            assert _send(server, case).status_code == status, name
        with connect(server.ws_url, max_size=None) as ws:
            _ws_bad_exchange(ws)
    server.advance(0.9)
    tr = server.trace(last=5)
    rows = (tr["t"] >= ans["start_time"] - 1e-9) & (tr["t"] <= ans["start_time"] + 1.2 - 1e-9)
    return ans, np.column_stack(
        [tr["t"][rows] - ans["start_time"], tr["q_ref"][rows], tr["qd_ref"][rows], tr["qdd_ref"][rows]]
    )


def test_rejected_requests_leave_the_active_motion_untouched(server):
    server.advance(1.0)
    q0 = server.state()["q_ref"]
    q1 = [q + (0.2 if i in (0, 3) else 0.05) for i, q in enumerate(q0)]
    _, ref = _run_motion(server, q0, q1, bad=False)
    server.ok("POST", "/v1/robots/fr3/rt-move-joint", {"waypoints": [{"q": q0, "duration": 1.0}]})
    server.advance(1.5)
    ans, got = _run_motion(server, q0, q1, bad=True)
    assert ref.shape == got.shape and ref.shape[0] == 120
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    rec = server.ok("GET", f"/v1/robots/fr3/motions/{ans['motion_id']}")
    assert rec["status"] == "succeeded"  # never preempted by a rejected request
    assert server.state()["motion"]["id"] == ans["motion_id"]
    assert server.ok("GET", "/healthz") == {"status": "ok"}


def test_what_clients_choose_never_becomes_a_metrics_label(server, caplog):
    """Unknown robot ids (HTTP path, WebSocket frame) and paths no route matches are counted
    under fixed labels: however many different ones clients send, /metrics does not grow, and
    the access log still names what was sent."""
    import logging

    def request_lines() -> list[str]:
        text = server.get("/metrics").text
        names = ("wosplan_requests_total", "wosplan_errors_total")
        return [ln for ln in text.splitlines() if ln.startswith(names)]

    def burst(tag: str) -> None:
        for i in range(20):
            assert server.get(f"/nope/{tag}{i}").status_code == 404
            assert server.get(f"/v1/robots/{tag}{i}/state").status_code == 404
            assert server.get(f"/ui/{tag}{i}.js").status_code == 404  # under the dashboard's mount
        with connect(server.ws_url) as ws:
            for i in range(20):
                ws.send(json.dumps({"id": i, "robot_id": f"{tag}{i}", "type": "get-state"}))
                assert json.loads(ws.recv())["error"]["code"] == "unknown_robot"
            ws.send(json.dumps({"id": 0, "robot_id": f"{tag} spaced " + "x" * 200, "type": "get-state"}))
            assert json.loads(ws.recv())["error"]["code"] == "unknown_robot"

    def total(lines: list[str]) -> float:
        return sum(float(ln.rsplit(" ", 1)[1]) for ln in lines)

    request_lines()  # (the /metrics route's own counter exists from here on)
    burst("a")
    before = request_lines()
    with caplog.at_level(logging.INFO, logger="wosplan.access"):
        burst("b")
    after = request_lines()
    assert len(after) == len(before)  # the same counters, counted up: no label per id or path
    assert not any("b1" in ln or "/nope" in ln or "spaced" in ln for ln in after)
    assert any('type="no_route"' in ln and 'outcome="not_found"' in ln for ln in after)
    assert any('type="static:/ui"' in ln and 'outcome="not_found"' in ln for ln in after)
    assert total(after) > total(before)
    logged = caplog.text
    # the log keeps what was sent: a value with a space as its repr, one field, cut at 80 characters
    assert "path=/nope/b3" in logged and "path=/ui/b4.js" in logged and "robot=b7" in logged
    line = next(ln for ln in logged.splitlines() if "spaced" in ln)
    assert "robot='b spaced xxx" in line and "x" * 90 not in line and "type=get-state" in line


def test_client_strings_are_logged_as_one_short_field():
    from wosplan.server.daemon import _loggable

    assert _loggable(None) == "-" and _loggable("") == "-" and _loggable("fr3") == "fr3"
    assert _loggable("a b") == "'a b'" and _loggable("a\nb") == "'a\\nb'"
    long = _loggable("x" * 10_000)
    assert long == "x" * 80 + "..."  # the first 80 characters, then a mark
    assert _loggable(" " + "y" * 500) == repr(" " + "y" * 79) + "..."  # cut, then quoted
    assert _loggable(12) == "12"


def test_health_probes_stay_out_of_the_counters_under_a_root_path(server):
    """Behind a proxy that mounts the daemon under a prefix, ``/healthz`` is still not a request
    to count, and a path no route matches is still ``no_route``."""
    import asyncio

    import httpx

    from wosplan.server.app import AccessLogMiddleware

    seen: list[tuple] = []

    class Recorder:
        def record(self, robot, kind, transport, outcome, t0, result=None, status=None, path=None):
            seen.append((kind, outcome, path))

    async def app(scope, receive, send):
        status = 200 if scope["path"].endswith("/api/healthz") else 404
        await send({"type": "http.response.start", "status": status})
        await send({"type": "http.response.body", "body": b"{}"})

    async def main() -> None:
        mw = AccessLogMiddleware(app, Recorder())  # type: ignore[arg-type]
        transport = httpx.ASGITransport(mw, root_path="/api")
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as client:
            await client.get("/api/healthz")
            await client.get("/api/nope")
            await client.get("/xyz/healthz")  # (not the probe: it only ends like it)

    asyncio.run(main())
    assert seen == [("no_route", "not_found", "/api/nope"), ("no_route", "not_found", "/xyz/healthz")]
