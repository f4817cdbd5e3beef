"""Gripper over the REAL server (uvicorn on loopback, lockstep cell paced by /v1/sim/advance):
pick a box with the FR3 (above, descend, close, lift: the box rises with the hand; open: it drops),
the WebSocket ``gripper`` request, the ``gripper`` field of the state answer and topic, ``no_gripper``
for the UR5 and ``invalid_request`` for bad input."""

from __future__ import annotations

import json
import math
import threading
import time
from typing import Any

import httpx
import pybullet as p
import pytest
from websockets.sync.client import connect

BOX_EDGE = 0.04  # [m] cube
BOX_MASS = 0.05  # [kg]
BOX_XY = (0.45, 0.0)  # [m] world = fr3 base frame (the FR3 stands at the origin)


def pace(server, fn, *args, chunk: float = 0.01, limit: float = 5.0) -> Any:
    """Run ``fn`` (a blocking request) in a thread while the test advances the simulated clock in
    ``chunk`` [s] steps, as a client of a paused lockstep daemon must; returns its result."""
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.setdefault("r", fn(*args)))
    th.start()
    simulated = 0.0
    while th.is_alive():
        assert simulated < limit, "the request did not answer within the simulated limit"
        server.advance(chunk)
        simulated += chunk
        th.join(0.002)
    th.join()
    return out["r"]


def gripper(server, robot: str, body: dict[str, Any]) -> httpx.Response:
    return pace(server, server.post, f"/v1/robots/{robot}/gripper", body)


def move_to(server, *waypoints: tuple[list[float], float]) -> None:
    """rt-move-cartesian through ``(pose, duration)`` waypoints; advance until the motion succeeded."""
    body = {"waypoints": [{"pose": pose, "duration": d} for pose, d in waypoints], "on_infeasible": "stretch"}
    ans = server.ok("POST", "/v1/robots/fr3/rt-move-cartesian", body)
    server.advance(ans["start_time"] + ans["duration"] - server.now() + 0.05)
    rec = server.ok("GET", f"/v1/robots/fr3/motions/{ans['motion_id']}")
    assert rec["status"] == "succeeded", rec


def box_z(server, box: int) -> float:
    world = server.cell.runtime.world
    with world.lock:
        return float(p.getBasePositionAndOrientation(box, physicsClientId=world.client_id)[0][2])


@pytest.fixture(scope="module")
def box(server) -> int:
    """A 4 cm, 50 g cube with friction 1 on the ground in front of the FR3."""
    world = server.cell.runtime.world
    cid = world.client_id
    with world.lock:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[BOX_EDGE / 2] * 3, physicsClientId=cid)
        b = p.createMultiBody(BOX_MASS, shape, basePosition=[*BOX_XY, BOX_EDGE / 2], physicsClientId=cid)
        p.changeDynamics(b, -1, lateralFriction=1.0, physicsClientId=cid)
    server.advance(0.1)
    return b


def test_state_carries_the_gripper(server):
    st = server.state("fr3")
    assert set(st["gripper"]) >= {"width", "grasped"}
    assert st["gripper"]["grasped"] is False
    assert "gripper" not in server.state("ur5") or server.state("ur5")["gripper"] is None


def test_pick_up_a_box_and_drop_it(server, box):
    st = server.state("fr3")
    x, _y, z, *rpy = st["pose"]  # the "ready" pose: tool pointing down (rpy ≈ (π, 0, 0))
    assert abs(abs(rpy[0]) - math.pi) < 0.05 and abs(rpy[1]) < 0.05
    res = gripper(server, "fr3", {"action": "open"})
    assert res.status_code == 200, res.text
    assert res.json() == {"action": "open", "width": pytest.approx(0.08, abs=1e-3), "grasped": False}
    grasp_z = BOX_EDGE - 0.012  # TCP 12 mm below the box's top: the finger pads cover its upper half
    # above the box (through a midpoint: IK solutions of consecutive waypoints must stay close)
    move_to(server, ([(x + BOX_XY[0]) / 2, BOX_XY[1], (z + grasp_z) / 2 + 0.06, *rpy], 0.8),
            ([*BOX_XY, grasp_z + 0.12, *rpy], 0.8))
    move_to(server, ([*BOX_XY, grasp_z, *rpy], 1.0))  # descend around it
    z0 = box_z(server, box)
    assert z0 == pytest.approx(BOX_EDGE / 2, abs=1e-3)  # the fingers did not disturb it

    t0 = server.now()
    res = gripper(server, "fr3", {"action": "close", "width": 0.0, "force": 20.0})
    assert res.status_code == 200, res.text
    ans = res.json()
    assert ans["action"] == "close" and ans["grasped"] is True
    assert ans["width"] == pytest.approx(BOX_EDGE, abs=1.5e-3)  # stopped on the box
    assert server.now() - t0 < 0.2  # 20 mm per finger at 0.2 m/s (+ stall window), not a full close
    st = server.state("fr3")
    assert st["gripper"]["grasped"] is True
    assert st["gripper"]["width"] == pytest.approx(BOX_EDGE, abs=1.5e-3)

    lift = 0.15
    move_to(server, ([*BOX_XY, grasp_z + lift, *rpy], 1.0))
    server.advance(0.2)
    z_lifted = box_z(server, box)
    assert z_lifted - z0 == pytest.approx(lift, abs=5e-3)  # the box rose with the hand
    assert server.state("fr3")["gripper"]["grasped"] is True

    res = gripper(server, "fr3", {"action": "open"})
    assert res.status_code == 200 and res.json()["grasped"] is False
    server.advance(0.6)
    assert box_z(server, box) == pytest.approx(BOX_EDGE / 2, abs=2e-3)  # dropped to the ground
    st = server.state("fr3")
    assert st["gripper"] == {**st["gripper"], "grasped": False}
    assert st["gripper"]["width"] == pytest.approx(0.08, abs=1e-3)


