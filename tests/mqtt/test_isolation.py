"""The bridge's request path without a broker: caps per robot lane and per reply topic (one busy
robot or requester locks out no other), redelivery keyed on (reply topic, robot, id) with the
request's content, and no coroutine left unawaited when lanes are cancelled at stop.

The bridge's paho client never connects; ``publish`` is replaced by a list, so each test sees
exactly the frames the bridge would hand to the broker."""

from __future__ import annotations

import asyncio
import gc
import math
import warnings

import numpy as np
import orjson
import pytest

from wosplan.config import load_cell
from wosplan.server import mqtt
from wosplan.server.daemon import Daemon
from wosplan.server.mqtt import MAX_PER_LANE, REDELIVERY_S, BrokerOptions, MqttBridge
from wosplan.service.cell import CellService


@pytest.fixture(scope="module")
def cell():
    c = CellService(load_cell(), clock_mode="lockstep")
    c.start(paused=True)  # a gripper command then waits for the fingers: it stays outstanding
    yield c
    c.stop()


class _Published:
    rc = 0

    def is_published(self) -> bool:
        return True


def _bridge(cell: CellService) -> tuple[MqttBridge, list[tuple[str, dict]]]:
    daemon = Daemon(cell, token=None, max_body_bytes=1_000_000, max_rate_hz=100)
    daemon.loop = asyncio.get_running_loop()
    bridge = MqttBridge(BrokerOptions(host="127.0.0.1", port=1, name="d"))
    out: list[tuple[str, dict]] = []

    def publish(topic, frame, qos=0, properties=None, **kw):
        out.append((topic, orjson.loads(frame)))
        return _Published()

    bridge.client.publish = publish  # type: ignore[method-assign]
    bridge.loop = daemon.loop
    bridge.daemon = daemon
    return bridge, out


def _send(bridge: MqttBridge, robot: str, reply: str, msg: dict) -> None:
    bridge._handle(f"wos/d/{robot}/request", orjson.dumps(msg), reply, None)


async def _until(cond, what: str) -> None:
    for _ in range(2000):
        if cond():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


def _answers(out, topic):
    return [f for t, f in out if t == topic]


async def _shutdown(bridge: MqttBridge) -> None:
    await bridge.stop()
    assert bridge.daemon is not None
    bridge.daemon.close()


def _gripper_robot(cell) -> str:
    return next(r for r in cell.robots if cell.robot(r).gripper is not None)


def test_a_full_gripper_lane_locks_out_no_other_robot(cell):
    async def main():
        bridge, out = _bridge(cell)
        busy = _gripper_robot(cell)
        other = next(r for r in cell.robots if r != busy)
        for i in range(MAX_PER_LANE + 8):  # each waits for the fingers, clock paused
            grip = {"id": i, "type": "gripper", "payload": {"action": "open"}}
            _send(bridge, busy, f"client/a{i % 4}", grip)
        refused = [f for _, f in out if f["ok"] is False]
        assert len(refused) == 8
        assert all(f["error"]["details"]["cap"] == MAX_PER_LANE for f in refused), refused
        assert all("lane" in f["error"]["message"] for f in refused)
        _send(bridge, other, "client/b", {"id": "x", "type": "get-state"})
        _send(bridge, busy, "client/b", {"id": "y", "type": "get-state"})  # the arm lane is free too
        await _until(lambda: len(_answers(out, "client/b")) == 2, "the other requester's answers")
        assert [f["ok"] for f in _answers(out, "client/b")] == [True, True]
        await _shutdown(bridge)

    asyncio.run(main())


def test_one_reply_topic_is_capped_and_the_others_are_served(cell, monkeypatch):
    monkeypatch.setattr(mqtt, "MAX_PER_REQUESTER", 3)

    async def main():
        bridge, out = _bridge(cell)
        busy = _gripper_robot(cell)
        other = next(r for r in cell.robots if r != busy)
        for i in range(3):
            _send(bridge, busy, "client/a", {"id": i, "type": "gripper", "payload": {"action": "open"}})
        _send(bridge, other, "client/a", {"id": 3, "type": "get-state"})
        (refusal,) = _answers(out, "client/a")
        assert refusal["id"] == 3 and refusal["ok"] is False
        assert refusal["error"]["code"] == "invalid_request" and refusal["error"]["details"]["cap"] == 3
        assert "client/a" in refusal["error"]["message"]
        _send(bridge, other, "client/b", {"id": 3, "type": "get-state"})
        await _until(lambda: _answers(out, "client/b"), "client/b's answer")
        assert _answers(out, "client/b")[0]["ok"] is True
        await _shutdown(bridge)

    asyncio.run(main())


