"""``wosplan bench e2e``: the daemon end to end, over real loopback sockets (issues 7 and 10).

By default (``--daemon subprocess``) the daemon runs as a child process, ``python -m
wosplan.cli.main serve`` on a free 127.0.0.1 port (the default cell: fr3, lite6, ur5, realtime,
100 Hz dispatchers), so the clients do not share its GIL or inflate its latency; it is stopped
with SIGINT at the end. Everything is read over the wire: dispatcher ticks, missed ticks and tick
lateness from ``/metrics``, traces from ``/v1/robots/{id}/trace``, homes from the cell files
(:func:`wosplan.config.load_cell`). ``--daemon inprocess`` runs the realtime
:class:`~wosplan.service.cell.CellService`, the app and uvicorn in this process instead (where
spawning is not possible): the client threads then share the daemon's GIL and CPU, so the figures
are an upper bound of what a client in another process would see. Scenarios, each
``--seconds`` long (bounded in count and time):

1. ``offline``: a 0.3 m, 7-waypoint line and an 18-waypoint circle (radius 8 cm) on fr3 over HTTP
   (``rt-move-cartesian``, ``stretch``), alternating every 0.4 s;
2. ``interruptible``: single-waypoint 1.5 s Cartesian moves on fr3 every 1 s over HTTP (each
   preempts the last one mid-motion);
3. ``teleop_ws`` / ``teleop_http``: fr3 at 25 Hz, each request the last 5 samples (0.04 s apart)
   of a moving Cartesian target (circle of 5 cm in y-z, 8 s a lap), ``tail``; over the WebSocket,
   then over HTTP keep-alive (one ``httpx.Client``) - the baseline of the same run;
4. ``three_robots``: the teleop stream on fr3, lite6 and ur5 at once, one WebSocket client thread
   per robot, 25 Hz each;
5. ``streaming`` (issue 10): the joint-space operator path of ``tests/server/test_streaming.py`` on
   fr3 at 25 and 50 Hz (5 waypoints spaced 1/rate) with ``tail`` and ``reject``, and the
   timestamped form (``{"q", "time": measured-at + 0.2 s}``) with ``tail``: refusals, what the
   planner applied, follower lag (the delay d that best maps the dispatched q_ref onto the operator
   path op(t - d), from ``/trace``) and reply latency;
6. ``teleop_stream`` (issue 19, subprocess daemons only): :mod:`wosplan.bench.teleop`, FR3
   Cartesian streams at 25 and 50 Hz in both forms, with grid and with paper stream timing (a
   daemon each), every figure beside a bare WebSocket echo of the same frame at the same rate.

Per scenario: request-to-reply latency (client-side ``perf_counter``, send to reply) [ms]; the
daemon's ``plan_ms`` / ``ik_ms`` from the replies; dispatcher tick lateness p50 / p99 / max and
missed ticks of every robot, as the delta of ``Dispatcher.metrics()`` over the scenario (p50 / p99
are bucket interpolations of the lateness histogram; max is exact when the scenario raised the
daemon's running max, else the upper bound of the highest bucket hit - always so over ``/metrics``,
which has no max); CPU time / wall time (1.0 = one core) of the daemon process (``/proc/<pid>/stat``),
of its physics process (its child in real time, ``physics_cpu_fraction``) and of the client process
separately (in-process: of the one process) with its busiest threads; the load average; and the
machine's floor over the same window (``floor``): lateness and missed ticks of a bare loop at the
dispatchers' rate in a process of its own (:mod:`wosplan.bench.floor`), so a missed tick the machine
causes is told from one wosplan causes. Before the daemon starts, the machine's cold penalty
(``machine_cold``, :mod:`wosplan.bench.cold`): FR3's request steps (validation, IK, plan) timed
back-to-back and after 40 ms of idle, printed beside the WebSocket latency target.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wosplan._requires import require
from wosplan.bench._common import (
    child_pids,
    dispatch_metrics,
    format_summary,
    lateness_delta,
    machine_info,
    paced,
    proc_cpu,
    spawn_daemon,
    stat_fields,
    strict_json,
    summarize,
    summary_header,
)
from wosplan.bench.floor import FloorProbe
from wosplan.errors import WosplanError

__all__ = ["TARGETS", "add_parser", "format_text", "public", "run", "run_cli"]

#: Issue 6's goals for the 5-waypoint fr3 teleop request [ms].
TARGETS = {"teleop_ws_p50_ms": 1.5, "teleop_ws_p99_ms": 5.0, "teleop_http_p50_ms": 3.0}
#: [Hz] rate of the machine-floor loop run beside every scenario (the default cell's dispatchers).
FLOOR_HZ = 100.0
#: Requests and idle gap [ms] of the cold-penalty probe run before the daemon starts.
COLD_SAMPLES, COLD_IDLE_MS = 60, 40.0
#: Teleop buffer: waypoints and spacing [s]; rate [Hz].
TELEOP_N, TELEOP_D, TELEOP_HZ = 5, 0.04, 25.0
#: Operator path of the streaming scenario (as tests/server/test_streaming.py) [rad], [rad/s].
AMP = np.array([0.4, 0.3, 0.4, 0.3, 0.5, 0.4, 0.5])
W_OP = 2.4
#: Timestamped form: each sample is due this long after it was measured [s].
TS_DELAY = 0.2


# -- server ----------------------------------------------------------------------------------------
@dataclass
class _Served:
    url: str
    ws_url: str
    http: Any  # httpx.Client
    mode: str  # "subprocess" or "inprocess"
    cell: Any = None  # the in-process CellService (inprocess mode only)
    pid: int | None = None  # the daemon's process id (subprocess mode only)

    def dispatch_metrics(self) -> dict[str, dict[str, Any]]:
        """Per robot: ``ticks``, ``missed_ticks``, ``lateness`` (cumulative histogram) and
        ``lateness_max`` [s] (``nan`` when read from ``/metrics``, which has no max)."""
        if self.cell is not None:
            return {rid: d.metrics() for rid, d in self.cell.runtime.dispatchers.items()}
        r = _request(self.http, "GET", "/metrics")
        if r.status_code != 200:
            raise WosplanError(f"GET /metrics: {r.status_code} {r.text[:300]}")
        return dispatch_metrics(r.text)


@contextlib.contextmanager
def _serve_subprocess(clock: str) -> Iterator[_Served]:
    """``wosplan serve`` as a child process on a free loopback port; SIGINT (then kill) on exit."""
    import httpx

    if clock != "realtime":
        raise WosplanError("only --clock realtime is supported")
    with spawn_daemon() as d, httpx.Client(base_url=d.url, timeout=30) as http:
        yield _Served(d.url, d.ws_url, http, "subprocess", pid=d.pid)


@contextlib.contextmanager
def _serve_inprocess(clock: str) -> Iterator[_Served]:
    """The real daemon on a free loopback port (cell + app + uvicorn thread); stopped on exit."""
    import httpx

    from wosplan.config import load_cell
    from wosplan.server.app import create_app
    from wosplan.server.config import ServerSettings
    from wosplan.server.run import ServeRefusedError, serve_in_thread
    from wosplan.service.cell import CellService

    logging.getLogger("wosplan.access").setLevel(logging.WARNING)
    cell = CellService(load_cell(), clock_mode=clock)  # type: ignore[arg-type]
    try:
        app = create_app(cell, owns_cell=True, start_paused=False)
        with serve_in_thread(app, ServerSettings(log_level="warning"), thread_name="uvicorn") as srv:
            http = httpx.Client(base_url=srv.url, timeout=30)
            try:
                yield _Served(srv.url, srv.ws_url, http, "inprocess", cell=cell)
            finally:
                http.close()
    except ServeRefusedError as exc:
        raise WosplanError(f"the daemon did not start: {exc}") from exc
    finally:
        cell.stop()


def _serve(clock: str, mode: str = "subprocess") -> contextlib.AbstractContextManager[_Served]:
    if mode == "subprocess":
        return _serve_subprocess(clock)
    if mode == "inprocess":
        return _serve_inprocess(clock)
    raise WosplanError(f"--daemon must be subprocess or inprocess, not {mode!r}")


def _request(http: Any, method: str, path: str, body: Any = None) -> Any:
    """One housekeeping request, sent again once when the daemon had just closed the idle keep-alive
    connection it went out on (uvicorn closes them after 5 s; the request was never read)."""
    import httpx

    for attempt in (0, 1):
        try:
            return http.request(method, path, json=body) if body is not None else http.request(method, path)
        except httpx.RemoteProtocolError:
            if attempt:
                raise
    raise AssertionError("unreachable")


def _ok(s: _Served, method: str, path: str, body: Any = None) -> dict[str, Any]:
    r = _request(s.http, method, path, body)
    if r.status_code != 200:
        raise WosplanError(f"{method} {path}: {r.status_code} {r.text[:300]}")
    return r.json()


# -- measurement helpers ---------------------------------------------------------------------------
class _Meter:
    """Dispatcher metrics, daemon and client CPU over one scenario.

    In-process: the dispatchers' own ``metrics()`` and the CPU of this one process (daemon and
    clients together). Subprocess: ``/metrics`` and the daemon's ``/proc/<pid>/stat``
    utime + stime; the clients' CPU (this process) is reported separately.
    """

    def __init__(self, s: _Served) -> None:
        self.s = s
        # the machine's floor in the same window: a bare loop at the dispatchers' rate in a process
        # of its own (none in-process, which is for machines that cannot spawn); started first, so
        # that its start-up is outside the window
        self.floor = FloorProbe(FLOOR_HZ) if s.pid is not None else None
        self.before = s.dispatch_metrics()
        self.threads0 = _thread_cpu()
        self.daemon0 = proc_cpu(s.pid) if s.pid is not None else math.nan
        self.children0 = _children_cpu(s.pid if s.pid is not None else os.getpid())
        self.cpu0 = time.process_time()
        self.wall0 = time.perf_counter()

    def finish(self) -> dict[str, Any]:
        wall = time.perf_counter() - self.wall0
        cpu = time.process_time() - self.cpu0
        daemon = (proc_cpu(self.s.pid) - self.daemon0) if self.s.pid is not None else math.nan
        threads1 = _thread_cpu()
        after = self.s.dispatch_metrics()
        per_thread: dict[str, float] = {}
        for key, t1 in threads1.items():
            name = key[1]
            per_thread[name] = per_thread.get(name, 0.0) + (t1 - self.threads0.get(key, 0.0)) / wall
        busiest = {k: round(v, 4) for k, v in sorted(per_thread.items(), key=lambda kv: -kv[1])[:6]}
        dispatch = {
            rid: lateness_delta(self.before[rid], m1, _hist_of(self.s, rid)) for rid, m1 in after.items()
        }
        children1 = _children_cpu(self.s.pid if self.s.pid is not None else os.getpid())
        # the daemon's child processes: the physics process (CellRuntime physics="process")
        physics = sum(v - self.children0.get(k, 0.0) for k, v in children1.items())
        out: dict[str, Any] = {"wall_s": wall, "physics_cpu_fraction": physics / wall}
        if self.s.pid is not None:
            out["cpu_fraction"] = daemon / wall  # the daemon process
            out["cpu_scope"] = "daemon process"
            out["client_cpu_fraction"] = cpu / wall
            out["client_cpu_threads"] = busiest
        else:
            out["cpu_fraction"] = cpu / wall
            out["cpu_scope"] = "daemon and clients (one process)"
            out["cpu_threads"] = busiest
        out["loadavg"] = list(os.getloadavg())
        out["dispatch"] = dispatch
        out["floor"] = self.floor.finish() if self.floor is not None else None
        return out

    def close(self) -> None:
        """Stop the floor probe without figures (the scenario failed); a no-op after :meth:`finish`."""
        if self.floor is not None:
            self.floor.close()


def _children_cpu(pid: int) -> dict[int, float]:
    """CPU seconds of every child process of ``pid`` (the physics process), by child pid."""
    return {c: proc_cpu(c) for c in child_pids(pid)}


def _hist_of(s: _Served, rid: str) -> Any:
    """The dispatcher's own histogram in-process (it knows the max); None over the wire."""
    return s.cell.runtime.dispatchers[rid].lateness if s.cell is not None else None


