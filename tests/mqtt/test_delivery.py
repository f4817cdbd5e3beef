"""Delivery rules: a redelivered QoS 1 request moves once; malformed messages get the contract's
error on their reply topic, or are dropped, and change nothing."""

from __future__ import annotations

import numpy as np
import orjson
from mqtt_util import Client, joint_move, wait_until


def _number(motion_id: str) -> int:
    return int(motion_id.rsplit("-", 1)[1])


def test_the_same_request_published_twice_moves_once(broker, cella, client):
    q = cella.state("fr3")["q_ref"]
    env = {
        "id": "dup-1",
        "type": "rt-move-joint",
        "payload": joint_move(q, 0.03),
        "reply_to": client.reply_to,
    }
    for _ in range(2):  # as a QoS 1 redelivery would: the same requester, the same id
        client.publish("wos/cella/fr3/request", env)
    first, second = client.reply("dup-1", n=2)
    assert first == second and first["ok"], (first, second)
    mid = first["result"]["motion_id"]
    # a third copy after the reply gets the stored reply, again without planning anything
    client.publish("wos/cella/fr3/request", env)
    assert client.reply("dup-1", n=3)[2] == first
    assert cella.bridge.duplicates >= 2
    # no motion was made in between: the next request's motion is the very next one
    nxt = client.request("cella", "fr3", "rt-move-joint", joint_move(q, 0.0, 0.3))
    assert _number(nxt["result"]["motion_id"]) == _number(mid) + 1
    # the same id with another request on that reply topic is refused, not given the stored reply
    client.publish("wos/cella/fr3/request", {"id": "dup-1", "type": "get-state", "reply_to": client.reply_to})
    reused = client.reply("dup-1", n=4)[3]
    assert reused["ok"] is False and reused["error"]["details"]["field"] == "id", reused
    # another requester (reply topic) may use the same id: it is another request
    other = Client(broker, name="other")
    try:
        rep = other.request("cella", "fr3", "get-state", rid="dup-1")
        assert rep["ok"] and "q_ref" in rep["result"]
    finally:
        other.close()
    cella.advance(0.5)


def test_mqtt5_response_topic_and_correlation_data_are_used(cella, client):
    client.publish(
        "wos/cella/fr3/request",
        {"id": 7, "type": "get-state"},
        response_topic=client.reply_to,
        corr=b"\x00corr-7",
    )
    msg = client.wait_for(lambda m: m.topic == client.reply_to and m.corr == b"\x00corr-7", "the reply")[0]
    assert msg.json()["id"] == 7 and msg.json()["ok"]


def _error(client, rid, n=1):
    rep = client.reply(rid, n)[n - 1]
    assert rep["ok"] is False, rep
    return rep["error"]


