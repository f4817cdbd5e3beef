"""WebSocket topics, reply order and the bounded outbound queue."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import time

import pytest
from server_util import FakeCell, ScriptedSocket, raw_ws, running_server
from websockets.sync.client import connect

from wosplan.bench._common import parse_metrics
from wosplan.bench.soak import _raw_close
from wosplan.server.ws import MAX_IN_FLIGHT, Outbox


def _ws_connections(server) -> float:
    """Open WebSocket connections, from ``/metrics``."""
    samples = parse_metrics(server.get("/metrics").text)
    return sum(v for name, _, v in samples if name == "wosplan_ws_connections")


def _recv_until(ws, pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        msg = json.loads(ws.recv(timeout=deadline - time.monotonic()))
        seen.append(msg)
        if pred(msg):
            return msg, seen
    raise AssertionError(f"not received; got {seen[-5:]}")


def test_state_topic_pushes_at_its_rate_and_unsubscribe_stops_it(server):
    with connect(server.ws_url) as ws:
        ws.send(
            json.dumps(
                {
                    "id": 1,
                    "robot_id": "lite6",
                    "type": "subscribe",
                    "payload": {"topic": "state", "rate_hz": 50},
                }
            )
        )
        reply, _ = _recv_until(ws, lambda m: m.get("id") == 1)
        assert reply["ok"] and reply["result"]["rate_hz"] == 50
        t0 = time.monotonic()
        frames = []
        while time.monotonic() - t0 < 0.5:
            msg = json.loads(ws.recv(timeout=2))
            assert msg["topic"] == "state" and msg["robot_id"] == "lite6"
            frames.append(msg)
        assert 10 <= len(frames) <= 40, len(frames)  # 50 Hz for 0.5 s of wall time
        assert len(frames[-1]["data"]["q"]) == 6 and "pose" in frames[-1]["data"]
        ws.send(
            json.dumps({"id": 2, "robot_id": "lite6", "type": "unsubscribe", "payload": {"topic": "state"}})
        )
        _recv_until(ws, lambda m: m.get("id") == 2)
        time.sleep(0.1)
        try:
            extra = ws.recv(timeout=0.2)
        except TimeoutError:
            extra = None
        assert extra is None or json.loads(extra).get("topic") != "state"


def test_motion_topic_reports_every_status_change(server):
    with connect(server.ws_url) as ws:
        ws.send(json.dumps({"id": "s", "type": "subscribe", "payload": {"topic": "motion"}}))
        assert _recv_until(ws, lambda m: m.get("id") == "s")[0]["result"]["robot_ids"] == [
            "fr3",
            "lite6",
            "ur5",
        ]
        q = server.state("lite6")["q_ref"]
        mk = {
            "robot_id": "lite6",
            "type": "rt-move-joint",
            "payload": {"waypoints": [{"q": [v + 0.05 for v in q], "duration": 0.5}]},
        }
        ws.send(json.dumps({"id": "a", **mk}))
        a, seen_a = _recv_until(ws, lambda m: m.get("id") == "a")
        ws.send(json.dumps({"id": "b", "robot_id": "lite6", "type": "stop"}))
        b, seen_b = _recv_until(ws, lambda m: m.get("id") == "b")
        server.advance(0.6)
        done = (b["result"]["motion_id"], "succeeded")
        _, seen_c = _recv_until(
            ws, lambda m: m.get("topic") == "motion" and (m["data"]["id"], m["data"]["status"]) == done
        )
        events = [m for m in seen_a + seen_b + seen_c if m.get("topic") == "motion"]
        assert all(m["robot_id"] == "lite6" for m in events)
        got = {(m["data"]["id"], m["data"]["status"]) for m in events}
        assert (a["result"]["motion_id"], "active") in got
        assert (a["result"]["motion_id"], "cancelled") in got  # a stop cancels the active motion
        assert (b["result"]["motion_id"], "succeeded") in got


def test_replies_of_one_robot_keep_arrival_order(server):
    with connect(server.ws_url) as ws:
        q = server.state("ur5")["q_ref"]
        for k in range(12):
            kind = ["rt-move-joint", "get-state", "stop"][k % 3]
            payload = (
                {"waypoints": [{"q": [v + 0.001 * k for v in q], "duration": 0.3}]} if k % 3 == 0 else {}
            )
            ws.send(json.dumps({"id": k, "robot_id": "ur5", "type": kind, "payload": payload}))
        replies = [json.loads(ws.recv(timeout=10)) for _ in range(12)]
        assert [r["id"] for r in replies] == list(range(12))
        # a stop overtakes the move before it unless that move was already planned
        cancelled = [k for k, r in enumerate(replies) if not r["ok"] and r["error"]["code"] == "cancelled"]
        assert all(r["ok"] for k, r in enumerate(replies) if k not in cancelled)
        assert all(k % 3 == 0 for k in cancelled)
        starts = [r["result"]["start_time"] for r in replies if r["ok"] and "motion_id" in r["result"]]
        assert starts == sorted(starts)
        server.advance(0.5)


def test_a_stop_does_not_wait_for_the_long_plan_before_it():
    """Over the wire: a stop sent behind a move of 3 000 waypoints (seconds of planning) answers at
    once, the move answers ``cancelled`` (409 on HTTP), and the robot did not move."""
    with running_server(max_waypoints=3000) as server:
        q = server.state("fr3")["q_ref"]
        long = [{"q": [q[0] + math.sin(k / 15.0), *q[1:]], "duration": 0.01} for k in range(1, 3001)]
        with connect(server.ws_url, max_size=None) as ws:
            ws.send(json.dumps({"id": 1, "robot_id": "fr3", "type": "rt-move-joint",
                                "payload": {"waypoints": long, "on_infeasible": "stretch"}}))  # fmt: skip
            time.sleep(0.3)  # (its plan has started)
            t0 = time.monotonic()
            ws.send(json.dumps({"id": 2, "robot_id": "fr3", "type": "stop"}))
            replies = [json.loads(ws.recv(timeout=30)) for _ in range(2)]
            waited = time.monotonic() - t0
        assert [r["id"] for r in replies] == [1, 2]
        assert not replies[0]["ok"] and replies[0]["error"]["code"] == "cancelled", replies[0]
        assert replies[0]["error"]["details"]["robot_id"] == "fr3" and replies[1]["ok"]
        assert waited < 1.5, waited  # the plan alone takes over 2 s
        server.advance(0.5)
        assert server.state("fr3")["q_ref"] == pytest.approx(q, abs=1e-12)
        r = server.post("/v1/robots/fr3/stop")  # (no move in flight: an ordinary stop)
        assert r.status_code == 200, r.text


@pytest.mark.parametrize("typ", ["stop", "st\\u006fp"], ids=["plain", "escaped"])
def test_a_stop_overtakes_a_full_request_window(typ):
    """64 moves outstanding fill the connection's window (the first a plan of seconds): a stop
    frame behind them still overtakes them at once, rather than waiting for the first reply, also
    one that spells its type with a JSON escape."""
    with running_server(max_waypoints=3000) as server:
        q = server.state("fr3")["q_ref"]
        long = [{"q": [q[0] + math.sin(k / 15.0), *q[1:]], "duration": 0.01} for k in range(1, 3001)]
        small = [{"q": [q[0] + 0.01, *q[1:]], "duration": 0.5}]
        with connect(server.ws_url, max_size=None) as ws:
            for k in range(MAX_IN_FLIGHT):
                payload = {"waypoints": long if k == 0 else small, "on_infeasible": "stretch"}
                ws.send(json.dumps({"id": k, "robot_id": "fr3", "type": "rt-move-joint", "payload": payload}))
            time.sleep(0.3)  # (the first plan has started; the others wait behind it)
            t0 = time.monotonic()
            ws.send(f'{{"id": "last", "robot_id": "fr3", "type": "{typ}"}}')
            replies = [json.loads(ws.recv(timeout=30)) for _ in range(MAX_IN_FLIGHT + 1)]
            waited = time.monotonic() - t0
        assert [r["id"] for r in replies] == [*range(MAX_IN_FLIGHT), "last"]
        assert all(r["error"]["code"] == "cancelled" for r in replies[:-1]), replies[0]
        assert replies[0]["error"]["details"]["stage"] == "planning" and replies[-1]["ok"]
        assert waited < 1.5, waited  # the first plan alone takes over 2 s
        server.advance(0.5)
        assert server.state("fr3")["q_ref"] == pytest.approx(q, abs=1e-12)


def test_a_stop_is_taken_beyond_a_window_full_of_another_robot_s_moves():
    """The window is full of ur5 moves (the first a plan of seconds): a stop for fr3 is taken at
    once, one place beyond the window, and stops fr3; ur5's moves are not its business. A stop
    frame over the size cap is not taken early and cancels nothing."""
    with running_server(max_waypoints=3000) as server:
        q = server.state("fr3")["q_ref"]
        u = server.state("ur5")["q_ref"]
        long = [{"q": [u[0] + math.sin(k / 15.0), *u[1:]], "duration": 0.01} for k in range(1, 3001)]
        small = [{"q": [u[0] + 0.01, *u[1:]], "duration": 0.5}]
        with connect(server.ws_url, max_size=None) as ws:
            move = {"waypoints": [{"q": [q[0] + 0.3, *q[1:]], "duration": 2.0}]}
            ws.send(json.dumps({"id": "fr3", "robot_id": "fr3", "type": "rt-move-joint", "payload": move}))
            fr3_move = json.loads(ws.recv(timeout=10))["result"]["motion_id"]
            for k in range(MAX_IN_FLIGHT):
                payload = {"waypoints": long if k == 0 else small, "on_infeasible": "stretch"}
                ws.send(json.dumps({"id": k, "robot_id": "ur5", "type": "rt-move-joint", "payload": payload}))
            time.sleep(0.3)  # (ur5's first plan has started)
            t0 = time.monotonic()
            ws.send(json.dumps({"id": "stop", "robot_id": "fr3", "type": "stop"}))
            first = json.loads(ws.recv(timeout=30))
            waited = time.monotonic() - t0
            padded = json.dumps({"id": "big", "robot_id": "ur5", "type": "stop"}) + " " * 1_000_001
            ws.send(padded)  # over the cap: refused in its turn, never taken early
            rest = [json.loads(ws.recv(timeout=60)) for _ in range(MAX_IN_FLIGHT + 1)]
        assert first["id"] == "stop" and first["ok"], first
        assert waited < 1.5, waited  # ur5's first plan alone takes over 2 s
        assert server.get(f"/v1/robots/fr3/motions/{fr3_move}").json()["status"] == "cancelled"
        by_id = {r["id"]: r for r in rest}
        assert by_id[0]["ok"] and all(by_id[k]["ok"] for k in range(MAX_IN_FLIGHT))  # nothing cancelled
        assert by_id[None]["error"]["code"] == "payload_too_large"  # (the padded stop: no id read)


def _ws_requests(server, robot: str) -> float:
    return sum(
        v
        for name, labels, v in parse_metrics(server.get("/metrics").text)
        if name == "wosplan_requests_total" and labels["robot"] == robot and labels["transport"] == "ws"
    )


def test_requests_in_flight_when_the_client_drops_are_each_counted(server):
    """The requests a client started still run on their robot when it drops its TCP connection
    without a close; each one's outcome is counted and logged (its reply has no one to go to), and
    the connection is then cleaned up."""
    n0 = _ws_requests(server, "ur5")
    q = server.state("ur5")["q_ref"]
    sent = 0
    with connect(server.ws_url) as ws:
        for k in range(24):
            if k % 4 == 3:
                frame = {"id": k, "robot_id": "ur5", "type": "get-state"}
            else:
                frame = {
                    "id": k,
                    "robot_id": "ur5",
                    "type": "rt-move-joint",
                    "payload": {"waypoints": [{"q": [v + 1e-4 * k for v in q], "duration": 0.3}]},
                }
            ws.send(json.dumps(frame))
            sent += 1
        _raw_close(ws)
    deadline = time.monotonic() + 10
    while _ws_requests(server, "ur5") - n0 < sent and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _ws_requests(server, "ur5") - n0 == sent
    while _ws_connections(server) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _ws_connections(server) == 0
    server.advance(0.5)


def test_outbox_is_bounded_and_coalesces_state():
    async def go():
        box = Outbox(motion_cap=8)
        for i in range(10_000):
            box.put_state("fr3", b"s%d" % i)
            box.put_state("ur5", b"u%d" % i)
        for i in range(100):
            box.put_motion(b"m%d" % i)
        box.put_reply(b"r")
        assert len(box) == 1 + 8 + 2
        assert box.coalesced == 2 * 9_999 and box.dropped == 92
        out = [await box.get() for _ in range(len(box))]
        assert out[0] == b"r" and out[1:9] == [b"m%d" % i for i in range(92, 100)]
        assert out[9:] == [b"s9999", b"u9999"]

    asyncio.run(go())


def _raw_ws(port: int, text: str) -> socket.socket:
    """A WebSocket client on a bare socket that sends one text frame and then never reads."""
    sock = raw_ws(port)  # a tiny window: back-pressure soon
    data = text.encode()
    mask = os.urandom(4)
    assert len(data) < 126
    frame = bytes([0x81, 0x80 | len(data)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data))
    sock.sendall(frame)
    return sock


def test_a_client_that_never_reads_does_not_slow_others():
    with running_server(paused=False) as srv:  # lockstep free-running: states change constantly
        port = int(srv.url.rsplit(":", 1)[1])
        slow = _raw_ws(
            port, json.dumps({"id": 1, "type": "subscribe", "payload": {"topic": "state", "rate_hz": 500}})
        )
        with connect(srv.ws_url) as fast:
            lat = []
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:  # the slow client reads nothing meanwhile
                t = time.perf_counter()
                fast.send(json.dumps({"id": 0, "robot_id": "fr3", "type": "get-state"}))
                assert json.loads(fast.recv(timeout=5))["ok"]
                lat.append(time.perf_counter() - t)
            lat.sort()
            assert lat[len(lat) // 2] < 0.05, lat[len(lat) // 2]
        assert srv.ok("GET", "/healthz") == {"status": "ok"}
        slow.close()


def test_a_stuck_client_costs_bounded_memory():
    from wosplan.server.app import Daemon
    from wosplan.server.ws import Connection

    async def go():
        daemon = Daemon(FakeCell(), token=None, max_body_bytes=1000, max_rate_hz=500)  # type: ignore[arg-type]
        subscribe = {"id": 1, "type": "subscribe", "payload": {"topic": "state", "rate_hz": 500}}
        conn = Connection(ScriptedSocket([subscribe], reads=1), daemon)  # type: ignore[arg-type]
        task = asyncio.create_task(conn.run())
        await asyncio.sleep(0.5)
        assert conn.ws.sent and json.loads(conn.ws.sent[0])["ok"]  # the reply went out first
        assert len(conn.outbox) <= 3  # one (the newest) state frame per robot, whatever the rate
        assert daemon.counters.ws_state_coalesced > 50
        # what the writer sends next is the newest state
        frames = {f["robot_id"]: f for f in (json.loads(conn.outbox.take()) for _ in range(len(conn.outbox)))}
        assert abs(frames["a"]["data"]["time"] - daemon.cell.robots["a"].n * 0.01) < 0.03
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        daemon.close()

    asyncio.run(go())


def test_motion_events_wake_the_loop_once_per_burst_and_never_from_a_request() -> None:
    from wosplan.server.daemon import Daemon

    class _Loop:
        def __init__(self) -> None:
            self.calls: list[tuple] = []

        def call_soon_threadsafe(self, *args) -> None:
            self.calls.append(args)

    daemon = Daemon(FakeCell(), token=None, max_body_bytes=1000, max_rate_hz=500)  # type: ignore[arg-type]
    loop = _Loop()
    daemon.loop = loop  # type: ignore[assignment]
    daemon.on_motion_threadsafe("a", {"id": "a-1", "status": "active"})
    assert loop.calls == []  # nobody listens: the planning thread does not wake the loop
    got: list[bytes] = []
    daemon.motion_listeners.add(lambda rid, frame: got.append(frame))
    daemon.on_motion_threadsafe("a", {"id": "a-2", "status": "active"})
    assert len(loop.calls) == 1
    daemon.on_motion_threadsafe("a", {"id": "a-2", "status": "preempted"})
    assert len(loop.calls) == 1  # one wake-up is pending: it will publish this one too
    fn, *args = loop.calls[0]
    fn(*args)
    assert [json.loads(f)["data"] for f in got] == [
        {"id": "a-2", "status": "active"},
        {"id": "a-2", "status": "preempted"},
    ]
    daemon.on_motion_threadsafe("a", {"id": "a-3", "status": "active"})
    assert len(loop.calls) == 2  # published: the next event wakes the loop again
    loop.calls[1][0]()
    # emitted by a robot operation on its own thread: no wake-up while it runs, one as it returns
    calls_meanwhile: list[int] = []

    def operation() -> None:
        daemon.on_motion_threadsafe("a", {"id": "a-4", "status": "active"})
        daemon.on_motion_threadsafe("a", {"id": "a-3", "status": "preempted"})
        calls_meanwhile.append(len(loop.calls))

    daemon._run_operation(operation)
    assert calls_meanwhile == [2] and len(loop.calls) == 3
    loop.calls[2][0]()
    assert [json.loads(f)["data"]["id"] for f in got[3:]] == ["a-4", "a-3"]
    daemon._run_operation(lambda: None)
    assert len(loop.calls) == 3  # nothing queued: no wake-up


def test_a_request_s_active_event_arrives_without_the_clock_moving(server):
    """The ``active`` event a move emits while it is planned reaches a motion subscriber although
    no dispatcher tick (the clock is parked) produces another event that would publish it."""
    with connect(server.ws_url) as ws:
        ws.send(json.dumps({"id": "s", "type": "subscribe", "payload": {"topic": "motion"}}))
        _recv_until(ws, lambda m: m.get("id") == "s")
        q = server.state("fr3")["q_ref"]
        payload = {"waypoints": [{"q": [v + 0.05 for v in q], "duration": 5.0}]}
        ws.send(json.dumps({"id": "m", "robot_id": "fr3", "type": "rt-move-joint", "payload": payload}))
        reply, seen = _recv_until(ws, lambda m: m.get("id") == "m")
        want = ("fr3", reply["result"]["motion_id"], "active")

        def event(m: dict) -> tuple:
            return m.get("robot_id"), m.get("data", {}).get("id"), m.get("data", {}).get("status")

        if want not in [event(m) for m in seen]:
            _recv_until(ws, lambda m: event(m) == want, timeout=5.0)
        ws.send(json.dumps({"id": "x", "robot_id": "fr3", "type": "stop"}))
        _recv_until(ws, lambda m: m.get("id") == "x")


def test_a_handshake_beyond_the_connection_cap_is_refused_and_the_open_ones_carry_on():
    """``max_ws_connections``: the next handshake gets HTTP 503 ``too_many_connections`` (with the
    cap), the open connections and HTTP answer as before, and a closed one frees its place."""
    import httpx
    from websockets.exceptions import InvalidStatus

    from wosplan.config import load_cell
    from wosplan.server.app import create_app
    from wosplan.server.config import ServerSettings
    from wosplan.server.run import serve_in_thread
    from wosplan.service import CellService

    cell = CellService(load_cell(), clock_mode="lockstep")
    app = create_app(cell, owns_cell=True, start_paused=True, max_ws_connections=2)
    with serve_in_thread(app, ServerSettings(log_level="warning"), thread_name="test-cap") as srv:

        def state(ws) -> dict:
            ws.send(json.dumps({"id": 1, "robot_id": "fr3", "type": "get-state"}))
            return json.loads(ws.recv(timeout=10))

        with contextlib.ExitStack() as stack:
            first, second = (stack.enter_context(connect(srv.ws_url)) for _ in range(2))
            for _ in range(3):  # refused every time while full
                with pytest.raises(InvalidStatus) as info:
                    connect(srv.ws_url)
                assert info.value.response.status_code == 503
                assert info.value.response.headers["retry-after"] == "1"
                error = json.loads(info.value.response.body)["error"]
                assert error["code"] == "too_many_connections" and error["details"]["cap"] == 2
            assert state(first)["ok"] and state(second)["ok"]
            gauge = {n: v for n, lab, v in parse_metrics(httpx.get(srv.url + "/metrics", timeout=10).text)}
            assert gauge["wosplan_ws_connections"] == 2 and gauge["wosplan_ws_connections_total"] == 2
            assert httpx.get(srv.url + "/v1/robots", timeout=10).status_code == 200
            second.close()
            deadline = time.monotonic() + 10
            while True:  # the daemon sees the close a moment later
                try:
                    third = stack.enter_context(connect(srv.ws_url))
                    break
                except InvalidStatus:
                    assert time.monotonic() < deadline
                    time.sleep(0.02)
            assert state(third)["ok"]
            metrics = httpx.get(srv.url + "/metrics", timeout=10).text
            want = {"type": "ws-connect", "outcome": "too_many_connections"}.items()
            rows = parse_metrics(metrics)
            refused = [v for n, lab, v in rows if n == "wosplan_requests_total" and want <= lab.items()]
            assert refused and refused[0] >= 3
