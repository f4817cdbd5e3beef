"""The batched state subscription: one frame per period with every robot's state and the motion
events since the last one, none lost, in the order a plain motion subscriber gets them."""

from __future__ import annotations

import asyncio
import json
import time

from websockets.sync.client import connect

from wosplan.server.ws import Outbox

ROBOTS = ["fr3", "lite6", "ur5"]


def _send(ws, rid, typ, payload, robot_id=None) -> dict:
    frame = {"id": rid, "type": typ, "payload": payload}
    ws.send(json.dumps(frame if robot_id is None else {**frame, "robot_id": robot_id}))
    while True:
        msg = json.loads(ws.recv(timeout=10))
        if msg.get("id") == rid:
            return msg


def _frames(ws, seconds: float) -> list[dict]:
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            out.append(json.loads(ws.recv(timeout=left)))
        except TimeoutError:
            break
    return out


def test_outbox_holds_motion_for_the_next_batch_in_order():
    async def go():
        box = Outbox(motion_cap=4)
        box.set_batching(True)
        for i in range(3):
            box.put_motion(b'{"m":%d}' % i)
        assert box.take() is None  # held: no frame per event
        box.put_batch([b'{"s":"a"}', b'{"s":"b"}'])
        box.put_reply(b'{"r":1}')
        assert await box.get() == b'{"r":1}'  # replies still first
        frame = json.loads(await box.get())
        assert frame == {"topic": "batch", "frames": [{"m": 0}, {"m": 1}, {"m": 2}, {"s": "a"}, {"s": "b"}]}
        assert box.take() is None and len(box) == 0
        for i in range(6):  # bounded as before: the oldest go, counted
            box.put_motion(b'{"m":%d}' % i)
        box.put_batch([b'{"s":"old"}'])
        box.put_batch([b'{"s":"new"}'])  # an unsent batch's states are replaced, its events kept
        assert box.dropped == 2 and box.coalesced == 1
        assert json.loads(box.take())["frames"] == [{"m": 2}, {"m": 3}, {"m": 4}, {"m": 5}, {"s": "new"}]
        box.put_motion(b'{"m":9}')
        box.set_batching(False)  # held events go out on their own again
        assert box.take() == b'{"m":9}'

    asyncio.run(go())


def test_lazy_motion_listeners_wake_nobody_until_the_bound():
    from wosplan.server.daemon import MOTION_LAZY_MAX, Daemon

    class _Loop:
        def __init__(self) -> None:
            self.calls: list[tuple] = []

        def call_soon_threadsafe(self, *args) -> None:
            self.calls.append(args)

    daemon = Daemon(None, token=None, max_body_bytes=1000, max_rate_hz=500)  # type: ignore[arg-type]
    daemon.loop = loop = _Loop()  # type: ignore[assignment]
    got: list[bytes] = []

    def lazy(rid: str, frame: bytes) -> None:
        got.append(frame)

    daemon.motion_listeners.add(lazy)
    daemon.motion_lazy.add(lazy)
    for i in range(MOTION_LAZY_MAX - 1):
        daemon.on_motion_threadsafe("a", {"id": f"a-{i}", "status": "active"})
    daemon._run_operation(lambda: None)
    assert loop.calls == []  # only lazy listeners: they collect the events at their own pace
    daemon.publish_motion()
    assert [json.loads(f)["data"]["id"] for f in got] == [f"a-{i}" for i in range(MOTION_LAZY_MAX - 1)]
    for i in range(MOTION_LAZY_MAX):
        daemon.on_motion_threadsafe("a", {"id": f"b-{i}", "status": "active"})
    assert len(loop.calls) == 1  # the bound: woken once anyway
    daemon.publish_motion()
    daemon.motion_listeners.add(got.append)  # an eager listener: every event wakes the loop again
    daemon.on_motion_threadsafe("a", {"id": "c", "status": "active"})
    assert len(loop.calls) == 2