def _thread_cpu() -> dict[tuple[int, str], float]:
    """CPU seconds (user + system) of every live thread of this process, keyed (native id, name)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[tuple[int, str], float] = {}
    with contextlib.suppress(OSError):
        for tid in os.listdir("/proc/self/task"):
            fields = stat_fields(f"self/task/{tid}")
            if fields is None:
                continue
            name = names.get(int(tid)) or _comm(tid)  # native threads threading does not know
            # one key per kind of thread (strip numeric suffixes such as "ThreadPoolExecutor-0_3")
            out[(int(tid), name.rstrip("0123456789_-") or name)] = (int(fields[11]) + int(fields[12])) / _TICK
    return out


_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _comm(tid: str) -> str:
    try:
        with open(f"/proc/self/task/{tid}/comm", encoding="ascii") as fh:
            return fh.read().strip()
    except OSError:
        return tid


def _summ(values: list[float]) -> dict[str, float] | None:
    return summarize(values) if values else None


def _count(counts: dict[str, int], key: str) -> None:
    counts[key] = counts.get(key, 0) + 1


@dataclass
class _Replies:
    """The replies of one stream of requests: latencies [ms], results, error codes and the limits
    named by refusals."""

    lat: list[float] = field(default_factory=list)
    results: list[dict[str, Any]] = field(default_factory=list)
    errors: dict[str, int] = field(default_factory=dict)
    limits: dict[str, int] = field(default_factory=dict)

    def add(self, ms: float, ok: bool, res: dict[str, Any]) -> None:
        self.lat.append(ms)
        if ok:
            self.results.append(res)
            return
        _count(self.errors, res["code"])
        if lim := res.get("details", {}).get("limit"):
            _count(self.limits, lim)

    def figures(self) -> dict[str, Any]:
        """Latency summary, plan/ik time from the replies, applied-policy counts and error codes."""
        applied: dict[str, int] = {}
        for r in self.results:
            _count(applied, r.get("plan", {}).get("applied", "none"))
        timing = [r["timing"] for r in self.results]
        return {
            "requests": len(self.lat),
            "latency": _summ(self.lat),
            "plan": _summ([t["plan_ms"] for t in timing]),
            "ik": _summ([t["ik_ms"] for t in timing if t.get("ik_ms", 0.0) > 0.0]),
            "applied": applied,
            "errors": self.errors,
        }


def _rest(s: _Served, robots: tuple[str, ...] = ("fr3",), settle: float = 0.6) -> None:
    for rid in robots:
        _ok(s, "POST", f"/v1/robots/{rid}/stop")
    time.sleep(settle)


# -- Cartesian targets -----------------------------------------------------------------------------
def _circle_target(home: list[float], t: float, radius: float = 0.05, period: float = 8.0) -> list[float]:
    """The moving teleop target: ``home`` pose shifted on a y-z circle (and a 1 cm x wobble)."""
    w = 2 * math.pi * t / period
    p = list(home)
    p[0] += 0.01 * math.sin(2 * w)
    p[1] += radius * math.sin(w)
    p[2] += radius * (math.cos(w) - 1.0)
    return p


class _Client:
    """One request/reply channel to the daemon: a WebSocket (sync) or the HTTP keep-alive client."""

    def __init__(self, s: _Served, transport: str) -> None:
        self.s = s
        self.transport = transport
        self.ws: Any = None
        self._stack = contextlib.ExitStack()
        if transport == "ws":
            from websockets.sync.client import connect

            self.ws = self._stack.enter_context(connect(s.ws_url, max_size=None))
        self.k = 0

    def move(self, robot: str, kind: str, payload: dict[str, Any]) -> tuple[float, bool, dict[str, Any]]:
        """Send one move; ``(latency_ms, ok, result_or_error)``."""
        self.k += 1
        if self.ws is not None:
            frame = json.dumps({"id": self.k, "robot_id": robot, "type": kind, "payload": payload})
            t0 = time.perf_counter()
            self.ws.send(frame)
            reply = json.loads(self.ws.recv(timeout=30))
            lat = (time.perf_counter() - t0) * 1e3
            if reply.get("id") != self.k:
                raise WosplanError(f"reply id {reply.get('id')} for request {self.k}")
            return lat, bool(reply["ok"]), reply["result"] if reply["ok"] else reply["error"]
        body = json.dumps(payload)
        t0 = time.perf_counter()
        r = self.s.http.post(
            f"/v1/robots/{robot}/{kind}", content=body, headers={"Content-Type": "application/json"}
        )
        data = r.json()
        lat = (time.perf_counter() - t0) * 1e3
        ok = r.status_code == 200
        return lat, ok, data if ok else data["error"]

    def close(self) -> None:
        """Close the WebSocket (if any)."""
        self._stack.close()


def _collect(client: _Client, robot: str, kind: str, payloads: Iterator[dict[str, Any]]) -> dict[str, Any]:
    """Send every payload (the iterator paces them); the reply figures."""
    replies = _Replies()
    for payload in payloads:
        replies.add(*client.move(robot, kind, payload))
    return replies.figures()


# -- scenarios -------------------------------------------------------------------------------------
def _offline(s: _Served, seconds: float) -> dict[str, Any]:
    home = _ok(s, "GET", "/v1/robots/fr3/state")["pose"]
    line = [
        {"pose": [home[0], home[1] - 0.15 + 0.05 * i, *home[2:]], "duration": 0.8 if i == 0 else 0.25}
        for i in range(7)
    ]
    circle = []
    for i in range(18):
        a = 2 * math.pi * i / 17
        p = [home[0], home[1] + 0.08 * math.sin(a), home[2] + 0.08 * (math.cos(a) - 1.0), *home[3:]]
        circle.append({"pose": p, "duration": 0.8 if i == 0 else 0.15})
    client = _Client(s, "http")

    def payloads() -> Iterator[dict[str, Any]]:
        for k, _ in paced(2.5, seconds):
            yield {"waypoints": line if k % 2 == 0 else circle, "on_infeasible": "stretch"}

    replies = {"line": _Replies(), "circle": _Replies()}
    for k, p in enumerate(payloads()):
        replies["line" if k % 2 == 0 else "circle"].add(*client.move("fr3", "rt-move-cartesian", p))
    out = {key: r.figures() for key, r in replies.items()}
    return {"waypoints": {"line": 7, "circle": 18}, **out}


def _interruptible(s: _Served, seconds: float) -> dict[str, Any]:
    home = _ok(s, "GET", "/v1/robots/fr3/state")["pose"]
    offsets = [(0.06, 0.0), (0.0, -0.06), (-0.06, 0.0), (0.0, 0.04)]
    client = _Client(s, "http")

    def payloads() -> Iterator[dict[str, Any]]:
        for k, _ in paced(1.0, max(seconds, 2.0)):
            dy, dz = offsets[k % len(offsets)]
            pose = [home[0], home[1] + dy, home[2] + dz, *home[3:]]
            yield {"waypoints": [{"pose": pose, "duration": 1.5}], "on_infeasible": "stretch"}

    return _collect(client, "fr3", "rt-move-cartesian", payloads())


def _teleop_payloads(home: list[float], rate: float, seconds: float) -> Iterator[dict[str, Any]]:
    t0 = time.perf_counter()
    for _, t_k in paced(rate, seconds):
        t = t_k - t0
        wps = [
            {"pose": _circle_target(home, t - TELEOP_D * j), "duration": TELEOP_D}
            for j in range(TELEOP_N - 1, -1, -1)
        ]
        yield {"waypoints": wps, "on_infeasible": "tail"}


def _teleop(s: _Served, seconds: float, transport: str, robot: str = "fr3") -> dict[str, Any]:
    home = _ok(s, "GET", f"/v1/robots/{robot}/state")["pose"]
    client = _Client(s, transport)
    try:
        return _collect(client, robot, "rt-move-cartesian", _teleop_payloads(home, TELEOP_HZ, seconds))
    finally:
        client.close()


def _three_robots(s: _Served, seconds: float, robots: tuple[str, ...]) -> dict[str, Any]:
    homes = {r: _ok(s, "GET", f"/v1/robots/{r}/state")["pose"] for r in robots}
    clients = {r: _Client(s, "ws") for r in robots}
    out: dict[str, Any] = {}
    failures: list[BaseException] = []

    def drive(r: str) -> None:
        try:
            out[r] = _collect(
                clients[r], r, "rt-move-cartesian", _teleop_payloads(homes[r], TELEOP_HZ, seconds)
            )
        except BaseException as exc:  # reported after the join
            failures.append(exc)

    threads = [threading.Thread(target=drive, args=(r,), name=f"bench-{r}") for r in robots]
    for t in threads:
        t.start()
    for t in threads:
        t.join(seconds + 60)
    for c in clients.values():
        c.close()
    if failures:
        raise WosplanError(f"three-robot client failed: {failures[0]!r}")
    return {"robots": out}


def _operator(home: np.ndarray, t0: float) -> Callable[[float], np.ndarray]:
    """The joint path of the streaming tests (robot clock): ramp-in, 0.5 s pause at t0 + 2 s."""

    def q(t: float) -> np.ndarray:
        tau = max(t - t0, 0.0)
        tt = tau if tau < 2.0 else (2.0 if tau < 2.5 else tau - 0.5)
        return home + AMP * np.sin(W_OP * tt) * min(1.0, tau / 0.6) ** 2

    return q


def _best_lag(
    tr: dict[str, np.ndarray], op: Callable[[float], np.ndarray], t_from: float, t_to: float
) -> tuple[float, float]:
    """The delay d [s] best mapping q_ref(t) onto op(t - d) over [t_from, t_to], and the error there."""
    m = (tr["t"] >= t_from) & (tr["t"] <= t_to)
    t, q = tr["t"][m], tr["q_ref"][m]
    if t.size < 2:
        return math.nan, math.nan
    best = (math.inf, math.nan)
    for d in np.arange(0.0, 0.6, 0.005):
        err = float(np.abs(q - np.array([op(x - d) for x in t])).max())
        best = min(best, (err, float(d)))
    return best[1], best[0]


def _go_home(s: _Served, robot: str = "fr3", duration: float = 2.0) -> np.ndarray:
    """Move to the robot's configured home and wait there, so every case starts from the same state
    (starting from wherever the previous case ended walks the operator path into joint limits)."""
    from wosplan.config import load_cell

    home = load_cell().robot(robot).home
    body = {"waypoints": [{"q": home.tolist(), "duration": duration}], "on_infeasible": "stretch"}
    ans = _ok(s, "POST", f"/v1/robots/{robot}/rt-move-joint", body)
    time.sleep(float(ans["duration"]) + 0.3)  # as planned: `stretch` may have lengthened it
    return home


def _streaming_case(
    s: _Served, seconds: float, rate: float, policy: str, timestamps: bool, home_s: float = 2.0
) -> dict[str, Any]:
    _rest(s)
    home = _go_home(s, duration=home_s)
    # map perf_counter to the robot clock once (realtime: both are monotonic wall clocks)
    a = time.perf_counter()
    robot_t = _ok(s, "GET", "/v1/clock")["time"]
    offset = robot_t - 0.5 * (a + time.perf_counter())
    t0 = time.perf_counter() + offset
    op = _operator(home, t0)
    D = 1.0 / rate
    client = _Client(s, "ws")

    def payloads() -> Iterator[dict[str, Any]]:
        for _, t_k in paced(rate, seconds):
            now = t_k + offset
            taus = now - D * np.arange(TELEOP_N - 1, -1, -1)
            if timestamps:
                wps = [{"q": op(t).tolist(), "time": float(t + TS_DELAY)} for t in taus]
            else:
                wps = [{"q": op(t).tolist(), "duration": D} for t in taus]
            yield {"waypoints": wps, "on_infeasible": policy}

    replies = _Replies()
    try:
        for p in payloads():
            replies.add(*client.move("fr3", "rt-move-joint", p))
    finally:
        client.close()
    t_end = time.perf_counter() + offset
    time.sleep(0.05)
    results = replies.results
    figs = replies.figures()
    ext = [r["plan"]["tail_extension"] for r in results if r.get("plan", {}).get("applied") == "tail"]
    figs["refused"] = sum(replies.errors.values())
    figs["refused_limits"] = replies.limits
    figs["tail_extension_mean_s"] = float(np.mean(ext)) if ext else 0.0
    figs["dropped_waypoints"] = sum(int(r.get("dropped_waypoints", 0)) for r in results)
    lag = err = math.nan
    if results:
        data = _ok(s, "GET", f"/v1/robots/fr3/trace?last={seconds + 2.0:.3f}")
        tr = {k: np.asarray(v, dtype=float) for k, v in data.items()}
        t_from = t0 + min(1.0, 0.3 * seconds)
        lag, err = _best_lag(tr, op, t_from, t_end)
    figs["lag_ms"] = lag * 1e3
    figs["lag_error_mrad"] = err * 1e3
    return figs


def _streaming(s: _Served, seconds: float, quick: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for rate in (25.0, 50.0):
        for policy, ts in (("tail", False), ("reject", False), ("tail", True)):
            key = f"{rate:g}hz_{policy}{'_timestamped' if ts else ''}"
            # --quick: the way home as fast as the limits allow (stretch), not a leisurely 2 s
            out[key] = _streaming_case(s, seconds, rate, policy, ts, home_s=0.3 if quick else 2.0)
    return out


# -- run -------------------------------------------------------------------------------------------
def run(
    seconds: float = 5.0,
    clock: str = "realtime",
    robots: tuple[str, ...] = ("fr3", "lite6", "ur5"),
    quick: bool = False,
    scenarios: tuple[str, ...] | None = None,
    daemon: str = "subprocess",
) -> dict[str, Any]:
    """Serve the daemon (``daemon``: ``subprocess``, a child ``wosplan serve``, or ``inprocess``, in
    this process) and run every scenario; one JSON-ready dict (each scenario a key)."""
    if clock != "realtime":
        raise WosplanError("only --clock realtime is supported: latency and tick lateness need real time")
    if not (seconds > 0 and math.isfinite(seconds)):
        raise WosplanError("--seconds must be a positive number")
    if daemon not in ("subprocess", "inprocess"):
        raise WosplanError(f"--daemon must be subprocess or inprocess, not {daemon!r}")
    if quick:
        seconds = min(seconds, 1.0)
    plan: list[tuple[str, Callable[[_Served], dict[str, Any]]]] = [
        ("offline", lambda s: _offline(s, seconds)),
        ("interruptible", lambda s: _interruptible(s, seconds)),
        ("teleop_ws", lambda s: _teleop(s, seconds, "ws")),
        ("teleop_http", lambda s: _teleop(s, seconds, "http")),
        ("three_robots", lambda s: _three_robots(s, seconds, robots)),
        ("streaming", lambda s: _streaming(s, seconds, quick)),
    ]
    result: dict[str, Any] = {
        "machine": machine_info(),
        "daemon": daemon,
        "settings": {
            "seconds": seconds,
            "clock": clock,
            "robots": list(robots),
            "quick": quick,
            "teleop": {"waypoints": TELEOP_N, "spacing_s": TELEOP_D, "rate_hz": TELEOP_HZ},
        },
        "loadavg_start": list(os.getloadavg()),
    }
    # the machine's cold penalty, before the daemon starts: the request's own steps back-to-back
    # and after the idle gap a 25 Hz stream leaves (wosplan.bench.cold)
    wants_ws = scenarios is None or "teleop_ws" in scenarios
    result["machine_cold"] = _cold_probe(20 if quick else COLD_SAMPLES) if wants_ws else None
    with _serve(clock, daemon) as s:
        ids = [r["id"] for r in _ok(s, "GET", "/v1/robots")["robots"]]
        missing = [r for r in robots if r not in ids]
        if missing:
            raise WosplanError(f"unknown robots {missing}; the cell has {ids}")
        time.sleep(0.5)  # let the dispatchers settle
        # warm-up: the first requests build caches (IK, planner structures, JSON paths)
        _teleop(s, 0.4, "ws")
        _teleop(s, 0.2, "http")
        for name, fn in plan:
            if scenarios is not None and name not in scenarios:
                continue
            _rest(s, robots)
            meter = _Meter(s)
            try:
                figs = fn(s)
                figs["resources"] = meter.finish()
            finally:
                meter.close()  # after finish() a no-op; stops the floor probe if the scenario failed
            result[name] = figs
    if daemon == "subprocess" and (scenarios is None or "teleop_stream" in scenarios):
        # FR3 streams with grid and paper timing beside their echo floor; wosplan.bench.teleop
        # runs daemons of its own (one per timing), after this one stopped
        from wosplan.bench import teleop

        result["teleop_stream"] = teleop.run(seconds, rates=(25.0,) if quick else teleop.RATES)
    result["loadavg_end"] = list(os.getloadavg())
    result["targets"] = _targets(result)
    return result


def _cold_probe(samples: int) -> dict[str, Any] | None:
    """FR3's request steps warm and after COLD_IDLE_MS of idle (None, with a warning, if the probe
    cannot run)."""
    from wosplan.bench import cold

    try:
        r = cold.run("fr3", samples, sleeps_ms=(0.0, COLD_IDLE_MS))
    except WosplanError as exc:  # a probe that cannot run is no reason to stop the bench
        logging.getLogger("wosplan.bench").warning("cold-penalty probe skipped: %s", exc)
        return None
    rows = r["p50_ms"]
    idle = f"{COLD_IDLE_MS:g}"
    return {
        "robot": "fr3",
        "samples": samples,
        "idle_ms": COLD_IDLE_MS,
        "warm_ms": rows["0"]["total"],
        "cold_ms": rows[idle]["total"],
        "ratio": r["ratio_to_warm"][idle],
        "steps_ms": rows,
    }


def _targets(r: dict[str, Any]) -> dict[str, Any]:
    """Issue 6's goals against what was measured (``None`` when the scenario did not run)."""
    out: dict[str, Any] = {}
    ws, http = r.get("teleop_ws", {}).get("latency"), r.get("teleop_http", {}).get("latency")
    if ws:
        out["teleop_ws_p50_ms"] = {
            "goal": TARGETS["teleop_ws_p50_ms"],
            "measured": ws["p50_ms"],
            "met": ws["p50_ms"] <= TARGETS["teleop_ws_p50_ms"],
        }
        mc = r.get("machine_cold")
        if mc:  # what the request's own steps cost on this machine after a stream's idle gap
            out["teleop_ws_p50_ms"]["cold_steps_ms"] = mc["cold_ms"]
            out["teleop_ws_p50_ms"]["warm_steps_ms"] = mc["warm_ms"]
        out["teleop_ws_p99_ms"] = {
            "goal": TARGETS["teleop_ws_p99_ms"],
            "measured": ws["p99_ms"],
            "met": ws["p99_ms"] <= TARGETS["teleop_ws_p99_ms"],
        }
    if http:
        out["teleop_http_p50_ms"] = {
            "goal": TARGETS["teleop_http_p50_ms"],
            "measured": http["p50_ms"],
            "met": http["p50_ms"] <= TARGETS["teleop_http_p50_ms"],
        }
    if ws and http:
        out["http_over_ws_p50"] = http["p50_ms"] / ws["p50_ms"]
    three = r.get("three_robots")
    if three:
        missed = {rid: d["missed_ticks"] for rid, d in three["resources"]["dispatch"].items()}
        out["three_robots_no_missed_tick"] = {"goal": 0, "measured": missed, "met": not any(missed.values())}
        floor = three["resources"].get("floor")
        if floor:  # what a bare loop missed in the same window: the part the machine causes
            out["three_robots_no_missed_tick"]["floor_missed"] = floor["missed_ticks"]
    return out


