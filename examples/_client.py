"""Client side shared by the examples: the wire contract over HTTP (httpx) and WebSocket
(websockets), clock pacing, the common command line, client-side FK and the final report.

Everything here talks to the daemon the way a user's own program would: JSON over HTTP and the
``/v1/ws`` WebSocket, nothing else. Two conveniences reach past the wire, both marked where used:

* :class:`ClientFK` computes forward kinematics on the client with ``wosplan.kinematics`` from the
  shipped robot configs (a user would use their own FK library, or the measured ``pose`` of
  ``GET /v1/robots/{id}/state``);
* :func:`session` may start an in-process daemon (``--embedded``) whose simulated world the
  examples use to place scene objects.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import httpx
import numpy as np
from websockets.sync.client import ClientConnection
from websockets.sync.client import connect as ws_connect

__all__ = [
    "ApiError",
    "Check",
    "ClientFK",
    "Session",
    "WosplanClient",
    "WsClient",
    "add_common_args",
    "finish",
    "matrix_to_pose",
    "pose_to_matrix",
    "session",
]

T = TypeVar("T")
Pose = list[float]


class ApiError(RuntimeError):
    """An error answer of the daemon: ``code``, ``message``, ``details`` (contract error body)."""

    def __init__(self, status: int, error: dict[str, Any]) -> None:
        self.status = status
        self.code = str(error.get("code", "?"))
        self.details = error.get("details") or {}
        super().__init__(f"{status} {self.code}: {error.get('message', '')}")


# -- HTTP ------------------------------------------------------------------------------------------
class WosplanClient:
    """The HTTP half of the contract, plus pacing of the daemon's clock.

    On a lockstep daemon (``GET /v1/sim`` says so) :meth:`wait` advances the simulated clock with
    ``POST /v1/sim/advance``; on a real-time daemon (or one without the extension) it sleeps.

    Args:
        url: ``http://host:port`` of the daemon. token: bearer token, if the daemon has one.
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)
        sim = self._sim_or_none()
        self.lockstep = bool(sim and sim.get("clock") == "lockstep")

    def close(self) -> None:
        self.http.close()

    # -- plumbing --
    def _answer(self, r: httpx.Response) -> Any:
        if r.status_code != 200:
            try:
                err = r.json()["error"]
            except (ValueError, KeyError, TypeError):
                err = {"code": "http", "message": r.text[:200]}
            raise ApiError(r.status_code, err)
        return r.json()

    def get(self, path: str) -> Any:
        return self._answer(self.http.get(path))

    def post(self, path: str, body: Any = None) -> Any:
        return self._answer(self.http.post(path, json=body) if body is not None else self.http.post(path))

    def _sim_or_none(self) -> dict[str, Any] | None:
        r = self.http.get("/v1/sim")
        return r.json() if r.status_code == 200 else None

    # -- contract routes --
    def robots(self) -> list[dict[str, Any]]:
        return self.get("/v1/robots")["robots"]

    def state(self, robot: str) -> dict[str, Any]:
        return self.get(f"/v1/robots/{robot}/state")

    def move_cartesian(
        self, robot: str, waypoints: Sequence[tuple[Pose, float]], on_infeasible: str = "reject"
    ) -> dict[str, Any]:
        """``rt-move-cartesian`` through ``(pose, duration)`` waypoints; the move answer."""
        body = {
            "waypoints": [{"pose": list(p), "duration": d} for p, d in waypoints],
            "on_infeasible": on_infeasible,
        }
        return self.post(f"/v1/robots/{robot}/rt-move-cartesian", body)

    def motion(self, robot: str, motion_id: str) -> dict[str, Any]:
        return self.get(f"/v1/robots/{robot}/motions/{motion_id}")

    def trace(self, robot: str, last: float = 60.0) -> dict[str, np.ndarray]:
        """``/trace`` as arrays: ``t`` (ticks,), ``q_ref``/``qd_ref``/``qdd_ref``/``q`` (ticks, dof)."""
        data = self.get(f"/v1/robots/{robot}/trace?last={last}")
        return {k: np.asarray(v, dtype=float) for k, v in data.items()}

    def gripper(self, robot: str, action: str, **kw: float) -> dict[str, Any]:
        """Open or close the gripper; on a lockstep daemon the clock is advanced until it answers."""
        return self.paced(lambda: self.post(f"/v1/robots/{robot}/gripper", {"action": action, **kw}))

    # -- the clock --
    def now(self) -> float:
        """Robot-clock time [s] (``/v1/sim`` on a wosplan daemon, else the newest state's time)."""
        sim = self._sim_or_none()
        if sim is not None:
            return float(sim["time"])
        return float(self.state(self.robots()[0]["id"])["time"])

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` of robot-clock time pass (lockstep: advance; real time: sleep)."""
        if seconds <= 0:
            return
        if self.lockstep:
            self.post("/v1/sim/advance", {"seconds": round(seconds, 6)})
        else:
            time.sleep(seconds)

    def wait_until(self, t: float) -> None:
        """Wait until the robot clock reads ``t`` [s] (at most one physics step early in lockstep)."""
        self.wait(t - self.now())

    def finish_motion(self, robot: str, answer: dict[str, Any], settle: float = 0.1) -> str:
        """Wait until the answered move has reached its last waypoint (+ ``settle`` s); its status."""
        self.wait_until(answer["start_time"] + answer["duration"] + settle)
        return str(self.motion(robot, answer["motion_id"])["status"])

    def paced(self, fn: Callable[[], T], chunk: float = 0.01, limit: float = 30.0) -> T:
        """Run a blocking request ``fn``; on a lockstep daemon advance the clock in ``chunk`` s steps
        from this thread until it answers (a paused clock would never let it finish)."""
        if not self.lockstep:
            return fn()
        out: dict[str, Any] = {}

        def run() -> None:
            try:
                out["value"] = fn()
            except BaseException as exc:
                out["error"] = exc

        th = threading.Thread(target=run, name="example-paced", daemon=True)
        th.start()
        simulated = 0.0
        while th.is_alive():
            if simulated > limit:
                raise TimeoutError(f"no answer within {limit} simulated seconds")
            self.wait(chunk)
            simulated += chunk
            th.join(0.002)
        if "error" in out:
            raise out["error"]
        return out["value"]


# -- WebSocket -------------------------------------------------------------------------------------
class WsClient:
    """The ``/v1/ws`` envelope: numbered requests, replies matched by id, pushed frames kept aside.
    A context manager (closes the connection on exit).

    Args:
        ws_url: ``ws://host:port/v1/ws``. token: bearer token, sent as the handshake header.
    """

    def __init__(self, ws_url: str, token: str | None = None) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else None
        # entered at once: websockets >= 17.1 wants its connection used as a context manager
        self.ws: ClientConnection = ws_connect(ws_url, additional_headers=headers, max_size=None).__enter__()
        self._next = 0
        self._replies: dict[Any, dict[str, Any]] = {}
        self.pushed: list[dict[str, Any]] = []

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> WsClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, robot: str, type_: str, payload: dict[str, Any] | None = None) -> int:
        """Send one request without waiting; its id."""
        rid = self._next
        self._next += 1
        frame: dict[str, Any] = {"id": rid, "robot_id": robot, "type": type_}
        if payload is not None:
            frame["payload"] = payload
        self.ws.send(json.dumps(frame))
        return rid

    def reply(self, rid: int, timeout: float = 30.0) -> dict[str, Any]:
        """The reply to request ``rid`` (its ``result``); raises :class:`ApiError` on ``ok: false``."""
        deadline = time.monotonic() + timeout
        while rid not in self._replies:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no reply to request {rid} within {timeout} s")
            msg = json.loads(self.ws.recv(timeout=left))
            if "topic" in msg and "id" not in msg:
                self.pushed.append(msg)
            else:
                self._replies[msg.get("id")] = msg
        msg = self._replies.pop(rid)
        if not msg.get("ok"):
            raise ApiError(0, msg.get("error") or {})
        return msg["result"]

    def request(self, robot: str, type_: str, payload: dict[str, Any] | None = None) -> dict[str, Any]:
        """Send a request and wait for its reply."""
        return self.reply(self.send(robot, type_, payload))


# -- kinematics on the client ------------------------------------------------------------------------
class ClientFK:
    """Forward kinematics of a robot of the default cell, on the client side.

    This reaches past the wire contract on purpose and only for plotting and measuring: it builds
    ``wosplan.kinematics.RobotModel`` from the shipped config of ``robot``. A user's program would
    use its own FK, or the measured ``pose`` that ``/state`` answers.
    """

    def __init__(self, robot: str) -> None:
        from wosplan.config import load_cell
        from wosplan.kinematics import RobotModel

        self.config = load_cell().robot(robot)
        self.model = RobotModel(self.config)

    def positions(self, Q: np.ndarray) -> np.ndarray:
        """EE positions (n, 3) [m] in the robot's base frame for joint rows ``Q`` (n, dof)."""
        return np.array([self.model.fk_position(np.asarray(q, dtype=float)) for q in Q]).reshape(-1, 3)

    def poses(self, Q: np.ndarray) -> np.ndarray:
        """EE poses (n, 4, 4) for joint rows ``Q``."""
        return np.array([np.asarray(self.model.fk(np.asarray(q, dtype=float))) for q in Q])


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
    """``[x, y, z, roll, pitch, yaw]`` (R = Rz·Ry·Rx) as a 4×4 homogeneous transform."""
    x, y, z, r, p, w = (float(v) for v in pose)
    cr, sr, cp, sp, cw, sw = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(w), math.sin(w)
    T = np.eye(4)
    T[:3, :3] = [
        [cw * cp, cw * sp * sr - sw * cr, cw * sp * cr + sw * sr],
        [sw * cp, sw * sp * sr + cw * cr, sw * sp * cr - cw * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = (x, y, z)
    return T


def matrix_to_pose(T: np.ndarray) -> Pose:
    """A 4×4 transform as ``[x, y, z, roll, pitch, yaw]`` (the inverse of :func:`pose_to_matrix`)."""
    R = T[:3, :3]
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return [float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), roll, pitch, yaw]


# -- command line, session and report ----------------------------------------------------------------
def add_common_args(parser: argparse.ArgumentParser, name: str) -> None:
    """The options every example has: where the daemon is, its clock, output folder, CI mode."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--url",
        help="talk to an already running daemon at this URL (e.g. http://127.0.0.1:8080); "
        "only the wire contract (HTTP + WebSocket) is used",
    )
    where.add_argument(
        "--embedded",
        action="store_true",
        help="start an in-process daemon on a free loopback port (the default)",
    )
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="clock of the embedded daemon: lockstep (deterministic, paced with /v1/sim/advance, "
        "as fast as the CPU allows) or realtime (default: lockstep)",
    )
    parser.add_argument("--token", default=None, help="bearer token of the daemon given by --url")
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("out/examples") / name,
        help=f"folder for the PNGs (default out/examples/{name})",
    )
    parser.add_argument("--quick", action="store_true", help="reduced run for CI")
    parser.add_argument(
        "--json", action="store_true", help="print the measured numbers as one JSON object on the last line"
    )


@dataclass
class Session:
    """What an example runs against: the HTTP client, the WebSocket URL, and the embedded daemon
    (None with ``--url``)."""

    client: WosplanClient
    ws_url: str
    token: str | None
    daemon: Any = None

    def ws(self) -> WsClient:
        return WsClient(self.ws_url, self.token)


@contextlib.contextmanager
def session(args: argparse.Namespace, *, needs_world: bool = False) -> Iterator[Session]:
    """Connect to ``--url``, or start the embedded daemon (``needs_world``: with its pybullet world
    in this process, see ``embedded_daemon``); close everything on exit."""
    with contextlib.ExitStack() as stack:
        if args.url:
            url, token, daemon = args.url, args.token, None
            ws_url = url.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
            ws_url = ws_url.rstrip("/") + "/v1/ws"
        else:
            from _daemon import embedded_daemon

            daemon = stack.enter_context(embedded_daemon(args.clock, needs_world=needs_world))
            url, ws_url, token = daemon.url, daemon.ws_url, None
        client = WosplanClient(url, token)
        stack.callback(client.close)
        yield Session(client, ws_url, token, daemon)


@dataclass
class Check:
    """A sanity bound of an example: ``name``, whether it held, and what was compared."""

    name: str
    ok: bool
    detail: str = field(default="")


def finish(results: dict[str, Any], checks: Sequence[Check], as_json: bool) -> int:
    """Print the checks and the measured numbers (last lines; with ``as_json`` one JSON object as
    the very last line); the exit code: 0 when every check held, 1 otherwise."""
    ok = all(c.ok for c in checks)
    for c in checks:
        print(f"check {'ok  ' if c.ok else 'FAIL'} {c.name}: {c.detail}")
    results = {**results, "ok": ok, "failed_checks": [c.name for c in checks if not c.ok]}
    if as_json:
        print(json.dumps(results, sort_keys=True))
    else:
        print("results:")
        for k, v in results.items():
            print(f"  {k} = {v}")
    return 0 if ok else 1
