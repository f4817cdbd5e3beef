"""The WebSocket ``/v1/ws``: the contract's request envelope, replies, and pushed topics.

Per connection:

* a **receive loop** that parses each text frame, validates the envelope and the payload, and
  starts the request at once (moves, stop and gripper go to their robot's thread in arrival order),
  without waiting for planning; at most :data:`MAX_IN_FLIGHT` requests are outstanding, after which
  the loop stops reading (TCP back-pressure) instead of queueing without bound. A request's slot
  is freed only when the writer has sent its reply (immediate error replies to malformed or
  binary frames take one too), so a client that never reads stops being read: the replies queued
  for it stay under :data:`MAX_IN_FLIGHT` and its own sends block;
* **lanes**: the replies of one robot's requests are sent in the order the requests arrived
  (gripper commands have their own lane, so a slow gripper never delays arm replies); requests
  without a robot (subscribe / unsubscribe for all robots) and malformed frames answer at once;
* an :class:`Outbox` drained by one **writer task**: replies are never dropped, ``motion`` events
  are kept up to :data:`MOTION_QUEUE` (oldest dropped and counted), ``state`` frames coalesce to the
  newest per robot, so a slow client costs a bounded amount of memory and never slows the
  dispatcher or other clients;
* ``state`` subscriptions on the daemon's :class:`~wosplan.server.daemon.StateTimers`: one timer
  per rate for all of them, whose period only marks each subscribed robot's frame **due** in its
  connection's outbox; the writer builds the frame when it takes it, so it is the newest state,
  and a client that does not read costs one dictionary look-up per period (counted as coalesced),
  no frame. A *batched* subscription (``"batch": true``) is one entry for all its robots, and each
  of its periods sends one ``batch`` frame: the motion events queued since the last one, then
  every robot's state (a page then gets a few frames a second instead of one per robot per period
  and one per event);
* a **budget**: all subscriptions of the daemon together may ask for ``max_state_frames`` state
  frames a second (a plain subscription ``rate_hz`` per robot, a batch ``rate_hz``); a subscribe
  beyond it is refused ``invalid_request`` and changes nothing, so clients, whether they read or
  not, cannot take the event loop (and with it the GIL) from the dispatchers.

Auth: with a token, a handshake without ``Authorization: Bearer T`` or ``?token=T`` is refused
before the upgrade with HTTP 401 and the contract's error body. Nothing about the robots is
revealed before that check. At most ``max_ws_connections`` are open at once: a handshake beyond
them is refused with HTTP 503 ``too_many_connections``. (On a server without the ASGI
``websocket.http.response`` extension, both refusals become a bare HTTP 403, as the ASGI spec
makes of a close before the accept.)
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import time
from collections import deque
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import FastAPI
from starlette.websockets import WebSocket, WebSocketDisconnect

from wosplan.errors import PayloadTooLargeError, TooManyConnectionsError, ValidationError, WosplanError
from wosplan.server.auth import unauthorized, websocket_authorized
from wosplan.server.daemon import Daemon
from wosplan.server.envelope import BODIES as _BODIES
from wosplan.server.envelope import after_lane, load_object
from wosplan.server.envelope import dumps as _dumps
from wosplan.server.envelope import err_frame as _err
from wosplan.server.envelope import ok_frame as _ok
from wosplan.server.errors import error_response
from wosplan.server.metrics import ServerCounters
from wosplan.server.schemas import WS_TYPES, parse

__all__ = ["MAX_IN_FLIGHT", "MOTION_QUEUE", "Connection", "Outbox", "close_all", "install"]

log = logging.getLogger("wosplan.server.ws")

#: Requests one connection may have outstanding before its receive loop pauses.
MAX_IN_FLIGHT = 64
#: Motion events queued per connection before the oldest are dropped.
MOTION_QUEUE = 1024
#: Seconds a closed connection waits for the outcomes of the requests it had started.
DRAIN_S = 5.0

_ENVELOPE_KEYS = frozenset(("id", "robot_id", "type", "payload"))


class Outbox:
    """A connection's bounded outbound queue (event-loop only).

    Replies (bounded by :data:`MAX_IN_FLIGHT`: each holds its request's slot until sent) go
    first, then motion events (a deque of at most ``motion_cap``; the oldest is dropped and
    counted), then the newest state frame per robot.

    While ``batching`` (a ``state`` subscription with ``batch``), motion events wait for the next
    batch: :meth:`put_batch` leaves the state frames of one period, and the writer then takes one
    ``{"topic": "batch", "frames": [...]}`` frame with every motion frame queued so far, in order,
    and those state frames (an unsent batch's state frames are replaced, as state frames are).
    """

    def __init__(self, motion_cap: int = MOTION_QUEUE, counters: ServerCounters | None = None) -> None:
        self.counters = counters if counters is not None else ServerCounters()
        self.replies: deque[bytes] = deque()
        self.motion: deque[bytes] = deque()
        self.motion_cap = motion_cap
        self.state: dict[str, bytes | Callable[[], bytes]] = {}  # due: the frame or its builder
        self.batch: list[bytes] | Callable[[], list[bytes]] | None = None  # the next batch's states
        self._batch_size = 0  # the state frames of the unsent batch
        self.batching = False
        self.coalesced = 0
        self.dropped = 0
        self._wake = asyncio.Event()

    def put_reply(self, frame: bytes) -> None:
        self.replies.append(frame)
        self._wake.set()

    def put_motion(self, frame: bytes) -> None:
        if len(self.motion) >= self.motion_cap:
            self.motion.popleft()
            self.dropped += 1
            self.counters.ws_motion_dropped += 1
        self.motion.append(frame)
        if not self.batching:  # else it goes with the next batch: no writer wake-up per event
            self._wake.set()

    def put_state(self, robot_id: str, frame: bytes | Callable[[], bytes]) -> None:
        """The robot's state frame is due: ``frame``, or what ``frame()`` builds when the writer
        takes it (then a frame that is never sent is never built). An unsent one is replaced and
        counted as coalesced; it keeps its place."""
        if robot_id in self.state:
            self.coalesced += 1
            self.counters.ws_state_coalesced += 1
            self.state[robot_id] = frame
            return  # (the writer is not waiting: it has this robot's frame to take)
        self.state[robot_id] = frame
        self._wake.set()

    def put_batch(self, states: list[bytes] | Callable[[], list[bytes]], size: int | None = None) -> None:
        """One period of a batched subscription: these state frames (or what ``states()`` returns
        when the writer takes the batch; ``size`` of them) and the queued motion events."""
        unsent = self.batch is not None
        if unsent:
            self.coalesced += self._batch_size
            self.counters.ws_state_coalesced += self._batch_size
        self.batch = states
        self._batch_size = len(states) if size is None else size  # type: ignore[arg-type]
        if not unsent:
            self._wake.set()

    def set_batching(self, on: bool) -> None:
        self.batching = on
        if not on:
            self.batch = None
            self._wake.set()  # motion events held for a batch go out on their own again

    def __len__(self) -> int:
        return len(self.replies) + len(self.motion) + len(self.state) + (self.batch is not None)

    def take(self) -> bytes | None:
        """The next frame to send, or None when empty."""
        item = self.take_item()
        return None if item is None else item[0]

    def take_item(self) -> tuple[bytes, bool] | None:
        """The next frame to send and whether it is a reply, or None when nothing is due."""
        if self.replies:
            return self.replies.popleft(), True
        if self.batch is not None:
            batch, self.batch = self.batch, None
            states = batch() if callable(batch) else batch  # (a builder may queue motion events first)
            frames = [*self.motion, *states]
            self.motion.clear()
            return b'{"topic":"batch","frames":[' + b",".join(frames) + b"]}", False
        if self.motion and not self.batching:
            return self.motion.popleft(), False
        if self.state:
            frame = self.state.pop(next(iter(self.state)))
            return (frame() if callable(frame) else frame), False
        return None

    async def get(self) -> bytes:
        """Wait for and return the next frame."""
        return (await self.get_item())[0]

    async def get_item(self) -> tuple[bytes, bool]:
        """Wait for and return the next frame and whether it is a reply."""
        while True:
            item = self.take_item()
            if item is not None:
                return item
            self._wake.clear()
            await self._wake.wait()


def _oversize(text: str, cap: int) -> bool:
    """Whether a text frame is over ``cap`` bytes (its UTF-8 encoded only when it may be)."""
    return len(text) > cap // 4 and len(text.encode()) > cap


class Connection:
    """One WebSocket client: receive loop, lanes, outbox, writer and state subscriptions."""

    def __init__(self, ws: WebSocket, daemon: Daemon) -> None:
        self.ws = ws
        self.daemon = daemon
        self.cell = daemon.cell
        self.outbox = Outbox(counters=daemon.counters)
        self.in_flight = asyncio.Semaphore(MAX_IN_FLIGHT)
        self.unslotted = 0  # a stop taken beyond the full window (at most one; _receive_loop)
        self.lanes: dict[str, asyncio.Task[None]] = {}
        self.tasks: set[asyncio.Task[Any]] = set()
        self.plain: dict[str, float] = {}  # the robots of plain state subscriptions: their rate
        self.motion_robots: set[str] = set()
        self.batch_robots: list[str] = []  # of the batched state subscription, in the cell's order
        self.batch_rate = 0.0
        self._prefixes: dict[str, bytes] = {}
        self._due: dict[str, Callable[[], None]] = {}  # per robot: marks its state frame due

    # -- lifecycle ---------------------------------------------------------------------------
    async def run(self) -> None:
        writer = asyncio.create_task(self._writer(), name="wosplan-ws-writer")
        receiver = asyncio.create_task(self._receive_loop(), name="wosplan-ws-receiver")
        # a writer that stops (client gone) frees no more slots: stop the receive loop too
        writer.add_done_callback(lambda _: receiver.cancel())
        try:
            try:
                await receiver
            except asyncio.CancelledError:
                if not writer.done():
                    raise
        finally:
            self.daemon.motion_listeners.discard(self._on_motion)
            self._stop_state(list(self.plain))
            self._batch(set(), 0.0)
            writer.cancel()
            try:
                # The requests already started run on their robot's thread whether or not anyone
                # reads the reply; wait for them so each outcome is counted and logged, and cancel
                # whatever is left after DRAIN_S (a robot thread stuck in a driver).
                if self.tasks:
                    await asyncio.wait(list(self.tasks), timeout=DRAIN_S)
            finally:
                for task in self.tasks:
                    task.cancel()
                await asyncio.gather(*self.tasks, writer, return_exceptions=True)

    async def _writer(self) -> None:
        send = self.ws.send
        try:
            while True:
                frame, is_reply = await self.outbox.get_item()
                # the server's send waits while the socket's buffer is full (the client does not
                # read); only then is the request's slot free for the receive loop to read more
                await send({"type": "websocket.send", "text": frame.decode()})
                if is_reply:
                    if self.unslotted:  # (a reply is a reply: this one stands for the stop's)
                        self.unslotted -= 1
                    else:
                        self.in_flight.release()
        except (WebSocketDisconnect, RuntimeError, OSError):
            return  # the client went away; the receive loop ends too

    # -- receiving --------------------------------------------------------------------------------
    async def _receive_loop(self) -> None:
        receive = self.ws.receive
        cap = self.daemon.max_body_bytes
        while True:
            message = await receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            t0 = time.perf_counter()
            if text is not None and self.in_flight.locked() and not self.unslotted and self._is_stop(text):
                # a stop does not wait for a slot: it is handled now, one place beyond the window
                # (the moves it overtakes then answer at once and free theirs)
                self.unslotted += 1
                try:
                    self._handle(text, t0)
                except BaseException:
                    self.unslotted -= 1
                    raise
                continue
            # every reply holds a slot until it is sent, immediate error replies included
            await self.in_flight.acquire()
            if text is None:
                data = message.get("bytes") or b""
                self._reply_now(
                    None,
                    None,
                    "invalid",
                    t0,
                    ValidationError(
                        f"binary frames are not accepted (got {len(data)} bytes); send each request as a "
                        "JSON text frame (UTF-8)",
                        field="frame",
                    ),
                )
                continue
            if _oversize(text, cap):
                self._reply_now(
                    None,
                    None,
                    "invalid",
                    t0,
                    PayloadTooLargeError(
                        f"the frame is {len(text.encode())} bytes, more than the cap of {cap} bytes; send "
                        "fewer waypoints per request",
                        cap=cap,
                        size=len(text.encode()),
                    ),
                )
                continue
            try:
                self._handle(text, t0)
            except BaseException:
                self.in_flight.release()
                raise

    def _reply_now(
        self,
        rid: Any,
        robot_id: str | None,
        kind: str,
        t0: float,
        exc: WosplanError | None = None,
        result: Any = None,
    ) -> None:
        if exc is not None:
            self.outbox.put_reply(_err(rid, exc))
            self.daemon.record(robot_id, kind, "ws", exc.code, t0)
        else:
            self.outbox.put_reply(_ok(rid, result))
            self.daemon.record(robot_id, kind, "ws", "ok", t0, result if isinstance(result, dict) else None)

    def _is_stop(self, text: str) -> bool:
        """Whether a frame is a valid stop for one robot, within the size cap (the substring test
        first, then the type, then the whole check: a window full of large moves is parsed once).
        A frame with a JSON escape may spell its type with one (``"st\\u006fp"``): it is parsed."""
        if ('"stop"' not in text and "\\u" not in text) or _oversize(text, self.daemon.max_body_bytes):
            return False
        try:
            parsed = self._parse(text, [None, None, "invalid"], only="stop")
        except WosplanError:
            return False  # (answered as usual when its turn comes)
        return parsed is not None  # (a stop names its robot, or _parse refused it)

    def _parse(self, text: str, head: list[Any], only: str | None = None) -> tuple[Any, Any] | None:
        """A frame's robot service (None: all robots) and payload; ``head`` gets its id, robot id
        and type as they are read (what an error reply names). Raises the request's error. With
        ``only``, None for a frame of another type, before its payload is read."""
        req = load_object(text, "frame", '{"id", "robot_id", "type", "payload"}')
        head[0] = req.get("id")
        extra = set(req) - _ENVELOPE_KEYS
        if extra:
            raise ValidationError(
                f"unknown envelope keys {sorted(extra)}; a request has only id, robot_id, type, payload",
                field=sorted(extra)[0],
            )
        typ = req.get("type")
        if not isinstance(typ, str) or typ not in WS_TYPES:
            got = "is missing" if "type" not in req else f"{typ!r} is not"
            raise ValidationError(
                f"type {got} one of {', '.join(WS_TYPES)}",
                field="type",
                accepted=list(WS_TYPES),
            )
        head[2] = typ
        if only is not None and typ != only:
            return None
        robot_id = head[1] = req.get("robot_id")
        if robot_id is not None and not isinstance(robot_id, str):
            raise ValidationError(
                f"robot_id must be a string, one of {', '.join(self.cell.robots)}",
                field="robot_id",
            )
        if robot_id is None and typ not in ("subscribe", "unsubscribe"):
            raise ValidationError(
                f"robot_id is required for {typ}; one of {', '.join(self.cell.robots)}",
                field="robot_id",
            )
        svc = self.cell.robot(robot_id) if robot_id is not None else None
        return svc, parse(_BODIES[typ], req.get("payload"), "payload")

    def _handle(self, text: str, t0: float) -> None:
        """Parse and start one request (its in-flight slot is freed when its reply is sent)."""
        head: list[Any] = [None, None, "invalid"]
        try:
            svc, body = self._parse(text, head)  # type: ignore[misc]  # (no ``only``: never None)
        except WosplanError as exc:
            rid, robot_id, kind = head
            self._finish_now(rid, robot_id if isinstance(robot_id, str) else None, kind, t0, exc)
            return
        rid, robot_id, kind = head
        if svc is None:  # subscribe / unsubscribe for all robots
            try:
                result = self._topic(kind, body, list(self.cell.robots))
            except WosplanError as exc:
                self._finish_now(rid, None, kind, t0, exc)
            else:
                self._finish_now(rid, None, kind, t0, None, result)
            return
        lane = f"{svc.id}/gripper" if kind == "gripper" else svc.id
        work: Any
        try:
            if kind in ("rt-move-cartesian", "rt-move-joint", "stop", "gripper"):
                work = self.daemon.submit(svc, kind, body)  # started now: planning in arrival order
            elif kind == "get-state":
                work = None
            else:
                work = self._topic(kind, body, [svc.id])
        except WosplanError as exc:
            work = exc
        self._enqueue(lane, functools.partial(self._complete, rid, svc, kind, t0, work), work)

    def _finish_now(
        self,
        rid: Any,
        robot_id: str | None,
        kind: str,
        t0: float,
        exc: WosplanError | None,
        result: Any = None,
    ) -> None:
        lane = self.lanes.get(robot_id) if robot_id is not None else None
        if lane is not None and not lane.done():
            # keep this robot's replies in arrival order behind its pending requests
            async def later() -> None:
                self._reply_now(rid, robot_id, kind, t0, exc, result)

            self._enqueue(robot_id, later)  # type: ignore[arg-type]
            return
        self._reply_now(rid, robot_id, kind, t0, exc, result)

    def _enqueue(self, lane: str, step: Callable[[], Coroutine[Any, Any, None]], work: Any = None) -> None:
        """Run ``step()`` after the lane's previous request (its reply frees the in-flight slot).

        The coroutine is made only when its turn comes: a lane cancelled while waiting (its
        connection closed) leaves no coroutine that is never awaited. ``work`` (the robot
        operation's future) is cancelled with it, so its outcome is not left unretrieved.
        """
        prev = self.lanes.get(lane)

        task = asyncio.create_task(after_lane(prev, step, work))
        self.lanes[lane] = task
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)

    async def _complete(self, rid: Any, svc: Any, kind: str, t0: float, work: Any) -> None:
        try:
            if isinstance(work, WosplanError):
                raise work
            if work is None:  # get-state, answered in order after this robot's earlier requests
                result: Any = self.daemon.state_json(svc)
            elif isinstance(work, asyncio.Future):
                result = await work
            else:
                result = work
        except WosplanError as exc:
            self._reply_now(rid, svc.id, kind, t0, exc)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.exception("unexpected error in WebSocket %s for %s", kind, svc.id)
            self._reply_now(
                rid,
                svc.id,
                kind,
                t0,
                WosplanError(f"internal error ({type(exc).__name__}); the daemon logged it"),
            )
        else:
            self._reply_now(rid, svc.id, kind, t0, None, result)

    # -- topics --------------------------------------------------------------------------------
    def _topic(self, kind: str, body: Any, robot_ids: list[str]) -> dict[str, Any]:
        if getattr(body, "batch", False) and body.topic != "state":
            raise ValidationError(
                "batch applies to the state topic (its batches carry this connection's motion "
                "events); subscribe motion without it",
                field="batch",
            )
        if kind == "subscribe":
            if body.topic == "state":
                if body.rate_hz is None:
                    raise ValidationError(
                        f"rate_hz is required for the state topic; a finite number, 0 < rate_hz <= "
                        f"{self.daemon.max_rate_hz:g} [Hz]",
                        field="rate_hz",
                    )
                rate = min(float(body.rate_hz), self.daemon.max_rate_hz)
                self._within_budget(robot_ids, rate, bool(body.batch))
                self._stop_state(robot_ids)
                if body.batch:
                    self._batch(set(self.batch_robots) | set(robot_ids), rate)
                    return {"topic": "state", "robot_ids": robot_ids, "rate_hz": rate, "batch": True}
                for rid in robot_ids:
                    self.plain[rid] = rate
                    self.daemon.state_timers.add(rate, (self, rid), self._marker(rid))
                return {"topic": "state", "robot_ids": robot_ids, "rate_hz": rate}
            self.motion_robots.update(robot_ids)
            # listed only while subscribed: with no listener the daemon does not wake the loop
            self.daemon.motion_listeners.add(self._on_motion)
            return {"topic": "motion", "robot_ids": robot_ids}
        if body.topic == "state":
            self._stop_state(robot_ids)
        else:
            self.motion_robots.difference_update(robot_ids)
            if not self.motion_robots:
                self.daemon.motion_listeners.discard(self._on_motion)
        return {"topic": body.topic, "robot_ids": robot_ids, "subscribed": False}

    def _within_budget(self, robot_ids: list[str], rate: float, batch: bool) -> None:
        """Refuse a state subscribe that would take the daemon's state frames per second beyond
        ``max_state_frames`` (one that asks for no more than this connection has always passes)."""
        names = set(robot_ids)
        now = sum(self.plain.values()) + (self.batch_rate if self.batch_robots else 0.0)
        after = sum(r for rid, r in self.plain.items() if rid not in names)
        if batch:
            after += rate
        else:
            after += rate * len(names) + (self.batch_rate if set(self.batch_robots) - names else 0.0)
        extra = after - now
        budget = self.daemon.max_state_frames
        in_use = self.daemon.state_timers.frames_hz()
        if extra <= 0 or in_use + extra <= budget * (1 + 1e-9):
            return
        how = "a lower rate_hz"
        if not batch:
            how += ', fewer robots, or "batch": true (one frame a period for all its robots)'
        raise ValidationError(
            f"this subscribe would take the daemon's state frames to {in_use + extra:.6g} a second, over "
            f"its budget of {budget:g} (--max-state-frames; every connection's state "
            f"subscriptions together use {in_use:.6g}, a plain one rate_hz per robot, a batch "
            f"rate_hz); subscribe with {how}, or unsubscribe others first",
            field="rate_hz",
            cap=budget,
            in_use=in_use,
            requested=extra,
        )

    def _stop_state(self, robot_ids: list[str]) -> None:
        """End these robots' state subscription, per-robot or batched (a new one replaces it)."""
        for rid in robot_ids:
            rate = self.plain.pop(rid, None)
            if rate is not None:
                self.daemon.state_timers.remove(rate, (self, rid))
            self.outbox.state.pop(rid, None)
        if self.batch_robots:
            left = set(self.batch_robots) - set(robot_ids)
            self._batch(left, self.batch_rate if left else 0.0)

    def _batch(self, robots: set[str], rate_hz: float) -> None:
        """(Re)start the batched subscription for ``robots`` at ``rate_hz``; none: stop it."""
        timers = self.daemon.state_timers
        if self.batch_robots:
            timers.remove(self.batch_rate, (self, None))
        self.batch_robots = [rid for rid in self.cell.robots if rid in robots]
        self.batch_rate = rate_hz
        on = bool(self.batch_robots)
        self.outbox.set_batching(on)
        if on:
            # the daemon then wakes the loop for no motion event of ours: each batch collects them
            self.daemon.motion_lazy.add(self._on_motion)
            timers.add(rate_hz, (self, None), self._put_batch)
        else:
            self.daemon.motion_lazy.discard(self._on_motion)

    def _on_motion(self, robot_id: str, frame: bytes) -> None:
        if robot_id in self.motion_robots:
            self.outbox.put_motion(frame)

    def _state_frame(self, robot_id: str) -> bytes:
        prefix = self._prefixes.get(robot_id)
        if prefix is None:
            prefix = b'{"topic":"state","robot_id":' + _dumps(robot_id) + b',"data":'
            self._prefixes[robot_id] = prefix
        return prefix + self.daemon.state_json(self.cell.robot(robot_id)) + b"}"

    def _marker(self, robot_id: str) -> Callable[[], None]:
        """What marks the robot's state frame due in the outbox (built when the writer takes it)."""
        fn = self._due.get(robot_id)
        if fn is None:
            build = functools.partial(self._state_frame, robot_id)
            fn = self._due[robot_id] = functools.partial(self.outbox.put_state, robot_id, build)
        return fn

    def _put_batch(self) -> None:
        self.outbox.put_batch(self._batch_states, len(self.batch_robots))

    def _batch_states(self) -> list[bytes]:
        self.daemon.publish_motion()  # the events queued since the last batch, ours among them
        return [self._state_frame(rid) for rid in self.batch_robots]


def install(app: FastAPI, daemon: Daemon) -> None:
    """Mount ``/v1/ws`` on ``app``."""
    connections = daemon.ws_connections

    async def refuse(ws: WebSocket, exc: WosplanError, headers: dict[str, str] | None = None) -> None:
        daemon.record(None, "ws-connect", "ws", exc.code, time.perf_counter())
        if "websocket.http.response" in ws.scope.get("extensions", {}):
            await ws.send_denial_response(error_response(exc, headers=headers))
        else:
            await ws.close(code=1008, reason=exc.code)  # (the server answers HTTP 403)

    @app.websocket("/v1/ws")
    async def websocket(ws: WebSocket) -> None:
        if (forbidden := daemon.origin_guard.check(ws.scope)) is not None:
            await refuse(ws, forbidden)
            return
        if not websocket_authorized(ws.scope, daemon.token):
            await refuse(ws, unauthorized(), {"www-authenticate": 'Bearer realm="wosplan"'})
            return
        cap = daemon.max_ws_connections
        if daemon.counters.ws_connections >= cap:
            full = TooManyConnectionsError(
                f"the daemon has {cap} WebSocket connections open, its cap (--max-ws-connections); "
                "close one or try again later",
                cap=cap,
            )
            await refuse(ws, full, {"retry-after": "1"})
            return
        daemon.counters.ws_connections += 1  # (taken before the first await: the check holds)
        try:
            await ws.accept()
            daemon.counters.ws_connections_total += 1
            connections.add(ws)
            await Connection(ws, daemon).run()
        except WebSocketDisconnect:
            pass
        finally:
            connections.discard(ws)
            daemon.counters.ws_connections -= 1


async def close_all(daemon: Daemon) -> None:
    """Close every open WebSocket (code 1001, going away) at shutdown."""
    for ws in list(daemon.ws_connections):
        with contextlib.suppress(Exception):
            await ws.close(code=1001, reason="daemon shutting down")