# -- output ----------------------------------------------------------------------------------------
def public(r: dict[str, Any]) -> dict[str, Any]:
    """The result, with NaN replaced by None so it is strict JSON."""
    return strict_json(r)  # type: ignore[no-any-return]


def _lat_line(name: str, figs: dict[str, Any]) -> list[str]:
    lines = []
    if figs.get("latency"):
        lines.append(format_summary(f"{name} reply", figs["latency"], width=30))
    if figs.get("plan"):
        lines.append(format_summary(f"{name} plan_ms", figs["plan"], width=30))
    if figs.get("ik"):
        lines.append(format_summary(f"{name} ik_ms", figs["ik"], width=30))
    return lines


def _res_line(res: dict[str, Any]) -> str:
    disp = "; ".join(
        f"{rid}: late p50 {d['lateness_p50_ms']:.3f} p99 {d['lateness_p99_ms']:.3f}"
        f" max {d['lateness_max_ms']:.3f} ms,"
        f" missed {d['missed_ticks']}/{d['ticks']}"
        for rid, d in res["dispatch"].items()
    )
    if "client_cpu_fraction" in res:
        top = ", ".join(f"{k} {v:.2f}" for k, v in list(res["client_cpu_threads"].items())[:3])
        cpu = (
            f"daemon cpu {res['cpu_fraction']:.2f} core (+ physics process "
            f"{res.get('physics_cpu_fraction', 0.0):.2f}), client {res['client_cpu_fraction']:.2f} ({top})"
        )
    else:
        top = ", ".join(f"{k} {v:.2f}" for k, v in list(res["cpu_threads"].items())[:4])
        cpu = (
            f"cpu {res['cpu_fraction']:.2f} core (threads: {top}; + physics process "
            f"{res.get('physics_cpu_fraction', 0.0):.2f})"
        )
    text = f"    {cpu}; load {res['loadavg'][0]:.2f}\n    dispatch {disp}"
    fl = res.get("floor")
    if fl and fl["ticks"]:
        text += (
            f"\n    machine floor (a bare {fl['control_hz']:g} Hz loop in its own process, same window): "
            f"late p50 {fl['lateness_p50_ms']:.3f} p99 {fl['lateness_p99_ms']:.3f} max "
            f"{fl['lateness_max_ms']:.3f} ms, missed {fl['missed_ticks']}/{fl['ticks']}"
        )
    return text