def test_websocket_gripper_request_and_state_topic(server):
    assert gripper(server, "fr3", {"action": "open"}).status_code == 200  # a close from any start
    with connect(server.ws_url) as ws:
        ws.send(json.dumps({"id": "g1", "robot_id": "fr3", "type": "gripper",
                            "payload": {"action": "close", "width": 0.03}}))
        deadline = time.monotonic() + 20
        reply = None
        while reply is None:
            assert time.monotonic() < deadline
            server.advance(0.01)
            try:
                reply = json.loads(ws.recv(timeout=0.01))
            except TimeoutError:
                continue
        assert reply["id"] == "g1" and reply["ok"] is True, reply
        assert reply["result"]["action"] == "close" and reply["result"]["grasped"] is False
        assert reply["result"]["width"] == pytest.approx(0.03, abs=1e-3)
        # bad input over the WebSocket: an error reply, the connection stays open
        ws.send(json.dumps({"id": "g2", "robot_id": "fr3", "type": "gripper",
                            "payload": {"action": "close", "width": 0.5}}))
        bad = json.loads(ws.recv(timeout=10))
        assert bad["id"] == "g2" and bad["ok"] is False and bad["error"]["code"] == "invalid_request"
        ws.send(json.dumps({"id": "g3", "robot_id": "ur5", "type": "gripper", "payload": {"action": "open"}}))
        none = json.loads(ws.recv(timeout=10))
        assert none["id"] == "g3" and none["ok"] is False and none["error"]["code"] == "no_gripper"
        # the state topic carries the gripper
        ws.send(json.dumps({"id": "s", "robot_id": "fr3", "type": "subscribe",
                            "payload": {"topic": "state", "rate_hz": 50}}))
        push = None
        deadline = time.monotonic() + 20
        while push is None:
            assert time.monotonic() < deadline
            msg = json.loads(ws.recv(timeout=10))
            if msg.get("topic") == "state":
                push = msg
        assert push["robot_id"] == "fr3"
        assert push["data"]["gripper"]["width"] == pytest.approx(0.03, abs=1e-3)
        assert push["data"]["gripper"]["grasped"] is False


def test_a_robot_without_gripper_answers_no_gripper(server):
    r = server.post("/v1/robots/ur5/gripper", {"action": "close"})
    assert r.status_code == 409
    assert r.json()["error"]["code"] == "no_gripper"


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"action": "grab"}, "action"),
        ({"width": 0.02}, "action"),
        ({"action": "close", "width": 0.09}, "width"),
        ({"action": "close", "width": -0.01}, "width"),
        ({"action": "close", "force": 0.0}, "force"),
        ({"action": "close", "force": -1.0}, "force"),
        ({"action": "close", "force": 1e-12}, "force"),
        ({"action": "close", "force": 1000.0}, "force"),
        ({"action": "close", "force": "strong"}, "force"),
    ],
)
def test_bad_gripper_input_is_422_invalid_request_and_moves_nothing(server, body, field):
    server.advance(0.3)  # an earlier command's fingers settle (its answer came within 1 mm)
    before = server.state("fr3")["gripper"]
    r = server.post("/v1/robots/fr3/gripper", body)  # answered at once: nothing to wait for
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_request"
    assert field in err["message"] or field in json.dumps(err["details"])
    server.advance(0.05)
    after = server.state("fr3")["gripper"]
    assert after["width"] == pytest.approx(before["width"], abs=1e-4) and after.get("moving") is not True


@pytest.mark.parametrize(
    ("start", "body", "use"),
    [
        ({"action": "open"}, {"action": "open", "width": 0.0}, "use close"),
        ({"action": "close", "width": 0.03}, {"action": "open", "width": 0.02}, "use close"),
        ({"action": "close"}, {"action": "close", "width": 0.05}, "use open"),
        ({"action": "open", "width": 0.04}, {"action": "close", "width": 0.06}, "use open"),
    ],
)
def test_open_never_closes_and_close_never_opens(server, start, body, use):
    assert gripper(server, "fr3", start).status_code == 200
    server.advance(0.3)  # (answered within 0.5 mm of the goal: the fingers settle on it first)
    before = server.state("fr3")["gripper"]["width"]
    r = server.post("/v1/robots/fr3/gripper", body)  # answered at once: nothing to wait for
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_request" and err["details"]["field"] == "width"
    assert err["details"]["current_width"] == pytest.approx(before, abs=1e-6)
    assert f"{before:.4f} m apart now; {use}" in err["message"]
    server.advance(0.1)
    assert server.state("fr3")["gripper"]["width"] == pytest.approx(before, abs=1e-4)  # not moved
    # a command to the width the fingers are at is taken
    again = gripper(server, "fr3", {**body, "action": start["action"], "width": before})
    assert again.status_code == 200, again.text


def test_non_finite_force_is_rejected(server):
    raw = '{"action": "close", "force": NaN}'
    r = server.client.post(
        "/v1/robots/fr3/gripper", content=raw, headers={"Content-Type": "application/json"}
    )
    assert r.status_code in (400, 422), r.text
    assert r.json()["error"]["code"] == "invalid_request"
