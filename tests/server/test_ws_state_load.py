"""What ``state`` subscriptions cost the event loop (which shares the GIL with the dispatchers):
a frame is built only when its client can take it, all subscriptions at one rate share one timer,
and the daemon's budget of state frames per second refuses a subscribe beyond it, clearly and
without changing anything. (Speed figures: ``benchmarks/bench_state_load.py``, not a test.)"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time

import pytest
from server_util import FakeCell, ScriptedSocket
from websockets.sync.client import connect

from wosplan.server.daemon import Daemon
from wosplan.server.ws import Connection


def _subscribe(rate: float, batch: bool = False, **extra) -> dict:
    payload = {"topic": "state", "rate_hz": rate, **({"batch": True} if batch else {})}
    return {"id": "sub", "type": "subscribe", "payload": payload, **extra}


async def _until(pred, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.005)


def _run(go) -> None:
    async def main() -> None:
        daemon = Daemon(FakeCell(), token=None, max_body_bytes=10_000, max_rate_hz=500)  # type: ignore[arg-type]
        tasks: list[asyncio.Task] = []

        def open_(socket: ScriptedSocket) -> Connection:
            conn = Connection(socket, daemon)  # type: ignore[arg-type]
            tasks.append(asyncio.create_task(conn.run()))
            return conn

        try:
            await go(daemon, open_)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            daemon.close()

    asyncio.run(main())


@pytest.mark.parametrize("batch", [False, True])
def test_a_client_that_does_not_read_gets_no_frame_built_while_one_is_unsent(batch):
    """The writer is stuck sending the first state frame (or batch): every later period finds
    the robot's frame still due and only counts it coalesced; no state is snapshotted for it."""

    async def go(daemon, open_):
        open_(ScriptedSocket([_subscribe(500, batch)], reads=1))  # the reply, then nothing
        await _until(lambda: daemon.counters.ws_state_coalesced >= 300)
        built = {rid: r.n for rid, r in daemon.cell.robots.items()}
        # one frame each is being sent (the batch's, or robot a's: the writer took it first)
        assert built == ({"a": 1, "b": 1, "c": 1} if batch else {"a": 1, "b": 0, "c": 0}), built

    _run(go)


def test_a_reading_client_gets_the_newest_state_at_its_rate():
    async def go(daemon, open_):
        sock = ScriptedSocket([_subscribe(200, robot_id="b")], reads=10**9)
        open_(sock)
        await _until(lambda: len(sock.sent) >= 41)
        reply, *frames = (json.loads(text) for text in sock.sent[:41])
        result = {"topic": "state", "robot_ids": ["b"], "rate_hz": 200}
        assert reply == {"id": "sub", "ok": True, "result": result}
        assert {f["robot_id"] for f in frames} == {"b"}
        times = [f["data"]["time"] for f in frames]
        assert times == sorted(times) and len(set(times)) == len(times)  # each a new snapshot

    _run(go)


def test_subscriptions_at_one_rate_share_one_timer_and_no_task_each():
    async def go(daemon, open_):
        idle = [open_(ScriptedSocket([], reads=10**9)) for _ in range(2)]
        await asyncio.sleep(0.05)
        base = len(asyncio.all_tasks()) / len(idle)  # a connection's own tasks
        socks = [ScriptedSocket([_subscribe(50, batch=k % 3 == 0)], reads=1) for k in range(30)]
        for sock in socks:
            open_(sock)
        await _until(lambda: all(s.sent for s in socks))  # every subscribe answered
        assert all(json.loads(s.sent[0])["ok"] for s in socks)
        await asyncio.sleep(0.05)
        assert len(asyncio.all_tasks()) <= base * (len(idle) + len(socks))  # no pusher task
        assert len(daemon.state_timers) == 1
        assert daemon.state_timers.frames_hz() == pytest.approx(50 * (10 * 1 + 20 * 3))
        socks.append(ScriptedSocket([_subscribe(20, robot_id="a")], reads=1))
        open_(socks[-1])
        await _until(lambda: socks[-1].sent)
        assert len(daemon.state_timers) == 2

    _run(go)