def test_a_stop_is_taken_on_a_full_lane_and_overtakes_its_moves(cell, monkeypatch):
    monkeypatch.setattr(mqtt, "MAX_PER_LANE", 2)

    async def main():
        bridge, out = _bridge(cell)
        q = cell.robot("fr3").state()["q_ref"]
        long = [{"q": [q[0] + math.sin(k / 15.0), *q[1:]], "duration": 0.01} for k in range(1, 3001)]
        moves = [long, [{"q": [q[0] + 0.01, *q[1:]], "duration": 0.5}]]
        for i, wps in enumerate(moves):  # the lane is full: the first plans for seconds
            payload = {"waypoints": wps, "on_infeasible": "stretch"}
            _send(bridge, "fr3", "client/a", {"id": i, "type": "rt-move-joint", "payload": payload})
        await asyncio.sleep(0.3)
        _send(bridge, "fr3", "client/a", {"id": "stop", "type": "stop"})
        _send(bridge, "fr3", "client/a", {"id": "again", "type": "stop"})  # one place only
        await _until(lambda: len(_answers(out, "client/a")) == 4, "four answers")
        got = {f["id"]: f for f in _answers(out, "client/a")}
        assert got["stop"]["ok"] is True, got["stop"]
        assert got["again"]["error"]["details"]["cap"] == 3, got["again"]
        assert [got[i]["error"]["code"] for i in (0, 1)] == ["cancelled", "cancelled"]
        assert np.allclose(cell.robot("fr3").state()["q_ref"], q, atol=1e-12)
        await _shutdown(bridge)

    asyncio.run(main())


def _move(q0: list[float], delta: float, rid=1) -> dict:
    return {
        "id": rid,
        "type": "rt-move-joint",
        "payload": {"waypoints": [{"q": [q0[0] + delta, *q0[1:]], "duration": 2.0}]},
    }


def test_an_id_reused_with_another_request_is_refused_not_answered_with_the_old_reply(cell):
    async def main():
        bridge, out = _bridge(cell)
        q0 = cell.robot("ur5").state()["q"]
        _send(bridge, "ur5", "client/a", _move(q0, 0.05))
        await _until(lambda: len(out) == 1, "the first reply")
        first = out[0][1]
        assert first["ok"] is True, first
        # a redelivered copy (same content) gets the original's reply and runs nothing
        _send(bridge, "ur5", "client/a", _move(q0, 0.05))
        assert out[1][1] == first and bridge.duplicates == 1
        # the same id with another target: refused, naming id, and nothing ran
        _send(bridge, "ur5", "client/a", _move(q0, -0.3))
        reused = out[2][1]
        assert reused["ok"] is False and reused["error"]["code"] == "invalid_request"
        assert reused["error"]["details"]["field"] == "id"
        assert reused["error"]["message"].startswith("id reused with a different request")
        assert bridge.duplicates == 1
        # the same id for another robot on the same reply topic is another request: it runs
        other = next(r for r in cell.robots if r != "ur5")
        _send(bridge, other, "client/a", {"id": 1, "type": "get-state"})
        await _until(lambda: len(out) == 4, "the other robot's answer")
        assert out[3][1]["ok"] is True and "q" in out[3][1]["result"], out[3][1]
        # once the redelivery window has passed, the id may name a new request
        for entry in bridge._recent._by["client/a"].values():
            entry.born -= REDELIVERY_S + 1
        _send(bridge, "ur5", "client/a", _move(q0, -0.3))
        await _until(lambda: len(out) == 5, "the new request's reply")
        fresh = out[4][1]
        assert fresh["ok"] is True and fresh["result"]["motion_id"] != first["result"]["motion_id"]
        assert bridge.duplicates == 1
        await _shutdown(bridge)

    asyncio.run(main())


def test_lanes_cancelled_at_stop_leave_no_unawaited_coroutine():
    # a cell of its own: its gripper is idle, so the 2nd and 3rd commands really wait in the lane
    cell = CellService(load_cell(), clock_mode="lockstep")
    cell.start(paused=True)

    async def main():
        bridge, _ = _bridge(cell)
        busy = _gripper_robot(cell)
        for i in range(3):  # the 2nd and 3rd wait behind the 1st on the gripper lane
            _send(bridge, busy, "client/a", {"id": i, "type": "gripper", "payload": {"action": "open"}})
        await asyncio.sleep(0.05)
        await _shutdown(bridge)

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            asyncio.run(main())
            gc.collect()
    finally:
        cell.stop()
    never = [str(w.message) for w in caught if "never awaited" in str(w.message)]
    assert never == []