def test_malformed_messages_get_the_contracts_errors_and_change_nothing(cella, cellb, client):
    topic = "wos/cella/fr3/request"
    q = cella.state("fr3")["q_ref"]
    active = client.request("cella", "fr3", "rt-move-joint", joint_move(q, 0.04, 1.0))
    mid = active["result"]["motion_id"]
    cella.advance(0.3)
    rt = client.reply_to

    # not JSON: the error goes to the MQTT 5 response topic (there is no envelope to read)
    client.publish(topic, b"{not json", response_topic=rt, corr=b"c1")
    msg = client.wait_for(lambda m: m.corr == b"c1", "not-JSON error")[0].json()
    assert msg["id"] is None and msg["error"]["code"] == "invalid_request"
    assert "not valid JSON" in msg["error"]["message"]
    client.publish(topic, b"[1, 2]", response_topic=rt, corr=b"c2")
    msg = client.wait_for(lambda m: m.corr == b"c2", "not-an-object error")[0].json()
    assert msg["error"]["code"] == "invalid_request"

    # wrong envelopes, with reply_to
    cases = {
        "e1": ({"id": "e1", "type": "rt-move-joint", "payload": {}, "reply_to": rt, "extra": 1}, "extra"),
        "e2": ({"id": "e2", "type": "fly", "reply_to": rt}, "type"),
        "e3": ({"id": "e3", "type": "subscribe", "payload": {"topic": "state"}, "reply_to": rt}, "type"),
        "e4": ({"id": "e4", "type": "rt-move-joint", "payload": {"waypoints": "x"}, "reply_to": rt}, None),
        "e5": ({"id": "e5", "type": "get-state", "robot_id": "lite6", "reply_to": rt}, "robot_id"),
    }
    for env, _ in cases.values():
        client.publish(topic, env)
    for rid, (_, field) in cases.items():
        err = _error(client, rid)
        assert err["code"] == "invalid_request", (rid, err)
        if field is not None:
            assert err["details"]["field"] == field, (rid, err)
    # no id (and no correlation data): refused, since a redelivery could not be told apart
    client.publish(topic, {"type": "stop", "reply_to": rt})
    err = client.wait_for(
        lambda m: m.topic == rt and m.json()["id"] is None and "id is required" in m.payload.decode(),
        "no-id error",
    )
    assert err[0].json()["error"]["details"]["field"] == "id"

    # unknown robot: the robots of that daemon are listed
    client.publish("wos/cella/nosuch/request", {"id": "u1", "type": "get-state", "reply_to": rt})
    err = _error(client, "u1")
    assert err["code"] == "unknown_robot" and err["details"]["robots"] == ["fr3"]

    # over the cap: payload_too_large on the response topic
    big = b'{"id": "big", "pad": "' + b"x" * (cella.bridge.max_body_bytes + 10) + b'"}'
    client.publish(topic, big, response_topic=rt, corr=b"c3")
    msg = client.wait_for(lambda m: m.corr == b"c3", "too-large error")[0].json()
    assert (
        msg["error"]["code"] == "payload_too_large"
        and msg["error"]["details"]["cap"] == cella.bridge.max_body_bytes
    )

    # nowhere to answer: logged and dropped (no reply topic, a wildcard one, a request topic)
    dropped = cella.bridge.dropped
    client.publish(topic, b"garbage")
    client.publish(topic, {"id": "d1", "type": "stop"})
    client.publish(topic, {"id": "d2", "type": "stop", "reply_to": "test/#"})
    client.publish(topic, {"id": "d3", "type": "stop", "reply_to": "wos/cellb/lite6/request"})
    client.publish(topic, {"id": "d4", "type": "stop", "reply_to": "wos/cellb/info"})
    client.publish(topic, {"id": "d5", "type": "stop", "reply_to": "wos/cella/fr3/state"})
    wait_until(lambda: cella.bridge.dropped >= dropped + 6, "six drops")
    assert not client.seen(lambda m: m.topic == rt and m.json().get("id") in ("d1", "d2", "d3", "d4", "d5"))

    # the bridge still serves and the arm kept its motion: it finishes where it was sent
    assert client.request("cella", "fr3", "get-state")["result"]["motion"] == {"id": mid, "status": "active"}
    cella.advance(1.0)
    assert cella.motion("fr3", mid)["status"] == "succeeded"
    assert np.allclose(cella.state("fr3")["q_ref"], np.add(q, 0.04), atol=1e-9)
    # the other daemon saw nothing of it
    assert client.request("cellb", "lite6", "get-state")["ok"]
    assert cellb.bridge.dropped == 0


def test_a_retained_request_never_runs_when_a_daemon_subscribes(broker, client, tmp_path):
    from mqtt_util import running_daemon

    move = {"id": "old", "type": "stop", "reply_to": client.reply_to}
    info = client.c.publish("wos/cellr2/fr3/request", orjson.dumps(move), qos=1, retain=True)
    info.wait_for_publish(30)
    try:
        with running_daemon(tmp_path, "cellr2", ["fr3"], broker) as d:
            # a later request on the same topic is answered, so the retained one would have come first
            assert client.request("cellr2", "fr3", "get-state")["result"]["motion"] is None
            assert not client.seen(lambda m: m.topic == client.reply_to and m.json().get("id") == "old")
            assert d.state("fr3")["motion"] is None
    finally:
        client.c.publish("wos/cellr2/fr3/request", b"", qos=1, retain=True).wait_for_publish(30)


def test_a_request_published_retained_to_a_live_daemon_is_refused_and_cleared(broker, cella, client):
    """The broker keeps the retain flag for the bridge (retain as published): the request is
    answered with an error naming the flag, the robot does not move, and the broker's copy is gone
    (a later subscriber gets nothing)."""
    before = cella.state("fr3")
    env = {"id": "kept", "type": "rt-move-joint", "reply_to": client.reply_to,
           "payload": joint_move(before["q_ref"], 0.05)}  # fmt: skip
    client.c.publish("wos/cella/fr3/request", orjson.dumps(env), qos=1, retain=True).wait_for_publish(30)
    (ans,) = client.reply("kept")
    assert ans["ok"] is False and ans["error"]["code"] == "invalid_request"
    assert ans["error"]["details"]["field"] == "retain" and "retain" in ans["error"]["message"]
    after = cella.state("fr3")
    assert after["motion"] == before["motion"] and np.allclose(after["q_ref"], before["q_ref"])
    late = Client(broker, name="late")
    try:
        late.subscribe("wos/cella/fr3/request")
        assert client.request("cella", "fr3", "get-state")["ok"]  # (a round trip after the subscribe)
        assert not late.seen(lambda m: m.retain and m.payload)
    finally:
        late.close()
