"""Soak / load driver: streamed teleoperation on every robot, a state subscriber, an HTTP poller
and WebSocket abuse against a running daemon, with the figures that prove it held.

``python -m wosplan.bench.soak --seconds 600 [--json] [--report docs/reliability.md]``

Without ``--url`` it starts ``wosplan serve`` (realtime clock, the default cell) as a child
process on a free loopback port and measures that process's memory; with ``--url`` it drives an
existing daemon (``--pid`` names its process for the memory figures). The clients always run in
this process, the daemon in its own: as in production, they never share a GIL.

Load (per robot): one WebSocket client streams ``rt-move-joint`` at ``--teleop-hz`` (50 Hz), each
request a buffer of 5 waypoints one teleop period apart on a smooth joint-space path around the
robot's home (``on_infeasible: tail``); plus one WebSocket subscribed to ``state`` for every robot
at 100 Hz and one HTTP poller (``/state`` of each robot and ``/healthz``). Every request must get a
reply. The dispatched stream of every robot (``/trace``, fetched in overlapping windows) is checked
against the robot's configured limits; the dispatcher figures come from ``/metrics``.

The test ``tests/reliability/test_rel_load.py`` runs this module for 30 s (``WOSPLAN_LOAD_SECONDS``)
against a daemon it serves itself; ``--report FILE`` rewrites the figures section of
``docs/reliability.md`` (between ``<!-- figures:begin -->`` and ``<!-- figures:end -->``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from websockets.sync.client import ClientConnection, connect

from wosplan._requires import require
from wosplan.bench._common import (
    child_pids,
    dispatch_metrics,
    parse_metrics,
    rss_bytes,
    spawn_daemon,
    summarize,
)
from wosplan.config import load_cell

__all__ = [
    "BEGIN",
    "END",
    "LIMIT_TOL",
    "MISSED_TICK_BUDGET",
    "add_parser",
    "check_trace",
    "main",
    "render_report",
    "rss_bytes",
    "run_load",
    "ws_abuse",
]

BEGIN = "<!-- figures:begin -->"
END = "<!-- figures:end -->"

MISSED_TICK_BUDGET = 0.02
"""Largest share of missed dispatcher ticks accepted on this shared 2-core machine (2 %)."""

LIMIT_TOL = 1e-6
"""Relative tolerance on the velocity, acceleration and jerk limits (float round-off of the planner)."""

POS_TOL = 1e-9
"""Absolute tolerance on the position limits [rad]."""


# -- small utilities ----------------------------------------------------------------------------
def _lat(values_s: Sequence[float]) -> dict[str, float]:
    """p50 / p95 / p99 / max of latencies given in seconds, in milliseconds (``nan`` when empty)."""
    return summarize(np.asarray(values_s, dtype=float) * 1e3, (50, 95, 99), allow_empty=True)


def _bucket_quantile(m0: dict[str, Any], m1: dict[str, Any], q: float) -> float:
    """Upper bucket bound [s] below which a share ``q`` of the ticks between two snapshots fell."""
    prev = dict(zip(m0["lateness"]["buckets"], m0["lateness"]["counts"], strict=True))
    rows = sorted((le, n - prev.get(le, 0)) for le, n in zip(*m1["lateness"].values(), strict=True))
    total = rows[-1][1] if rows else 0
    if total <= 0:
        return math.nan
    return next((le for le, n in rows if n >= q * total), math.inf)


def _ws_connections(client: httpx.Client) -> int:
    """Open WebSocket connections, from ``/metrics``."""
    samples = parse_metrics(client.get("/metrics").text)
    return int(sum(v for name, _, v in samples if name == "wosplan_ws_connections"))


# -- the limit check of a dispatched stream ------------------------------------------------------
def check_trace(
    tr: dict[str, Any],
    lim: Any,
    hz: float,
    *,
    breaks: Sequence[float] = (),
) -> dict[str, Any]:
    """Figures of one ``/trace`` window against the robot's limits.

    Ratios (1.0 = at the limit): ``v`` = max |qd_ref| / v_max, ``a`` = max |qdd_ref| / a_max,
    ``j`` = max |Δqdd_ref| / Δt / j_max over consecutive ticks (the jerk as seen at the control
    rate; Δt is the period in lockstep, the actual spacing of the rows in real time; None without a
    jerk limit), ``jerk_max`` [rad/s³], ``pos_excess`` [rad] (how far q_ref left [q_min, q_max];
    <= 0 inside), ``c1`` = max |Δqd_ref| / Δt / a_max (velocity continuity: a jump of qd_ref would
    show as a huge ratio), ``gaps`` (tick rows missing: missed ticks),
    ``rows``. ``breaks``: robot-clock times of intended discontinuities (a fault, a reset): the
    tick pairs within one period of them are left out of the difference checks.
    """
    t = np.asarray(tr["t"], dtype=float)
    q = np.asarray(tr["q_ref"], dtype=float)
    qd = np.asarray(tr["qd_ref"], dtype=float)
    qdd = np.asarray(tr["qdd_ref"], dtype=float)
    out: dict[str, Any] = {
        "rows": len(t),
        "v": 0.0,
        "a": 0.0,
        "j": None,
        "jerk_max": 0.0,
        "c1": 0.0,
        "pos_excess": -math.inf,
        "gaps": 0,
    }
    if len(t) == 0:
        return out
    v_max, a_max = np.asarray(lim.v_max), np.asarray(lim.a_max)
    out["v"] = float(np.max(np.abs(qd) / v_max))
    out["a"] = float(np.max(np.abs(qdd) / a_max))
    out["pos_excess"] = float(max(np.max(q - lim.q_max), np.max(lim.q_min - q)))
    if len(t) < 2:
        return out
    dt = np.diff(t)
    steps = np.rint(dt * hz)
    out["gaps"] = int(np.sum(np.maximum(steps - 1, 0)))
    # consecutive ticks: one period apart on the grid (a realtime tick runs, and evaluates its
    # reference, at the time it woke up, so the spacing jitters around the period)
    keep = steps == 1
    period = 1.0 / hz
    for b in breaks:
        keep &= ~((t[1:] >= b - period - 1e-9) & (t[:-1] <= b + period + 1e-9))
    if keep.any():
        dtk = dt[keep][:, None]
        dqd = np.abs(np.diff(qd, axis=0))[keep] / dtk
        dqdd = np.abs(np.diff(qdd, axis=0))[keep] / dtk
        out["c1"] = float(np.max(dqd / a_max))
        out["jerk_max"] = float(np.max(dqdd))
        if lim.j_max is not None:
            out["j"] = float(np.max(dqdd / np.asarray(lim.j_max)))
    return out


def merge_checks(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """The worst of two :func:`check_trace` figures (rows and gaps of disjoint windows add up)."""
    out = dict(a)
    for k in ("v", "a", "jerk_max", "c1", "pos_excess"):
        out[k] = max(a[k], b[k])
    out["j"] = None if a["j"] is None and b["j"] is None else max(a["j"] or 0.0, b["j"] or 0.0)
    return out


def within_limits(fig: dict[str, Any], a_tol: float = LIMIT_TOL) -> bool:
    """Whether :func:`check_trace` figures stay within the limits (relative :data:`LIMIT_TOL`,
    ``a_tol`` on the acceleration, :data:`POS_TOL` on positions)."""
    ok = fig["v"] <= 1 + LIMIT_TOL and fig["a"] <= 1 + a_tol and fig["pos_excess"] <= POS_TOL
    return ok and (fig["j"] is None or fig["j"] <= 1 + LIMIT_TOL)


# -- the load clients --------------------------------------------------------------------------
@dataclass
class _Stats:
    sent: int = 0
    ok: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    lost: int = 0
    late: int = 0
    latency: list[float] = field(default_factory=list)
    failure: str | None = None

    def error(self, code: str) -> None:
        self.errors[code] = self.errors.get(code, 0) + 1


def _ws_url(url: str, token: str | None) -> str:
    base = url.replace("http://", "ws://", 1).rstrip("/") + "/v1/ws"
    return base + (f"?token={token}" if token else "")


def joint_path(home: np.ndarray, q_min: np.ndarray, q_max: np.ndarray, amplitude: float, freq: float):
    """A smooth path q(t) = home + s·A·(1 − cos 2πft)/2, starting at rest at home; each joint moves
    towards its larger margin, by at most half that margin."""
    room_up, room_down = q_max - home, home - q_min
    sign = np.where(room_up >= room_down, 1.0, -1.0)
    amp = np.minimum(amplitude, 0.5 * np.maximum(room_up, room_down)) * sign
    w = 2 * math.pi * freq

    def q(t: float) -> list[float]:
        return (home + amp * 0.5 * (1 - math.cos(w * t))).tolist()

    return q


def _teleop(
    url: str,
    token: str | None,
    robot: str,
    path: Any,
    hz: float,
    horizon: int,
    stop_at: float,
    stats: _Stats,
) -> None:
    period = 1.0 / hz
    try:
        with connect(_ws_url(url, token), open_timeout=10, max_size=None) as ws:
            t0 = time.monotonic()
            k = 0
            while True:
                deadline = t0 + k * period
                now = time.monotonic()
                if deadline >= stop_at:
                    break
                if deadline > now:
                    time.sleep(deadline - now)
                elif now - deadline > period:  # fell a period behind: count it, keep the pace
                    skip = int((now - deadline) / period)
                    stats.late += skip
                    k += skip
                    deadline = t0 + k * period
                ts = deadline - t0
                wps = [{"q": path(ts + period * (i + 1)), "duration": period} for i in range(horizon)]
                frame = {
                    "id": k,
                    "robot_id": robot,
                    "type": "rt-move-joint",
                    "payload": {"waypoints": wps, "on_infeasible": "tail"},
                }
                sent = time.perf_counter()
                ws.send(json.dumps(frame))
                stats.sent += 1
                try:
                    reply = json.loads(ws.recv(timeout=5))
                except TimeoutError:
                    stats.lost += 1
                    break
                stats.latency.append(time.perf_counter() - sent)
                if reply.get("id") != k:
                    stats.lost += 1
                    stats.failure = f"reply id {reply.get('id')!r} for request {k}"
                    break
                if reply["ok"]:
                    stats.ok += 1
                else:
                    stats.error(reply["error"]["code"])
                k += 1
    except Exception as exc:
        stats.failure = f"{type(exc).__name__}: {exc}"


def _subscriber(url: str, token: str | None, rate: float, stop_at: float, out: dict[str, Any]) -> None:
    times: dict[str, list[float]] = {}
    try:
        with connect(_ws_url(url, token), open_timeout=10, max_size=None) as ws:
            ws.send(
                json.dumps({"id": "sub", "type": "subscribe", "payload": {"topic": "state", "rate_hz": rate}})
            )
            while time.monotonic() < stop_at:
                try:
                    msg = json.loads(ws.recv(timeout=1))
                except TimeoutError:
                    continue
                if msg.get("topic") == "state":
                    times.setdefault(msg["robot_id"], []).append(time.monotonic())
                elif msg.get("id") == "sub":
                    out["subscribed"] = bool(msg.get("ok"))
    except Exception as exc:
        out["failure"] = f"{type(exc).__name__}: {exc}"
    out["frames"] = {r: len(v) for r, v in times.items()}
    gaps = [float(g) for v in times.values() for g in np.diff(v)]
    out["interval"] = _lat(gaps)
    span = {r: (v[-1] - v[0]) for r, v in times.items() if len(v) > 1}
    out["rate_hz"] = {r: (len(times[r]) - 1) / s for r, s in span.items() if s > 0}


def _poller(
    url: str, token: str | None, robots: list[str], hz: float, stop_at: float, out: dict[str, Any]
) -> None:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    lat: list[float] = []
    health: list[float] = []
    bad: dict[str, int] = {}
    n = 0
    with httpx.Client(base_url=url, headers=headers, timeout=10) as client:
        k = 0
        t0 = time.monotonic()
        while time.monotonic() < stop_at:
            path = (
                "/healthz"
                if k % (len(robots) + 1) == 0
                else f"/v1/robots/{robots[k % (len(robots) + 1) - 1]}/state"
            )
            s = time.perf_counter()
            try:
                r = client.get(path)
                code = str(r.status_code)
            except httpx.HTTPError as exc:
                code = type(exc).__name__
            (health if path == "/healthz" else lat).append(time.perf_counter() - s)
            n += 1
            if code != "200":
                bad[code] = bad.get(code, 0) + 1
            k += 1
            delay = t0 + k / hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    out.update({"requests": n, "non_200": bad, "state": _lat(lat), "healthz": _lat(health)})


class _TraceWatch:
    """Fetches ``/trace`` of every robot in overlapping windows and keeps the worst figures."""

    def __init__(self, client: httpx.Client, cell: Any, robots: list[str]) -> None:
        self.client = client
        self.cfg = {r: cell.robot(r) for r in robots}
        self.last_t: dict[str, float] = {r: -math.inf for r in robots}
        self.figures: dict[str, dict[str, Any]] = {}

    def fetch(self, window: float, since: float) -> None:
        for rid, cfg in self.cfg.items():
            data = self.client.get(f"/v1/robots/{rid}/trace", params={"last": window}).json()
            t = np.asarray(data["t"], dtype=float)
            # overlap one row with the previous window so that its first difference is checked too
            sel = t >= max(since, self.last_t[rid]) - 0.5 / cfg.control_hz
            if not sel.any():
                continue
            win = {k: np.asarray(v, dtype=float)[sel] for k, v in data.items()}
            fig = check_trace(win, cfg.limits, cfg.control_hz)
            if self.last_t[rid] > -math.inf:
                fig["rows"] -= 1
            self.last_t[rid] = float(win["t"][-1])
            old = self.figures.get(rid)
            if old is None:
                self.figures[rid] = fig
            else:
                merged = merge_checks(old, fig)
                merged["rows"] = old["rows"] + fig["rows"]
                merged["gaps"] = old["gaps"] + fig["gaps"]
                self.figures[rid] = merged


def run_load(
    url: str,
    seconds: float,
    *,
    token: str | None = None,
    pid: int | None = None,
    teleop_hz: float = 50.0,
    horizon: int = 5,
    state_hz: float = 100.0,
    poll_hz: float = 40.0,
    amplitude: float = 0.2,
    freq: float = 0.5,
    cell_path: str | None = None,
) -> dict[str, Any]:
    """Run the load for ``seconds`` against the daemon at ``url``; returns the figures (JSON-able)."""
    cell = load_cell(cell_path)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    client = httpx.Client(base_url=url, headers=headers, timeout=30)
    try:
        robots = [r["id"] for r in client.get("/v1/robots").json()["robots"]]
        paths = {}
        for rid in robots:
            st = client.get(f"/v1/robots/{rid}/state").json()
            lim = cell.robot(rid).limits
            paths[rid] = joint_path(np.asarray(st["q_ref"]), lim.q_min, lim.q_max, amplitude, freq)
        m0 = dispatch_metrics(client.get("/metrics").text)
        rss0 = rss_bytes(pid) if pid is not None else 0
        watch = _TraceWatch(client, cell, robots)
        t_robot0 = client.get("/v1/robots/" + robots[0] + "/state").json()["time"]
        start = time.monotonic()
        stop_at = start + seconds
        teleop = {r: _Stats() for r in robots}
        sub: dict[str, Any] = {}
        poll: dict[str, Any] = {}
        threads = [
            threading.Thread(
                target=_teleop,
                args=(url, token, r, paths[r], teleop_hz, horizon, stop_at, teleop[r]),
                name=f"soak-teleop-{r}",
                daemon=True,
            )
            for r in robots
        ]
        threads.append(
            threading.Thread(
                target=_subscriber, args=(url, token, state_hz, stop_at, sub), name="soak-state", daemon=True
            )
        )
        threads.append(
            threading.Thread(
                target=_poller,
                args=(url, token, robots, poll_hz, stop_at, poll),
                name="soak-poll",
                daemon=True,
            )
        )
        for th in threads:
            th.start()
        window = 20.0
        next_fetch = start + window / 2
        while any(th.is_alive() for th in threads):
            if time.monotonic() >= next_fetch and time.monotonic() < stop_at - 1:
                watch.fetch(window, t_robot0)
                next_fetch += window / 2
            for th in threads:
                th.join(0.2)
            if time.monotonic() > stop_at + 30:
                break
        time.sleep(1.0)  # let the last plans run out to rest
        watch.fetch(min(60.0, seconds + 2.0) if not watch.figures else window, t_robot0)
        elapsed = time.monotonic() - start
        m1 = dispatch_metrics(client.get("/metrics").text)
        rss1 = rss_bytes(pid) if pid is not None else 0
        rss_children = sum(rss_bytes(c) for c in child_pids(int(pid))) if pid is not None else 0
        rest = {r: max(abs(v) for v in client.get(f"/v1/robots/{r}/state").json()["qd_ref"]) for r in robots}
    finally:
        client.close()
    dispatch = {}
    for rid in robots:
        a, b = m0[rid], m1[rid]
        ticks = b["ticks"] - a["ticks"]
        missed = b["missed_ticks"] - a["missed_ticks"]
        dispatch[rid] = {
            "ticks": int(ticks),
            "missed": int(missed),
            "missed_share": missed / max(ticks + missed, 1.0),
            "lateness_p50_ms": _bucket_quantile(a, b, 0.5) * 1e3,
            "lateness_p99_ms": _bucket_quantile(a, b, 0.99) * 1e3,
            "faulted": bool(b["faulted"]),
        }
    teleop_out = {
        r: {
            "sent": s.sent,
            "ok": s.ok,
            "errors": s.errors,
            "lost": s.lost,
            "late_sends": s.late,
            "rate_hz": s.sent / seconds,
            "latency": _lat(s.latency),
            "failure": s.failure,
        }
        for r, s in teleop.items()
    }
    all_lat = [x for s in teleop.values() for x in s.latency]
    return {
        "seconds": seconds,
        "elapsed": elapsed,
        "robots": robots,
        "teleop": teleop_out,
        "teleop_latency": _lat(all_lat),
        "subscriber": sub,
        "poller": poll,
        "dispatch": dispatch,
        "limits": watch.figures,
        "within_limits": {r: within_limits(f) for r, f in watch.figures.items()},
        "at_rest_qd_ref": rest,
        "rss_before_mb": rss0 / 2**20,
        "rss_after_mb": rss1 / 2**20,
        "physics_rss_mb": rss_children / 2**20,  # the daemon's child processes (physics), after
    }


# -- WebSocket abuse ------------------------------------------------------------------------------
def _raw_close(ws: ClientConnection) -> None:
    """Drop the TCP connection without a close handshake."""
    with contextlib.suppress(OSError):
        ws.socket.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        ws.socket.close()
    with contextlib.suppress(Exception):
        ws.close()


def _health_ms(client: httpx.Client) -> float:
    s = time.perf_counter()
    r = client.get("/healthz")
    assert r.status_code == 200
    return (time.perf_counter() - s) * 1e3


def _frame_header(length: int) -> bytes:
    """The header of a masked client text frame announcing ``length`` payload bytes (RFC 6455 5.2)."""
    return bytes((0x81, 0x80 | 127)) + length.to_bytes(8, "big") + os.urandom(4)


def ws_abuse(
    url: str, *, token: str | None = None, burst: int = 1000, connections: int = 200, big: int = 2**20
) -> dict[str, Any]:
    """Abuse the WebSocket; returns what each attack got back (JSON-able), with ``/healthz`` times
    measured by a concurrent poller at 20 Hz.

    Attacks: a binary frame, a text frame with invalid UTF-8, a ``big``-byte text and binary frame,
    ``burst`` frames sent without reading (mixed valid and malformed), an abrupt disconnect with
    moves in flight, and ``connections`` connections opened and dropped (half of them abruptly).
    """
    ws_url = _ws_url(url, token)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    out: dict[str, Any] = {}
    health: list[float] = []
    done = threading.Event()
    client = httpx.Client(base_url=url, headers=headers, timeout=10)

    def poll() -> None:
        with httpx.Client(base_url=url, timeout=10) as c:
            while not done.wait(0.05):
                health.append(_health_ms(c))

    poller = threading.Thread(target=poll, name="abuse-health", daemon=True)
    poller.start()
    try:
        robot = client.get("/v1/robots").json()["robots"][0]["id"]
        state_frame = json.dumps({"id": "s", "robot_id": robot, "type": "get-state"})
        # binary and big frames: an error reply each, the connection stays open
        with connect(ws_url, max_size=None, open_timeout=10) as ws:
            replies = []
            for data, text in ((b"\x00\x01binary", False), (b"x" * big, True), (b"\x00" * big, False)):
                ws.send(data.decode() if text else data)
                replies.append(json.loads(ws.recv(timeout=10)))
            ws.send(state_frame)
            alive = json.loads(ws.recv(timeout=10))
            out["binary"] = replies[0]["error"]["code"] if not replies[0]["ok"] else "ok"
            out["big_text"] = replies[1]["error"]["code"] if not replies[1]["ok"] else "ok"
            out["big_binary"] = replies[2]["error"]["code"] if not replies[2]["ok"] else "ok"
            out["open_after_bad_frames"] = bool(alive.get("ok"))
        # invalid UTF-8 in a text frame: the protocol layer closes with 1007
        with connect(ws_url, open_timeout=10) as ws:
            ws.send(b'{"id": \xff\xfe}', text=True)
            try:
                ws.recv(timeout=10)
                out["invalid_utf8_close"] = None
            except Exception:
                out["invalid_utf8_close"] = ws.close_code
        # a frame over the protocol cap: closed with 1009 when its header arrives. Only the header
        # is sent: a client still sending the payload when the server closes gets its connection
        # reset (1006) before it can read the close frame (a TCP race, not the server's answer).
        with connect(ws_url, open_timeout=10, max_size=None) as ws:
            try:
                ws.socket.sendall(_frame_header(4 * 1_000_000 + 65536 + 1024))
                ws.recv(timeout=10)
                out["oversize_close"] = None
            except Exception:
                out["oversize_close"] = ws.close_code
        # a burst: frames sent without reading, then every reply read
        with connect(ws_url, open_timeout=10, max_size=None, max_queue=None) as ws:
            s = time.perf_counter()
            kinds = [state_frame, "{not json", '{"id": %d, "type": "nope"}', "[1, 2]"]
            for i in range(burst):
                f = kinds[i % len(kinds)]
                ws.send(f.replace('"s"', str(i)) if i % 4 == 0 else (f % i if "%d" in f else f))
            got = 0
            oks = 0
            ids = set()
            while got < burst:
                msg = json.loads(ws.recv(timeout=20))
                got += 1
                oks += bool(msg.get("ok"))
                ids.add(msg.get("id"))
            out["burst"] = {
                "frames": burst,
                "replies": got,
                "ok": oks,
                "seconds": time.perf_counter() - s,
                "valid_ids_answered": len([i for i in ids if isinstance(i, int)]),
            }
        # abrupt disconnect with moves in flight
        st = client.get(f"/v1/robots/{robot}/state").json()
        with connect(ws_url, open_timeout=10) as ws:
            for i in range(20):
                ws.send(
                    json.dumps(
                        {
                            "id": i,
                            "robot_id": robot,
                            "type": "rt-move-joint",
                            "payload": {
                                "waypoints": [{"q": st["q_ref"], "duration": 0.05}],
                                "on_infeasible": "tail",
                            },
                        }
                    )
                )
            _raw_close(ws)
        # many connections opened and dropped
        s = time.perf_counter()
        for i in range(connections):
            with connect(ws_url, open_timeout=10) as ws:
                if i % 3 == 0:
                    ws.send(state_frame)
                if i % 2:
                    _raw_close(ws)
        out["churn"] = {"connections": connections, "seconds": time.perf_counter() - s}
        time.sleep(0.5)
        deadline = time.monotonic() + 10
        open_now = _ws_connections(client)
        while open_now > 0 and time.monotonic() < deadline:
            time.sleep(0.1)
            open_now = _ws_connections(client)
        out["ws_connections_after"] = int(open_now)
    finally:
        done.set()
        poller.join(5)
        out["healthz_during"] = _lat([h / 1e3 for h in health])
        out["healthz_after_ms"] = min(_health_ms(client) for _ in range(3))
        client.close()
    return out


# -- the figures section of docs/reliability.md -------------------------------------------------
def _f(x: Any, nd: int = 1) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return "–" if math.isnan(x) else f"{x:.{nd}f}"
    return str(x)


def render_report(fig: dict[str, Any]) -> str:
    """The markdown between the figures markers of docs/reliability.md."""
    load = fig["load"]
    lines = [
        BEGIN,
        f"Produced by `{fig['command']}` on {fig['host']} ({fig['cpus']} CPUs, load average "
        f"{fig['loadavg']}), {fig['date']}. Daemon: `wosplan serve` (realtime clock, default cell) in "
        "its own process; clients in the soak process.",
        "",
        f"**Load, {_f(load['seconds'], 0)} s**: 3 robots × `rt-move-joint` at {load['teleop_hz']:g} Hz "
        f"(5 waypoints × {1e3 / load['teleop_hz']:g} ms, `tail`), 1 state subscriber at 100 Hz (all robots), "
        "1 HTTP poller at 40 Hz.",
        "",
        "| robot | teleop sent | ok | errors | lost | teleop p50 / p99 / max [ms] | ticks | missed | "
        "lateness p50 / p99 [ms] (bucket bounds) | max v / a / j ratio | q beyond limits [rad] | "
        "trace gaps |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in load["robots"]:
        t, d, li = load["teleop"][r], load["dispatch"][r], load["limits"].get(r, {})
        lat = t["latency"]
        lines.append(
            f"| {r} | {t['sent']} | {t['ok']} | {sum(t['errors'].values())} | {t['lost']} | "
            f"{_f(lat['p50_ms'])} / {_f(lat['p99_ms'])} / {_f(lat['max_ms'])} | {d['ticks']} | {d['missed']} "
            f"({100 * d['missed_share']:.2f} %) | "
            f"{_f(d['lateness_p50_ms'], 2)} / {_f(d['lateness_p99_ms'], 2)} | "
            f"{_f(li.get('v'), 3)} / {_f(li.get('a'), 3)} / {_f(li.get('j'), 3)} | "
            f"{_f(max(li.get('pos_excess', 0.0), 0.0), 3)} | {li.get('gaps', '–')} |"
        )
    sub, poll = load["subscriber"], load["poller"]
    rates = ", ".join(f"{r} {v:.1f} Hz" for r, v in sub.get("rate_hz", {}).items())
    lines += [
        "",
        f"State subscriber: {rates}; interval p99 {_f(sub.get('interval', {}).get('p99_ms'))} ms. "
        f"HTTP poller: {poll.get('requests')} requests, non-200: {poll.get('non_200') or 'none'}; "
        f"`/state` p50 / p99 {_f(poll['state']['p50_ms'])} / {_f(poll['state']['p99_ms'])} ms, "
        f"`/healthz` p99 {_f(poll['healthz']['p99_ms'])} ms. Daemon RSS {_f(load['rss_before_mb'])} → "
        f"{_f(load['rss_after_mb'])} MB (its physics process: "
        f"{_f(load.get('physics_rss_mb', 0.0))} MB more).",
    ]
    ab = fig.get("abuse")
    if ab:
        b = ab["burst"]
        lines += [
            "",
            f"**WebSocket abuse**: binary frame → `{ab['binary']}`; 1 MiB text frame → `{ab['big_text']}`; "
            f"1 MiB binary → `{ab['big_binary']}`; "
            f"connection open afterwards: {ab['open_after_bad_frames']}; "
            f"invalid UTF-8 → close {ab['invalid_utf8_close']}; 4 MB frame → close {ab['oversize_close']}; "
            f"burst of {b['frames']} frames → {b['replies']} replies in {b['seconds']:.2f} s; "
            f"{ab['churn']['connections']} connections opened and dropped in {ab['churn']['seconds']:.1f} s, "
            f"{ab['ws_connections_after']} left open; `/healthz` during p50 / p99 / max "
            f"{_f(ab['healthz_during']['p50_ms'])} / {_f(ab['healthz_during']['p99_ms'])} / "
            f"{_f(ab['healthz_during']['max_ms'])} ms; daemon RSS {_f(ab['rss_before_mb'])} → "
            f"{_f(ab['rss_after_mb'])} MB.",
        ]
    lines.append(END)
    return "\n".join(lines)


def write_report(path: str | Path, fig: dict[str, Any]) -> None:
    """Rewrite the figures section of ``path`` (the markers must be there)."""
    p = Path(path)
    text = p.read_text()
    i, j = text.find(BEGIN), text.find(END)
    if i < 0 or j < i:
        raise SystemExit(f"{p}: no {BEGIN} ... {END} section to rewrite")
    p.write_text(text[:i] + render_report(fig) + text[j + len(END) :])


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=600.0, help="load duration [s] (default 600)")
    p.add_argument("--url", help="drive this daemon instead of starting one (http://127.0.0.1:PORT)")
    p.add_argument("--pid", type=int, help="with --url: the daemon's pid, for its memory figures")
    p.add_argument("--token", help="the daemon's bearer token")
    p.add_argument("--no-abuse", action="store_true", help="skip the WebSocket abuse phase")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument(
        "--report", metavar="FILE", help="rewrite the figures section of FILE (docs/reliability.md)"
    )


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``soak`` on a bench sub-parser set (``wosplan bench soak``), like ``qp``."""
    p = sub.add_parser(
        "soak",
        help="soak / load the daemon and prove it held",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_arguments(p)
    p.set_defaults(func=lambda args: run(args, "wosplan bench soak"))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m wosplan.bench.soak", description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    args = p.parse_args(argv)
    return run(args, "python -m wosplan.bench.soak", argv)


def run(args: argparse.Namespace, prog: str, argv: Sequence[str] | None = None) -> int:
    """Run the soak with parsed ``args``; returns the exit code (1 when something did not hold)."""
    with contextlib.ExitStack() as stack:
        if args.url:
            url, pid = args.url.rstrip("/"), args.pid
        else:
            require("pybullet", prog)  # for the daemon it starts
            d = stack.enter_context(spawn_daemon(args.token))
            url, pid = d.url, d.pid
        fig: dict[str, Any] = {
            "command": f"{prog} " + " ".join(argv if argv is not None else sys.argv[1:]),
            "host": platform.node() or "?",
            "cpus": os.cpu_count(),
            "loadavg": " ".join(f"{x:.2f}" for x in os.getloadavg()),
            "date": time.strftime("%Y-%m-%d %H:%M"),
        }
        fig["load"] = run_load(url, args.seconds, token=args.token, pid=pid)
        fig["load"]["teleop_hz"] = 50.0
        if not args.no_abuse:
            rss0 = rss_bytes(pid) if pid else 0
            ab = ws_abuse(url, token=args.token)
            ab["rss_before_mb"], ab["rss_after_mb"] = rss0 / 2**20, (rss_bytes(pid) if pid else 0) / 2**20
            fig["abuse"] = ab
    if args.report:
        write_report(args.report, fig)
    if args.json:
        print(json.dumps(fig, indent=1, default=str))
    else:
        print(render_report(fig))
    load = fig["load"]
    ok = (
        all(load["within_limits"].values())
        and all(t["lost"] == 0 and t["failure"] is None for t in load["teleop"].values())
        and all(d["missed_share"] <= MISSED_TICK_BUDGET for d in load["dispatch"].values())
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
