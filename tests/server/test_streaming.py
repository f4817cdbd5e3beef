"""Teleoperation streams that never stall, over the real server's WebSocket, in lockstep.

The operator path is scripted in joint space on FR3 with peak joint speeds of about 1 rad/s, and
streamed as the paper's buffer: the last 5 operator samples, 0.04 s apart, sent at 25 Hz.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from server_util import Served, assert_continuous, limits_of, running_server
from websockets.sync.client import connect

HZ = 100.0
PERIOD = 0.04  # client period and buffer spacing [s]
AMP = np.array([0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.5])  # [rad]
W = 2.4  # [rad/s]: peak speed AMP * W ~ 0.7-1.2 rad/s


@pytest.fixture(scope="module")
def served() -> Iterator[Served]:
    with running_server() as s:
        yield s


def operator(home: np.ndarray, t0: float) -> Callable[[float], np.ndarray]:
    """A smooth joint path from ``home`` with a ramp-in and a 0.5 s pause at t0 + 2 s."""

    def q(t: float) -> np.ndarray:
        tau = max(t - t0, 0.0)
        tt = tau if tau < 2.0 else (2.0 if tau < 2.5 else tau - 0.5)
        ramp = min(1.0, tau / 0.6) ** 2
        return home + AMP * np.sin(W * tt) * ramp

    return q


def stream(
    served: Served, policy: str, seconds: float, *, timestamps: bool = False, jitter: float = 0.0
) -> tuple[list[dict[str, Any]], Callable[[float], np.ndarray], float]:
    """Stream the operator buffer to fr3 for ``seconds``; returns (replies, operator path, t0)."""
    served.ok("POST", "/v1/robots/fr3/stop")
    served.advance(1.0)
    home = np.array(served.state("fr3")["q_ref"])
    t0 = served.now()
    op = operator(home, t0)
    rng = np.random.default_rng(7)
    replies = []
    with connect(served.ws_url, max_size=None) as ws:
        for k in range(round(seconds / PERIOD)):
            now = served.now()
            taus = now - PERIOD * np.arange(4, -1, -1)
            if timestamps:
                wps = [{"q": op(t).tolist(), "time": float(t + 0.2)} for t in taus]
            else:
                wps = [{"q": op(t).tolist(), "duration": PERIOD} for t in taus]
            payload = {"waypoints": wps, "on_infeasible": policy}
            ws.send(json.dumps({"id": k, "robot_id": "fr3", "type": "rt-move-joint", "payload": payload}))
            reply = json.loads(ws.recv(timeout=30))
            assert reply["id"] == k
            replies.append(reply)
            served.advance(PERIOD + (rng.uniform(-jitter, jitter) if jitter else 0.0))
    return replies, op, t0


def best_lag(
    served: Served, op: Callable[[float], np.ndarray], t_from: float, t_to: float
) -> tuple[float, float]:
    """The delay d [s] that best maps the follower's q_ref onto op(t - d), and the error there [rad]."""
    tr = served.trace("fr3", 60.0)
    m = (tr["t"] >= t_from) & (tr["t"] <= t_to)
    t, q = tr["t"][m], tr["q_ref"][m]
    best = (np.inf, 0.0)
    for d in np.arange(0.0, 0.5, 0.005):
        err = float(np.abs(q - np.array([op(x - d) for x in t])).max())
        best = min(best, (err, float(d)))
    return best[1], best[0]


def test_tail_streams_without_refusal_within_limits_and_lag(served: Served) -> None:
    replies, op, t0 = stream(served, "tail", 5.0)
    refused = [r for r in replies if not r["ok"]]
    applied = [r["result"]["plan"]["applied"] for r in replies if r["ok"]]
    print(
        f"\n[tail] {len(replies)} requests, {len(refused)} refused; applied: "
        f"tail {applied.count('tail')}, none {applied.count('none')}, stretch {applied.count('stretch')}"
    )
    assert not refused, refused[:2]
    # the reply says what was lengthened, and by how much
    ext = [r["result"]["plan"]["tail_extension"] for r in replies if r["result"]["plan"]["applied"] == "tail"]
    assert ext and all(e > 0 for e in ext)
    lag, err = best_lag(served, op, t0 + 1.0, t0 + 4.9)
    print(f"[tail] follower lag {lag * 1e3:.0f} ms (error {err * 1e3:.2f} mrad at that lag)")
    assert lag <= 0.25
    served.advance(2.0)
    tr = served.trace("fr3", 60.0)
    keep = tr["t"] >= t0
    tr = {k: v[keep] for k, v in tr.items()}
    lim = limits_of(served.cell, "fr3")
    assert np.all(np.abs(tr["qd_ref"]) <= lim.v_max * (1 + 1e-6))
    assert np.all(np.abs(tr["qdd_ref"]) <= lim.a_max * (1 + 1e-6))
    assert_continuous(tr, lim, HZ)
    # the stream stopped abruptly: the arm is at rest at the last sent pose
    last = np.array(replies[-1]["result"]["joint_waypoints"][-1])
    assert np.abs(tr["qd_ref"][-1]).max() == 0.0
    np.testing.assert_allclose(tr["q_ref"][-1], last, atol=1e-9)


