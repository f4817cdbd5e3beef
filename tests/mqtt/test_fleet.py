"""Two daemons, different cells, one broker, one client: moves, states, events and errors."""

from __future__ import annotations

import numpy as np
from mqtt_util import joint_move


def test_each_daemon_announces_its_robots_retained_and_online(cella, cellb, client):
    client.subscribe("wos/+/info")
    client.subscribe("wos/+/online")
    infos = client.wait_for(lambda m: m.topic.endswith("/info"), "both infos", n=2)
    by = {m.topic: m for m in infos}
    assert all(m.retain for m in infos)  # retained: a late subscriber gets them at once
    assert [r["id"] for r in by["wos/cella/info"].json()["robots"]] == ["fr3"]
    assert [r["id"] for r in by["wos/cellb/info"].json()["robots"]] == ["lite6", "ur5"]
    assert by["wos/cellb/info"].json()["daemon"] == "cellb"
    online = client.wait_for(lambda m: m.topic.endswith("/online"), "both online flags", n=2)
    assert {m.topic: m.json()["online"] for m in online} == {
        "wos/cella/online": True,
        "wos/cellb/online": True,
    }


def test_one_client_moves_a_robot_on_each_daemon_and_sees_both_states(cella, cellb, client):
    client.subscribe("wos/+/+/state")
    client.subscribe("wos/+/+/motion")
    qa = cella.state("fr3")["q_ref"]
    qb = cellb.state("lite6")["q_ref"]
    ra = client.request("cella", "fr3", "rt-move-joint", joint_move(qa, 0.05))
    rb = client.request("cellb", "lite6", "rt-move-joint", joint_move(qb, -0.05))
    assert ra["ok"] and rb["ok"], (ra, rb)
    assert ra["result"]["motion_id"].startswith("fr3-") and rb["result"]["motion_id"].startswith("lite6-")
    cella.advance(0.7)
    cellb.advance(0.7)
    for daemon, robot, rep in (("cella", "fr3", ra), ("cellb", "lite6", rb)):
        done = client.wait_for(
            lambda m, d=daemon, r=robot, mid=rep["result"]["motion_id"]: (
                m.topic == f"wos/{d}/{r}/motion" and m.json()["data"] == {"id": mid, "status": "succeeded"}
            ),
            f"{robot} succeeded",
        )
        assert done[0].json()["robot_id"] == robot
    assert np.allclose(cella.state("fr3")["q_ref"], np.add(qa, 0.05), atol=1e-9)
    assert np.allclose(cellb.state("lite6")["q_ref"], np.add(qb, -0.05), atol=1e-9)
    # states of every robot of both daemons reach the one client, in the WS topic's frame
    for topic in ("wos/cella/fr3/state", "wos/cellb/lite6/state", "wos/cellb/ur5/state"):
        frame = client.wait_for(lambda m, t=topic: m.topic == t, topic)[0].json()
        assert frame["topic"] == "state" and frame["robot_id"] == topic.split("/")[2]
        assert {"q", "q_ref", "pose", "motion", "fault"} <= set(frame["data"])
    # the state topic follows the robot: once at rest it shows the reached reference
    client.wait_for(
        lambda m: (
            m.topic == "wos/cellb/lite6/state"
            and np.allclose(m.json()["data"]["q_ref"], np.add(qb, -0.05), atol=1e-9)
        ),
        "lite6's state at its target",
    )


def test_a_robot_without_gripper_answers_no_gripper(cella, cellb, client):
    rep = client.request("cellb", "ur5", "gripper", {"action": "close"})
    assert rep["ok"] is False
    assert rep["error"]["code"] == "no_gripper"
    assert "ur5" in rep["error"]["message"]


def test_get_state_answers_with_the_state(cella, client):
    rep = client.request("cella", "fr3", "get-state")
    assert rep["ok"] and {"q", "q_ref", "pose"} <= set(rep["result"])


def test_planning_errors_reach_the_requester_with_their_details(cella, client):
    q = cella.state("fr3")["q_ref"]
    fast = {"waypoints": [{"q": [v + 1.0 for v in q], "duration": 0.05}], "on_infeasible": "reject"}
    err = client.request("cella", "fr3", "rt-move-joint", fast)["error"]
    assert err["code"] == "infeasible" and {"joint", "limit", "min_scale"} <= set(err["details"])
    far = {"waypoints": [{"pose": [5.0, 0.0, 0.5, 3.14159, 0.0, 0.0], "duration": 1.0}]}
    err = client.request("cella", "fr3", "rt-move-cartesian", far)["error"]
    assert err["code"] == "out_of_workspace", err
    assert cella.state("fr3")["q_ref"] == q  # nothing moved
