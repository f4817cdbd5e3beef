"""The broker dies mid-motion: the arm finishes its motion, the bridge reconnects with backoff,
re-subscribes and re-publishes its retained info, and the next request works."""

from __future__ import annotations

import numpy as np
from mqtt_util import Client, joint_move, running_broker, running_daemon, wait_until


def test_broker_killed_and_restarted_mid_motion(tmp_path):
    with (
        running_broker(tmp_path / "broker") as broker,
        running_daemon(tmp_path / "cell", "cellr", ["fr3"], broker) as d,
    ):
        client = Client(broker)
        try:
            client.subscribe("wos/cellr/info")
            client.subscribe("wos/cellr/fr3/motion")
            client.wait_for(lambda m: m.topic == "wos/cellr/info", "the info")
            q = d.state("fr3")["q_ref"]
            rep = client.request("cellr", "fr3", "rt-move-joint", joint_move(q, 0.1, 2.0))
            mid = rep["result"]["motion_id"]
            d.advance(0.5)

            broker.kill()
            wait_until(lambda: not d.bridge.connected.is_set(), "the bridge to see the broker gone")
            assert d.state("fr3")["motion"] == {"id": mid, "status": "active"}
            d.advance(2.0)  # the arm runs on without the broker
            assert d.motion("fr3", mid)["status"] == "succeeded"
            assert np.allclose(d.state("fr3")["q_ref"], np.add(q, 0.1), atol=1e-9)

            connects = d.bridge.connects
            infos = len(client.seen(lambda m: m.topic == "wos/cellr/info"))
            broker.start()  # same port, an empty broker: no retained messages, no subscriptions
            wait_until(lambda: d.bridge.connects > connects, "the bridge to reconnect")
            wait_until(lambda: client.connects >= 2, "the test client to reconnect")
            info = client.wait_for(lambda m: m.topic == "wos/cellr/info", "the info again", n=infos + 1)[-1]
            assert [r["id"] for r in info.json()["robots"]] == ["fr3"]

            nxt = client.request("cellr", "fr3", "rt-move-joint", joint_move(q, 0.0, 0.5))
            assert nxt["ok"], nxt
            d.advance(0.6)
            assert d.motion("fr3", nxt["result"]["motion_id"])["status"] == "succeeded"
            assert np.allclose(d.state("fr3")["q_ref"], q, atol=1e-9)
        finally:
            client.close()