def test_closing_a_connection_ends_its_subscriptions_and_their_timer():
    async def go(daemon, open_):
        sock = ScriptedSocket([_subscribe(100), _subscribe(30, batch=True, robot_id="a")], reads=10**9)
        conn = open_(sock)
        await _until(lambda: conn.batch_robots)
        assert daemon.state_timers.frames_hz() == pytest.approx(2 * 100 + 30)
        await sock.inbox.put(json.dumps({"id": 2, "type": "unsubscribe", "payload": {"topic": "state"}}))
        await _until(lambda: not conn.plain and not conn.batch_robots)
        assert daemon.state_timers.frames_hz() == 0 and len(daemon.state_timers) == 0

    _run(go)


def test_the_state_frame_budget_refuses_a_subscribe_clearly_and_changes_nothing():
    from wosplan.config import load_cell
    from wosplan.server.app import create_app
    from wosplan.server.config import ServerSettings
    from wosplan.server.run import serve_in_thread
    from wosplan.service import CellService

    def ask(ws, frame: dict) -> dict:
        ws.send(json.dumps(frame))
        while True:
            msg = json.loads(ws.recv(timeout=10))
            if "id" in msg:
                return msg

    def robots_seen(ws, seconds: float) -> dict[str, int]:
        seen: dict[str, int] = {}
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                msg = json.loads(ws.recv(timeout=left))
            except TimeoutError:
                break
            for f in msg["frames"] if msg.get("topic") == "batch" else [msg]:
                if f.get("topic") == "state":
                    seen[f["robot_id"]] = seen.get(f["robot_id"], 0) + 1
        return seen

    cell = CellService(load_cell(), clock_mode="lockstep")
    app = create_app(cell, owns_cell=True, start_paused=True, max_state_frames=1000)
    settings = ServerSettings(log_level="warning")
    with serve_in_thread(app, settings, thread_name="test-budget") as srv, contextlib.ExitStack() as stack:
        first, second = (stack.enter_context(connect(srv.ws_url)) for _ in range(2))
        assert ask(first, _subscribe(300))["ok"]  # 3 robots x 300 = 900 frames/s
        assert ask(second, _subscribe(20, robot_id="ur5"))["ok"]  # 920
        refused = ask(second, _subscribe(500, robot_id="fr3"))  # would be 1420
        assert refused["ok"] is False and refused["id"] == "sub"
        error = refused["error"]
        assert error["code"] == "invalid_request"
        assert error["details"] == {"field": "rate_hz", "cap": 1000, "in_use": 920, "requested": 500}
        assert "budget of 1000" in error["message"] and '"batch": true' in error["message"]
        # replacing its own ur5 subscription at a higher rate: refused too, the old one stays
        assert ask(second, _subscribe(200, robot_id="ur5"))["error"]["details"]["requested"] == 180
        # nothing changed: the first still gets every robot, the second ur5 only, at 20 Hz
        assert app.state.daemon.state_timers.frames_hz() == pytest.approx(920)
        assert set(robots_seen(first, 0.3)) == {"fr3", "lite6", "ur5"}
        assert set(robots_seen(second, 0.3)) == {"ur5"}
        # asking for fewer frames always passes: the first batches its robots at 400 Hz
        assert ask(first, _subscribe(400, batch=True))["ok"]  # 400 + 20
        assert ask(second, _subscribe(500, robot_id="fr3"))["ok"]  # 920
        third = stack.enter_context(connect(srv.ws_url))
        error = ask(third, _subscribe(100, batch=True))["error"]  # would be 1020
        assert error["code"] == "invalid_request" and error["details"]["requested"] == 100
        assert "fewer robots" not in error["message"]  # (a batch is one frame a period)
        assert ask(third, _subscribe(80, batch=True))["ok"]  # 1000: the budget itself
        assert app.state.daemon.state_timers.frames_hz() == pytest.approx(1000)
