"""Usage modes against a real uvicorn server on the lockstep clock, paced with /v1/sim/advance.

Offline drawing (line and circle), interruptible single-waypoint requests, and WebSocket teleop.
"""

from __future__ import annotations

import json
import math

import numpy as np
from server_util import assert_continuous, fk_positions, limits_of, rows_at
from websockets.sync.client import connect

HZ = 100.0


def _settle(server, robot: str = "fr3") -> list[float]:
    """Let any motion finish; return the resting pose."""
    server.advance(0.5)
    st = server.state(robot)
    assert max(abs(v) for v in st["qd_ref"]) < 1e-9
    return st["pose"]


def _check_passes(server, ans, positions, robot="fr3"):
    """FK(q_ref) at each waypoint's time equals the requested position to 0.1 mm."""
    tr = server.trace(robot)
    times = ans["start_time"] + np.cumsum([0.5] * len(positions))
    idx = rows_at(tr, times)
    err = np.linalg.norm(fk_positions(server.cell, robot, tr["q_ref"][idx]) - np.asarray(positions), axis=1)
    assert err.max() < 1e-4, f"waypoint position errors {err} m"
    seg = tr["t"] >= ans["start_time"] - 0.05
    assert_continuous({k: v[seg] for k, v in tr.items()}, limits_of(server.cell, robot), HZ)


def test_offline_line_and_circle(server):
    p0 = _settle(server)
    # a 0.3 m line of 7 waypoints at 0.5 s each, along y through the resting pose
    line = [[p0[0], p0[1] - 0.15 + 0.05 * i, p0[2]] for i in range(7)]
    ans = server.ok(
        "POST",
        "/v1/robots/fr3/rt-move-cartesian",
        {"waypoints": [{"pose": [*p, *p0[3:]], "duration": 0.5} for p in line]},
    )
    assert ans["duration"] == 3.5 and len(ans["joint_waypoints"]) == 7
    server.advance(3.6)
    _check_passes(server, ans, line)
    assert server.ok("GET", f"/v1/robots/fr3/motions/{ans['motion_id']}")["status"] == "succeeded"
    # an 18-waypoint circle of radius 8 cm in the y-z plane, starting and ending where the line ended
    p1 = server.state()["pose"]
    r = 0.08
    angles = [2 * math.pi * k / 18 for k in range(1, 19)]
    circle = [[p1[0], p1[1] - r + r * math.cos(a), p1[2] + r * math.sin(a)] for a in angles]
    ans = server.ok(
        "POST",
        "/v1/robots/fr3/rt-move-cartesian",
        {"waypoints": [{"pose": [*p, *p1[3:]], "duration": 0.5} for p in circle]},
    )
    assert ans["duration"] == 9.0
    server.advance(9.1)
    _check_passes(server, ans, circle)


def test_interruptible_single_waypoints(server):
    p0 = _settle(server)
    targets = [
        [p0[0] + 0.03 * math.sin(0.9 * k), p0[1] + 0.04 * math.cos(0.7 * k) - 0.04, p0[2] - 0.01 * k]
        for k in range(1, 7)
    ]
    answers = []
    for k, p in enumerate(targets):
        ans = server.ok(
            "POST",
            "/v1/robots/fr3/rt-move-cartesian",
            {"waypoints": [{"pose": [*p, *p0[3:]], "duration": 1.5}]},
        )
        if answers:  # the new plan takes over from the old one at a tick
            assert abs(ans["start_time"] - (answers[-1]["start_time"] + 1.0)) < 1e-9
        answers.append(ans)
        server.advance(1.0 if k < len(targets) - 1 else 2.0)
    statuses = [server.ok("GET", f"/v1/robots/fr3/motions/{a['motion_id']}")["status"] for a in answers]
    assert statuses == ["preempted"] * 5 + ["succeeded"]
    tr = server.trace()
    seg = tr["t"] >= answers[0]["start_time"] - 0.05
    assert_continuous({k: v[seg] for k, v in tr.items()}, limits_of(server.cell, "fr3"), HZ)
    st = server.state()
    end = fk_positions(server.cell, "fr3", np.array([st["q_ref"]]))[0]
    assert np.linalg.norm(end - targets[-1]) < 1e-4
    assert max(abs(v) for v in st["qd_ref"]) < 1e-9 and max(abs(v) for v in st["qdd_ref"]) < 1e-6
    assert np.linalg.norm(np.array(st["pose"][:3]) - targets[-1]) < 2e-3  # the measured arm follows


def test_websocket_teleop_25hz(server):
    p0 = _settle(server)
    t_start = server.now()
    n_req, period, horizon = 75, 0.04, 5  # 3 s at 25 Hz, a 5-waypoint buffer of 0.04 s each

    def path(t: float) -> list[float]:  # a slow circle: 3 cm radius, 0.25 rev/s (≈ 5 cm/s)
        a = 2 * math.pi * 0.25 * t
        return [p0[0], p0[1] + 0.03 * math.sin(a), p0[2] + 0.03 * (1 - math.cos(a)), *p0[3:]]

    replies = []
    with connect(server.ws_url) as ws:
        for k in range(n_req):
            t = k * period
            wps = [{"pose": path(t + period * (i + 1)), "duration": period} for i in range(horizon)]
            ws.send(
                json.dumps(
                    {
                        "id": k,
                        "robot_id": "fr3",
                        "type": "rt-move-cartesian",
                        "payload": {"waypoints": wps, "on_infeasible": "tail"},
                    }
                )
            )
            reply = json.loads(ws.recv(timeout=10))
            replies.append(reply)
            server.advance(period)
    assert [r["id"] for r in replies] == list(range(n_req))
    assert all(r["ok"] for r in replies), [r for r in replies if not r["ok"]][:1]
    starts = [r["result"]["start_time"] for r in replies]
    assert np.allclose(np.diff(starts), period, atol=1e-9)
    server.advance(1.0)
    tr = server.trace(last=10)
    seg = tr["t"] >= t_start - 0.05
    assert_continuous({k: v[seg] for k, v in tr.items()}, limits_of(server.cell, "fr3"), HZ)
    st = server.state()
    assert max(abs(v) for v in st["qd_ref"]) < 1e-9 and max(abs(v) for v in st["qdd_ref"]) < 1e-6
    assert max(abs(v) for v in st["qd"]) < 1e-2  # the measured arm is at rest too
    last = replies[-1]["result"]
    assert server.ok("GET", f"/v1/robots/fr3/motions/{last['motion_id']}")["status"] == "succeeded"