def test_batches_carry_every_robot_s_state_and_every_motion_event_in_order(server):
    with connect(server.ws_url) as batched, connect(server.ws_url) as plain:
        _send(plain, "m", "subscribe", {"topic": "motion"})
        _send(batched, "m", "subscribe", {"topic": "motion"})
        reply = _send(batched, "s", "subscribe", {"topic": "state", "rate_hz": 20, "batch": True})
        assert reply["result"] == {"topic": "state", "robot_ids": ROBOTS, "rate_hz": 20, "batch": True}
        for k in range(4):  # preempting moves on two robots, a stop, then they finish
            for robot in ("fr3", "lite6"):
                q = server.state(robot)["q_ref"]
                body = {"waypoints": [{"q": [v + 0.01 * (k + 1) for v in q], "duration": 0.3}]}
                assert server.post(f"/v1/robots/{robot}/rt-move-joint", body).status_code == 200
        assert server.post("/v1/robots/lite6/stop").status_code == 200
        server.advance(1.0)
        want = [m for m in _frames(plain, 1.0) if m.get("topic") == "motion"]
        assert {m["data"]["status"] for m in want} >= {"active", "preempted", "cancelled", "succeeded"}
        got: list[dict] = []
        batches = _frames(batched, 1.5)
        for b in batches:
            assert b["topic"] == "batch", b  # nothing on its own: one frame per period
            topics = [f["topic"] for f in b["frames"]]
            n = topics.count("motion")
            assert topics == ["motion"] * n + ["state"] * 3  # the events since the last, then states
            assert [f["robot_id"] for f in b["frames"][n:]] == ROBOTS
            assert all(len(f["data"]["q"]) >= 6 for f in b["frames"][n:])
            got += b["frames"][:n]
        assert got == want  # none lost, none repeated, the plain subscriber's order


def test_batch_is_refused_for_motion_and_changes_nothing(server):
    with connect(server.ws_url) as ws:
        bad = _send(ws, 1, "subscribe", {"topic": "motion", "batch": True})
        assert not bad["ok"] and bad["error"]["code"] == "invalid_request"
        assert bad["error"]["details"]["field"] == "batch"
        bad = _send(ws, 2, "subscribe", {"topic": "state", "rate_hz": 5, "batch": "yes"})
        assert not bad["ok"] and bad["error"]["code"] == "invalid_request"
        q = server.state("ur5")["q_ref"]
        body = {"waypoints": [{"q": [v + 0.01 for v in q], "duration": 0.2}]}
        assert server.post("/v1/robots/ur5/rt-move-joint", body).status_code == 200
        server.advance(0.4)
        assert _frames(ws, 0.5) == []  # subscribed to nothing


def test_a_plain_subscription_takes_its_robot_out_of_the_batch(server):
    with connect(server.ws_url) as ws:
        _send(ws, "m", "subscribe", {"topic": "motion"})
        _send(ws, 1, "subscribe", {"topic": "state", "rate_hz": 20, "batch": True})
        _send(ws, 2, "subscribe", {"topic": "state", "rate_hz": 20}, robot_id="lite6")
        seen = _frames(ws, 0.5)
        batches = [m for m in seen if m.get("topic") == "batch"]
        assert 5 <= len(batches) <= 20, len(batches)  # 20 Hz for 0.5 s of wall time
        assert batches and all([f["robot_id"] for f in b["frames"]] == ["fr3", "ur5"] for b in batches[1:])
        assert any(m.get("topic") == "state" and m["robot_id"] == "lite6" for m in seen)
        _send(ws, 3, "unsubscribe", {"topic": "state"})
        _frames(ws, 0.2)
        q = server.state("ur5")["q_ref"]
        body = {"waypoints": [{"q": [v - 0.01 for v in q], "duration": 0.2}]}
        mid = server.post("/v1/robots/ur5/rt-move-joint", body).json()["motion_id"]
        server.advance(0.4)
        after = _frames(ws, 0.5)
        # no batch any more: the motion events come one frame each again
        assert [m["topic"] for m in after] == ["motion"] * len(after) and after
        assert (mid, "succeeded") in [(m["data"]["id"], m["data"]["status"]) for m in after]