def format_text(r: dict[str, Any]) -> str:
    """A compact text report of every scenario."""
    m = r["machine"]
    st = r["settings"]
    sub = r.get("daemon", "inprocess") == "subprocess"
    where = "child process" if sub else "in-process"
    lines = [
        f"wosplan bench e2e: real daemon ({where}) on 127.0.0.1 ({st['clock']}),"
        f" {st['seconds']:g} s per scenario",
        f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; load average at start "
        f"{' '.join(f'{x:.2f}' for x in r['loadavg_start'])}",
        summary_header(width=30),
    ]
    mc = r.get("machine_cold")
    if mc:
        lines.insert(
            2,
            f"machine's cold penalty (wosplan.bench.cold, before the daemon started): fr3's validation, IK "
            f"and plan p50 {mc['warm_ms']:.3f} ms back-to-back, {mc['cold_ms']:.3f} ms after "
            f"{mc['idle_ms']:g} ms idle ({mc['ratio']:.1f}x)",
        )
    for name in ("offline", "interruptible", "teleop_ws", "teleop_http", "three_robots", "streaming"):
        if name not in r:
            continue
        figs = r[name]
        lines.append(f"[{name}]")
        if name == "offline":
            for key in ("line", "circle"):
                lines += _lat_line(f"  {key}", figs[key])
        elif name == "three_robots":
            for rid, f in figs["robots"].items():
                lines += _lat_line(f"  {rid}", f)
                if f["errors"]:
                    lines.append(f"    errors {f['errors']}")
        elif name == "streaming":
            for key, f in figs.items():
                if key == "resources":
                    continue
                lines += _lat_line(f"  {key}", f)[:1]
                lines.append(
                    f"    refused {f['refused']}/{f['requests']} {f['refused_limits'] or ''}"
                    f" applied {f['applied']}"
                    f" tail+ {f['tail_extension_mean_s'] * 1e3:.0f} ms, lag {f['lag_ms']:.0f} ms"
                    f" (err {f['lag_error_mrad']:.1f} mrad), dropped {f['dropped_waypoints']}"
                )
        else:
            lines += _lat_line("  fr3", figs)
            if figs["errors"]:
                lines.append(f"    errors {figs['errors']}")
        lines.append(_res_line(figs["resources"]))
    if r.get("teleop_stream"):
        from wosplan.bench import teleop

        lines.append("[teleop_stream] (issue 19: grid and paper timing, each beside the echo floor)")
        lines.append(teleop.format_text(r["teleop_stream"]))
    lines.append("[targets, issue 6]")
    for k, v in r["targets"].items():
        if isinstance(v, dict):
            line = f"  {k}: goal {v['goal']}, measured {v['measured']}, {'met' if v['met'] else 'MISSED'}"
            if "floor_missed" in v:
                line += f" (a bare loop in its own process missed {v['floor_missed']} in the same window)"
            if "cold_steps_ms" in v:
                line += (
                    f" (validation, IK and plan alone: {v['warm_steps_ms']:.2f} ms warm, "
                    f"{v['cold_steps_ms']:.2f} ms after the idle gap)"
                )
            lines.append(line)
        else:
            lines.append(f"  {k}: {v:.2f}")
    lines.append(
        f"load average at end {' '.join(f'{x:.2f}' for x in r['loadavg_end'])} "
        + ("(clients in their own process)" if sub else "(clients share the daemon's process and GIL)")
    )
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:  # type: ignore[type-arg]
    """Register ``e2e`` on a bench sub-parser set."""
    p = sub.add_parser(
        "e2e",
        help="the daemon end to end over loopback HTTP and WebSocket",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, default=5.0, help="length of each scenario [s] (default 5)")
    p.add_argument(
        "--clock",
        choices=["realtime"],
        default="realtime",
        help="daemon clock (realtime only: latency and lateness need real time)",
    )
    p.add_argument(
        "--robots",
        nargs="+",
        default=["fr3", "lite6", "ur5"],
        help="robots of the simultaneous-streams scenario (default fr3 lite6 ur5)",
    )
    p.add_argument(
        "--scenarios",
        nargs="+",
        default=None,
        choices=[
            "offline",
            "interruptible",
            "teleop_ws",
            "teleop_http",
            "three_robots",
            "streaming",
            "teleop_stream",
        ],
        help="run only these scenarios",
    )
    p.add_argument(
        "--daemon",
        choices=["subprocess", "inprocess"],
        default="subprocess",
        help="subprocess (default): run `wosplan serve` as a child process, so the clients do not share "
        "its GIL; inprocess: the daemon in this process (where spawning is not possible; the clients "
        "inflate its latency and tick lateness)",
    )
    p.add_argument("--quick", action="store_true", help="a handful of samples per scenario (smoke test)")
    p.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    other = p.add_mutually_exclusive_group()
    other.add_argument(
        "--mqtt",
        metavar="URL",
        help="instead of the scenarios: `wosplan bench mqtt --broker URL` (the teleop round trip through "
        "the broker beside the WebSocket and a bare MQTT echo, and the state fan-out)",
    )
    other.add_argument(
        "--cell",
        metavar="FILE",
        help="a cell with a libfranka robot (configs/cells/franka.toml): instead of the scenarios, "
        "`wosplan bench franka` (a franka-sim started for the run, beside the pybullet FR3)",
    )
    p.set_defaults(func=run_cli)
    return p