def test_reject_refuses_where_tail_does_not(served: Served) -> None:
    replies, _, _ = stream(served, "reject", 1.0)
    refused = [r for r in replies if not r["ok"]]
    print(f"\n[reject] {len(refused)} of {len(replies)} requests refused (tail: 0)")
    assert len(refused) > len(replies) // 2
    assert all(r["error"]["code"] == "infeasible" for r in refused)
    assert all(r["error"]["details"]["limit"] in ("acceleration", "velocity", "jerk") for r in refused)


def test_timestamped_stream_tracks_on_time_under_send_jitter(served: Served) -> None:
    replies, op, t0 = stream(served, "tail", 4.0, timestamps=True, jitter=0.012)
    assert all(r["ok"] for r in replies)
    stretched = [r for r in replies if r["result"]["plan"]["applied"] == "stretch"]
    lag, err = best_lag(served, op, t0 + 1.0, t0 + 3.9)
    print(
        f"\n[timestamps, ±12 ms jitter] lag {lag * 1e3:.0f} ms, error {err * 1e3:.2f} mrad, "
        f"{len(stretched)} stretched, dropped {sum(r['result']['dropped_waypoints'] for r in replies)}"
    )
    # the buffer's own delay is 0.2 s; on time means no stretching and no drift beyond one period
    assert not stretched
    assert 0.19 <= lag <= 0.25
    assert err < 0.05
    served.advance(2.0)
    tr = served.trace("fr3", 60.0)
    keep = tr["t"] >= t0
    assert_continuous({k: v[keep] for k, v in tr.items()}, limits_of(served.cell, "fr3"), HZ)


def test_clock_route_and_timing_form_validation(served: Served) -> None:
    clock = served.ok("GET", "/v1/clock")
    assert clock["clock"] == "lockstep" and clock["time"] == pytest.approx(served.now())
    q = served.state("fr3")["q_ref"]
    for wp, what in [
        ({"q": q}, "exactly one of duration"),
        ({"q": q, "duration": 0.5, "time": 3.0}, "exactly one of duration"),
        ({"q": q, "time": -1.0}, "time"),
    ]:
        r = served.post("/v1/robots/fr3/rt-move-joint", {"waypoints": [wp]})
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "invalid_request"
        assert what in r.json()["error"]["message"] or what in json.dumps(r.json()["error"]["details"])
    mixed = [{"q": q, "duration": 0.5}, {"q": q, "time": served.now() + 2.0}]
    r = served.post("/v1/robots/fr3/rt-move-joint", {"waypoints": mixed})
    assert r.status_code == 422 and "mix" in r.json()["error"]["message"]
    backwards = [{"q": q, "time": served.now() + 2.0}, {"q": q, "time": served.now() + 1.0}]
    r = served.post("/v1/robots/fr3/rt-move-joint", {"waypoints": backwards})
    assert r.status_code == 422 and "increase" in r.json()["error"]["message"]


def test_idle_time_work_starts_only_after_the_reply_is_out(served, monkeypatch):
    """A move's idle-time work (``RobotService.idle``, structure builds that hold the GIL) is
    queued on the planning thread only after the event loop has put that move's reply out; it
    goes on (one build per turn) until nothing is left to build."""
    from wosplan.server.ws import Connection

    events: list[str] = []
    finished = threading.Event()
    svc = served.cell.robot("fr3")
    idle = svc.idle

    def recording_idle() -> bool:
        events.append("idle")
        more = idle()
        if not more:
            finished.set()
        return more

    reply_now = Connection._reply_now

    def recording_reply(self: Any, rid: Any, robot_id: Any, kind: str, *args: Any, **kw: Any) -> None:
        if kind == "rt-move-joint":
            events.append("reply")
        reply_now(self, rid, robot_id, kind, *args, **kw)

    time.sleep(0.05)  # past the timers of earlier tests' moves
    # an earlier move's idle chain may still be queued: end it (nothing left to build), then let
    # its last step run before the recording starts
    svc.executor.submit(lambda: setattr(svc, "_warm_seed", None)).result()
    svc.executor.submit(lambda: None).result()
    monkeypatch.setattr(svc, "idle", recording_idle)
    monkeypatch.setattr(Connection, "_reply_now", recording_reply)
    home = np.asarray(served.state("fr3")["q"])
    with connect(served.ws_url) as ws:
        for k in range(4):
            finished.clear()
            events.append("send")
            q = (home + 0.02 * (k + 1)).tolist()
            payload = {"waypoints": [{"q": q, "duration": 0.3}], "on_infeasible": "tail"}
            ws.send(json.dumps({"id": k, "robot_id": "fr3", "type": "rt-move-joint", "payload": payload}))
            assert json.loads(ws.recv())["ok"]
            assert finished.wait(10)
    moves = " ".join(events).split("send")[1:]
    assert len(moves) == 4
    for move in moves:
        seen = move.split()
        assert seen[0] == "reply" and len(seen) >= 2 and set(seen[1:]) == {"idle"}, events
