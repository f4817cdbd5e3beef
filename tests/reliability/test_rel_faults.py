"""Faults on a realtime daemon: a robot's driver dies mid-motion (injected fault, or a driver that
raises like a lost simulator connection): that robot is faulted, its motion aborted, its state says
so, the other robots keep dispatching; ``stop`` and a new move work after ``POST /reset``. A client
that vanishes mid-teleop leaves its arm decelerating to rest on its last plan.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
import pytest
from rel_util import assert_within_limits
from server_util import Served
from websockets.sync.client import connect

from wosplan.bench.soak import _raw_close, joint_path


def _wait(pred: Any, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False


def _move(served: Served, robot: str, dq: float, duration: float) -> dict[str, Any]:
    q = served.state(robot)["q_ref"]
    target = [v + dq for v in q]
    return served.ok(
        "POST",
        f"/v1/robots/{robot}/rt-move-joint",
        {"waypoints": [{"q": target, "duration": duration}], "on_infeasible": "stretch"},
    )


def _ticks(served: Served) -> dict[str, int]:
    return {r: served.cell.robot(r).dispatcher.ticks for r in served.cell.robots}


@pytest.mark.parametrize("how", ["inject_fault", "driver_raises"])
def test_driver_dies_mid_motion(rt_server, log_guard, how):
    s = rt_server
    log_guard.expect("faulted")  # the daemon logs the fault at ERROR, without a traceback
    t0 = s.now()
    moves = {r: _move(s, r, 0.15 if r != "ur5" else -0.15, 1.5) for r in ("fr3", "lite6", "ur5")}
    time.sleep(0.4)  # mid-motion
    driver = s.cell.runtime.drivers["lite6"]
    saved = None
    if how == "inject_fault":
        driver.inject_fault("drill: simulator connection lost")
    else:  # the driver raises as a broken connection would (not a DriverError: a driver bug)
        saved = driver.read

        def broken() -> Any:
            raise ConnectionResetError("pybullet connection reset")

        driver.read = broken  # type: ignore[method-assign]
    assert _wait(lambda: s.state("lite6")["fault"] is not None)
    t_fault = s.state("lite6")["time"]
    fault = s.state("lite6")["fault"]
    assert ("drill" in fault) if how == "inject_fault" else ("ConnectionResetError" in fault)
    motion = s.ok("GET", f"/v1/robots/lite6/motions/{moves['lite6']['motion_id']}")
    assert motion["status"] == "aborted" and motion.get("reason")
    r = s.post(
        "/v1/robots/lite6/rt-move-joint", {"waypoints": [{"q": s.state("lite6")["q_ref"], "duration": 1}]}
    )
    assert r.status_code == 409 and r.json()["error"]["code"] == "robot_fault"
    assert s.post("/v1/robots/lite6/stop").json()["error"]["code"] == "robot_fault"
    # the others continue: dispatching, their motions still active, then succeeded
    before = _ticks(s)
    time.sleep(0.3)
    after = _ticks(s)
    for r in ("fr3", "ur5"):
        assert after[r] - before[r] >= 15, (r, before, after)  # ~30 expected at 100 Hz
        assert s.state(r)["fault"] is None
        assert s.ok("GET", f"/v1/robots/{r}/motions/{moves[r]['motion_id']}")["status"] in (
            "active",
            "succeeded",
        )
    assert after["lite6"] - before["lite6"] >= 15  # the faulted robot's dispatcher still ticks (holds)
    if saved is not None:
        driver.read = saved  # type: ignore[method-assign]  # the "restarted" driver
    assert s.ok("POST", "/v1/robots/lite6/reset") == {"robot_id": "lite6", "fault": None}
    t_reset = s.now()
    stop = s.ok("POST", "/v1/robots/lite6/stop")
    assert stop["duration"] > 0
    new = _move(s, "lite6", -0.1, 0.6)
    assert _wait(
        lambda: s.ok("GET", f"/v1/robots/lite6/motions/{new['motion_id']}")["status"] == "succeeded", 5
    )
    st = s.state("lite6")
    assert st["fault"] is None and max(abs(v) for v in st["qd_ref"]) == 0.0
    assert _wait(
        lambda: all(
            s.ok("GET", f"/v1/robots/{r}/motions/{moves[r]['motion_id']}")["status"] == "succeeded"
            for r in ("fr3", "ur5")
        ),
        5,
    )
    for r in ("fr3", "ur5"):
        assert_within_limits(s, r, t0)
    # the faulted robot: within limits except at the fault (the reference freezes) and the reset
    # (it takes the measured position): those two ticks are intended discontinuities
    assert_within_limits(s, "lite6", t0, breaks=(t_fault, t_reset))


def test_reset_while_the_driver_is_still_broken_is_refused_cleanly(rt_server, log_guard):
    s = rt_server
    log_guard.expect("faulted")
    driver = s.cell.runtime.drivers["ur5"]
    driver.inject_fault("drill: cable pulled")
    assert _wait(lambda: s.state("ur5")["fault"] is not None)
    original = driver.reset

    def failing_reset() -> None:
        from wosplan.errors import DriverError

        raise DriverError("re-initialisation failed: no simulator", reason="no simulator")

    driver.reset = failing_reset  # type: ignore[method-assign]
    try:
        r = s.post("/v1/robots/ur5/reset")
        assert r.status_code == 409 and r.json()["error"]["code"] == "robot_fault", r.text
        assert s.state("ur5")["fault"] is not None
    finally:
        driver.reset = original  # type: ignore[method-assign]
    assert s.ok("POST", "/v1/robots/ur5/reset")["fault"] is None


def _teleop_then_vanish(s: Served, ws: Any, robot: str, path: Any) -> tuple[dict[str, Any], float, float]:
    """1.2 s of 50 Hz teleop (buffers of 5 × 20 ms, ``tail``), then the TCP connection drops without
    a close handshake, with frames in flight; returns the last move's answer, the robot time of the
    drop and the speed then [rad/s]."""
    period = 0.02
    t0 = time.monotonic()
    last: dict[str, Any] = {}
    for k in range(60):
        ts = k * period
        wps = [{"q": path(ts + period * (i + 1)), "duration": period} for i in range(5)]
        ws.send(
            json.dumps(
                {
                    "id": k,
                    "robot_id": robot,
                    "type": "rt-move-joint",
                    "payload": {"waypoints": wps, "on_infeasible": "tail"},
                }
            )
        )
        reply = json.loads(ws.recv(timeout=5))
        assert reply["ok"], reply
        last = reply["result"]
        delay = t0 + (k + 1) * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    for i in range(3):
        ws.send(json.dumps({"id": f"x{i}", "robot_id": robot, "type": "get-state"}))
    t_drop = s.now()
    speed = max(abs(v) for v in s.state(robot)["qd_ref"])
    _raw_close(ws)
    return last, t_drop, speed


def test_client_vanishing_mid_teleop_leaves_the_arm_decelerating_to_rest(rt_server, log_guard):
    s = rt_server
    robot = "fr3"
    lim = s.cell.robot(robot).config.limits
    home = np.asarray(s.state(robot)["q_ref"])
    path = joint_path(home, lim.q_min, lim.q_max, 0.3, 0.5)
    with connect(s.ws_url, open_timeout=10) as ws:
        last, t_drop, speed = _teleop_then_vanish(s, ws, robot, path)
    assert speed > 0.05, speed  # it was moving when the client vanished
    time.sleep(1.0)
    tr = s.trace(robot, last=3.0)
    after = tr["t"] >= t_drop
    t = tr["t"][after]
    qd = np.abs(tr["qd_ref"][after]).max(axis=1)
    end = last["start_time"] + last["duration"]
    assert end < t_drop + 0.5  # the last plan ends soon after (5 × 20 ms + the tail stop)
    assert qd[-1] == 0.0 and np.all(qd[t > end + 1e-6] == 0.0)  # at rest after its end
    q_rest = tr["q_ref"][after][-1]
    assert np.allclose(q_rest, last["joint_waypoints"][-1], atol=1e-9)  # on its last plan's end
    # never frozen mid-velocity: while the reference has a velocity its position keeps moving (a
    # row with a velocity is followed by a position step; from the first row after the drop, since
    # a slow arm may finish its stop within one tick)
    moving = qd[:-1] > 1e-3
    step = np.abs(np.diff(tr["q_ref"][after], axis=0)).max(axis=1)
    assert moving.any() and np.all(step[moving] > 0.0)
    assert np.all(lim.q_min <= q_rest) and np.all(q_rest <= lim.q_max)
    status = lambda: s.ok("GET", f"/v1/robots/{robot}/motions/{last['motion_id']}")["status"]  # noqa: E731
    assert _wait(lambda: status() == "succeeded")
    assert_within_limits(s, robot, t_drop - 1.2)