def _delegate(args: argparse.Namespace) -> int:
    """``--mqtt`` / ``--cell``: run that bench with its own parser's defaults (same output)."""
    import importlib

    if args.mqtt is not None:
        name, argv = "mqtt", ["--broker", args.mqtt]
    else:
        from pathlib import Path

        from wosplan.config.loader import load_cell

        try:
            kinds = {r.driver.kind for r in load_cell(Path(args.cell)).robots}
        except WosplanError as exc:
            print(f"wosplan bench e2e --cell: {exc.message}", file=sys.stderr)
            return 2
        if "libfranka" not in kinds:
            print(
                f"wosplan bench e2e --cell: {args.cell} has no libfranka robot (driver kinds: "
                f"{', '.join(sorted(kinds))}); --cell runs the libfranka bench, e.g. with "
                "configs/cells/franka.toml",
                file=sys.stderr,
            )
            return 2
        name, argv = "franka", []
    parser = argparse.ArgumentParser(prog="wosplan bench")
    importlib.import_module(f"wosplan.bench.{name}").add_parser(parser.add_subparsers())
    argv += ["--seconds", f"{args.seconds:g}", *(["--json"] if args.json else [])]
    ns = parser.parse_args([name, *argv])
    return int(ns.func(ns))


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of ``wosplan bench e2e``; returns the exit code."""
    if getattr(args, "mqtt", None) is not None or getattr(args, "cell", None) is not None:
        return _delegate(args)
    for module in ("httpx", "pybullet"):  # the clients; the daemon it starts (either way)
        require(module, "wosplan bench e2e")
    try:
        r = run(
            args.seconds,
            args.clock,
            tuple(args.robots),
            args.quick,
            tuple(args.scenarios) if args.scenarios else None,
            args.daemon,
        )
    except WosplanError as exc:
        print(f"wosplan bench e2e: {exc.message}", file=sys.stderr)
        return 2
    print(json.dumps(public(r), indent=2) if args.json else format_text(r))
    return 0
